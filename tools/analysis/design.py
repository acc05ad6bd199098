"""The law designer behind ``rideblend design``: coefficients of a law for a road, a speed and a force budget.

Model: :mod:`rideblend_analysis.law_model` (the plant's own continuous model, rigid or unsprung, its IMU
filter, the zero-order hold's T/2 and the loop latency, the motor lag). The plant's responses do not
depend on the law, so a :class:`Problem` computes them once on three grids (the a_w bands, the force
band 0..road band, the margin band 0..Nyquist) and one evaluation of a law is vector arithmetic.

Objective and constraints (``scipy.optimize.minimize``, SLSQP, several starts):

* minimise a_w(closed) / a_w(open) (ISO 2631-1 W_k, as the HIL prediction);
* front-axle force RMS over the road band = the budget (equality);
* modulus margin |1 + L(f)| >= ``MARGIN_MIN`` on every line up to Nyquist (the issue's |1 - L| in its
  sign convention);
* stability: a margin alone does not exclude a loop gain that circles -1 at a distance (found so: a pitch
  gain that made |1 + L| >= 1 everywhere and the loop unstable). Nyquist's criterion on the exact sampled
  loop gain L_d (:func:`rideblend_analysis.design_ss.sampled_plant_response`): 1 + L_d must not wind around
  0 (a constraint on its phase turn over 0..Nyquist), and a result is accepted only if the eigenvalues of the
  discrete closed loop in state space (:mod:`rideblend_analysis.design_ss`) lie inside the unit circle;
* the torque request's rate: the firmware slews the request at ``limits.max_torque_rate_nm_per_s`` per
  motor and the inverter its target at ``inverter.rate_limit_nm_per_s``, i.e. 2 min(rates) / R_w per axle; a Gaussian request rate exceeds it with probability
  P = 2 Q(limit / sigma), so sigma <= limit / z with z = ``norm.isf(RATE_EXCEED_PROB / 2)`` (2.58 for 1 %).

Parameters: each filter is one biquad of :mod:`rideblend_analysis.design_params` (gain, zero and pole
natural frequencies and dampings, stable by construction); the preview offset is a design variable.
``skyhook`` has (c, tau), ``p`` only Kp (solved from the budget, no optimisation).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, stats

from firmware_py.calibration import Calibration, FilterCal, PreviewCal, SkyhookCal
from plant_sim import iso2631, iso8608
from plant_sim.body import road_band_hz
from rideblend_analysis import design_params as dp
from rideblend_analysis import design_ss as dss
from rideblend_analysis import law_model as lm
from rideblend_analysis import rate_limit as rl
from rideblend_analysis.study import Grids, rms_grid_hz

#: Smallest modulus margin min |1 + L| a design may have (the issue's robustness constraint).
MARGIN_MIN = 0.5
#: The margin the optimiser holds on its coarser grid, so the fine grid's minimum stays >= MARGIN_MIN.
MARGIN_DESIGN = 0.52
#: How many of the smallest |1 + L| lines the optimiser constrains (all of them would make its QP slow).
MARGIN_WORST = 24
#: Largest probability that the request's rate exceeds the firmware's rate limit (Gaussian).
RATE_EXCEED_PROB = 0.01
#: Law names the designer knows.
LAWS = ("p", "skyhook", "filter", "preview")
#: Bounds of the preview offset as a design variable (ms; the calibration allows 0..100).
OFFSET_MS_RANGE = (0.0, 60.0)


class DesignError(ValueError):
    """A design cannot be made (budget not reachable within the margin, bad argument)."""


def rate_sigma_max(cal: Calibration, pcfg) -> float:
    """Largest RMS of the axle-force request's rate (N/s) with P(|rate| > limit) <= RATE_EXCEED_PROB, the limit
    the firmware's and the plant's inverter's slew rates allow together (:func:`rate_limit.axle_rate_n_per_s`)."""
    return rl.axle_rate_n_per_s(cal, pcfg) / float(stats.norm.isf(RATE_EXCEED_PROB / 2.0))


def _trapezoid_weights(f: np.ndarray) -> np.ndarray:
    w = np.zeros_like(f)
    d = np.diff(f)
    w[:-1] += d / 2
    w[1:] += d / 2
    return w


def aw_weights(f_hz: np.ndarray) -> np.ndarray:
    """c with a_w^2 = c @ PSD for ``iso2631.aw_from_psd`` (table weights) on this grid: that function is
    linear in the PSD, so c is its value on the unit vectors."""
    return np.asarray(iso2631.aw_from_psd(f_hz, np.eye(len(f_hz)))) ** 2


@dataclass
class Problem:
    """Everything of one design that does not depend on the law (see the module docstring)."""

    pcfg: object
    cal: Calibration
    road_k: float
    speed_mps: float
    delay_s: float
    law_speed_mps: float = None
    period_s: float = field(init=False)
    pr: dict = field(init=False)
    zinv: dict = field(init=False)
    w: dict = field(init=False)
    aw_open: float = field(init=False)
    rate_sigma_max: float = field(init=False)

    def __post_init__(self):
        self.period_s = self.cal.control.period_s
        if self.law_speed_mps is None:
            self.law_speed_mps = self.speed_mps
        grids = {"aw": Grids.default().aw_f_hz, "force": rms_grid_hz(road_band_hz(self.pcfg)),
                 "margin": lm.margin_grid_hz(self.period_s, spacing_hz=0.5)}
        self.pr = {k: lm.plant_responses(self.pcfg, f, self.speed_mps) for k, f in grids.items()}
        self.zinv = {k: np.exp(-2j * np.pi * f * self.period_s) for k, f in grids.items()}
        road = {k: iso8608.road_psd_temporal(f, self.road_k, self.speed_mps) for k, f in grids.items()}
        fa = grids["aw"]
        self.w = {"aw": aw_weights(fa) * road["aw"], "force": _trapezoid_weights(grids["force"]) * road["force"]}
        self.aw_open = math.sqrt(float(self.w["aw"] @ np.abs(self.pr["aw"].acc_road) ** 2))
        zf = self.zinv["force"]
        self.w["request_rate"] = self.w["force"] * np.abs((1.0 - zf) / self.period_s) ** 2
        self.rate_sigma_max = rate_sigma_max(self.cal, self.pcfg)
        # the sampled plant's exact response for Nyquist's criterion (whole periods of latency beyond T/2)
        self.delay_periods = max(int(round((self.delay_s - self.period_s / 2) / self.period_s)), 0)
        self.pd = dss.sampled_plant_response(self.pcfg, self.period_s, grids["margin"], self.delay_periods)

    def stable(self, spec: "LawSpec") -> bool:
        """All poles of the sampled closed loop inside the unit circle (the state-space eigenvalues)."""
        loop = dss.discrete_loop(self.pcfg, spec.to_calibration(self.cal, self.road_k), self.speed_mps,
                                 delay_periods=self.delay_periods, kp=spec.kp, law_speed_mps=self.law_speed_mps)
        return bool(np.max(np.abs(dss.closed_loop_poles(loop))) < 1.0)

    def evaluate(self, cz: dict, cq: dict, margin: bool = True) -> dict:
        """a_w ratio, force RMS, request-rate RMS and the modulus-margin lines of a law given by its
        responses (dicts grid -> Cz, Cq)."""
        out = {}
        cl = lm.closed_loop_from(self.pr["aw"], cz["aw"], cq["aw"], self.delay_s)
        out["aw_ratio"] = math.sqrt(float(self.w["aw"] @ np.abs(cl["acc_closed"]) ** 2)) / self.aw_open
        cl = lm.closed_loop_from(self.pr["force"], cz["force"], cq["force"], self.delay_s)
        f2 = np.abs(cl["force_xf"]) ** 2
        out["force_rms_n"] = math.sqrt(float(self.w["force"] @ f2))
        # the request (before the motor lag, at the law's output): force / motor lag, rate by the difference
        req2 = f2 / np.abs(self.pr["force"].motor) ** 2
        out["request_rate_rms_n_per_s"] = math.sqrt(float(self.w["request_rate"] @ req2))
        if margin:
            cl = lm.closed_loop_from(self.pr["margin"], cz["margin"], cq["margin"], self.delay_s)
            out["margin_lines"] = np.abs(1.0 + cl["loop_gain"])
            # Nyquist on the exact sampled loop gain over 0..Nyquist (half the unit circle; law and plant are
            # stable, so the closed loop is stable when 1 + L_d does not wind around 0): turns of pi
            ret = 1.0 + cz["margin"] * self.pd[:, 0] + cq["margin"] * self.pd[:, 1]
            ang = np.unwrap(np.angle(ret))
            out["winding"] = float(abs(ang[-1] - ang[0]) / math.pi)
        return out


# --- laws as parameter vectors -----------------------------------------------------------------

@dataclass(frozen=True)
class LawSpec:
    """A law's coefficients, as the calibration will hold them."""

    name: str
    kp: float | None = None
    skyhook: tuple[float, float] | None = None      # (c N s/m, tau s)
    h_sos: tuple = ()
    g_sos: tuple = ()
    hp_sos: tuple = ()
    gp_sos: tuple = ()
    offset_ms: float = 10.0
    params: tuple = ()  # the optimiser's vector it came from (warm starts), empty for p

    def responses(self, prob: Problem) -> tuple[dict, dict]:
        """(Cz, Cq) on each grid of ``prob`` (the same formulas as :func:`law_model.law_response`)."""
        cz, cq = {}, {}
        for k, zinv in prob.zinv.items():
            if self.name == "p":
                cz[k], cq[k] = np.full_like(zinv, self.kp), np.zeros_like(zinv)
                continue
            if self.name == "skyhook":
                c, tau = self.skyhook
                d = math.exp(-prob.period_s / tau)
                cz[k], cq[k] = c * tau * (1 - d) / (1 - d * zinv), np.zeros_like(zinv)
                continue
            a = lm.sos_response(self.h_sos, zinv)
            b = lm.sos_response(self.g_sos, zinv)
            if self.name == "preview":
                pv = prob.cal.law.preview
                nb = lm.preview_delay_samples(pv.wheelbase_m, self.offset_ms, pv.speed_min_mps, prob.period_s,
                                              prob.law_speed_mps)
                dz = lm.fractional_delay(nb, zinv)
                a = a + dz * lm.sos_response(self.hp_sos, zinv)
                b = b + dz * lm.sos_response(self.gp_sos, zinv)
            cz[k], cq[k] = a, b
        return cz, cq

    def to_calibration(self, base: Calibration, road_k: float, estimator_kp_kg: float = 0.0) -> Calibration:
        """``base`` with ``[law]`` set to this law (k_ref = road_k), validated as the loader would."""
        law = dataclasses.replace(base.law, name=self.name, k_ref=float(road_k),
                                  estimator_kp_kg=float(estimator_kp_kg))
        period_ms = base.control.period_ms
        if self.name == "skyhook":
            law = dataclasses.replace(law, skyhook=SkyhookCal(damping_n_s_per_m=self.skyhook[0], tau_s=self.skyhook[1]))
        if self.name in ("filter", "preview"):
            law = dataclasses.replace(law, filter=FilterCal(period_ms=period_ms, h_sos=self.h_sos, g_sos=self.g_sos))
        if self.name == "preview":
            pv = base.law.preview
            law = dataclasses.replace(law, preview=PreviewCal(period_ms=period_ms, wheelbase_m=pv.wheelbase_m,
                                                              offset_ms=self.offset_ms, speed_min_mps=pv.speed_min_mps,
                                                              hp_sos=self.hp_sos, gp_sos=self.gp_sos))
        return dataclasses.replace(base, law=law)


#: Parameters of one biquad in the optimiser: gain (in units), log10 f_z, zeta_z, log10 f_p, zeta_p.
_SEC_N = 5


def _sec_bounds(nyq_hz: float, gmax: float = 60.0):
    lo, hi = math.log10(dp.F_MIN_HZ), math.log10(0.98 * nyq_hz)
    return [(-gmax, gmax), (lo, hi), (-3.0, 3.0), (lo, hi), (0.05, 5.0)]


def _sec_from(v, unit: float, period_s: float) -> tuple:
    return (dp.section(v[0] * unit, 10 ** v[1], v[2], 10 ** v[3], v[4], period_s),)


@dataclass
class Codec:
    """Maps a law's parameter vector to a :class:`LawSpec` and back (units keep the vector near 1)."""

    name: str
    period_s: float
    unit_z: float   # N per m/s^2 per unit of gain
    unit_q: float   # N per rad/s per unit of gain

    @property
    def n(self) -> int:
        return {"skyhook": 2, "filter": 2 * _SEC_N, "preview": 4 * _SEC_N + 1}[self.name]

    def bounds(self):
        nyq = 0.5 / self.period_s
        if self.name == "skyhook":
            # c in kN s/m up to the calibration's 1e5 N s/m; tau from 5 periods (the loader's floor) to 10 s
            return [(0.0, 100.0), (math.log10(5 * self.period_s), 1.0)]
        b = _sec_bounds(nyq) * 2
        if self.name == "preview":
            b = b + _sec_bounds(nyq) * 2 + [OFFSET_MS_RANGE]
        return b

    def spec(self, x) -> LawSpec:
        x = np.asarray(x, dtype=float)
        t = self.period_s
        v = tuple(float(a) for a in x)
        if self.name == "skyhook":
            return LawSpec("skyhook", skyhook=(x[0] * 1000.0, 10 ** x[1]), params=v)
        h = _sec_from(x[0:5], self.unit_z, t)
        g = _sec_from(x[5:10], self.unit_q, t)
        if self.name == "filter":
            return LawSpec("filter", h_sos=h, g_sos=g, params=v)
        return LawSpec("preview", h_sos=h, g_sos=g, hp_sos=_sec_from(x[10:15], self.unit_z, t),
                       gp_sos=_sec_from(x[15:20], self.unit_q, t), offset_ms=float(x[20]), params=v)


def _flat(gain_units: float) -> list:
    """A section with equal zero and pole (a constant gain): the P law's shape."""
    return [gain_units, 1.3, 0.7, 1.3, 0.7]


def _starts(codec: Codec, kp_units: float, rng: np.random.Generator, n: int) -> list:
    """Starting vectors: the P law at the budget (as a filter), low-passed variants, random shapes."""
    starts = []
    base_h = [_flat(kp_units), [kp_units, 0.0, 0.7, 1.0, 0.7], [kp_units, 0.3, 1.0, 1.2, 0.5]]
    for i in range(n):
        h = base_h[i % len(base_h)] if i < len(base_h) else [kp_units * rng.uniform(0.3, 2), rng.uniform(-0.5, 1.5),
                                                              rng.uniform(-0.5, 1.5), rng.uniform(0.3, 1.8),
                                                              rng.uniform(0.2, 1.5)]
        g = [rng.uniform(-0.3, 0.3) * kp_units, rng.uniform(0, 1.2), rng.uniform(0.2, 1.0), rng.uniform(0.3, 1.5),
             rng.uniform(0.2, 1.0)]
        x = h + g
        if codec.name == "preview":
            hp = [rng.uniform(-0.5, 0.5) * kp_units, rng.uniform(0, 1.2), rng.uniform(0.2, 1.0), rng.uniform(0.3, 1.5),
                  rng.uniform(0.2, 1.0)]
            gp = [rng.uniform(-0.3, 0.3) * kp_units, rng.uniform(0, 1.2), rng.uniform(0.2, 1.0),
                  rng.uniform(0.3, 1.5), rng.uniform(0.2, 1.0)]
            x = x + hp + gp + [rng.uniform(2.0, 20.0)]
        starts.append(np.array(x, dtype=float))
    return starts


def _p_start(codec: Codec, kp_units: float) -> np.ndarray:
    """The P law at the budget as a filter (flat H, zero G, no preview branch): feasible whenever the P law
    at that budget meets the margin and the rate limit, so an optimisation from it ends no worse than P."""
    x = _flat(kp_units) + [0.0, 1.0, 0.7, 1.0, 0.7]
    if codec.name == "preview":
        x = x + [0.0, 1.0, 0.7, 1.0, 0.7] * 2 + [10.0]
    return np.array(x, dtype=float)


def _optimise_or_from_p(prob: Problem, codec: Codec, budget_n: float, starts: list, maxiter: int,
                        kp_units: float) -> tuple[np.ndarray, dict]:
    """:func:`_optimise` from ``starts``; where none of them ends feasible (SLSQP from a random shape can end
    outside the margin), once more from the P law itself (:func:`_p_start`)."""
    try:
        return _optimise(prob, codec, budget_n, starts, maxiter)
    except DesignError:
        return _optimise(prob, codec, budget_n, [_p_start(codec, kp_units)], maxiter)


def solve_p(prob: Problem, budget_n: float) -> LawSpec:
    """The P law's Kp whose force RMS is the budget (force grows monotonically with Kp here)."""
    def f(log_kp):
        return prob.evaluate(*LawSpec("p", kp=10 ** log_kp).responses(prob), margin=False)["force_rms_n"] - budget_n
    lo, hi = 0.0, 6.0
    if f(hi) < 0:
        raise DesignError(f"--force-rms-n: {budget_n:g} N is beyond what the P law reaches (Kp <= 1e6 kg)")
    return LawSpec("p", kp=10 ** optimize.brentq(f, lo, hi, xtol=1e-10))


def _optimise(prob: Problem, codec: Codec, budget_n: float, starts: list, maxiter: int) -> tuple[np.ndarray, dict]:
    cache = {}

    def ev(x):
        key = x.tobytes()
        if key not in cache:
            if len(cache) > 64:
                cache.clear()
            spec = codec.spec(x)
            cache[key] = prob.evaluate(*spec.responses(prob))
        return cache[key]

    cons = [{"type": "eq", "fun": lambda x: ev(x)["force_rms_n"] / budget_n - 1.0},
            {"type": "ineq", "fun": lambda x: 1.0 - ev(x)["request_rate_rms_n_per_s"] / prob.rate_sigma_max},
            {"type": "ineq", "fun": lambda x: 0.5 - ev(x)["winding"]},
            # the MARGIN_WORST smallest |1 + L| lines (a fixed count for SLSQP; the sorted values are continuous)
            {"type": "ineq", "fun": lambda x: np.partition(ev(x)["margin_lines"], MARGIN_WORST)[:MARGIN_WORST] ** 2
             / MARGIN_DESIGN ** 2 - 1.0}]
    best = None
    bounds = codec.bounds()
    for x0 in starts:
        x0 = np.clip(x0, [b[0] for b in bounds], [b[1] for b in bounds])
        try:
            res = optimize.minimize(lambda x: ev(x)["aw_ratio"], x0, method="SLSQP", bounds=bounds, constraints=cons,
                                    options={"maxiter": maxiter, "ftol": 1e-9})
        except (ValueError, np.linalg.LinAlgError):
            continue
        for x in (x0, res.x):  # the start itself counts (a polish never makes a feasible point worse)
            r = ev(x)
            ok = (abs(r["force_rms_n"] / budget_n - 1) < 1e-3 and r["margin_lines"].min() >= MARGIN_MIN
                  and r["request_rate_rms_n_per_s"] <= prob.rate_sigma_max * 1.001 and r["winding"] < 0.5
                  and prob.stable(codec.spec(x)))
            score = r["aw_ratio"] if ok else 10.0 + r["aw_ratio"]
            if best is None or score < best[0]:
                best = (score, x.copy(), r)
    if best is None or best[0] >= 10.0:
        raise DesignError(f"--force-rms-n: no {codec.name} law found that uses {budget_n:g} N RMS with a modulus "
                          f"margin >= {MARGIN_MIN} and the request's rate within the firmware's limit")
    return best[1], best[2]


def design_law(prob: Problem, name: str, budget_n: float, *, starts: int = 6, maxiter: int = 150, seed: int = 0,
               warm: LawSpec | None = None) -> LawSpec:
    """The law ``name`` with force RMS = ``budget_n`` that minimises a_w on ``prob`` (see module docstring)."""
    if name not in LAWS:
        raise DesignError(f"--law: {name!r}: must be one of {', '.join(LAWS)}")
    if not budget_n > 0 or not math.isfinite(budget_n):
        raise DesignError(f"--force-rms-n: must be a finite number > 0, got {budget_n!r}")
    p = solve_p(prob, budget_n)
    if name == "p":
        return p
    pr = prob.pr["force"]
    unit_z = 1000.0
    # pitch-rate gain unit: the force it makes equal to unit_z's on zb_ddot, open loop
    w = prob.w["force"]
    rz = math.sqrt(float(w @ np.abs(pr.imu_road[:, 0]) ** 2))
    rq = math.sqrt(float(w @ np.abs(pr.imu_road[:, 1]) ** 2))
    codec = Codec(name, prob.period_s, unit_z, unit_z * rz / rq)
    rng = np.random.default_rng(seed)
    if warm is not None and warm.name == name and len(warm.params) == codec.n:
        xs = [np.array(warm.params)]
    elif name == "skyhook":
        xs = [np.array([c, t]) for c in (5.0, 20.0, 60.0) for t in (-1.3, -0.5, 0.0)]
    elif name == "filter":
        xs = _starts(codec, p.kp / unit_z, rng, starts)
    else:
        # from the best filter law, the preview branch small and of several shapes, plus one random start
        fcodec = Codec("filter", prob.period_s, unit_z, codec.unit_q)
        fx, _ = _optimise_or_from_p(prob, fcodec, budget_n, _starts(fcodec, p.kp / unit_z, rng, max(2, starts // 2)),
                                    maxiter, p.kp / unit_z)
        xs = _starts(codec, p.kp / unit_z, rng, 3)
        for x in xs[:-1]:
            x[:10] = fx
        off = xs[0].copy()
        off[[10, 15]] = 0.0  # the filter law itself, preview branch off: a feasible start
        xs.insert(0, off)
    x, _ = (_optimise(prob, codec, budget_n, xs, maxiter) if name == "skyhook"
            else _optimise_or_from_p(prob, codec, budget_n, xs, maxiter, p.kp / unit_z))
    # polish: SLSQP restarted from its own best point often gains a little more
    x, _ = _optimise(prob, codec, budget_n, [x], maxiter)
    return codec.spec(x)


__all__ = ["Codec", "DesignError", "LAWS", "LawSpec", "MARGIN_MIN", "Problem", "RATE_EXCEED_PROB", "aw_weights",
           "design_law", "rate_sigma_max", "solve_p"]

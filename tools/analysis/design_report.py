"""A design and everything said about it: coefficients, prediction, peaks, stability, robustness, LQ limits,
the road estimator's gain; the motor's budget (``l1500``); the frontier over force budgets. Compute only:
functions return data (dicts of plain numbers), the CLI writes files and figures from them.

* Peak force: a 30 s realisation of the plant's own road (:func:`plant_sim.body.make_road`, the generator of
  :mod:`plant_sim.iso8608`, the HIL's default seed) through the linear closed loop, by FFT: the road's
  components times the force response at their frequencies. ``force_peak_n`` = its maximum and 99.9th
  percentile of |F_xf| (applied force); ``request_peak_n`` the same for the law's request (before the motor
  lag), which the firmware's limiter clips at the peak torque.
* ``--budget l1500``: the largest RMS budget whose request's 30 s peak is <= the peak axle force and whose
  applied force exceeds the continuous axle force at most 5 % of the time (the paper's Table 9 criterion),
  both limits from the motor's ratings (:func:`rideblend_analysis.limits.axle_force_limits_n`), met by the
  model's force times 1 + :data:`L1500_FORCE_MARGIN` (what the HIL applies beyond the model); found by a
  secant iteration on the budget, each step a design warm-started from the last.
* ``estimator_kp_kg``: the road estimator reads its rms_ref(speed, Kp) table at Kp = estimator_kp_kg x scale;
  the design picks the Kp whose table value equals the 2-15 Hz band RMS this law's closed loop leaves in
  z_b_ddot (for k = 0), so k_hat = k at the design point. Where the table's Kp range cannot reach it (a law
  that takes more out of that band than Kp = kp_bp[-1] does), k_hat = k + bias: ``k_ref`` is then written as
  road_k + bias, so the scale 2^(k_ref - k_hat) is still 1 at the design point (and 2^(k - k') on a road k').
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from scipy import stats

from firmware_py.calibration import Calibration
from firmware_py.lookup import bilinear
from plant_sim import iso2631, iso8608
from plant_sim.body import make_road
from plant_sim.config import load_plant_config
from rideblend_analysis import design as dz
from rideblend_analysis import design_ss as ss
from rideblend_analysis import law_model as lm
from rideblend_analysis import rate_limit as rl
from rideblend_analysis.limits import axle_force_limits_n
from rideblend_analysis.study import Grids

try:  # the "lq" engineer's module; the limits are None until it is there
    from rideblend_analysis.lq import lq_limit
except ImportError:  # pragma: no cover - depends on the merge
    lq_limit = None

#: Seconds of the realisation the peak force is read from (the HIL run's length), and its road's seed.
PEAK_SECONDS = 30.0
PEAK_SEED = 1
#: Largest fraction of time the applied force may exceed the continuous axle force (Table 9's criterion).
CONTINUOUS_FRACTION_MAX = 0.05
#: Speeds of the robustness sweep (m/s) and the speed error of the preview schedule.
SWEEP_SPEEDS_MPS = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
SPEED_ERROR = 0.05
#: Force margin of an ``l1500`` design: its limits are checked on the model's force times (1 + this). The HIL of
#: such a design applied ~1 % more force than the model (and, before the road scale's clamp by the modulus
#: margin, a scale up to 1.05), which put it 5.3-6.1 % of the time above the continuous force with no margin;
#: 5 % left the unsprung design at 3.3 % of the time (0.25 pp of a_w below the issue's 32 %): 3 %.
L1500_FORCE_MARGIN = 0.03
#: Factor on an ``l1500`` trial budget that no law of the class meets (margin, rate limit) for the next trial.
INFEASIBLE_STEP = 0.85


def force_realisation(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, *, kp=None,
                      scale: float = 1.0, seconds: float = PEAK_SECONDS, seed: int = PEAK_SEED) -> dict:
    """Applied F_xf and the request over ``seconds`` of the plant's road (see module docstring)."""
    road = make_road(pcfg, road_k, speed_mps, seed, seconds)
    z = np.asarray(road.z_m[:-1])  # periodic: the last sample repeats the first
    n = len(z)
    spec = np.fft.rfft(z)
    f = np.arange(len(spec)) * speed_mps / (n * road.dx_m)
    keep = (f > 0) & (np.abs(spec) > 0)
    cz, cq = lm.law_response(cal, f[keep], speed_mps, scale, kp=kp)
    cl = lm.closed_loop(pcfg, f[keep], speed_mps, cz, cq, delay_s)
    pr_motor = 1.0 / (1.0 + pcfg.inverter.torque_tau_ms * 1e-3 * 2j * np.pi * f[keep])
    out = {}
    for name, h in (("force", cl["force_xf"]), ("request", cl["force_xf"] / pr_motor)):
        s = np.zeros_like(spec)
        s[keep] = spec[keep] * h
        x = np.fft.irfft(s, n=n)
        dt = road.dx_m / speed_mps
        x = x[: int(round(seconds / dt))]
        a = np.abs(x)
        out[name] = {"max_n": float(a.max()), "p99_9_n": float(np.percentile(a, 99.9)), "rms_n": float(np.sqrt(np.mean(x * x)))}
        out[name + "_abs"] = a
    return out


def peak_summary(real: dict, cont_n: float, peak_n: float) -> dict:
    a = real["force_abs"]
    return {"force_peak_n": {"max_30s": real["force"]["max_n"], "p99_9": real["force"]["p99_9_n"]},
            "request_peak_n": {"max_30s": real["request"]["max_n"], "p99_9": real["request"]["p99_9_n"]},
            "frac_above_continuous": float(np.mean(a > cont_n)), "axle_continuous_n": cont_n, "axle_peak_n": peak_n}


def estimator_gain(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, kp=None) -> dict:
    """``estimator_kp_kg`` for the law of ``cal`` (see module docstring) and the k bias left (0 unless the
    table's Kp range cannot reach the law's band RMS)."""
    est = cal.estimator
    design = est.design_for(cal.control.period_ms)
    t_s = cal.control.period_s
    f = lm.margin_grid_hz(t_s)
    zinv = np.exp(-2j * np.pi * f * t_s)
    band = lm.sos_response([tuple(s) for s in design.sos], zinv)
    cz, cq = lm.law_response(cal, f, speed_mps, 1.0, kp=kp)
    pr = lm.plant_responses(pcfg, f, speed_mps)
    cl = lm.closed_loop_from(pr, cz, cq, delay_s)
    imu = pr.imu_road[:, 0] + pr.imu_force[:, 0] * cl["force_xf"]
    road0 = iso8608.road_psd_temporal(f, 0.0, speed_mps)
    target = math.sqrt(float(np.trapezoid(np.abs(band * imu) ** 2 * road0, f)))

    def ref(k):
        return bilinear(speed_mps, k, est.speed_bp_mps, est.kp_bp, design.rms_ref)[0]

    lo, hi = est.kp_bp[0], est.kp_bp[-1]
    if target >= ref(lo):
        kp_est = lo
    elif target <= ref(hi):
        kp_est = hi
    else:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ref(mid) > target else (lo, mid)
        kp_est = 0.5 * (lo + hi)
    return {"estimator_kp_kg": float(kp_est), "band_rms_k0_mps2": target,
            "k_hat_bias": float(math.log2(target / ref(kp_est)))}


def p_estimator_bias(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, kp: float) -> dict:
    """The road estimate's bias under a P law at ``kp``: the estimator reads its table at the running Kp, which
    ends at ``kp_bp[-1]`` (600 kg), so above it k_hat = k + log2(band RMS the law leaves / rms_ref(600 kg)) (a
    1261 kg design on the rigid plant: -0.25, measured -0.25 in HIL). The budget schedule Kp = budget / 2^k_hat
    then holds the design's Kp only if the budget is written at k + bias."""
    est = cal.estimator
    design = est.design_for(cal.control.period_ms)
    target = estimator_gain(pcfg, cal, road_k, speed_mps, delay_s, kp=kp)["band_rms_k0_mps2"]
    ref = bilinear(speed_mps, min(max(kp, est.kp_bp[0]), est.kp_bp[-1]), est.speed_bp_mps, est.kp_bp, design.rms_ref)[0]
    return {"band_rms_k0_mps2": target, "k_hat_bias": float(math.log2(target / ref))}


def stability(pcfg, cal: Calibration, speed_mps: float, delay_s: float, kp=None, law_speed_mps=None) -> dict:
    """Largest closed-loop pole modulus of the sampled loop (:mod:`rideblend_analysis.design_ss`)."""
    t_s = cal.control.period_s
    m = int(round((delay_s - t_s / 2) / t_s))
    loop = ss.discrete_loop(pcfg, cal, speed_mps, delay_periods=max(m, 0), kp=kp, law_speed_mps=law_speed_mps)
    rho = float(np.max(np.abs(ss.closed_loop_poles(loop))))
    return {"max_pole_modulus": rho, "stable": rho < 1.0, "loop": loop}


def sampled_decrease(pcfg, cal, road_k: float, speed_mps: float, delay_s: float, aw_open: float, kp=None) -> float:
    """a_w decrease (%) of the sampled loop (:func:`design_ss.sampled_road_response`, the independent computation)."""
    f = Grids.default().aw_f_hz
    t_s = cal.control.period_s
    m = max(int(round((delay_s - t_s / 2) / t_s)), 0)
    r = ss.sampled_road_response(pcfg, cal, f, speed_mps, delay_periods=m, kp=kp)
    aw_c = iso2631.aw_from_psd(f, np.abs(r["acc"]) ** 2 * iso8608.road_psd_temporal(f, road_k, speed_mps))
    return 100.0 * (1.0 - aw_c / aw_open)


def other_model(model: str) -> str:
    return "unsprung" if model == "rigid" else "rigid"


def robustness(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, kp=None) -> dict:
    """The design off its point, as a run would measure it (:func:`law_model.predict_run`: the run's metric, the
    torque slew limit modelled, which binds hardest off the design's plant): a speed sweep (law scheduled on
    the true speed), +-5 % speed error (the law sees the wrong speed), the other plant model. A figure whose
    slew-limit fit fails is None and counts as worse than passive."""
    def run(pc, v, law_v=None) -> dict:
        return lm.predict_run(pc, cal, road_k, v, delay_s, kp=kp, scale=1.0, law_speed_mps=law_v)

    base = run(pcfg, speed_mps)["aw_decrease_pct"]
    sweep = [{"speed_mps": v, "aw_decrease_pct": run(pcfg, v)["aw_decrease_pct"]} for v in SWEEP_SPEEDS_MPS]
    err = []
    for e in (-SPEED_ERROR, SPEED_ERROR):
        p = run(pcfg, speed_mps, speed_mps * (1 + e))
        err.append({"speed_error": e, "aw_decrease_pct": p["aw_decrease_pct"], "modulus_margin": p["modulus_margin"]})
    om = other_model(pcfg.sim.model)
    other_pcfg = dataclasses.replace(pcfg, sim=dataclasses.replace(pcfg.sim, model=om))  # the user's plant file, other model
    p_other = run(other_pcfg, speed_mps)
    st_other = stability(other_pcfg, cal, speed_mps, delay_s, kp=kp)
    values = [s["aw_decrease_pct"] for s in sweep]
    ratio = (min(values) / base if base and base > 0 and None not in values else float("nan"))
    worst = [e["aw_decrease_pct"] for e in err] + [p_other["aw_decrease_pct"]]
    return {"design_point_pct": base, "speed_sweep": sweep, "sweep_min_ratio": ratio, "speed_error": err,
            "other_model": {"model": om, "aw_decrease_pct": p_other["aw_decrease_pct"],
                            "modulus_margin": p_other["modulus_margin"], "stable": st_other["stable"],
                            "rate_limited_frac": (p_other["rate_limit"] or {}).get("limited_frac")},
            "never_worse_than_passive": bool(None not in worst and min(worst) > 0 and st_other["stable"])}


def lq_limits(pcfg, road_k: float, speed_mps: float, force_rms_n: float, period_s: float, delay_s: float) -> dict:
    """(preview, no preview) LQ limits at this force, or None while :mod:`rideblend_analysis.lq` is absent."""
    out = {"lq_preview_limit_pct": None, "lq_limit_pct": None}
    if lq_limit is None:
        return out
    for key, pv in (("lq_preview_limit_pct", True), ("lq_limit_pct", False)):
        r = lq_limit(pcfg, road_k, speed_mps, force_rms_n, preview=pv, period_s=period_s, delay_s=delay_s)
        out[key] = float(r["aw_decrease_pct"])
    return out


def _one(prob, law, budget_n, warm=None, quick=False):
    kw = {"starts": 3, "maxiter": 80} if quick else {}
    return dz.design_law(prob, law, budget_n, warm=warm, **kw)


def l1500_budget(prob: dz.Problem, law: str, *, quick: bool = False, iterations: int = 8) -> tuple[float, dz.LawSpec, dict]:
    """The largest budget within the L1500's limits (module docstring): (budget, spec, peak summary)."""
    cont_n, peak_n = axle_force_limits_n(prob.pcfg.vehicle)
    base = prob.cal

    def check(budget, warm):
        spec = _one(prob, law, budget, warm, quick)
        cal = spec.to_calibration(base, prob.road_k)
        real = force_realisation(prob.pcfg, cal, prob.road_k, prob.speed_mps, prob.delay_s, kp=spec.kp)
        pk = peak_summary(real, cont_n, peak_n)
        # the limits with the design margin: the model's force times (1 + margin) must meet them
        m = 1.0 + L1500_FORCE_MARGIN
        frac_m = float(np.mean(real["force_abs"] * m > cont_n))
        # how far the budget may scale: the request's peak to the peak limit, and the Gaussian bound of the
        # continuous criterion (P(|F| > cont) = 5 % at sigma = cont / 1.96)
        ratio = min(peak_n / (m * pk["request_peak_n"]["max_30s"]), cont_n / (1.96 * m * real["force"]["rms_n"]))
        ok = m * pk["request_peak_n"]["max_30s"] <= peak_n and frac_m <= CONTINUOUS_FRACTION_MAX
        return spec, pk, ratio, ok

    budget = peak_n / 4.6  # the Gaussian 30 s peak is ~4.6 sigma for a few-Hz force
    best = None
    warm = None
    for _ in range(iterations):
        try:
            spec, pk, ratio, ok = check(budget, warm)
        except dz.DesignError:
            # no law of this class uses that much force within the margin and the rate limit: a smaller
            # budget (the limits are then the designer's constraints, not the motor's force)
            budget *= INFEASIBLE_STEP
            continue
        warm = spec
        if not ok:  # the Gaussian bound only guides: the force's tails are heavier, so a miss steps down
            ratio = min(ratio, 0.97)
        if ok and (best is None or budget > best[0]):
            best = (budget, spec, pk)
        if ok and ratio < 1.01:
            break
        budget = budget * min(max(ratio, 0.7), 1.4) * (0.998 if ratio < 1 else 1.0)
    if best is None:
        raise dz.DesignError("--budget l1500: no budget found within the motor's peak and continuous limits")
    return best


def make_design(pcfg, base: Calibration, law: str, road_k: float, speed_mps: float, *, budget_n: float | None,
                delay_s: float | None = None, quick: bool = False, with_lq: bool = True) -> tuple[Calibration, dict]:
    """The whole design (``budget_n`` None = the L1500 budget): the calibration and the report dict."""
    t0 = time.monotonic()
    t_s = base.control.period_s
    delay_s = t_s / 2 if delay_s is None else delay_s
    prob = dz.Problem(pcfg, base, road_k, speed_mps, delay_s)
    cont_n, peak_n = axle_force_limits_n(pcfg.vehicle)
    if budget_n is None:
        budget_n, spec, _ = l1500_budget(prob, law, quick=quick)
        budget_label = "l1500"
    else:
        spec = _one(prob, law, budget_n, quick=quick)
        budget_label = budget_n
    cal0 = spec.to_calibration(base, road_k)
    est = estimator_gain(pcfg, cal0, road_k, speed_mps, delay_s, kp=spec.kp) if law != "p" else None
    # k_ref carries the estimator's bias where its table cannot reach this law's band RMS (k_hat = k + bias),
    # so the scale 2^(k_ref - k_hat) is 1 at the design point all the same
    k_ref = road_k + (est["k_hat_bias"] if est else 0.0)
    cal = spec.to_calibration(base, k_ref, est["estimator_kp_kg"] if est else 0.0)
    if law == "p":
        est = p_estimator_bias(pcfg, cal0, road_k, speed_mps, delay_s, spec.kp)
        cal = _p_calibration(cal, spec.kp, road_k + est["k_hat_bias"])
    else:
        cal = _margin_scale_max(pcfg, cal, road_k, speed_mps, delay_s)
    pred = lm.predict(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp, scale=1.0)
    # what the HIL will predict for its run at the design point: the run's metric, the slew limit modelled
    hil = lm.predict_run(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp, scale=1.0)
    real = force_realisation(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp)
    st = stability(pcfg, cal, speed_mps, delay_s, kp=spec.kp)
    rate_rms = prob.evaluate(*spec.responses(prob), margin=False)["request_rate_rms_n_per_s"]
    rate_limit = rl.axle_rate_n_per_s(base, pcfg)
    p_law = dz.solve_p(prob, pred["force_rms_n"])
    p_pred = lm.predict(pcfg, dz.LawSpec("p", kp=p_law.kp).to_calibration(base, road_k), road_k, speed_mps, delay_s,
                        kp=p_law.kp)
    report = {
        "law": law, "model": pcfg.sim.model, "road_k": road_k, "speed_mps": speed_mps, "budget": budget_label,
        "period_ms": base.control.period_ms, "delay_s": delay_s,
        "predicted_aw_decrease_pct": pred["aw_decrease_pct"], "aw_open_mps2": pred["aw_open_mps2"],
        "aw_closed_mps2": pred["aw_closed_mps2"], "force_rms_n": pred["force_rms_n"],
        **peak_summary(real, cont_n, peak_n),
        "modulus_margin": pred["modulus_margin"], "margin_min": dz.MARGIN_MIN,
        "max_pole_modulus": st["max_pole_modulus"], "stable": st["stable"],
        "sampled_aw_decrease_pct": sampled_decrease(pcfg, cal, road_k, speed_mps, delay_s, pred["aw_open_mps2"], kp=spec.kp),
        "request_rate_rms_n_per_s": rate_rms,
        "request_rate_rms_max_n_per_s": prob.rate_sigma_max, "rate_exceed_prob_max": dz.RATE_EXCEED_PROB,
        # Gaussian share of cycles whose request step exceeds the rate limit's (the P law has no shape to
        # keep it below RATE_EXCEED_PROB; where it is large the limiter cuts the comfort the prediction shows)
        "rate_exceed_prob": float(2.0 * stats.norm.sf(rate_limit / rate_rms)) if rate_rms > 0 else 0.0,
        "max_torque_rate_nm_per_s": base.limits.max_torque_rate_nm_per_s,
        # the HIL's prediction at the design point (rideblend.hil.report.predicted_decrease): W_k over the road
        # band as the run's time-domain filter weighs it, the slew limit as its equivalent gain
        "hil_predicted_aw_decrease_pct": hil["aw_decrease_pct"], "rate_limit": hil["rate_limit"],
        "force_rms_rate_limited_n": hil["force_rms_n"],
        "p_law_same_force": {"kp": p_law.kp, "aw_decrease_pct": p_pred["aw_decrease_pct"]},
        "estimator": est, "k_ref": k_ref if law != "p" else road_k + est["k_hat_bias"], "scale_max": cal.law.scale_max,
        "coefficients": _coefficients(spec),
        "robustness": robustness(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp),
    }
    if law == "p":
        report["kp"] = spec.kp
        report["kp_cap_blocks"] = bool(spec.kp > base.gain.kp_max)
        report["kp_max"] = base.gain.kp_max
    report.update(lq_limits(pcfg, road_k, speed_mps, pred["force_rms_n"], t_s, delay_s) if with_lq
                  else {"lq_preview_limit_pct": None, "lq_limit_pct": None})
    report["design_seconds"] = time.monotonic() - t0
    return cal, report


#: Bisection steps of :func:`_margin_scale_max` (the scale to ~1e-4 of its range).
SCALE_MAX_STEPS = 14


def margin_at_scale(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, scale: float) -> float:
    """The law's modulus margin min |1 + L| with its output scaled by ``scale`` (the road scale)."""
    return lm.predict(pcfg, cal, road_k, speed_mps, delay_s, scale=scale)["modulus_margin"]


def _margin_scale_max(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float) -> Calibration:
    """``law.scale_max`` lowered to the largest road scale that keeps the modulus margin >= ``MARGIN_MIN``.

    The road scale 2^(k_ref - k_hat) multiplies the law's output, i.e. its loop gain: a law designed at the
    margin bound on k = 3 and run on k = 2 is scaled x2 (the base's scale_max) and keeps a margin of ~0.2
    (measured: a preview design at 1140 N lost 3.7 pp to its prediction there). Holding the force budget on a
    smoother road is worth less than the robustness the design was made for, so the clamp wins."""
    import dataclasses
    law = cal.law
    lo, hi = 1.0, law.scale_max
    if hi <= lo or margin_at_scale(pcfg, cal, road_k, speed_mps, delay_s, hi) >= dz.MARGIN_MIN:
        return cal
    for _ in range(SCALE_MAX_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if margin_at_scale(pcfg, cal, road_k, speed_mps, delay_s, mid) >= dz.MARGIN_MIN else (lo, mid)
    return dataclasses.replace(cal, law=dataclasses.replace(law, scale_max=float(lo)))


def _p_calibration(cal: Calibration, kp: float, road_k: float) -> Calibration:
    """A P design: the [gain] schedule's constant force budget Kp 2^k at this Kp, clamped by the cap
    (``gain.kp_max``; a cap below Kp is reported, never raised here). Start and slew as the other laws' road
    scale: Kp starts at ``law.scale_initial`` x Kp and moves at ``law.scale_rate_per_s`` x Kp per second (the
    base's ``kp_rate_kg_per_s``, 150 kg/s for Table 9's 75-300 kg, would take 40 s to reach a budget's
    6000 kg: a 30 s HIL run of such a design never applied it)."""
    import dataclasses
    g = cal.gain
    kp_used = min(kp, g.kp_max)
    gain = dataclasses.replace(g, mode="budget", budget_kp_times_2k=float(kp_used * 2.0 ** road_k),
                               kp_initial=min(kp_used * cal.law.scale_initial, g.kp_max),
                               kp_rate_kg_per_s=max(g.kp_rate_kg_per_s, kp_used * cal.law.scale_rate_per_s))
    return dataclasses.replace(cal, gain=gain)


def _coefficients(spec: dz.LawSpec) -> dict:
    if spec.name == "p":
        return {"kp": spec.kp}
    if spec.name == "skyhook":
        return {"damping_n_s_per_m": spec.skyhook[0], "tau_s": spec.skyhook[1]}
    out = {"h_sos": [list(s) for s in spec.h_sos], "g_sos": [list(s) for s in spec.g_sos]}
    if spec.name == "preview":
        out.update(hp_sos=[list(s) for s in spec.hp_sos], gp_sos=[list(s) for s in spec.gp_sos],
                   offset_ms=spec.offset_ms)
    return out


def frontier(pcfg, base: Calibration, road_k: float, speed_mps: float, *, budgets_n=None, laws=dz.LAWS,
             quick: bool = False, with_lq: bool = True, delay_s: float | None = None) -> dict:
    """a_w decrease against RMS force and against the 30 s peak request for every law class and both LQ
    limits, over a list of budgets (warm-started along it)."""
    t_s = base.control.period_s
    delay_s = t_s / 2 if delay_s is None else delay_s
    prob = dz.Problem(pcfg, base, road_k, speed_mps, delay_s)
    cont_n, peak_n = axle_force_limits_n(pcfg.vehicle)
    if budgets_n is None:
        budgets_n = (300.0, 1140.0, 2000.0) if quick else (250.0, 500.0, 800.0, 1140.0, 1500.0, 2000.0, 2500.0)
    curves = {}
    for law in laws:
        pts, warm = [], None
        for b in budgets_n:
            try:
                spec = _one(prob, law, b, warm, quick)
            except dz.DesignError:
                continue
            warm = spec
            cal = spec.to_calibration(base, road_k)
            pred = lm.predict(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp, scale=1.0)
            real = force_realisation(pcfg, cal, road_k, speed_mps, delay_s, kp=spec.kp)
            pts.append({"budget_n": b, "force_rms_n": pred["force_rms_n"], "aw_decrease_pct": pred["aw_decrease_pct"],
                        "request_peak_n": real["request"]["max_n"], "modulus_margin": pred["modulus_margin"]})
        curves[law] = pts
    lq = {"lq_preview": [], "lq": []}
    if with_lq and lq_limit is not None:
        for b in budgets_n:
            r = lq_limits(pcfg, road_k, speed_mps, b, t_s, delay_s)
            lq["lq_preview"].append({"force_rms_n": b, "aw_decrease_pct": r["lq_preview_limit_pct"]})
            lq["lq"].append({"force_rms_n": b, "aw_decrease_pct": r["lq_limit_pct"]})
    return {"road_k": road_k, "speed_mps": speed_mps, "model": pcfg.sim.model, "budgets_n": list(budgets_n),
            "laws": curves, "lq": lq, "axle_continuous_n": cont_n, "axle_peak_n": peak_n}

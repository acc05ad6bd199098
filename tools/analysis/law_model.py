"""Frequency-domain model of any calibrated control law through the real chain, on the plant's own model.

Generalises :func:`rideblend_analysis.prediction.plant_closed_loop_accel_response` (the P law) to the
four laws of :mod:`firmware_py.laws`. The law is a discrete filter on the two IMU signals, evaluated at
z = exp(j 2 pi f T) (T the law's period), exactly as the firmware computes it sample for sample:

* ``p``        Cz = Kp, Cq = 0 (Kp is the scheduled gain, given separately; no road scale);
* ``skyhook``  Cz = s c tau (1 - d) / (1 - d z^-1), d = exp(-T / tau) (the firmware's leaky integrator);
* ``filter``   Cz = s H(z), Cq = s G(z) (cascaded biquads [b0, b1, b2, a1, a2]);
* ``preview``  ``filter`` plus s D(z) (Hp(z), Gp(z)), D = (1 - frac) z^-n0 + frac z^-(n0+1) with
  nb = (wheelbase / v - offset) / T = n0 + frac (zero below ``speed_min_mps``: the branch is off).

s is the road scale the law's output carries. The loop closes on the plant simulator's continuous
model (:func:`plant_sim.model.continuous_model`, rigid or unsprung, with its IMU anti-alias filter):
F_xf = -exp(-delay s)/(1 + tau_motor s) (Cz imu_z + Cq imu_p), F_xr = -F_xf, the delay being the
zero-order hold's T/2 plus the loop latency (:func:`rideblend_analysis.prediction.loop_delay_s`).

The plant's responses do not depend on the law: :func:`plant_responses` computes them once per
frequency grid and speed, and :func:`closed_loop_from` closes any law on them with vector arithmetic
(what the optimiser of :mod:`rideblend_analysis.design` evaluates thousands of times).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.calibration import Calibration, LawCal
from plant_sim import iso2631, iso8608
from plant_sim.body import road_band_hz
from plant_sim.model import continuous_model
from rideblend_analysis import rate_limit as rl
from rideblend_analysis.study import Grids, rms_grid_hz

#: Law names whose output carries the road scale 2^(k_ref - k_hat) (all but ``p``).
SCALED_LAWS = ("skyhook", "filter", "preview")


def sos_response(sos, zinv: np.ndarray) -> np.ndarray:
    """Response of cascaded biquads [b0, b1, b2, a1, a2] (a0 = 1) at z^-1 = ``zinv``."""
    h = np.ones_like(zinv)
    for b0, b1, b2, a1, a2 in sos:
        h = h * (b0 + zinv * (b1 + zinv * b2)) / (1.0 + zinv * (a1 + zinv * a2))
    return h


def preview_delay_samples(wheelbase_m: float, offset_ms: float, speed_min_mps: float, period_s: float,
                          speed_mps: float) -> float:
    """nb as :meth:`firmware_py.laws.PreviewLaw.delay_samples` computes it (same float operations), or
    -1.0 when the branch is off (speed below ``speed_min_mps`` or not a number)."""
    if not speed_mps >= speed_min_mps:
        return -1.0
    nb = (wheelbase_m / speed_mps - offset_ms * 1e-3) * (1.0 / period_s)
    return nb if nb > 0.0 else 0.0


def fractional_delay(nb: float, zinv: np.ndarray) -> np.ndarray:
    """(1 - frac) z^-n0 + frac z^-(n0+1), nb = n0 + frac: the firmware's linear interpolation (0 if nb < 0)."""
    if nb < 0.0:
        return np.zeros_like(zinv)
    whole = int(nb)
    frac = nb - whole
    zn = zinv ** whole
    return zn * ((1.0 - frac) + frac * zinv)


def _law_and_period(cal, period_s: float | None) -> tuple[LawCal, float]:
    if isinstance(cal, Calibration):
        return cal.law, (period_s if period_s is not None else cal.control.period_s)
    if period_s is None:
        for sub in (cal.filter, cal.preview):
            if sub is not None:
                return cal, sub.period_ms * 1e-3
        raise ValueError("law_response: period_s is required with a bare [law] section without a filter table")
    return cal, period_s


def law_response(cal, f_hz, speed_mps: float, scale: float = 1.0, *, kp: float | None = None,
                 period_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(Cz, Cq): the law's complex response at z = exp(j 2 pi f T) in N per m/s^2 (zb_ddot) and N per rad/s
    (pitch rate), F_xf = -(Cz zb_ddot + Cq q), with the road ``scale`` applied (not to ``p``).

    ``cal`` is a :class:`firmware_py.calibration.Calibration` (T its control period) or its ``law``
    section (T = ``period_s``, else the period its filter tables were designed for); ``kp`` is the P
    law's gain (required for ``p``).
    """
    law, t_s = _law_and_period(cal, period_s)
    f = np.asarray(f_hz, dtype=float)
    zinv = np.exp(-2j * np.pi * f * t_s)
    zero = np.zeros_like(zinv)
    name = law.name
    if name == "p":
        if kp is None:
            raise ValueError("law_response: law 'p' needs kp (its gain comes from the [gain] schedule)")
        return np.full_like(zinv, float(kp)), zero
    if name == "skyhook":
        sk = law.skyhook
        d = math.exp(-t_s / sk.tau_s)
        g = sk.tau_s * (1.0 - d)
        return scale * sk.damping_n_s_per_m * g / (1.0 - d * zinv), zero
    fl = law.filter
    cz = sos_response(fl.h_sos, zinv)
    cq = sos_response(fl.g_sos, zinv)
    if name == "preview":
        pv = law.preview
        dz = fractional_delay(preview_delay_samples(pv.wheelbase_m, pv.offset_ms, pv.speed_min_mps, t_s, speed_mps),
                              zinv)
        cz = cz + dz * sos_response(pv.hp_sos, zinv)
        cq = cq + dz * sos_response(pv.gp_sos, zinv)
    elif name != "filter":
        raise ValueError(f"law_response: law name = {name!r}: must be one of p, skyhook, filter, preview")
    return scale * cz, scale * cq


@dataclass(frozen=True)
class PlantResponse:
    """The plant's law-independent responses on a frequency grid at one speed (per unit front road height).

    ``acc_road``: road -> z_b_ddot (open loop); ``acc_force``: F_xf -> z_b_ddot (F_xr = -F_xf);
    ``imu_road`` (f, 2) and ``imu_force`` (f, 2): road and F_xf -> the IMU filter outputs (zb_ddot, pitch
    rate); ``motor``: 1 / (1 + tau_motor s) (the delay is applied in :func:`closed_loop_from`).
    """

    f_hz: np.ndarray
    speed_mps: float
    acc_road: np.ndarray
    acc_force: np.ndarray
    imu_road: np.ndarray
    imu_force: np.ndarray
    motor: np.ndarray


#: Plant responses kept per (plant, grid, speed): a prediction closes several laws and gains on the same few
#: grids (the a_w, force, margin and full-band lines), and the plant's solve is most of its cost.
PLANT_RESPONSE_CACHE_SIZE = 32


def plant_responses(pcfg, f_hz, speed_mps: float) -> PlantResponse:
    """The responses of the plant's continuous model ``pcfg`` (:class:`plant_sim.config.PlantConfig`), read-only
    arrays (kept for the next call on the same plant, lines and speed)."""
    f = np.ascontiguousarray(f_hz, dtype=float)
    return _plant_responses_cached(pcfg, f.tobytes(), float(speed_mps))


@functools.lru_cache(maxsize=PLANT_RESPONSE_CACHE_SIZE)
def _plant_responses_cached(pcfg, f_bytes: bytes, speed_mps: float) -> PlantResponse:
    pr = _plant_responses(pcfg, np.frombuffer(f_bytes, dtype=float).copy(), speed_mps)
    for a in (pr.f_hz, pr.acc_road, pr.acc_force, pr.imu_road, pr.imu_force, pr.motor):
        a.setflags(write=False)  # shared by every caller of the cache
    return pr


def _plant_responses(pcfg, f: np.ndarray, speed_mps: float) -> PlantResponse:
    cm = continuous_model(pcfg)
    s = 2j * np.pi * f
    n = cm.A.shape[0]
    tau = pcfg.vehicle.wheelbase_m / speed_mps
    zvec = np.stack([np.ones_like(s), np.exp(-tau * s)], axis=1)  # front, rear road per unit front road
    rhs_road = (cm.Bz[None] + s[:, None, None] * cm.Bs[None]) @ zvec[:, :, None]
    rhs_force = (cm.BF @ np.array([1.0, -1.0]))[None, :, None].repeat(len(s), axis=0)
    m = s[:, None, None] * np.eye(n)[None] - cm.A[None]
    sol = np.linalg.solve(m, np.concatenate([rhs_road, rhs_force], axis=2))
    g_road, g_force = sol[:, :, 0], sol[:, :, 1]
    acc_road = g_road @ cm.acc_x + zvec @ cm.acc_z + s * (zvec @ cm.acc_s)
    acc_force = g_force @ cm.acc_x + cm.acc_F @ np.array([1.0, -1.0])
    idx = [cm.i_imu_z, cm.i_imu_p]
    motor = 1.0 / (1.0 + pcfg.inverter.torque_tau_ms * 1e-3 * s)
    return PlantResponse(f, float(speed_mps), acc_road, acc_force, g_road[:, idx], g_force[:, idx], motor)


def closed_loop_from(pr: PlantResponse, cz: np.ndarray, cq: np.ndarray, delay_s: float, rate_gain: float = 1.0,
                     period_s: float | None = None) -> dict:
    """Close the law (Cz, Cq) on precomputed plant responses: see :func:`closed_loop`. ``rate_gain`` < 1: the
    slew limit's equivalent gain N in the actuator path (:func:`rideblend_analysis.rate_limit.limiter_response`
    at the law's period ``period_s``), and the responses of F_xf and z_b_ddot to its remnant d
    (``remnant_force_xf``, ``remnant_acc``, per N of d)."""
    s = 2j * np.pi * pr.f_hz
    act = np.exp(-delay_s * s) * pr.motor
    remnant = None
    if rate_gain != 1.0:
        if period_s is None:
            raise ValueError("closed_loop_from: a rate_gain below 1 needs the law's period_s")
        lim = rl.limiter_response(rate_gain, np.exp(-period_s * s))
        remnant = act * lim / rate_gain  # the remnant d enters as y += d / (1 - (1 - N) z^-1)
        act = act * lim
    loop = act * (cz * pr.imu_force[:, 0] + cq * pr.imu_force[:, 1])
    law_road = cz * pr.imu_road[:, 0] + cq * pr.imu_road[:, 1]
    drive = act * law_road
    force = -drive / (1.0 + loop)
    out = {"f_hz": pr.f_hz, "acc_open": pr.acc_road, "acc_closed": pr.acc_road + pr.acc_force * force,
           "force_xf": force, "loop_gain": loop, "command_xf": -law_road / (1.0 + loop)}
    if remnant is not None:
        out["remnant_force_xf"] = remnant / (1.0 + loop)
        out["remnant_acc"] = pr.acc_force * out["remnant_force_xf"]
    return out


def fit_rate_limit(pr: PlantResponse, cz: np.ndarray, cq: np.ndarray, delay_s: float, period_s: float,
                   step_n: float, road_psd: np.ndarray) -> rl.RateLimitFit:
    """The slew limit's equivalent gain N in this loop (:func:`rideblend_analysis.rate_limit.equivalent_gain`):
    sigma_e over ``pr``'s grid (the force band, 0..the road band) with the road's temporal PSD ``road_psd``
    (per unit front road height, as ``pr``). ``step_n``: the bound per period, front-axle force."""
    f = pr.f_hz
    zinv = np.exp(-2j * np.pi * f * period_s)

    def error_rms_n(n: float) -> float:
        e = closed_loop_from(pr, cz, cq, delay_s, n, period_s)["command_xf"] * rl.error_response(n, zinv)
        return _rms(f, e, road_psd)

    return rl.equivalent_gain(step_n, error_rms_n)


def closed_loop(pcfg, f_hz, speed_mps: float, cz, cq, delay_s: float, rate_gain: float = 1.0,
                period_s: float | None = None) -> dict:
    """Road (front height, rear = front delayed by wheelbase / v) -> z_b_ddot open (``acc_open``) and closed
    (``acc_closed``), -> front axle force F_xf (``force_xf``, N/m), -> the law's command before the slew limit,
    delay and motor lag (``command_xf``), and the loop gain ``loop_gain`` L:
    F_xf = -exp(-delay s)/(1 + tau s) (Cz imu_z + Cq imu_p), closed loop 1/(1 + L), modulus margin
    min |1 + L|. ``rate_gain``, ``period_s``: see :func:`closed_loop_from`."""
    return closed_loop_from(plant_responses(pcfg, f_hz, speed_mps), np.asarray(cz), np.asarray(cq), delay_s,
                            rate_gain, period_s)


def road_scale(law: LawCal, road_k: float) -> float:
    """The scale :class:`firmware_py.laws.RoadScale` settles to with k_hat = road_k: 2^(k_ref - k) clamped."""
    return min(max(2.0 ** (law.k_ref - road_k), law.scale_min), law.scale_max)


def margin_grid_hz(period_s: float, spacing_hz: float = 0.25) -> np.ndarray:
    """Lines for the modulus margin: up to the law's Nyquist, fine enough for the preview delay's ripple
    (|1 + L| ripples every 1 / (nb T) ~ 10 Hz at 30 m/s)."""
    return rms_grid_hz(0.5 / period_s * (1.0 - 1e-6), spacing_hz)


@dataclass(frozen=True)
class PredictionGrids:
    """The frequency lines of one prediction: a_w (0.5-80 Hz bands), force RMS (0..road band), margin."""

    aw_f_hz: np.ndarray
    force_f_hz: np.ndarray
    margin_f_hz: np.ndarray

    @classmethod
    def for_plant(cls, pcfg, period_s: float) -> "PredictionGrids":
        return cls(Grids.default().aw_f_hz, rms_grid_hz(road_band_hz(pcfg)), margin_grid_hz(period_s))


def _power_rms(f: np.ndarray, power: np.ndarray) -> float:
    """sqrt of a PSD's integral over its lines ``f`` (trapezoid)."""
    return math.sqrt(float(np.trapezoid(power, f)))


def _rms(f: np.ndarray, h: np.ndarray, psd: np.ndarray) -> float:
    return _power_rms(f, np.abs(h) ** 2 * psd)


def remnant_psd_on(cl: dict, key: str, fit: "rl.RateLimitFit | None", period_s: float) -> np.ndarray | float:
    """The slew limit's remnant through the loop's response ``cl[key]`` as a PSD on cl's lines (0 without): white
    up to the law's Nyquist frequency 1 / (2 T), none above (a sampled sequence has no power there)."""
    if fit is None or key not in cl or fit.remnant_rms_n == 0.0:
        return 0.0
    inside = cl["f_hz"] <= 0.5 / period_s
    return np.abs(cl[key]) ** 2 * rl.remnant_psd(fit.remnant_rms_n, period_s) * inside


def _remnant_rms(cl: dict, key: str, fit: "rl.RateLimitFit | None", period_s: float) -> float:
    p = remnant_psd_on(cl, key, fit, period_s)
    return 0.0 if np.isscalar(p) else _power_rms(cl["f_hz"], p)


def predict(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, kp: float | None = None,
            scale: float | None = None, grids: PredictionGrids | None = None,
            law_speed_mps: float | None = None, rate_limit_step_n: float | None = None) -> dict:
    """What the calibrated law ``cal.law.name`` does on road ``road_k`` at ``speed_mps`` on the plant ``pcfg``.

    Returns ``aw_open_mps2``, ``aw_closed_mps2``, ``aw_decrease_pct`` (ISO 2631-1 W_k, physical PSD, as
    :func:`rideblend_analysis.prediction.predicted_plant_decrease`), ``force_rms_n`` and
    ``force_rate_rms_n_per_s`` (front axle F_xf over 0..the plant's road band), ``modulus_margin``
    (min |1 + L| up to the law's Nyquist), ``law``, ``scale`` (the road scale used: 1 for ``p``, else
    ``scale`` or 2^(k_ref - k) clamped), ``kp`` (``p`` only), ``delay_s``. ``law_speed_mps``: the speed the
    law is scheduled on (the preview delay), if not the true one (a speed-measurement error).

    ``rate_limit_step_n``: model the torque slew limit (:mod:`rideblend_analysis.rate_limit`, the bound as
    front-axle force per period, :func:`rideblend_analysis.rate_limit.step_of`): its equivalent gain is fitted
    on the force band and the a_w and force numbers are of the loop with it (its gain and remnant; the force's
    rate with its gain only); ``rate_limit`` then holds the fit
    (:meth:`~rideblend_analysis.rate_limit.RateLimitFit.as_dict`), else None. The margin stays the linear loop's
    (the design's robustness constraint; the limiter only lowers the loop gain). Raises
    :class:`rideblend_analysis.rate_limit.RateLimitFitError` where the fit fails (:func:`rideblend_analysis.rate_limit.equivalent_gain`).
    """
    return _predict(pcfg, cal, road_k, speed_mps, delay_s, kp, scale, grids, law_speed_mps, rate_limit_step_n)[0]


def _predict(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, kp, scale, grids,
             law_speed_mps, rate_limit_step_n) -> tuple[dict, "rl.RateLimitFit | None"]:
    """:func:`predict`, and its slew-limit fit (None without one)."""
    law = cal.law
    t_s = cal.control.period_s
    grids = grids or PredictionGrids.for_plant(pcfg, t_s)
    if law.name == "p":
        if kp is None:
            raise ValueError("predict: law 'p' needs kp")
        used = 1.0
    else:
        used = road_scale(law, road_k) if scale is None else float(scale)
    out = {"law": law.name, "scale": used, "kp": float(kp) if law.name == "p" else None, "delay_s": float(delay_s)}

    law_v = speed_mps if law_speed_mps is None else law_speed_mps
    fit = None

    def loop_on(f, linear=False):
        cz, cq = law_response(cal, f, law_v, used, kp=kp)
        n = 1.0 if (linear or fit is None) else fit.gain
        return closed_loop(pcfg, f, speed_mps, cz, cq, delay_s, n, t_s)

    fr = grids.force_f_hz
    road_r = iso8608.road_psd_temporal(fr, road_k, speed_mps)
    if rate_limit_step_n is not None:
        cz_r, cq_r = law_response(cal, fr, law_v, used, kp=kp)
        fit = fit_rate_limit(plant_responses(pcfg, fr, speed_mps), cz_r, cq_r, delay_s, t_s, rate_limit_step_n,
                             road_r)
    f = grids.aw_f_hz
    road = iso8608.road_psd_temporal(f, road_k, speed_mps)
    cl = loop_on(f)
    aw_o = iso2631.aw_from_psd(f, np.abs(cl["acc_open"]) ** 2 * road)
    aw_c = iso2631.aw_from_psd(f, np.abs(cl["acc_closed"]) ** 2 * road + remnant_psd_on(cl, "remnant_acc", fit, t_s))
    cf = loop_on(fr)
    fm = grids.margin_f_hz
    lm = loop_on(fm, linear=True)["loop_gain"]
    out["rate_limit"] = None if fit is None else fit.as_dict()
    out.update(aw_open_mps2=float(aw_o), aw_closed_mps2=float(aw_c), aw_decrease_pct=100.0 * (1.0 - aw_c / aw_o),
               force_rms_n=math.hypot(_rms(fr, cf["force_xf"], road_r), _remnant_rms(cf, "remnant_force_xf", fit, t_s)),
               force_rate_rms_n_per_s=_rms(fr, 2j * np.pi * fr * cf["force_xf"], road_r),
               modulus_margin=float(np.min(np.abs(1.0 + lm))))
    return out, fit


def predict_run(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, *, kp: float | None = None,
                scale: float | None = None, law_speed_mps: float | None = None) -> dict:
    """What a run of the calibrated law on the plant ``pcfg`` measures (HIL and SIL, whose a_w is the time
    signal filtered by W_k), from the model: the loop with the torque slew limit's equivalent gain and remnant
    (:mod:`rideblend_analysis.rate_limit`, the bound from the calibration and the plant's inverter), in the
    run's metric (:func:`full_band_aw`).

    ``aw_open_mps2``, ``aw_closed_mps2``, ``aw_decrease_pct``: that prediction; ``aw_decrease_linear_pct``: the
    same metric without the slew limit; ``third_octave``: the linear loop in the paper's metric (:func:`predict`:
    one-third-octave bands 0.5-80 Hz); ``rate_limit``: the fit (``limited_frac``: the share of cycles at the
    limit); ``force_rms_n`` (front-axle F_xf over the road band, with the limit), ``force_rms_linear_n``;
    ``modulus_margin`` (the linear loop's); ``rms_open_mps2``, ``rms_closed_mps2``, ``rms_change_pct`` (z_b_ddot
    over the road band); ``law``, ``scale``, ``kp``, ``delay_s``, ``law_speed_mps``. Arguments as :func:`predict`.

    Where the slew limit's fit fails (it would dominate the loop, or the loop's error is not finite), the
    prediction's numbers are None, ``rate_limit`` is ``{"error": ...}`` and ``note`` says why; the linear ones stay.
    """
    law_v = speed_mps if law_speed_mps is None else law_speed_mps
    linear = predict(pcfg, cal, road_k, speed_mps, delay_s, kp=kp, scale=scale, law_speed_mps=law_v)
    used = linear["scale"]
    out = {"law": linear["law"], "scale": used, "kp": linear["kp"], "delay_s": float(delay_s), "law_speed_mps": law_v,
           "aw_decrease_linear_pct": full_band_decrease(pcfg, cal, road_k, speed_mps, delay_s, kp=kp, scale=used,
                                                        law_speed_mps=law_v),
           "third_octave": {k: linear[k] for k in ("aw_open_mps2", "aw_closed_mps2", "aw_decrease_pct")},
           "force_rms_linear_n": linear["force_rms_n"], "modulus_margin": linear["modulus_margin"]}
    try:
        limited, fit = _predict(pcfg, cal, road_k, speed_mps, delay_s, kp, used, None, law_v, rl.step_of(cal, pcfg))
    except rl.RateLimitFitError as exc:  # the slew limit dominates the loop: no number rather than a wrong one
        none = dict.fromkeys(("aw_open_mps2", "aw_closed_mps2", "aw_decrease_pct", "force_rms_n", "rms_open_mps2",
                              "rms_closed_mps2", "rms_change_pct"))
        return {**out, **none, "rate_limit": {"error": str(exc)}, "note": f"no prediction: {exc}"}
    ao, ac = full_band_aw(pcfg, cal, road_k, speed_mps, delay_s, kp=kp, scale=used, law_speed_mps=law_v, rate_limit=fit)
    t_s = cal.control.period_s
    fr = rms_grid_hz(road_band_hz(pcfg))
    road = iso8608.road_psd_temporal(fr, road_k, speed_mps)
    cz, cq = law_response(cal, fr, law_v, used, kp=kp)
    cl = closed_loop(pcfg, fr, speed_mps, cz, cq, delay_s, fit.gain, t_s)
    r_o = _rms(fr, cl["acc_open"], road)
    r_c = _power_rms(fr, np.abs(cl["acc_closed"]) ** 2 * road + remnant_psd_on(cl, "remnant_acc", fit, t_s))
    return {**out, "aw_open_mps2": ao, "aw_closed_mps2": ac, "aw_decrease_pct": 100.0 * (1.0 - ac / ao),
            "rate_limit": fit.as_dict(), "force_rms_n": limited["force_rms_n"],
            "rms_open_mps2": r_o, "rms_closed_mps2": r_c, "rms_change_pct": 100.0 * (r_c / r_o - 1.0)}


#: Lowest frequency and points of :func:`full_band_decrease`'s log-spaced grid (~0.25 % spacing: the body
#: modes near 1 Hz are resolved to a few mHz).
FULL_BAND_F_MIN_HZ = 0.01
FULL_BAND_POINTS = 4000


def full_band_decrease(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, *,
                       kp: float | None = None, scale: float = 1.0, law_speed_mps: float | None = None,
                       rate_limit: "rl.RateLimitFit | None" = None) -> float:
    """a_w decrease (%) weighed as a time-domain W_k filter weighs it (:func:`plant_sim.iso2631.aw_from_time`,
    the HIL's and the SIL's measurement): |W_k(f)|^2 with its band limits, integrated over
    ``FULL_BAND_F_MIN_HZ`` .. the plant's road band, instead of :func:`predict`'s third-octave bands 0.5-80 Hz.
    The two differ where the body acceleration has content above ~89 Hz, which W_k's 100 Hz band limit still
    passes: on the rigid plant (the damper passes the road's white velocity) by ~0.6-1 pp for the designed
    laws; on the unsprung plant (the tyre filters it) by < 0.1 pp. ``rate_limit``: the slew limit's fit
    (:class:`rideblend_analysis.rate_limit.RateLimitFit`: its gain and remnant), None for the linear loop."""
    ao, ac = full_band_aw(pcfg, cal, road_k, speed_mps, delay_s, kp=kp, scale=scale, law_speed_mps=law_speed_mps,
                          rate_limit=rate_limit)
    return 100.0 * (1.0 - ac / ao)


def full_band_aw(pcfg, cal: Calibration, road_k: float, speed_mps: float, delay_s: float, *,
                 kp: float | None = None, scale: float = 1.0, law_speed_mps: float | None = None,
                 rate_limit: "rl.RateLimitFit | None" = None) -> tuple[float, float]:
    """(a_w open, a_w closed) in m/s^2 in :func:`full_band_decrease`'s metric (the same arguments). The slew
    limit's remnant, white up to the law's Nyquist frequency, is counted over the same lines."""
    f = np.geomspace(FULL_BAND_F_MIN_HZ, road_band_hz(pcfg), FULL_BAND_POINTS)
    cz, cq = law_response(cal, f, speed_mps if law_speed_mps is None else law_speed_mps, scale, kp=kp)
    t_s = cal.control.period_s
    cl = closed_loop(pcfg, f, speed_mps, cz, cq, delay_s, 1.0 if rate_limit is None else rate_limit.gain, t_s)
    wk2 = np.abs(iso2631.wk_response(f)) ** 2
    w = wk2 * iso8608.road_psd_temporal(f, road_k, speed_mps)
    ao = _power_rms(f, w * np.abs(cl["acc_open"]) ** 2)
    ac = _power_rms(f, w * np.abs(cl["acc_closed"]) ** 2 + wk2 * remnant_psd_on(cl, "remnant_acc", rate_limit, t_s))
    return ao, ac


__all__ = ["FULL_BAND_F_MIN_HZ", "FULL_BAND_POINTS", "PlantResponse", "PredictionGrids", "SCALED_LAWS", "closed_loop", "closed_loop_from", "fit_rate_limit", "fractional_delay",
           "full_band_aw", "full_band_decrease", "predict_run", "remnant_psd_on",
           "law_response", "margin_grid_hz", "plant_responses", "predict", "preview_delay_samples", "road_scale",
           "sos_response"]

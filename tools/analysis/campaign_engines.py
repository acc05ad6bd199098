"""Campaign engines ``model`` and ``sil``: one point in, one row of figures out (compute only).

* ``model``: the paper's study (:mod:`rideblend_analysis.study`) for one gain: a_w and RMS from the
  frequency domain, open (Kp = 0) and closed loop, and the front-axle force of its 30 s time
  response on the seed's road -- what ``rideblend analyze`` computes for a row of Tables 3-9.
* ``sil``: :func:`rideblend_analysis.sil.run_sil` closed loop (the point's calibration file, law and
  gain: Kp, or a law's fixed output scale) and its passive twin (``p``, Kp = 0, the packaged
  calibration, same road and noise) on the point's plant (rigid/unsprung, load case), figures after ``settle_s``;
  ``predicted_aw_decrease_pct`` is the HIL's prediction through the chain
  (:func:`rideblend_analysis.law_model.predict_run`: ``p`` at the Kp the run applied, another law at its
  scale; the slew limit modelled, a_w in the run's metric).

The ``hil`` engine runs processes and lives in the CLI package (:mod:`rideblend.campaign.hil_engine`).
Every figure is a float (NaN where the engine has none). The force a motor-limit check looks at is
the front axle's, F = 2 T / R_w; with the firmware in the loop T is the request after its limiter,
so a request held at the motor's peak counts as reaching the peak (it wanted at least that).
Caches (roads, vehicles, passive runs) are per process and keyed by every input they depend on,
so a point's figures do not depend on which points ran before it in that process.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from plant_sim import iso8608
from plant_sim.vehicle import VehicleParams, load_vehicle_params, with_overrides
from rideblend_analysis import study
from rideblend_analysis.campaign_points import FIGURES, calibration_digest
from rideblend_analysis.campaign_spec import Point
from rideblend_analysis.limits import MOTORS_PER_AXLE, axle_force_limits_n

#: A torque request within this fraction of the motor's peak counts as at the peak (the limiter holds
#: it there exactly; 1e-6 of 1500 N m is far below the DBC's torque resolution).
PEAK_REACHED_REL = 1e-6


def empty_figures() -> dict:
    """Every figure NaN (an engine fills in what it has)."""
    return dict.fromkeys(FIGURES, math.nan)


@functools.lru_cache(maxsize=8)
def vehicle_for(mass_scale: float) -> VehicleParams:
    """The paper's half-car with the sprung mass and the pitch inertia scaled by ``mass_scale`` (a load case)."""
    p = load_vehicle_params()
    if mass_scale == 1.0:
        return p
    return with_overrides(p, sprung_mass_kg=p.sprung_mass_kg * mass_scale,
                          pitch_inertia_kgm2=p.pitch_inertia_kgm2 * mass_scale)


@functools.lru_cache(maxsize=1)
def _grids() -> study.Grids:
    return study.Grids.default()


@functools.lru_cache(maxsize=2)
def _study_road(k: float, speed_mps: float, seed: int, wheelbase_m: float):
    """The study's road of a point and its wheel inputs: shared by the points on one road (gains,
    loads), whose time responses differ only after them (2 kept: ~32 MB each at the study's rate;
    read-only, so no point can change what a later one on the same road is given)."""
    road = study.study_road(k, speed_mps, seed, study.TIME_RESPONSE_S, study.RMS_BANDWIDTH_HZ)
    inputs = study.time_inputs(*road, speed_mps, wheelbase_m)
    for a in inputs:
        a.setflags(write=False)
    return road, inputs


def force_figures(force_n: np.ndarray, p: VehicleParams) -> dict:
    """Force RMS, max and the fractions of samples above the continuous limit and at/above the peak limit."""
    cont_n, peak_n = axle_force_limits_n(p)
    f = np.abs(np.asarray(force_n, dtype=float))
    if f.size == 0:
        return {}
    return {"force_front_rms_n": float(np.sqrt(np.mean(f ** 2))), "force_front_max_n": float(f.max()),
            "frac_above_cont": float(np.mean(f > cont_n)),
            "frac_above_peak": float(np.mean(f >= peak_n * (1.0 - PEAK_REACHED_REL)))}


def model_point(pt: Point) -> dict:
    """Figures of a ``model`` point (the study's computation for one road, speed, gain, load and seed)."""
    p = vehicle_for(pt.mass_scale)
    g = _grids()
    aw0, rms0 = study.aw_rms(p, pt.road_k, pt.speed_mps, 0.0, iso8608.PHYSICAL, g)
    aw1, rms1 = study.aw_rms(p, pt.road_k, pt.speed_mps, pt.kp, iso8608.PHYSICAL, g)
    out = empty_figures()
    dec = 100.0 * (1.0 - aw1 / aw0)
    out.update(aw_open_mps2=aw0, aw_closed_mps2=aw1, aw_decrease_pct=dec, predicted_aw_decrease_pct=dec,
               rms_open_mps2=rms0, rms_closed_mps2=rms1, rms_decrease_pct=100.0 * (1.0 - rms1 / rms0),
               force_front_rms_n=0.0, force_front_max_n=0.0, frac_above_cont=0.0, frac_above_peak=0.0,
               torque_cmd_max_nm=0.0)
    if pt.kp > 0:
        road, inputs = _study_road(pt.road_k, pt.speed_mps, pt.seed, p.wheelbase_m)
        tr = study.time_response(p, pt.road_k, pt.kp, pt.speed_mps, pt.seed, road=road, inputs=inputs)
        out.update(force_figures(tr.force_front_n, p))
        out["torque_cmd_max_nm"] = out["force_front_max_n"] * p.wheel_radius_m / MOTORS_PER_AXLE
    return out


def derating_s(torque_nm: np.ndarray, period_s: float, inv) -> float:
    """Seconds the plant's winding model (``plant.toml`` [inverter], first order in torque^2) spends above
    ``derate_start_degc`` (where TqAvail starts to fall) for a torque held per period, from ambient."""
    from scipy.signal import lfilter
    k = -math.expm1(-period_s / inv.thermal_tau_s)
    rise = inv.rise_at_continuous_k / inv.continuous_torque_nm ** 2 * np.asarray(torque_nm, dtype=float) ** 2
    # T[n+1] - amb = (1 - k)(T[n] - amb) + k rise[n], from T[0] = amb (the inverter's own update)
    excess = lfilter([0.0, k], [1.0, -(1.0 - k)], rise)
    return float(np.count_nonzero(inv.ambient_degc + excess > inv.derate_start_degc) * period_s)


@functools.lru_cache(maxsize=2)
def _passive_sil(road_k: float, speed_mps: float, seconds: float, seed: int, model: str,
                 mass_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, body acceleration) of the point's passive twin: the SIL loop at Kp = 0 (sil.run_passive)."""
    from rideblend_analysis.sil import run_passive
    out = run_passive(road_k, speed_mps, seconds, seed, model=model, vehicle=vehicle_for(mass_scale))
    for a in out:
        a.setflags(write=False)  # cached: shared by the points on this road
    return out


def fixed_law_scale(pt: Point) -> float | None:
    """The output scale a point holds its law at (a law other than ``p`` at ``gain_mode = "fixed"``), else None."""
    return pt.law_scale if pt.law != "p" and pt.gain_mode == "fixed" else None


def checked_calibration(pt: Point) -> str | None:
    """The point's calibration file (None: the packaged one, versioned with the code); ValueError if its
    content is no longer what the spec was read with (the point's key would lie)."""
    if not pt.calibration:
        return None
    digest = calibration_digest(pt.calibration)
    if digest != pt.calibration_sha256:
        raise ValueError(f"{pt.calibration}: changed since the spec was read (SHA-256 {digest[:12]}..., "
                         f"the point's {pt.calibration_sha256[:12]}...)")
    return pt.calibration


def _after(t_s: np.ndarray, settle_s: float) -> np.ndarray:
    return np.asarray(t_s) >= settle_s - 1e-12


def sil_point(pt: Point) -> dict:
    """Figures of a ``sil`` point: the closed loop against its passive twin on the same road and noise."""
    from plant_sim import iso2631
    from plant_sim.config import load_plant_config
    from rideblend_analysis.sil import run_sil

    p = vehicle_for(pt.mass_scale)
    cal_path = checked_calibration(pt)
    closed = run_sil(pt.road_k, pt.speed_mps, pt.seconds, pt.seed, gain_mode=pt.gain_mode, kp=pt.kp,
                     model=pt.model, law=pt.law, vehicle=p, calibration=cal_path, law_scale=fixed_law_scale(pt))
    passive = _passive_sil(pt.road_k, pt.speed_mps, pt.seconds, pt.seed, pt.model, pt.mass_scale)
    pcfg = load_plant_config(vehicle=p, sim__model=pt.model)
    out = empty_figures()
    fs = 1.0 / pcfg.sim.period_s
    runs = (passive, (closed.t_s, closed.zb_ddot_mps2))
    aw = [iso2631.aw_from_time(zb, fs, discard_s=pt.settle_s) for _, zb in runs]
    rms = [float(np.sqrt(np.mean(zb[_after(t, pt.settle_s)] ** 2))) for t, zb in runs]
    out.update(aw_open_mps2=aw[0], aw_closed_mps2=aw[1], aw_decrease_pct=100.0 * (1.0 - aw[1] / aw[0]),
               rms_open_mps2=rms[0], rms_closed_mps2=rms[1], rms_decrease_pct=100.0 * (1.0 - rms[1] / rms[0]))
    n = len(closed.torque_front_nm)
    t_cycle = np.arange(n) * pcfg.sim.period_s
    keep = _after(t_cycle, pt.settle_s)
    tq = closed.torque_front_nm[keep]
    out.update(force_figures(MOTORS_PER_AXLE * tq / p.wheel_radius_m, p))
    out["torque_cmd_max_nm"] = float(np.max(np.abs(tq))) if tq.size else math.nan
    out["derating_s"] = derating_s(closed.torque_front_nm, pcfg.sim.period_s, pcfg.inverter)
    kh = closed.k_hat[keep]
    valid = np.isfinite(kh)
    out["k_hat_valid_frac"] = float(np.mean(valid)) if kh.size else math.nan
    if valid.any():
        err = kh[valid] - pt.road_k
        out.update(k_hat_err_mean=float(np.mean(err)), k_hat_err_rms=float(np.sqrt(np.mean(err ** 2))),
                   k_hat_err_max=float(np.max(np.abs(err))))
    # the HIL's prediction (the law's model through the same chain, the slew limit modelled, the run's metric):
    # ``p`` at the Kp the run applied, another law at its fixed scale (or 2^(k_ref - k) clamped)
    from firmware_py.calibration import load_calibration
    from rideblend_analysis import law_model
    from rideblend_analysis.prediction import loop_delay_s
    cal = load_calibration(cal_path).with_overrides(law=pt.law, law_scale=fixed_law_scale(pt))
    kp_eff = (float(np.median(closed.kp[keep])) if keep.any() else pt.kp) if pt.law == "p" else None
    pred = law_model.predict_run(pcfg, cal, pt.road_k, pt.speed_mps, loop_delay_s(pcfg.sim.period_s)[0], kp=kp_eff,
                                 scale=fixed_law_scale(pt))
    # None where the slew limit's fit fails (law_model.predict_run): a missing figure, not an error of the run
    out["predicted_aw_decrease_pct"] = math.nan if pred["aw_decrease_pct"] is None else float(pred["aw_decrease_pct"])
    out["deadline_misses"] = 0.0  # one process, simulated time: no deadline to miss
    return out


#: Engines that run inside a Python process (name -> point -> figures).
ENGINES = {"model": model_point, "sil": sil_point}

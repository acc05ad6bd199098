"""Predictions of the closed loop through the real chain: what the HIL run should measure.

The paper's loop F_xf = -Kp z_b_ddot with what lies between the body and the axle force in the
HIL: the IMU's anti-alias filter, sampling and the loop delay, the inverters' torque lag. Two
models, both in the frequency domain: the paper's half-car with a :class:`LoopChain`
(:func:`predicted_aw_decrease_pct`), and the plant simulator's own continuous model, rigid or
unsprung, with its IMU filter (:func:`predicted_plant_decrease`). For rigid wheels the two agree to 1e-9
(tests/test_sil.py). Both are linear P-law references: what ``rideblend hil`` reports as
``predicted_aw_decrease_pct`` is :func:`rideblend_analysis.law_model.predict_run` (every law, the torque slew
limit modelled, the run's metric), whose third-octave P-law loop the tests check against these.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_sim import iso2631, iso8608
from plant_sim.body import road_band_hz
from plant_sim.config import PlantConfig
from plant_sim.vehicle import VehicleParams, accel_response, input_responses, plant_state_space
from rideblend_analysis.law_model import closed_loop_from, plant_responses
from rideblend_analysis.study import Grids, rms_grid_hz


@dataclass(frozen=True)
class LoopChain:
    """What lies between the body and the axle force in the HIL loop (all in the frequency domain).

    aa_b/aa_a: the IMU anti-alias filter as analog polynomials (highest power first, rad/s);
    delay_s: pure delay from the body's acceleration to the applied torque (sampling's half
    period of the zero-order hold, the controller's latency, the plant's wait for the next step);
    motor_tau_s: the inverters' first-order torque lag.
    """

    aa_b: tuple[float, ...] = (1.0,)
    aa_a: tuple[float, ...] = (1.0,)
    delay_s: float = 0.0
    motor_tau_s: float = 0.0

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        aa = np.polyval(self.aa_b, s) / np.polyval(self.aa_a, s)
        return aa * np.exp(-self.delay_s * s) / (1.0 + self.motor_tau_s * s)


def closed_loop_accel_response(p: VehicleParams, f_hz: np.ndarray, speed_mps: float, kp: float, chain: LoopChain,
                               pitch_moment: str = "paper") -> np.ndarray:
    """Road -> z_b_ddot with F_xf = -kp * chain(s) * z_b_ddot (F_xr = -F_xf): H_road / (1 + kp L H_F)."""
    f_hz = np.asarray(f_hz, dtype=float)
    s = 2j * np.pi * f_hz
    g = input_responses(plant_state_space(p, pitch_moment), s)[:, 0, :]
    tau = p.wheelbase_m / speed_mps
    e = np.exp(-tau * s)
    h_road = g[:, 0] + e * g[:, 1] + s * g[:, 2] + e * s * g[:, 3]
    h_force = g[:, 4]
    return h_road / (1.0 + kp * chain.response(f_hz) * h_force)


def predicted_aw_decrease_pct(p: VehicleParams, k: float, speed_mps: float, kp: float, chain: LoopChain,
                              grids: Grids | None = None, pitch_moment: str = "paper",
                              rms_band_hz: float | None = None) -> dict:
    """a_w (physical) open and closed loop through the chain, and the percent decrease.

    With ``rms_band_hz`` also the RMS of z_b_ddot over 0..rms_band_hz (e.g. the plant's road
    band): the loop delay and the motor lag make the controller push *up* the acceleration above
    ~20 Hz, so the RMS can rise while a_w (weighted to 0.5-80 Hz) falls.
    """
    grids = grids or Grids.default()
    f = grids.aw_f_hz
    road = iso8608.road_psd_temporal(f, k, speed_mps)
    aw_open = iso2631.aw_from_psd(f, np.abs(accel_response(p, f, speed_mps, 0.0)) ** 2 * road)
    closed = closed_loop_accel_response(p, f, speed_mps, kp, chain, pitch_moment)
    aw_closed = iso2631.aw_from_psd(f, np.abs(closed) ** 2 * road)
    out = {"aw_open_mps2": float(aw_open), "aw_closed_mps2": float(aw_closed),
           "aw_decrease_pct": 100.0 * (1.0 - aw_closed / aw_open)}
    if rms_band_hz is not None:
        fr = rms_grid_hz(rms_band_hz)
        road_r = iso8608.road_psd_temporal(fr, k, speed_mps)
        rms_o = math.sqrt(float(np.trapezoid(np.abs(accel_response(p, fr, speed_mps, 0.0)) ** 2 * road_r, fr)))
        h_c = closed_loop_accel_response(p, fr, speed_mps, kp, chain, pitch_moment)
        rms_c = math.sqrt(float(np.trapezoid(np.abs(h_c) ** 2 * road_r, fr)))
        out.update(rms_open_mps2=rms_o, rms_closed_mps2=rms_c, rms_change_pct=100.0 * (rms_c / rms_o - 1.0))
    return out


def plant_closed_loop_accel_response(pcfg, f_hz: np.ndarray, speed_mps: float, kp: float, delay_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(open, closed) road -> z_b_ddot responses of the plant simulator's own continuous model.

    ``pcfg`` is a :class:`plant_sim.config.PlantConfig`: its body model (rigid or unsprung), pitch
    convention and IMU anti-alias filter are used as they are; the loop closes on the IMU filter
    output with F_xf = -kp * exp(-delay s)/(1 + tau_motor s) * imu, F_xr = -F_xf.
    """
    # the P law is law_model's general law with Cz = kp, Cq = 0: one plant response for every law
    pr = plant_responses(pcfg, f_hz, speed_mps)
    cl = closed_loop_from(pr, np.full(pr.f_hz.shape, float(kp)), np.zeros(pr.f_hz.shape), delay_s)
    return cl["acc_open"], cl["acc_closed"]


def predicted_plant_decrease(pcfg, k: float, speed_mps: float, kp: float, delay_s: float, rms_band_hz: float) -> dict:
    """a_w decrease (and RMS change over 0..rms_band_hz) predicted for the plant simulator's model."""
    grids = Grids.default()
    f = grids.aw_f_hz
    road = iso8608.road_psd_temporal(f, k, speed_mps)
    h_o, h_c = plant_closed_loop_accel_response(pcfg, f, speed_mps, kp, delay_s)
    aw_o = iso2631.aw_from_psd(f, np.abs(h_o) ** 2 * road)
    aw_c = iso2631.aw_from_psd(f, np.abs(h_c) ** 2 * road)
    fr = rms_grid_hz(rms_band_hz)
    road_r = iso8608.road_psd_temporal(fr, k, speed_mps)
    r_o, r_c = (math.sqrt(float(np.trapezoid(np.abs(h) ** 2 * road_r, fr)))
                for h in plant_closed_loop_accel_response(pcfg, fr, speed_mps, kp, delay_s))
    return {"aw_open_mps2": float(aw_o), "aw_closed_mps2": float(aw_c), "aw_decrease_pct": 100.0 * (1 - aw_c / aw_o),
            "rms_open_mps2": r_o, "rms_closed_mps2": r_c, "rms_change_pct": 100.0 * (r_c / r_o - 1.0)}


def loop_delay_s(period_s: float, latency_us: list[float] | None = None, realtime: bool = False) -> tuple[float, float]:
    """(pure delay of the loop, fraction of late replies) for the prediction of a HIL run.

    The torque computed from the sample at boundary n acts over [n, n+1] (zero-order hold: T/2)
    in lockstep, and in real time too when the reply reaches the plant before its next step; a
    reply later than one period (``latency_us`` measured from the bus log) waits one more step.
    """
    frac_late = float(np.mean(np.asarray(latency_us) > period_s * 1e6)) if (realtime and latency_us) else 0.0
    return period_s / 2.0 + frac_late * period_s, frac_late


def predicted_hil_decrease(pcfg: PlantConfig, k: float, speed_mps: float, kp: float, period_s: float,
                           latency_us: list[float] | None = None, realtime: bool = False) -> dict:
    """:func:`predicted_plant_decrease` for a HIL run of the plant ``pcfg`` (RMS over the plant's road
    band), with the loop delay of :func:`loop_delay_s`; adds ``delay_s``, ``kp``, ``frac_replies_late``."""
    delay_s, frac_late = loop_delay_s(period_s, latency_us, realtime)
    pred = predicted_plant_decrease(pcfg, k, speed_mps, kp, delay_s, road_band_hz(pcfg))
    pred.update(delay_s=delay_s, kp=kp, frac_replies_late=frac_late)
    return pred

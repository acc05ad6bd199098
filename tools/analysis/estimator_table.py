"""The road estimator's calibration, computed: its band-pass and the rms_ref(speed, Kp) table.

For a control period the band-pass of ``[estimator]`` is a Butterworth design as second-order
sections for that sampling rate, and the RMS of the band-passed body acceleration is predicted on
the plant model for road k = 0::

    rms_ref(v, Kp)^2 = integral |H_bp(f)|^2 |H_imu(f)|^2 |H_acc(f; v, Kp)|^2 G_t(f; k=0, v) df

with H_acc = ``plant_sim.vehicle.accel_response`` (road -> z_b_ddot, closed loop for Kp > 0),
G_t = ``plant_sim.iso8608.road_psd_temporal`` (physical one-sided PSD), integrated up to the Nyquist
frequency of the period. H_imu = 1: the plant's IMU anti-alias filter (2nd-order Butterworth at
100 Hz, ``plant.toml``) is left out -- over the 2-15 Hz band it passes |H|^2 = 1/(1 + (f/100)^4)
>= 0.9995 of the power, a k error below 0.0004. The plant is linear, so for road k the RMS is 2^k
times this. ``rideblend calibrate`` writes the result for the firmware.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import signal

from plant_sim import iso8608, vehicle

#: Speeds (m/s) and gains (kg) of the generated table; the firmware clamps outside them.
DEFAULT_SPEED_BP_MPS = (2.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)
DEFAULT_KP_BP = (0.0, 25.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0, 400.0, 600.0)
DEFAULT_PERIODS_MS = (1.0, 2.0, 2.5, 4.0, 5.0, 10.0)
FILTER_ORDER = 2  # per band edge: butter(2, band) = two biquads
#: Lowest frequency of the RMS integral (Hz); the band-pass removes everything near it.
F_MIN_HZ = 0.01
N_FREQ = 20_000


def design_bandpass(lo_hz: float, hi_hz: float, period_ms: float) -> np.ndarray:
    """Butterworth band-pass as SOS rows [b0, b1, b2, 1, a1, a2] for sampling period period_ms."""
    fs = 1e3 / period_ms
    return signal.butter(FILTER_ORDER, [lo_hz, hi_hz], btype="bandpass", fs=fs, output="sos")


def rms_ref_table(sos: np.ndarray, period_ms: float, speeds_mps, kps, params=None) -> np.ndarray:
    """rms_ref[i][j] (m/s^2) of the band-passed z_b_ddot for road k = 0 (see module doc)."""
    p = params if params is not None else vehicle.load_vehicle_params()
    fs = 1e3 / period_ms
    f = np.geomspace(F_MIN_HZ, 0.5 * fs, N_FREQ)
    _, h_bp = signal.sosfreqz(sos, worN=f, fs=fs)
    h_bp2 = np.abs(h_bp) ** 2
    h_imu2 = 1.0
    out = np.empty((len(speeds_mps), len(kps)))
    for i, v in enumerate(speeds_mps):
        g_t = iso8608.road_psd_temporal(f, 0.0, v)
        for j, kp in enumerate(kps):
            h_acc2 = np.abs(vehicle.accel_response(p, f, v, kp, delay="exact")) ** 2
            out[i, j] = math.sqrt(np.trapezoid(h_bp2 * h_imu2 * h_acc2 * g_t, f))
    return out

"""Gain schedule: Kp (kg = N/(m/s^2)) from the road estimate, slew-rate limited.

Modes (calibration ``gain.mode``, CLI ``--gain-mode``):

* ``table``: paper Table 9 as breakpoints over k_hat (k 3, 4, 5 -> Kp 300, 150, 75), linear
  interpolation, clamped outside the breakpoints.
* ``budget``: Kp = budget / 2^k_hat (budget 2400 kg reproduces Table 9: the axle force budget
  stays constant as the road amplitude doubles), clamped to [kp_min, kp_max].
* ``fixed``: Kp = ``kp_initial`` (``--kp``), regardless of the road.

Until the estimator is valid the target is ``kp_initial``. The applied Kp moves toward its
target by at most ``kp_rate_kg_per_s * period`` per cycle.
"""
from __future__ import annotations

from firmware_py.calibration import Calibration
from firmware_py.estimator import interp1
from rideblend_dbc.enums import GainMode


def target_kp(mode: str, k_hat: float, cal: Calibration) -> float:
    """Scheduled Kp (kg) for roughness k_hat in the given mode (no slew limit)."""
    g = cal.gain
    if mode == "fixed":
        return g.kp_initial
    if mode == "table":
        return interp1(k_hat, g.table_k, g.table_kp)
    kp = g.budget_kp_times_2k / 2.0 ** k_hat
    if kp < g.kp_min:
        return g.kp_min
    if kp > g.kp_max:
        return g.kp_max
    return kp


class GainSchedule:
    __slots__ = ("mode", "mode_code", "kp", "target", "step_kg", "table_k", "table_kp",
                 "budget", "kp_min", "kp_max", "kp_initial")

    def __init__(self, cal: Calibration) -> None:
        g = cal.gain
        self.mode = g.mode
        self.mode_code = GainMode[g.mode.upper()]
        self.kp_initial = g.kp_initial
        self.kp = g.kp_initial
        self.target = g.kp_initial
        self.step_kg = g.kp_rate_kg_per_s * cal.control.period_s
        self.table_k = g.table_k
        self.table_kp = g.table_kp
        self.budget = g.budget_kp_times_2k
        self.kp_min = g.kp_min
        self.kp_max = g.kp_max

    def update(self, k_hat: float, valid: bool) -> float:
        """Advance one cycle; returns the applied Kp (kg)."""
        mode = self.mode
        if mode == "fixed" or not valid:
            target = self.target  # fixed gain, or hold the last scheduled gain (kp_initial at start)
        elif mode == "table":
            target = interp1(k_hat, self.table_k, self.table_kp)
        else:
            target = self.budget / 2.0 ** k_hat
            if target < self.kp_min:
                target = self.kp_min
            elif target > self.kp_max:
                target = self.kp_max
        self.target = target
        kp = self.kp
        step = self.step_kg
        if target > kp + step:
            kp += step
        elif target < kp - step:
            kp -= step
        else:
            kp = target
        self.kp = kp
        return kp

"""Gain schedule: Kp (kg = N/(m/s^2)) from the road estimate, slew-rate limited.

Modes (calibration ``gain.mode``, CLI ``--gain-mode``; RB_Status_GainMode, :class:`GainMode`):

* ``table``: paper Table 9 as breakpoints over k_hat (k 3, 4, 5 -> Kp 300, 150, 75), linear
  interpolation, clamped outside the breakpoints.
* ``budget``: Kp = budget / 2^k_hat (budget 2400 kg reproduces Table 9: the axle force budget
  stays constant as the road amplitude doubles), clamped to [kp_min, kp_max].
* ``fixed``: Kp = ``kp_initial`` (``--kp``), regardless of the road.

Until the estimator is valid the target is ``kp_initial``. The applied Kp moves toward its
target by at most ``kp_rate_kg_per_s * min(dt, period)`` per cycle, ``dt`` the time since the previous
cycle: a rate in time, so a burst of cycles slews Kp no faster. :meth:`GainSchedule.target_for` is the
schedule itself (the one the loop runs and the tests check against Table 9).
"""
from __future__ import annotations

from firmware_py.calibration import Calibration
from firmware_py.filters import slew_toward
from firmware_py.lookup import interp1
from rideblend_dbc.enums import GainMode

_FIXED, _TABLE = GainMode.FIXED, GainMode.TABLE


class GainSchedule:
    """The scheduled, slew-limited Kp of one controller (preallocated; :meth:`update` per cycle)."""

    __slots__ = ("mode", "mode_code", "kp", "target", "rate_kg_per_s", "period_s", "table_k", "table_kp",
                 "budget", "kp_min", "kp_max", "kp_initial")

    def __init__(self, cal: Calibration) -> None:
        g = cal.gain
        self.mode = g.mode
        self.mode_code = GainMode[g.mode.upper()].value  # the RB_Status_GainMode code (an int, compiled or not)
        self.kp_initial = g.kp_initial
        self.kp = g.kp_initial
        self.target = g.kp_initial
        self.rate_kg_per_s = g.kp_rate_kg_per_s
        self.period_s = cal.control.period_s
        self.table_k = g.table_k
        self.table_kp = g.table_kp
        self.budget = g.budget_kp_times_2k
        self.kp_min = g.kp_min
        self.kp_max = g.kp_max

    def target_for(self, k_hat: float) -> float:
        """Scheduled Kp (kg) for roughness ``k_hat`` in this schedule's mode (no slew limit)."""
        mode = self.mode_code
        if mode == _FIXED:
            return self.kp_initial
        if mode == _TABLE:
            return interp1(k_hat, self.table_k, self.table_kp)
        kp = self.budget / 2.0 ** k_hat
        if kp < self.kp_min:
            return self.kp_min
        if kp > self.kp_max:
            return self.kp_max
        return kp

    def update(self, k_hat: float, valid: bool, dt_s: float) -> float:
        """Advance one cycle ``dt_s`` after the previous one; returns the applied Kp (kg). An invalid
        estimate holds the last target (``kp_initial`` at start)."""
        if valid:
            self.target = self.target_for(k_hat)
        kp = self.kp = slew_toward(self.kp, self.target, self.rate_kg_per_s, dt_s, self.period_s)
        return kp

"""Torque limiting: every limit acts on one axle's per-motor torque; the other axle is its mirror.

Invariants (per motor torque T, front motors = T, rear motors = -T, exactly):
``|T| <= torque_peak_nm`` always; ``|T[n] - T[n-1]| <= max_torque_rate * period``;
``|T| <= max(soft_limit, |T[n-1]| - rate * period)`` where the soft limit is the smaller of the
thermal limit and the inverters' reported available torque: a limit that drops faster than the
rate limit is approached at the rate limit (the inverter enforces its own TqAvail meanwhile).
"""
from __future__ import annotations

from firmware_py.calibration import LimitsCal


def mirror(front_nm: float) -> tuple[float, float]:
    """(front, rear) per-motor torques: the rear axle gets exactly the negated front torque,
    so F_xr = -F_xf and the net longitudinal force is zero."""
    return front_nm, -front_nm


def is_mirrored(front_nm: float, rear_nm: float) -> bool:
    """The mirrored-axle invariant, exactly (no tolerance: negation is exact in IEEE 754)."""
    return rear_nm == -front_nm


class TorqueLimiter:
    """Limits the per-motor torque magnitude of one axle; the other axle is its mirror.

    Order per cycle: non-finite request -> 0; not permitted -> target 0; clamp to the soft
    limit min(thermal limit, available torque, peak); rate-limit against the previous command;
    integrate the I^2t budget with the command actually sent.
    """

    __slots__ = ("peak_nm", "cont_nm", "rate_nm_per_step", "budget_nm2s", "recover_nm2s",
                 "max_dt_s", "energy_nm2s", "derated", "torque_nm", "soft_limit_nm", "period_s")

    def __init__(self, limits: LimitsCal, period_s: float) -> None:
        self.peak_nm = limits.torque_peak_nm
        self.cont_nm = limits.torque_cont_nm
        self.period_s = period_s
        self.rate_nm_per_step = limits.max_torque_rate_nm_per_s * period_s
        self.budget_nm2s = limits.thermal_budget_nm2s
        self.recover_nm2s = limits.thermal_recover_fraction * self.budget_nm2s
        # A stalled loop must not integrate a huge dt in one go (the budget is about heat).
        self.max_dt_s = 10.0 * period_s
        self.energy_nm2s = 0.0
        self.derated = False
        self.torque_nm = 0.0
        self.soft_limit_nm = self.peak_nm

    def step(self, request_nm: float, permitted: bool, avail_nm: float, dt_s: float) -> float:
        """New per-motor front torque (Nm) for a request, permission and the inverters'
        available torque (Nm; NaN = unknown); ``dt_s`` is the elapsed time for the thermal
        integrator. Never raises."""
        peak = self.peak_nm
        if not permitted or not (-1e12 < request_nm < 1e12):  # False for NaN and inf
            request_nm = 0.0
        soft = self.cont_nm if self.derated else peak
        if 0.0 <= avail_nm < soft:  # False for NaN: unknown availability is not a limit
            soft = avail_nm
        self.soft_limit_nm = soft
        if request_nm > soft:
            request_nm = soft
        elif request_nm < -soft:
            request_nm = -soft
        prev = self.torque_nm
        step = self.rate_nm_per_step
        if request_nm > prev + step:
            request_nm = prev + step
        elif request_nm < prev - step:
            request_nm = prev - step
        # Belt and braces: the hard clamp holds even if a caller corrupted torque_nm.
        if request_nm > peak:
            request_nm = peak
        elif request_nm < -peak:
            request_nm = -peak
        self.torque_nm = request_nm
        if not (0.0 <= dt_s <= self.max_dt_s):
            dt_s = self.max_dt_s if dt_s > 0.0 else 0.0
        e = self.energy_nm2s + (request_nm * request_nm - self.cont_nm * self.cont_nm) * dt_s
        if e < 0.0:
            e = 0.0
        self.energy_nm2s = e
        if self.derated:
            if e <= self.recover_nm2s:
                self.derated = False
        elif e >= self.budget_nm2s:
            self.derated = True
        return request_nm

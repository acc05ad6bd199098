"""Torque limiting: every limit acts on one axle's per-motor torque; the other axle is its mirror.

Invariants (per motor torque T, front motors = T, rear motors = -T, exactly):
``|T| <= torque_peak_nm`` always; the rate limit is in time, ``|T[n] - T[n-1]| <= rate * min(dt, period)``
with ``dt`` the time since the previous cycle, so over any window of length W the command moves by at
most ``rate * W`` plus one period's step, however fast cycles come (a burst of frames runs many cycles
in one period); ``|T| <= max(soft_limit, |T[n-1]| - rate * min(dt, period))`` where the soft limit is the
smaller of the thermal limit and the inverters' reported available torque: a limit that drops faster
than the rate limit is approached at the rate limit (the inverter enforces its own TqAvail meanwhile).

A cycle that comes more than ``stall_s`` after the previous one (the process was stopped or starved)
starts again from 0 Nm: the inverters dropped the old request when it timed out, so ramping down from
it would re-apply torque computed from data as old as the stall.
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

    __slots__ = ("peak_nm", "cont_nm", "rate_nm_per_s", "budget_nm2s", "recover_nm2s", "stall_s",
                 "max_dt_s", "energy_nm2s", "derated", "torque_nm", "soft_limit_nm", "period_s")

    def __init__(self, limits: LimitsCal, period_s: float, stall_s: float) -> None:
        self.peak_nm = limits.torque_peak_nm
        self.cont_nm = limits.torque_cont_nm
        self.period_s = period_s
        self.stall_s = stall_s
        self.rate_nm_per_s = limits.max_torque_rate_nm_per_s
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
        available torque (Nm; NaN = unknown); ``dt_s`` is the time since the previous cycle (rate limit,
        stall reset, thermal integrator). Never raises."""
        peak = self.peak_nm
        if dt_s > self.stall_s:  # also False for NaN
            self.torque_nm = 0.0
        # the step this cycle may take: rate * elapsed time, at most one period's (a negative or NaN
        # dt -- a clock that went backwards -- allows no step at all)
        span = dt_s if dt_s < self.period_s else self.period_s
        step = self.rate_nm_per_s * span if span > 0.0 else 0.0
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

"""Shared helpers of the firmware tests (no tests here): a frame feeder and a fake clock."""
from __future__ import annotations

import dataclasses
import math

from firmware_py import core
from firmware_py.calibration import Calibration, load_calibration
from firmware_py.core import N_INVERTERS
from rideblend_dbc.enums import InverterState

_CAL = None


def default_cal() -> Calibration:
    global _CAL
    if _CAL is None:
        _CAL = load_calibration()
    return _CAL


def cal_with(cal: Calibration | None = None, **sections) -> Calibration:
    """Copy of a calibration with some fields replaced: cal_with(monitor={"x": 1}, gain={...})."""
    cal = cal or default_cal()
    changes = {}
    for sec, fields in sections.items():
        changes[sec] = dataclasses.replace(getattr(cal, sec), **fields)
    return dataclasses.replace(cal, **changes)


class Feeder:
    """Drives a core with well-formed frames at the contract's rates on a fake 2-ms clock (inverters FL, FR
    front, RL, RR rear, as in :data:`rideblend_dbc.enums.WHEELS`)."""

    def __init__(self, cal: Calibration | None = None, speed_mps: float = 30.0) -> None:
        self.cal = cal or default_cal()
        self.state = core.make_state(self.cal)
        self.inp = core.Inputs()
        self.n = 0
        self.period_ns = int(round(self.cal.control.period_ms * 1e6))
        self.imu_counter = 0
        self.speed_counter = 0
        self.inv_counter = [0] * N_INVERTERS
        self.speed_mps = speed_mps
        self.tq_avail_nm = 1500.0
        self.inv_state = InverterState.RUNNING
        #: None: every inverter reports the torque last requested of it (a perfect inverter);
        #: a number: every inverter reports that TqActual (Nm)
        self.tq_actual_nm: float | None = None
        self.out = self.state.outputs

    def cycle(self, zb: float | None = 0.1, *, imu_e2e_ok: bool = True, imu_counter: int | None = None,
              imu_status: int = 0, speed: bool | None = None, inverters: bool | None = None,
              overrun: bool = False, advance_counter: bool = True, now_ns: int | None = None,
              foreign: int = 0) -> core.Outputs:
        """One cycle. zb=None: no IMU frame this cycle. speed/inverters None: at their rates.
        ``now_ns``: the cycle's time (default n * period); ``foreign``: frames on our own IDs
        from another sender this cycle."""
        inp = self.inp
        inp.clear()
        n = self.n
        if zb is not None:
            inp.imu_new = True
            inp.imu_e2e_ok = imu_e2e_ok
            inp.imu_status = imu_status
            inp.imu_zb_ddot_mps2 = zb
            if imu_counter is None:
                inp.imu_counter = self.imu_counter
                if advance_counter:
                    self.imu_counter = (self.imu_counter + 1) & 15
            else:
                inp.imu_counter = imu_counter
        if speed if speed is not None else n % 5 == 0:
            inp.speed_new = True
            inp.speed_e2e_ok = True
            inp.speed_counter = self.speed_counter
            self.speed_counter = (self.speed_counter + 1) & 15
            inp.speed_mps = self.speed_mps
        if inverters if inverters is not None else n % 10 == 0:
            for i in range(N_INVERTERS):
                inp.inv_new[i] = True
                inp.inv_e2e_ok[i] = True
                inp.inv_counter[i] = self.inv_counter[i]
                self.inv_counter[i] = (self.inv_counter[i] + 1) & 15
                inp.inv_state[i] = self.inv_state
                inp.inv_tq_avail_nm[i] = self.tq_avail_nm
                if self.tq_actual_nm is None:
                    front = self.state.limiter.torque_nm
                    inp.inv_tq_actual_nm[i] = front if i < N_INVERTERS // 2 else -front
                else:
                    inp.inv_tq_actual_nm[i] = self.tq_actual_nm
        inp.overrun = overrun
        inp.rej_foreign = foreign
        _, out = core.step(self.state, inp, n * self.period_ns if now_ns is None else now_ns)
        self.n += 1
        return out

    def run(self, cycles: int, zb: float | None = 0.1, **kw) -> core.Outputs:
        out = self.out
        for _ in range(cycles):
            out = self.cycle(zb, **kw)
        return out

    def run_varying(self, cycles: int, amp: float = 0.1, **kw) -> core.Outputs:
        """Cycles with good, slowly varying IMU samples (never frozen)."""
        out = self.out
        for i in range(cycles):
            out = self.cycle(wiggle(self.n + i, amp), **kw)
        return out

    def until_active(self, zb: float = 0.1, limit: int = 10_000) -> int:
        """Cycles until ACTIVE (raises AssertionError if it never gets there)."""
        for i in range(limit):
            # alternate the value slightly so the frozen-sensor check never trips
            out = self.cycle(zb if i % 2 else zb * 0.999)
            if out.state == 2:
                return i + 1
        raise AssertionError(f"not ACTIVE after {limit} cycles (state {self.out.state}, faults {self.out.faults:#x})")


def wiggle(i: int, amp: float = 0.1) -> float:
    """A non-frozen test signal (m/s^2)."""
    return amp * (1.0 + 0.01 * math.sin(i))

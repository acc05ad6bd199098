"""Input monitoring and the controller's state machine: what the sources say, and what it permits.

Per cycle :meth:`Monitor.update` runs the receive checks of every source (the table of
:mod:`firmware_py.safety.rx`), then what only the monitor knows: the plausibility of the IMU sample
(range, SNA, status, frozen), the speed and its low-speed hysteresis, the inverters' states and
available torque; then the fault bits and the state machine (RB_Status_State)::

    INIT --all sources seen--> STANDBY --N good cycles--> ACTIVE <--> DEGRADED --latch--> FAULT

* INIT: not every source (RB_IMU, ESC_VehSpeed, the four INV_xx_Status) has delivered an
  accepted frame yet. Zero torque, Enable = 0. Faults are reported but do not latch here, except
  (c) below: an IMU reporting Status = FAULT.
* STANDBY: all sources seen, not yet armed: needs ``recovery_good_frames`` consecutive cycles
  that each carry a good RB_IMU frame with no degrading condition (speed high enough, ...).
* ACTIVE: the only state with permission to actuate.
* DEGRADED (recoverable): any *degrading* fault bit is set (b0..b7). The torque command ramps
  to zero at the torque rate limit, then Enable = 0. Back to ACTIVE after
  ``recovery_good_frames`` consecutive good cycles; that also clears the sticky bits.
* FAULT (latched until the controller restarts): entered from STANDBY/ACTIVE/DEGRADED when
  (a) a degrading data fault (E2E, range/SNA, frozen, inverter state FAULT: not "speed low" and
  not a timeout) stays set (sticky, i.e. not yet cleared by a recovery) for ``fault_latch_cycles``
  consecutive cycles (a peer that keeps talking nonsense), or (b) ``max_consecutive_overruns``
  consecutive overrun cycles occur; and from any state (INIT included) when (c) the IMU reports
  Status = FAULT. Torque ramps to zero.
* An IMU frame with Status = INIT keeps the source alive but carries no usable sample (no
  fault bit, no good cycle). Repeated alive counters are stale data (see the receive checks).

Fault bits (RB_Status_Faults, :class:`rideblend_dbc.enums.ControllerFault`): degrading b0 IMU
timeout, b1 IMU E2E (CRC or counter), b2 IMU range/SNA/NaN/bad status, b3 IMU frozen, b4 speed
timeout, b5 speed E2E, b6 speed low, b7 inverter (state FAULT, E2E, or status timeout); warnings
only (no state change) b8 overrun (within the last recovery window), b9 thermal derating active,
b10 calibration (estimator input outside the calibrated table, value clamped).

Pure (no I/O, clock or logging) and allocation-free per cycle.
"""
from __future__ import annotations

import math

from firmware_py.calibration import Calibration, MonitorCal
from firmware_py.safety.rx import ACCEPT, BAD, STALE, Diagnostics, RxState, rx_checks
from rideblend_dbc.codec import default_codec
from rideblend_dbc.enums import WHEELS, ControllerFault, ControllerState, ImuStatus, InverterState

INIT, STANDBY, ACTIVE, DEGRADED, FAULT = ControllerState
N_INVERTERS = len(WHEELS)

_F = ControllerFault
# plain ints: the per-cycle bit arithmetic stays in C (IntFlag operators are Python code)
F_IMU_E2E = _F.IMU_E2E.value
F_IMU_RANGE = _F.IMU_RANGE.value
F_IMU_FROZEN = _F.IMU_FROZEN.value
F_SPEED_LOW = _F.SPEED_LOW.value
F_INVERTER = _F.INVERTER.value
F_OVERRUN = _F.OVERRUN.value
F_THERMAL = _F.THERMAL.value
F_CALIBRATION = _F.CALIBRATION.value

#: Bits that withdraw permission to actuate (ACTIVE -> DEGRADED): b0-b7.
DEGRADING = (_F.IMU_TIMEOUT | _F.IMU_E2E | _F.IMU_RANGE | _F.IMU_FROZEN | _F.SPEED_TIMEOUT | _F.SPEED_E2E
             | _F.SPEED_LOW | _F.INVERTER).value

_IMU_OK = ImuStatus.OK.value
_IMU_INIT = ImuStatus.INIT.value
_IMU_FAULT = ImuStatus.FAULT.value
_INV_FAULT = InverterState.FAULT
# a tuple, not a set: membership by ==, so a value of any type maps to FAULT instead of raising
_INV_STATES = tuple(s.value for s in InverterState)


class Monitor:
    """Input checks, fault bits and the INIT/STANDBY/ACTIVE/DEGRADED/FAULT state machine.

    :meth:`update` consumes one cycle of :class:`firmware_py.core.Inputs` and sets
    ``imu_good`` (a new, fully valid IMU sample is in ``zb_ddot_mps2``), ``speed_mps``
    (NaN until a valid frame), ``avail_nm`` (min TqAvail of the inverters), ``state``,
    ``faults`` and ``permitted``.
    """

    __slots__ = (
        "cal", "diag", "rx", "rx_imu", "rx_speed", "rx_inv", "state", "faults", "permitted", "latch_reason",
        "imu_good", "zb_ddot_mps2", "frozen_run", "frozen_value",
        "speed_mps", "speed_low", "speed_lo_mps", "speed_hi_mps",
        "inv_state", "inv_avail_nm", "avail_nm",
        "good_run", "latch_run", "latch_sticky", "overrun_run", "overrun_hold",
    )

    def __init__(self, cal: Calibration) -> None:
        self.cal: MonitorCal = cal.monitor
        self.diag = Diagnostics()
        self.rx = tuple(RxState(c, self.diag) for c in rx_checks(cal.monitor))
        by_msg = {rx.check.msg: rx for rx in self.rx}
        self.rx_imu, self.rx_speed = by_msg["RB_IMU"], by_msg["ESC_VehSpeed"]
        self.rx_inv = tuple(by_msg[f"INV_{w}_Status"] for w in WHEELS)  # in Inputs' inverter order
        self.state = INIT
        self.faults = 0
        self.permitted = False
        self.latch_reason = ""
        self.imu_good = False
        self.zb_ddot_mps2 = 0.0
        self.frozen_run = 0
        self.frozen_value = math.nan
        self.speed_mps = math.nan
        self.speed_low = True
        speed = default_codec().signal("ESC_VehSpeed_Speed")
        self.speed_lo_mps, self.speed_hi_mps = speed.minimum, speed.maximum
        self.inv_state = [InverterState.OFF] * N_INVERTERS
        self.inv_avail_nm = [0.0] * N_INVERTERS
        self.avail_nm = math.nan
        self.good_run = 0
        self.latch_run = 0
        self.latch_sticky = 0
        self.overrun_run = 0
        self.overrun_hold = 0

    # -- what the sources say ----------------------------------------------------------------
    def _imu(self, inp) -> int:
        """Checks a new IMU frame; returns 0 for a good sample, -1 for no usable sample, else the
        content bits it violates."""
        rx = self.rx_imu
        if rx.receive(inp.imu_e2e_ok, inp.imu_counter) != ACCEPT:
            return -1  # stale or E2E-bad: the receive check set the E2E bit where due
        rx.refresh()
        cal = self.cal
        diag = self.diag
        status = inp.imu_status
        if status == _IMU_FAULT:
            self.state = FAULT
            self.latch_reason = "IMU reports Status=FAULT"
            return F_IMU_RANGE
        x = inp.imu_zb_ddot_mps2
        if x != x:
            diag.sna += 1
            return F_IMU_RANGE
        if not -cal.zb_ddot_max_mps2 <= x <= cal.zb_ddot_max_mps2:
            diag.range += 1
            return F_IMU_RANGE
        if status != _IMU_OK:
            if status != _IMU_INIT:
                diag.range += 1
                return F_IMU_RANGE
            return -1  # sensor still initialising: alive, but no usable sample
        if x == self.frozen_value:
            self.frozen_run += 1
            if self.frozen_run >= cal.frozen_frames:
                diag.frozen += 1
                return F_IMU_FROZEN
        else:
            self.frozen_value = x
            self.frozen_run = 1
        self.zb_ddot_mps2 = x
        return 0

    def _speed(self, inp) -> None:
        rx = self.rx_speed
        if rx.receive(inp.speed_e2e_ok, inp.speed_counter) != ACCEPT:
            return
        v = inp.speed_mps
        if v != v:
            self.diag.sna += 1
            return  # ESC says "not available": like a missing frame
        if not self.speed_lo_mps <= v <= self.speed_hi_mps:
            self.diag.range += 1
            return
        self.speed_mps = v
        rx.refresh()
        cal = self.cal
        if v < cal.speed_min_mps:
            self.speed_low = True
        elif v >= cal.speed_min_mps + cal.speed_hysteresis_mps:
            self.speed_low = False

    def _inverters(self, inp) -> bool:
        """Takes the new INV_xx_Status frames; returns True if an inverter reports FAULT."""
        avail = math.inf
        fault = False
        inv_state = self.inv_state
        for i, rx in enumerate(self.rx_inv):
            if inp.inv_new[i] and rx.receive(inp.inv_e2e_ok[i], inp.inv_counter[i]) == ACCEPT:
                rx.refresh()
                st = inp.inv_state[i]
                inv_state[i] = st if st in _INV_STATES else _INV_FAULT
                a = inp.inv_tq_avail_nm[i]
                if not (a >= 0.0):  # NaN/SNA or negative garbage
                    self.diag.sna += 1
                    a = 0.0  # unknown availability from a live inverter: allow nothing
                self.inv_avail_nm[i] = a
            if rx.seen:
                if inv_state[i] == _INV_FAULT:
                    fault = True
                a = self.inv_avail_nm[i]
                if a < avail:
                    avail = a
        self.avail_nm = avail if avail != math.inf else math.nan
        return fault

    # -- per cycle -------------------------------------------------------------------------
    def update(self, inp, thermal_derated: bool, calibration_warning: bool) -> None:
        """One cycle of monitoring; sets ``imu_good``, ``state``, ``faults``, ``permitted``."""
        cal = self.cal
        diag = self.diag
        # Rejections the shell saw before anything reached the core.
        diag.dlc += inp.rej_dlc
        diag.unknown_id += inp.rej_unknown_id
        for rx in self.rx:
            rx.age += 1  # one more cycle since each source's last valid frame

        # what may latch FAULT: data faults of a peer that talks, never silence (timeouts)
        latch_now = 0
        self.imu_good = False
        if inp.imu_new:
            r = self._imu(inp)
            if r == 0:
                self.imu_good = True
            elif r > 0:
                latch_now = r
        if inp.speed_new:
            self._speed(inp)
        if self._inverters(inp):
            latch_now |= F_INVERTER
        all_seen = True
        now = 0
        for rx in self.rx:
            if not rx.seen:
                all_seen = False
            if rx.timed_out():
                now |= rx.timeout_bit
            if rx.bad:
                latch_now |= rx.e2e_bit
        now |= latch_now
        if self.speed_low:
            now |= F_SPEED_LOW

        # Overruns: a warning, latching only when they come back to back.
        if inp.overrun:
            self.overrun_run += 1
            self.overrun_hold = cal.recovery_good_frames
        else:
            self.overrun_run = 0
            if self.overrun_hold > 0:
                self.overrun_hold -= 1
        warn = 0
        if self.overrun_hold > 0:
            warn |= F_OVERRUN
        if thermal_derated:
            warn |= F_THERMAL
        if calibration_warning:
            warn |= F_CALIBRATION

        # Sticky degrading bits: set by any violation, cleared by N consecutive good cycles.
        sticky = (self.faults | now) & DEGRADING
        latch_sticky = self.latch_sticky | latch_now
        if now & DEGRADING:
            self.good_run = 0
        elif self.imu_good:
            self.good_run += 1
            if self.good_run >= cal.recovery_good_frames:
                sticky = 0
                latch_sticky = 0
        self.faults = sticky | warn
        self.latch_sticky = latch_sticky

        state = self.state
        if state != FAULT and state != INIT:
            if latch_sticky:
                self.latch_run += 1
                if self.latch_run >= cal.fault_latch_cycles:
                    state = FAULT
                    self.latch_reason = f"fault bits 0x{latch_sticky:03x} persisted"
            else:
                self.latch_run = 0
            if self.overrun_run >= cal.max_consecutive_overruns:
                state = FAULT
                self.latch_reason = "consecutive overruns"
        if state == INIT:
            if all_seen:
                state = STANDBY
                self.good_run = 0 if now & DEGRADING else self.good_run
        elif state == STANDBY or state == DEGRADED:
            if sticky == 0 and self.good_run >= cal.recovery_good_frames:
                state = ACTIVE
        elif state == ACTIVE:
            if sticky:
                state = DEGRADED
        self.state = state
        self.permitted = state == ACTIVE


__all__ = ["ACCEPT", "BAD", "STALE", "Monitor"]

"""Safety layer: transmit allow-list, torque limiting, input monitoring and the state machine.

Everything here is pure (no I/O, clock or logging) and allocation-free per cycle, so the core
can call it from its step and it can be tested on its own.

State machine (RB_Status_State)::

    INIT --all sources seen--> STANDBY --N good cycles--> ACTIVE <--> DEGRADED --latch--> FAULT

* INIT: not every source (RB_IMU, ESC_VehSpeed, the four INV_xx_Status) has delivered an
  accepted frame yet. Zero torque, Enable = 0. Faults are reported but never latch here.
* STANDBY: all sources seen, not yet armed: needs ``recovery_good_frames`` consecutive cycles
  that each carry a good RB_IMU frame with no degrading condition (speed high enough, ...).
* ACTIVE: the only state with permission to actuate.
* DEGRADED (recoverable): any *degrading* fault bit is set (b0..b7). The torque command ramps
  to zero at the torque rate limit, then Enable = 0. Back to ACTIVE after
  ``recovery_good_frames`` consecutive good cycles; that also clears the sticky bits.
* FAULT (latched until the controller restarts): entered from STANDBY/ACTIVE/DEGRADED when
  (a) a degrading data fault (E2E, range/SNA, frozen, inverter fault: not "speed low" and not
  a timeout) stays set (sticky, i.e. not yet cleared by a recovery) for ``fault_latch_cycles``
  consecutive cycles (a peer that keeps talking nonsense), or (c) ``max_consecutive_overruns`` consecutive overrun cycles occur; and from any
  state (INIT included) when (b) the IMU reports Status = FAULT. Torque ramps to zero.
* An IMU frame with Status = INIT keeps the source alive but carries no usable sample (no
  fault bit, no good cycle). Repeated alive counters are stale data: counted as counter
  rejections, ignored, and eventually a timeout; a jump above ``counter_max_jump`` is an E2E
  error (b1) unless the source had already timed out (resynchronisation).

Fault bits (RB_Status_Faults): degrading b0 IMU timeout, b1 IMU E2E (CRC or counter),
b2 IMU range/SNA/NaN/bad status, b3 IMU frozen, b4 speed timeout, b5 speed E2E, b6 speed low,
b7 inverter fault (state FAULT or status timeout); warnings only (no state change)
b8 overrun (within the last recovery window), b9 thermal derating active, b10 calibration
(estimator input outside the calibrated table, value clamped).

Torque invariants (per motor torque T, front motors = T, rear motors = -T, exactly):
``|T| <= torque_peak_nm`` always; ``|T[n] - T[n-1]| <= max_torque_rate * period``;
``|T| <= max(soft_limit, |T[n-1]| - rate * period)`` where the soft limit is the smaller of the
thermal limit and the inverters' reported available torque: a limit that drops faster than the
rate limit is approached at the rate limit (the inverter enforces its own TqAvail meanwhile).
"""
from __future__ import annotations

import math

from firmware_py.calibration import Calibration, LimitsCal, MonitorCal

# --- RB_Status_State -------------------------------------------------------------------------
INIT, STANDBY, ACTIVE, DEGRADED, FAULT = 0, 1, 2, 3, 4
STATE_NAMES = ("INIT", "STANDBY", "ACTIVE", "DEGRADED", "FAULT")

# --- RB_Status_Faults bits -------------------------------------------------------------------
F_IMU_TIMEOUT = 1 << 0
F_IMU_E2E = 1 << 1
F_IMU_RANGE = 1 << 2
F_IMU_FROZEN = 1 << 3
F_SPEED_TIMEOUT = 1 << 4
F_SPEED_E2E = 1 << 5
F_SPEED_LOW = 1 << 6
F_INVERTER = 1 << 7
F_OVERRUN = 1 << 8
F_THERMAL = 1 << 9
F_CALIBRATION = 1 << 10

#: Bits that withdraw permission to actuate (ACTIVE -> DEGRADED).
DEGRADING = 0xFF
#: Degrading bits that latch FAULT when they persist: bad data from a peer that is talking. Not low
#: speed (a normal driving condition) and not a silent peer (timeouts; for the inverters, b7 set by
#: a status timeout alone does not count): a stopped and restarted plant, IMU, ESC or inverter
#: must bring the controller back to ACTIVE without a restart of its own.
LATCHING = DEGRADING & ~(F_SPEED_LOW | F_IMU_TIMEOUT | F_SPEED_TIMEOUT)

# --- Enumerations of the received frames -----------------------------------------------------
IMU_OK, IMU_INIT, IMU_FAULT = 0, 1, 2
INV_OFF, INV_READY, INV_RUNNING, INV_DERATED, INV_FAULT = 0, 1, 2, 3, 4
N_INVERTERS = 4  # FL, FR, RL, RR

# --- Transmit allow-list ---------------------------------------------------------------------
#: The only CAN IDs the controller may transmit (frame contract: RBC is their sender).
ALLOWED_TX_IDS = frozenset({0x0B0, 0x0B1, 0x200, 0x210, 0x211, 0x212})


def tx_allowed(frame_id: int) -> bool:
    """True if the controller may transmit ``frame_id`` (11-bit ID of an RBC-sent frame)."""
    return frame_id in ALLOWED_TX_IDS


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


class Diagnostics:
    """Wrapping rejection counters (uint16 on the bus) for RB_DiagRejects/RB_DiagRejects2."""

    __slots__ = ("crc", "counter", "timeout", "range", "dlc", "frozen", "unknown_id", "sna")

    def __init__(self) -> None:
        self.crc = self.counter = self.timeout = self.range = 0
        self.dlc = self.frozen = self.unknown_id = self.sna = 0


class Monitor:
    """Input checks, fault bits and the INIT/STANDBY/ACTIVE/DEGRADED/FAULT state machine.

    :meth:`update` consumes one cycle of :class:`firmware_py.core.Inputs` and sets
    ``imu_good`` (a new, fully valid IMU sample is in ``zb_ddot_mps2``), ``speed_mps``
    (NaN until a valid frame), ``avail_nm`` (min TqAvail of the inverters), ``state``,
    ``faults`` and ``permitted``.
    """

    __slots__ = (
        "cal", "diag", "state", "faults", "permitted", "latch_reason",
        "imu_seen", "imu_age", "imu_prev_counter", "imu_good", "zb_ddot_mps2", "frozen_run",
        "frozen_value", "imu_fault_bits",
        "speed_seen", "speed_age", "speed_prev_counter", "speed_mps", "speed_good_run", "speed_e2e_bad",
        "speed_low",
        "inv_seen", "inv_age", "inv_prev_counter", "inv_good_run", "inv_bad", "inv_state", "inv_avail_nm",
        "avail_nm",
        "good_run", "latch_run", "latch_sticky", "overrun_run", "overrun_hold", "warn_bits",
    )

    def __init__(self, cal: Calibration) -> None:
        self.cal: MonitorCal = cal.monitor
        self.diag = Diagnostics()
        self.state = INIT
        self.faults = 0
        self.permitted = False
        self.latch_reason = ""
        self.imu_seen = False
        self.imu_age = 0
        self.imu_prev_counter = -1
        self.imu_good = False
        self.zb_ddot_mps2 = 0.0
        self.frozen_run = 0
        self.frozen_value = math.nan
        self.imu_fault_bits = 0
        self.speed_seen = False
        self.speed_age = 0
        self.speed_prev_counter = -1
        self.speed_mps = math.nan
        self.speed_good_run = 0
        self.speed_e2e_bad = False
        self.speed_low = True
        self.inv_seen = [False] * N_INVERTERS
        self.inv_age = [0] * N_INVERTERS
        self.inv_prev_counter = [-1] * N_INVERTERS
        self.inv_good_run = [0] * N_INVERTERS
        self.inv_bad = [False] * N_INVERTERS
        self.inv_state = [INV_OFF] * N_INVERTERS
        self.inv_avail_nm = [0.0] * N_INVERTERS
        self.avail_nm = math.nan
        self.good_run = 0
        self.latch_run = 0
        self.latch_sticky = 0
        self.overrun_run = 0
        self.overrun_hold = 0
        self.warn_bits = 0

    # -- helpers ---------------------------------------------------------------------------
    def _counter_ok(self, prev: int, new: int, age: int, timeout: int) -> int:
        """0 = accept, 1 = repeated (stale, ignore), 2 = sequence error."""
        if prev < 0:
            return 0  # first frame
        delta = (new - prev) & 0xF
        if delta == 0:
            return 1  # a repeat is stale data even after a timeout
        if age > timeout:
            return 0  # resynchronisation after a timeout: any jump is accepted
        if delta > self.cal.counter_max_jump:
            return 2
        return 0

    def _imu(self, inp) -> int:
        """Checks a new IMU frame; returns the bits it violates now (0 = good frame)."""
        cal = self.cal
        diag = self.diag
        if not inp.imu_e2e_ok:
            diag.crc += 1
            return F_IMU_E2E
        counter = inp.imu_counter
        if not (isinstance(counter, int) and 0 <= counter <= 15):
            diag.counter += 1
            return F_IMU_E2E
        c = self._counter_ok(self.imu_prev_counter, counter, self.imu_age, cal.imu_timeout_cycles)
        if c == 1:
            diag.counter += 1
            return -1  # repeated frame: no new data, not an error by itself
        self.imu_prev_counter = counter
        if c == 2:
            diag.counter += 1
            self.imu_age = 0
            return F_IMU_E2E
        self.imu_age = 0
        self.imu_seen = True
        status = inp.imu_status
        if status == IMU_FAULT:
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
        if status != IMU_OK:
            if status != IMU_INIT:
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
        cal = self.cal
        diag = self.diag
        bad = False
        if not inp.speed_e2e_ok:
            diag.crc += 1
            bad = True
        else:
            counter = inp.speed_counter
            if not (isinstance(counter, int) and 0 <= counter <= 15):
                c = 2
            else:
                c = self._counter_ok(self.speed_prev_counter, counter, self.speed_age, cal.speed_timeout_cycles)
            if c == 1:
                diag.counter += 1
                return
            if c == 2:
                diag.counter += 1
                bad = True
            else:
                self.speed_prev_counter = counter
                v = inp.speed_mps
                if v != v:
                    diag.sna += 1
                    return  # ESC says "not available": like a missing frame
                if not 0.0 <= v <= 100.0:
                    diag.range += 1
                    return
                self.speed_mps = v
                self.speed_age = 0
                self.speed_seen = True
                if v < cal.speed_min_mps:
                    self.speed_low = True
                elif v >= cal.speed_min_mps + cal.speed_hysteresis_mps:
                    self.speed_low = False
        if bad:
            self.speed_e2e_bad = True
            self.speed_good_run = 0
        else:
            self.speed_good_run += 1
            if self.speed_good_run >= cal.recovery_good_frames_slow:
                self.speed_e2e_bad = False

    def _inverters(self, inp) -> None:
        cal = self.cal
        diag = self.diag
        avail = math.inf
        for i in range(N_INVERTERS):
            if inp.inv_new[i]:
                ok = True
                if not inp.inv_e2e_ok[i]:
                    diag.crc += 1
                    ok = False
                else:
                    counter = inp.inv_counter[i]
                    if not (isinstance(counter, int) and 0 <= counter <= 15):
                        c = 2
                    else:
                        c = self._counter_ok(self.inv_prev_counter[i], counter, self.inv_age[i],
                                             cal.inverter_timeout_cycles)
                    if c == 1:
                        diag.counter += 1
                    elif c == 2:
                        diag.counter += 1
                        ok = False
                    else:
                        self.inv_prev_counter[i] = counter
                        self.inv_age[i] = 0
                        self.inv_seen[i] = True
                        st = inp.inv_state[i]
                        self.inv_state[i] = st if st in (0, 1, 2, 3, 4) else INV_FAULT
                        a = inp.inv_tq_avail_nm[i]
                        if not (a >= 0.0):  # NaN/SNA or negative garbage
                            diag.sna += 1
                            a = 0.0  # unknown availability from a live inverter: allow nothing
                        self.inv_avail_nm[i] = a
                if ok:
                    self.inv_good_run[i] += 1
                    if self.inv_good_run[i] >= cal.recovery_good_frames_slow:
                        self.inv_bad[i] = False
                else:
                    self.inv_good_run[i] = 0
                    self.inv_bad[i] = True
            if self.inv_seen[i]:
                a = self.inv_avail_nm[i]
                if a < avail:
                    avail = a
        self.avail_nm = avail if avail != math.inf else math.nan

    # -- per cycle -------------------------------------------------------------------------
    def update(self, inp, thermal_derated: bool, calibration_warning: bool) -> None:
        """One cycle of monitoring; sets ``imu_good``, ``state``, ``faults``, ``permitted``."""
        cal = self.cal
        diag = self.diag
        # Rejections the shell saw before anything reached the core.
        diag.dlc += inp.rej_dlc
        diag.unknown_id += inp.rej_unknown_id
        diag.crc += inp.rej_crc

        self.imu_age += 1
        self.speed_age += 1
        ages = self.inv_age
        for i in range(N_INVERTERS):
            ages[i] += 1

        now = 0
        self.imu_good = False
        imu_new_ok = False
        if inp.imu_new:
            r = self._imu(inp)
            if r == 0:
                self.imu_good = True
                imu_new_ok = True
            elif r > 0:
                now |= r
        if self.imu_age > cal.imu_timeout_cycles:
            if self.imu_age == cal.imu_timeout_cycles + 1:
                diag.timeout += 1
            now |= F_IMU_TIMEOUT
        if inp.speed_new:
            self._speed(inp)
        if self.speed_age > cal.speed_timeout_cycles:
            if self.speed_age == cal.speed_timeout_cycles + 1:
                diag.timeout += 1
            now |= F_SPEED_TIMEOUT
        if self.speed_e2e_bad:
            now |= F_SPEED_E2E
        if self.speed_low:
            now |= F_SPEED_LOW
        self._inverters(inp)
        all_inv_seen = True
        inv_data_fault = False
        for i in range(N_INVERTERS):
            if not self.inv_seen[i]:
                all_inv_seen = False
            if self.inv_bad[i] or self.inv_state[i] == INV_FAULT:
                now |= F_INVERTER
                inv_data_fault = True
            if ages[i] > cal.inverter_timeout_cycles:
                if ages[i] == cal.inverter_timeout_cycles + 1:
                    diag.timeout += 1
                now |= F_INVERTER
        # what may latch FAULT this cycle: data faults, not silence
        latch_now = now & LATCHING & ~F_INVERTER
        if inv_data_fault:
            latch_now |= F_INVERTER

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
        elif imu_new_ok:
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
            if self.imu_seen and self.speed_seen and all_inv_seen:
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

"""Input monitoring and the controller's state machine: what the sources say, and what it permits.

Per cycle :meth:`Monitor.update` runs the receive checks of every source (the table of
:mod:`firmware_py.safety.rx`), then what only the monitor knows: the plausibility of the IMU sample
(range, SNA, status, rate of change, mean over a window, frozen), the speed and its low-speed hysteresis, the inverters' states and
available torque; then the fault bits and the state machine (RB_Status_State)::

    INIT --all sources seen--> STANDBY --N good cycles--> ACTIVE <--> DEGRADED --latch--> FAULT

* INIT: not every source (RB_IMU, ESC_VehSpeed, the four INV_xx_Status) has delivered an
  accepted frame yet. Zero torque, Enable = 0. Faults are reported but do not latch here, except
  (c) below: an IMU reporting Status = FAULT.
* STANDBY: all sources seen, not yet armed: needs ``recovery_ms`` of clean data (every cycle since
  the last degrading condition clean, good RB_IMU samples arriving within the IMU timeout).
* ACTIVE: the only state with permission to actuate.
* DEGRADED (recoverable): any *degrading* fault bit is set (b0..b7, b11, b12). The torque command
  ramps to zero at the torque rate limit, then Enable = 0 (a foreign sender on our IDs drops it to
  zero at once). Back to ACTIVE after ``recovery_ms`` of clean data; that also clears the sticky bits.
* FAULT (latched until the controller restarts): entered from STANDBY/ACTIVE/DEGRADED when
  (a) live bad data (E2E, range/SNA/jerk, frozen, inverter state FAULT, foreign sender, torque
  mismatch: not "speed low" and never a timeout) comes again after ``fault_latch_ms`` during which
  it never stopped for ``fault_latch_ms`` (a peer that keeps talking nonsense, even with short
  recoveries in between), or (b) overruns come back to
  back for ``overrun_latch_ms`` (and as many as that window has periods); and from any state (INIT included) when (c) the IMU reports
  Status = FAULT. Torque ramps to zero. Silence is never bad data: a source that times out stops
  counting towards (a), whatever its last frame said (an inverter whose last status was FAULT and
  that then falls silent is a timeout, not a FAULT that goes on).

Every window is a duration on the monotonic clock (``now_ns``), never a count of cycles: a burst of
frames runs many cycles in one period and shortens none of them.
* An IMU frame with Status = INIT keeps the source alive but carries no usable sample (no
  fault bit, no good cycle); once the last good sample is older than the IMU timeout (taken off the
  bus that long ago) the IMU counts as timed out (b0), so a law never acts on a sample held while the
  sensor talks without one. Repeated alive counters are stale data (see the receive checks).

Fault bits (RB_Status_Faults, :class:`rideblend_dbc.enums.ControllerFault`): degrading b0 IMU
timeout, b1 IMU E2E (CRC or counter), b2 IMU range/SNA/NaN/bad status (of zb_ddot, and of the pitch rate under a law that reads it), b3 IMU frozen, b4 speed
timeout, b5 speed E2E, b6 speed low, b7 inverter (state FAULT, E2E, or status timeout), b11 foreign
sender (a frame on an ID only the controller transmits, that it did not send), b12 torque mismatch
(an inverter's TqActual outside what was requested of it, :mod:`firmware_py.safety.torque_check`);
warnings only (no state change) b8 overrun (within the last recovery window), b9 thermal derating
active, b10 calibration (estimator input outside the calibrated table, value clamped).

Pure (no I/O, clock or logging) and allocation-free per cycle.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from firmware_py.calibration import Calibration
from firmware_py.laws import LAWS
from firmware_py.safety.rx import ACCEPT, BAD, STALE, Diagnostics, RxState, rx_checks
from firmware_py.safety.torque_check import TorqueHistory
from rideblend_dbc import e2e
from rideblend_dbc.codec import default_codec
from rideblend_dbc.enums import WHEELS, ControllerFault, ControllerState, ImuStatus, InverterState

if TYPE_CHECKING:  # (core imports this module) typed: compiled code reads the inputs' fields directly
    from firmware_py.core import Inputs

INIT, STANDBY, ACTIVE, DEGRADED, FAULT = ControllerState
N_INVERTERS = len(WHEELS)

_F = ControllerFault
# plain ints: the per-cycle bit arithmetic stays in C (IntFlag operators are Python code)
F_IMU_TIMEOUT = _F.IMU_TIMEOUT.value
F_IMU_E2E = _F.IMU_E2E.value
F_IMU_RANGE = _F.IMU_RANGE.value
F_IMU_FROZEN = _F.IMU_FROZEN.value
F_SPEED_LOW = _F.SPEED_LOW.value
F_INVERTER = _F.INVERTER.value
F_OVERRUN = _F.OVERRUN.value
F_THERMAL = _F.THERMAL.value
F_CALIBRATION = _F.CALIBRATION.value
F_TX_CONFLICT = _F.TX_CONFLICT.value
F_TORQUE_MISMATCH = _F.TORQUE_MISMATCH.value

#: Bits that withdraw permission to actuate (ACTIVE -> DEGRADED): b0-b7, b11, b12.
DEGRADING = (_F.IMU_TIMEOUT | _F.IMU_E2E | _F.IMU_RANGE | _F.IMU_FROZEN | _F.SPEED_TIMEOUT | _F.SPEED_E2E
             | _F.SPEED_LOW | _F.INVERTER | _F.TX_CONFLICT | _F.TORQUE_MISMATCH).value

_IMU_OK = ImuStatus.OK.value
_IMU_INIT = ImuStatus.INIT.value
_IMU_FAULT = ImuStatus.FAULT.value
_INV_FAULT = int(InverterState.FAULT)  # (ints: the states the inverters' frames carry)
# a tuple, not a set: membership by ==, so a value of any type maps to FAULT instead of raising
_INV_STATES = tuple(s.value for s in InverterState)
#: later than any cycle: no live inverter can time out
_NEVER_NS = 1 << 126


def _ns(ms: float) -> int:
    return int(round(ms * 1e6))


class Monitor:
    """Input checks, fault bits and the INIT/STANDBY/ACTIVE/DEGRADED/FAULT state machine.

    :meth:`update` consumes one cycle of :class:`firmware_py.core.Inputs` at ``now_ns`` and sets
    ``imu_good`` (a new, fully valid IMU sample is in ``zb_ddot_mps2``), ``speed_mps``
    (NaN until a valid frame), ``avail_nm`` (min TqAvail of the inverters), ``state``,
    ``faults``, ``permitted`` and ``drop_torque`` (stop requesting torque at once, no ramp).
    The core records every front torque request in :attr:`history` for the torque check.
    """

    __slots__ = (
        "cal", "zb_ddot_max_mps2", "speed_min_mps", "speed_on_mps", "diag", "rx", "rx_imu", "rx_speed", "rx_inv",
        "state", "faults", "permitted", "latch_reason",
        "imu_good", "good_sample_ns", "zb_ddot_mps2", "frozen_value", "frozen_since_ns", "prev_sample_ns", "prev_sample",
        "prev_sample_counter", "jerk_max_step_mps2", "mean_ring", "mean_head", "mean_count", "mean_sum",
        "mean_max_sum",
        "speed_mps", "speed_low", "speed_lo_mps", "speed_hi_mps",
        "inv_state", "inv_avail_nm", "avail_nm", "history", "last_mismatch_ns", "mismatch_active", "inv_sign",
        "started", "period_ns", "clean_since_ns", "latch_clean_ns", "overrun_clean_ns", "last_overrun_ns",
        "overrun_run", "overrun_latch_cycles",
        "drop_torque", "latch_sticky", "last_latch_ns",
        "recovery_ns", "fault_latch_ns", "overrun_latch_ns", "frozen_ns", "imu_timeout_ns",
        "mismatch_window_ns", "mismatch_ns", "mismatch_tol_nm", "_inv_bits", "_inv_from_ns", "_inv_until_ns",
        "pitch_rate_read", "pitch_lo_radps", "pitch_hi_radps",
    )

    def __init__(self, cal: Calibration) -> None:
        m = self.cal = cal.monitor
        self.diag = Diagnostics()
        self.rx = tuple(RxState(c, self.diag) for c in rx_checks(m))
        by_msg = {rx.check.msg: rx for rx in self.rx}
        self.rx_imu, self.rx_speed = by_msg["RB_IMU"], by_msg["ESC_VehSpeed"]
        self.rx_inv = tuple(by_msg[f"INV_{w}_Status"] for w in WHEELS)  # in Inputs' inverter order
        # front motors are asked the front torque, rear motors its negation (the mirror)
        self.inv_sign = tuple(1.0 if w[0] == "F" else -1.0 for w in WHEELS)
        self.period_ns = int(round(cal.control.period_ms * 1e6))
        self.recovery_ns = _ns(m.recovery_ms)
        self.fault_latch_ns = _ns(m.fault_latch_ms)
        self.overrun_latch_ns = _ns(m.overrun_latch_ms)
        # the periods of that window: an overrun cycle is late by more than one, so they take at least as long
        self.overrun_latch_cycles = max(1, math.ceil(m.overrun_latch_ms / cal.control.period_ms - 1e-9))
        self.frozen_ns = _ns(m.frozen_ms)
        self.imu_timeout_ns = _ns(m.imu_timeout_ms)
        # the bounds each cycle compares with, as this object's floats (compiled: a calibration attribute is a
        # dictionary look-up and a float object each time)
        self.zb_ddot_max_mps2 = float(m.zb_ddot_max_mps2)
        self.speed_min_mps = float(m.speed_min_mps)
        self.speed_on_mps = float(m.speed_min_mps + m.speed_hysteresis_mps)  # (the sum the check made)
        # the mean over the last zb_ddot_mean_window_ms of samples: a ring and its running sum
        n_mean = max(1, int(round(m.zb_ddot_mean_window_ms / cal.control.period_ms)))
        self.mean_ring = [0.0] * n_mean
        self.mean_head = 0
        self.mean_count = 0
        self.mean_sum = 0.0
        self.mean_max_sum = m.zb_ddot_mean_max_mps2 * n_mean
        # the largest change between two consecutive samples (one sample period apart)
        self.jerk_max_step_mps2 = m.zb_ddot_jerk_max_mps3 * cal.control.period_s
        self.mismatch_window_ns = _ns(m.torque_mismatch_window_ms)
        self.mismatch_ns = _ns(m.torque_mismatch_ms)
        self.mismatch_tol_nm = m.torque_mismatch_tol_nm
        self.state = INIT
        self.faults = 0
        self.permitted = False
        self.drop_torque = False
        self.latch_reason = ""
        self.imu_good = False
        #: when the last good IMU sample was taken off the bus (None before the first)
        self.good_sample_ns: int | None = None
        self.zb_ddot_mps2 = 0.0
        self.frozen_value = math.nan
        self.frozen_since_ns = 0
        self.prev_sample_ns: int | None = None
        self.prev_sample = 0.0
        self.prev_sample_counter = 0
        self.speed_mps = math.nan
        self.speed_low = True
        speed = default_codec().signal("ESC_VehSpeed_Speed")
        self.speed_lo_mps, self.speed_hi_mps = speed.minimum, speed.maximum
        # a law that reads the pitch rate cannot use a sample whose pitch rate is SNA or out of range: for it
        # that is an implausible sample like a bad zb_ddot (counted, b2), not a silent restart of the law
        self.pitch_rate_read = LAWS[cal.law.name].reads_pitch_rate
        pitch = default_codec().signal("RB_IMU_PitchRate")
        # the DBC range, widened by half an LSB: a value the bus can carry, after any rounding to its resolution
        self.pitch_lo_radps = pitch.minimum - 0.5 * pitch.scale
        self.pitch_hi_radps = pitch.maximum + 0.5 * pitch.scale
        self.inv_state: list[Any] = [int(InverterState.OFF)] * N_INVERTERS  # (Any: as the inputs give them)
        self.inv_avail_nm = [0.0] * N_INVERTERS
        self.avail_nm = math.nan
        self.history = TorqueHistory()
        self.last_mismatch_ns: list[int | None] = [None] * N_INVERTERS
        self.mismatch_active = [False] * N_INVERTERS
        self.started = False
        # the last cycle with a degrading condition / a latching condition / an overrun-free cycle
        self.clean_since_ns = 0
        self.latch_clean_ns = 0
        self.overrun_clean_ns = 0
        self.last_overrun_ns: int | None = None
        self.overrun_run = 0
        self.latch_sticky = 0
        self.last_latch_ns = 0
        # _inverters' verdict (bits; avail_nm) holds from _inv_from_ns to _inv_until_ns while no status
        # frame comes (see _inverters); an empty span until it first runs
        self._inv_bits = 0
        self._inv_from_ns = 1
        self._inv_until_ns = 0

    # -- what the sources say ----------------------------------------------------------------
    def _imu(self, inp: Inputs, now_ns: int) -> int:
        """Checks a new IMU frame; returns 0 for a good sample, -1 for no usable sample, else the
        content bits it violates."""
        rx = self.rx_imu
        verdict = rx.receive(inp.imu_e2e_ok, inp.imu_counter, now_ns, inp.imu_data)
        if verdict != ACCEPT:
            # an E2E-bad frame is live bad data (the receive check set the E2E bit); a repeat is stale
            return rx.e2e_bit if verdict == BAD else -1
        # the sample is as old as the time the shell took it off the bus (imu_age_ns before now_ns; 0 in
        # lockstep): a stop between then and this cycle must not make it look younger
        rx.refresh(now_ns - inp.imu_age_ns)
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
        if not -self.zb_ddot_max_mps2 <= x <= self.zb_ddot_max_mps2:
            diag.range += 1
            return F_IMU_RANGE
        if self.pitch_rate_read:
            q = inp.imu_pitch_rate_radps
            if q != q:
                diag.sna += 1
                return F_IMU_RANGE
            if not self.pitch_lo_radps <= q <= self.pitch_hi_radps:
                diag.range += 1
                return F_IMU_RANGE
        if status != _IMU_OK:
            if status != _IMU_INIT:
                diag.range += 1
                return F_IMU_RANGE
            return -1  # sensor still initialising: alive, but no usable sample
        # rate of change since the previous sample, in the sensor's time: the alive counter says how
        # many sample periods lie between them (transport jitter and bursts change nothing)
        prev_t = self.prev_sample_ns
        prev_x = self.prev_sample
        prev_c = self.prev_sample_counter
        self.prev_sample_ns = now_ns
        self.prev_sample = x
        self.prev_sample_counter = inp.imu_counter
        if prev_t is not None and now_ns - prev_t <= self.imu_timeout_ns:
            periods = (inp.imu_counter - prev_c) % e2e.COUNTER_MODULO  # 1 .. counter_max_jump here
            dx = x - prev_x if x >= prev_x else prev_x - x
            if dx > self.jerk_max_step_mps2 * periods:
                diag.range += 1
                return F_IMU_RANGE
        # the mean over the window (judged once the window is full): a body cannot hold a large acceleration
        ring = self.mean_ring
        h = self.mean_head
        self.mean_sum += x - ring[h]
        ring[h] = x
        h += 1
        self.mean_head = h if h < len(ring) else 0
        if self.mean_count < len(ring):
            self.mean_count += 1
        elif not -self.mean_max_sum <= self.mean_sum <= self.mean_max_sum:
            diag.range += 1
            return F_IMU_RANGE
        if x == self.frozen_value:
            if now_ns - self.frozen_since_ns >= self.frozen_ns:
                diag.frozen += 1
                return F_IMU_FROZEN
        else:
            self.frozen_value = x
            # unchanged since the previous sample (the last one that still had another value)
            self.frozen_since_ns = prev_t if prev_t is not None else now_ns - self.period_ns
        self.zb_ddot_mps2 = x
        return 0

    def _speed(self, inp: Inputs, now_ns: int) -> int:
        """Takes a new ESC_VehSpeed frame; returns the latching bits it raises (an E2E-bad frame)."""
        rx = self.rx_speed
        verdict = rx.receive(inp.speed_e2e_ok, inp.speed_counter, now_ns, inp.speed_data)
        if verdict != ACCEPT:
            return rx.e2e_bit if verdict == BAD else 0
        v = inp.speed_mps
        if v != v:
            self.diag.sna += 1
            return 0  # ESC says "not available": like a missing frame
        if not self.speed_lo_mps <= v <= self.speed_hi_mps:
            self.diag.range += 1
            return 0
        self.speed_mps = v
        rx.refresh(now_ns)
        if v < self.speed_min_mps:
            self.speed_low = True
        elif v >= self.speed_on_mps:
            self.speed_low = False
        return 0

    def _inverters(self, inp: Inputs, now_ns: int) -> int:
        """Takes the new INV_xx_Status frames; returns the latching bits they raise (state FAULT of a live
        inverter, an E2E-bad frame, a torque mismatch). An inverter that has timed out raises none for
        what it said before: silence is a timeout.

        Without a new frame nothing it reads changes but time, and time only changes the verdict when
        a live inverter times out: so in a cycle without a status frame (most cycles: the frames come
        every 20 ms) the last verdict holds from the cycle it was made until the first live inverter's
        timeout (``_inv_until_ns``), and is returned as it is (the same bits and ``avail_nm`` as the
        loop would give; an E2E-bad frame's bit is its cycle's only, as a frame is)."""
        if not any(inp.inv_new) and self._inv_from_ns <= now_ns <= self._inv_until_ns:
            return self._inv_bits
        avail = math.inf
        bits = frame_bits = 0
        until = _NEVER_NS  # the first time a live inverter times out
        inv_state = self.inv_state
        hist = self.history
        for i, rx in enumerate(self.rx_inv):
            verdict = (rx.receive(inp.inv_e2e_ok[i], inp.inv_counter[i], now_ns, inp.inv_data[i]) if inp.inv_new[i]
                       else STALE)
            if verdict == BAD:
                frame_bits |= rx.e2e_bit  # an E2E-bad frame is live bad data (this cycle's, not held)
            elif verdict == ACCEPT:
                rx.refresh(now_ns)
                st = inp.inv_state[i]
                inv_state[i] = st if st in _INV_STATES else _INV_FAULT
                a = inp.inv_tq_avail_nm[i]
                if not (a >= 0.0):  # NaN/SNA or negative garbage
                    self.diag.sna += 1
                    a = 0.0  # unknown availability from a live inverter: allow nothing
                self.inv_avail_nm[i] = a
                # TqActual against what this motor was asked over the window before the frame was sent
                age = inp.inv_age_ns[i]
                t_sent = now_ns - (age if age > 0 else 0)
                lo, hi = hist.range_nm(t_sent - self.mismatch_window_ns, t_sent)
                if self.inv_sign[i] < 0.0:
                    lo, hi = -hi, -lo
                act = inp.inv_tq_actual_nm[i]
                if self.mismatch_tol_nm + hi >= act >= lo - self.mismatch_tol_nm:  # False for NaN
                    self.mismatch_active[i] = False
                else:
                    # a mismatch counts once a second one follows within torque_mismatch_ms (one frame
                    # alone may have been sampled while the torque crossed zero)
                    self.diag.mismatch += 1
                    prev = self.last_mismatch_ns[i]
                    if self.mismatch_ns == 0 or (prev is not None and now_ns - prev <= self.mismatch_ns):
                        self.mismatch_active[i] = True
                    self.last_mismatch_ns[i] = now_ns
            if rx.seen:
                if now_ns - rx.last_ns > rx.timeout_ns:
                    # silent: its last words no longer count (the timeout bit says it is gone)
                    self.last_mismatch_ns[i] = None
                    self.mismatch_active[i] = False
                    continue
                if inv_state[i] == _INV_FAULT:
                    bits |= F_INVERTER
                if self.mismatch_active[i]:
                    bits |= F_TORQUE_MISMATCH
                a = self.inv_avail_nm[i]
                if a < avail:
                    avail = a
                t = rx.last_ns + rx.timeout_ns
                if t < until:
                    until = t
        self.avail_nm = avail if avail != math.inf else math.nan
        self._inv_bits = bits
        self._inv_from_ns = now_ns
        self._inv_until_ns = until
        return bits | frame_bits

    # -- per cycle -------------------------------------------------------------------------
    def update(self, inp: Inputs, now_ns: int, thermal_derated: bool, calibration_warning: bool) -> None:
        """One cycle of monitoring at ``now_ns``; sets ``imu_good``, ``state``, ``faults``, ``permitted``."""
        diag = self.diag
        if not self.started:
            self.started = True
            period = self.period_ns
            for rx in self.rx:
                rx.start(now_ns, period)
            self.clean_since_ns = self.latch_clean_ns = self.overrun_clean_ns = now_ns - period
        # Rejections the shell saw before anything reached the core (most cycles: none).
        if inp.rej_dlc or inp.rej_unknown_id or inp.rej_stale or inp.rej_frame_kind or inp.rej_foreign:
            diag.dlc += inp.rej_dlc
            diag.unknown_id += inp.rej_unknown_id
            diag.stale += inp.rej_stale
            diag.frame_kind += inp.rej_frame_kind
            diag.foreign += inp.rej_foreign
        # Silence is judged before this cycle's frames are taken: a source silent for longer than its
        # timeout is a timeout this cycle even if a fresh frame arrives now (after a stall of the
        # controller or of the bus), so the recovery window must pass before anything is actuated.
        silent = 0
        for rx in self.rx:
            if now_ns - rx.last_ns > rx.timeout_ns:  # rx.timed_out(now_ns), inlined (per cycle, per source)
                if not rx.timeout_counted:
                    rx.timeout_counted = True
                    diag.timeout += 1
                silent |= rx.timeout_bit
        # An IMU that talks but gives no usable sample (Status = INIT) is as good as silent once its last
        # good sample is older than the timeout: the law would act on that sample for as long as it talks.
        good = self.good_sample_ns
        if good is not None and now_ns - good > self.imu_timeout_ns:
            silent |= F_IMU_TIMEOUT

        # what may latch FAULT: data faults of a peer that talks, never silence (timeouts)
        latch_now = 0
        self.imu_good = False
        if inp.imu_new:
            r = self._imu(inp, now_ns)
            if r == 0:
                self.imu_good = True
                self.good_sample_ns = now_ns - inp.imu_age_ns  # (as the receive check's time)
            elif r > 0:
                latch_now = r
        if inp.speed_new:
            latch_now |= self._speed(inp, now_ns)
        latch_now |= self._inverters(inp, now_ns)
        # someone else sends on an ID only we transmit: stop requesting torque at once
        self.drop_torque = inp.rej_foreign > 0
        if self.drop_torque:
            latch_now |= F_TX_CONFLICT
        # A source that is silent now was silent before its frames were taken (a frame that refreshed it
        # makes it live): its timeout is counted and its bit is in `silent` already.
        for rx in self.rx:
            if rx.bad and now_ns - rx.last_ns <= rx.timeout_ns:  # an E2E error of a source that is still talking
                latch_now |= rx.e2e_bit
        now = silent | latch_now
        if self.speed_low:
            now |= F_SPEED_LOW

        # Overruns: a warning, latching only when the loop keeps missing its deadline: overrun cycles back
        # to back for overrun_latch_ms, and as many of them as that window has periods (two overruns
        # around one long stall of a starved process are a stall, which the timeouts handle, not a
        # loop that cannot keep its period).
        overrun_latched = False
        if inp.overrun:
            self.last_overrun_ns = now_ns
            self.overrun_run += 1
            overrun_latched = (self.overrun_run >= self.overrun_latch_cycles
                               and now_ns - self.overrun_clean_ns >= self.overrun_latch_ns)
        else:
            self.overrun_clean_ns = now_ns
            self.overrun_run = 0
        warn = 0
        if self.last_overrun_ns is not None and now_ns - self.last_overrun_ns < self.recovery_ns:
            warn |= F_OVERRUN
        if thermal_derated:
            warn |= F_THERMAL
        if calibration_warning:
            warn |= F_CALIBRATION

        # Sticky degrading bits: set by any violation, cleared by recovery_ms of clean data.
        sticky = (self.faults | now) & DEGRADING
        # The latch: the bits of live bad data, held until fault_latch_ms pass without any (the peer
        # fell silent, or talks sense again), so short recoveries in between do not restart it; FAULT
        # when bad data is live again after the latch has been held for fault_latch_ms. Silence never
        # latches: a source that times out stops being live bad data, whatever it said last.
        latch_sticky = self.latch_sticky | latch_now
        if latch_now:
            self.last_latch_ns = now_ns
        elif latch_sticky and now_ns - self.last_latch_ns >= self.fault_latch_ns:
            latch_sticky = 0
        recovered = False
        if now & DEGRADING:
            self.clean_since_ns = now_ns
        elif now_ns - self.clean_since_ns >= self.recovery_ns:
            recovered = True
            sticky = 0
        self.faults = sticky | warn
        self.latch_sticky = latch_sticky

        state = self.state
        if state != FAULT and state != INIT:
            if latch_sticky:
                if latch_now and now_ns - self.latch_clean_ns >= self.fault_latch_ns:
                    state = FAULT
                    self.latch_reason = f"fault bits 0x{latch_sticky:03x} persisted"
            else:
                self.latch_clean_ns = now_ns
            if overrun_latched:
                state = FAULT
                self.latch_reason = "consecutive overruns"
        else:
            self.latch_clean_ns = now_ns
        if state == INIT:
            for rx in self.rx:
                if not rx.seen:
                    break
            else:  # every source seen
                state = STANDBY
        elif state == STANDBY or state == DEGRADED:
            if sticky == 0 and recovered:
                state = ACTIVE
        elif state == ACTIVE:
            if sticky:
                state = DEGRADED
        self.state = state
        self.permitted = state == ACTIVE


__all__ = ["ACCEPT", "BAD", "STALE", "Monitor"]

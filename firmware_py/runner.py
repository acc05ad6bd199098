"""Runner: the thin I/O shell around the pure step core.

Timing model (decided): **timer-driven** by default. The runner keeps absolute deadlines
``t0 + n * period`` on ``time.monotonic_ns`` and sleeps until each one (no spinning, no drift:
the next deadline never depends on when the previous cycle ran). Lateness (wake-up minus
deadline) is measured every cycle; a cycle later than one full period counts an overrun, runs
once, and the schedule skips to the next deadline in the future (missed cycles are not
replayed). Why a timer and not the IMU frame: the torque frames and every timeout must keep
their cadence exactly when the IMU is silent, which is the case the safety layer exists for.
The cost is up to one period of extra latency between an IMU frame and its torque frame.

``trigger="imu"`` (the CLI default, ``--trigger imu``) runs each cycle as soon as an RB_IMU frame
arrives, with a timer watchdog: when no IMU frame has come for 1.5 periods the cycle runs on
absolute deadlines (``last IMU cycle + 1.5 T``, then every period) until frames return, so the
torque frames and every timeout keep their cadence when the IMU is silent. Why it is the default
on a bus: the plant's and the controller's clocks are not aligned, and a free-running timer adds
a random 0..T (mean T/2) between an IMU sample and the torque computed from it; triggered, the
sample-to-request latency is the processing time alone (the HIL goal is p50 <= 0.5 ms at T = 2 ms),
and a slightly slow or fast plant clock cannot beat against the controller's.

``lockstep=True`` (``--lockstep``) is for deterministic HIL instead: one cycle per received
RB_IMU frame (the plant paces the loop), with the cycle time ``now_ns`` taken as
``n * period`` (simulated time, not the wall clock), so a run is reproducible. If no IMU frame
arrives for ``imu_timeout_cycles + 1`` periods of wall time, the runner steps without one
(one cycle per period), so the core still sees the timeout.

Per cycle: drain received frames (non-blocking), decode them with the Codec, fill
:class:`~firmware_py.core.Inputs`, call :func:`~firmware_py.core.step` (timed with
``monotonic_ns``), then send RB_TorqueReq_F/R every cycle, RB_Status every 20 ms and the
three diagnostic frames every 100 ms, all through the safety allow-list. The Runner is a
context manager: on exit -- normal, Ctrl-C or error -- it sends Enable = 0 with zero torque.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import can

from firmware_py import core
from firmware_py.calibration import Calibration
from rideblend_dbc.codec import Codec, DecodeFault, default_codec
from firmware_py.safety import STATE_NAMES, tx_allowed

log = logging.getLogger(__name__)

IMU_ID = 0x0A0
STATUS_PERIOD_NS = 20_000_000
DIAG_PERIOD_NS = 100_000_000
#: Most frames handled per cycle: a flooded bus cannot stretch a cycle without bound.
MAX_DRAIN_PER_CYCLE = 256
#: Step-time histogram: 1-us bins, the last one collects everything longer.
STEP_HIST_BINS = 4096
#: Fraction of the period that draining received frames may take per cycle.
DRAIN_BUDGET_FRACTION = 0.25
_U16 = 0xFFFF
_LOG_INTERVAL_NS = 1_000_000_000
#: Cycle triggers outside lockstep: a free-running timer, or each RB_IMU frame with a timer watchdog.
TRIGGERS = ("timer", "imu")
#: Lockstep: wall time without an RB_IMU frame after which the runner steps on its own.
LOCKSTEP_GUARD_NS = 250_000_000

_INV_INDEX = {"INV_FL_Status": 0, "INV_FR_Status": 1, "INV_RL_Status": 2, "INV_RR_Status": 3}


class Runner:
    """Runs the controller on ``bus`` (any ``can.BusABC``; the caller owns and closes it).

    ``clock_ns`` and ``sleep_s`` are injectable for tests (defaults: ``time.monotonic_ns``,
    ``time.sleep``).
    """

    def __init__(self, bus: can.BusABC, cal: Calibration, *, codec: Codec | None = None,
                 lockstep: bool = False, trigger: str = "timer", clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_s: Callable[[float], None] = time.sleep) -> None:
        self.bus = bus
        self.cal = cal
        self.codec = codec or default_codec()
        self.lockstep = lockstep
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger: expected one of {', '.join(TRIGGERS)}, got {trigger!r}")
        self.trigger = trigger
        self.watchdog_cycles = 0
        self._held: can.Message | None = None
        # step-time histogram, 1-us bins (preallocated: no allocation per cycle)
        self._step_hist = [0] * STEP_HIST_BINS
        self._drain_budget_ns = int(DRAIN_BUDGET_FRACTION * cal.control.period_ms * 1e6)
        self.clock_ns = clock_ns
        self.sleep_s = sleep_s
        self.period_ns = int(round(cal.control.period_ms * 1e6))
        self.state = core.make_state(cal)
        self.inputs = core.Inputs()
        self.cycles = 0
        self.overruns = 0
        self.tx_errors = 0
        self.tx_blocked = 0
        self.step_ns_last = 0
        self.step_ns_max_window = 0
        self.step_ns_max = 0
        self.lateness_ns_max_window = 0
        self.lateness_ns_max = 0
        self._overrun_flag = False
        self._next_status_ns = 0
        self._next_diag_ns = 0
        self._last_state = -1
        self._last_log_ns = -_LOG_INTERVAL_NS
        self._stop = False
        names = {m: self.codec.signal_names(m) for m in ("RB_TorqueReq_F", "RB_TorqueReq_R")}
        assert names["RB_TorqueReq_F"] == ("RB_TorqueReq_F_Enable", "RB_TorqueReq_F_Left", "RB_TorqueReq_F_Right")
        self._tq_f = {"RB_TorqueReq_F_Enable": 0, "RB_TorqueReq_F_Left": 0.0, "RB_TorqueReq_F_Right": 0.0}
        self._tq_r = {"RB_TorqueReq_R_Enable": 0, "RB_TorqueReq_R_Left": 0.0, "RB_TorqueReq_R_Right": 0.0}
        self._ids = {name: self.codec.spec(name).frame_id for name in
                     ("RB_TorqueReq_F", "RB_TorqueReq_R", "RB_Status", "RB_DiagTiming",
                      "RB_DiagRejects", "RB_DiagRejects2")}

    # -- context manager: zero torque on every exit -----------------------------------------
    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.send_zero_torque()

    def send_zero_torque(self) -> None:
        """Enable = 0, 0 Nm on both axles (never raises: it runs on the way out of errors)."""
        for name, key in (("RB_TorqueReq_F", "RB_TorqueReq_F"), ("RB_TorqueReq_R", "RB_TorqueReq_R")):
            sig = {f"{key}_Enable": 0, f"{key}_Left": 0.0, f"{key}_Right": 0.0}
            try:
                self._send(name, sig)
            except Exception:  # the exit path must reach the second axle too
                log.exception("zero-torque frame %s could not be sent", name)

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current cycle (e.g. from a signal handler)."""
        self._stop = True

    # -- sending ----------------------------------------------------------------------------
    def _send(self, name: str, signals: dict) -> None:
        frame_id = self._ids[name]
        if not tx_allowed(frame_id):  # defence in depth: only RBC frames leave the controller
            self.tx_blocked += 1
            return
        data = self.codec.encode(name, signals)
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def _send_safe(self, name: str, signals: dict, now_ns: int) -> None:
        try:
            self._send(name, signals)
        except (can.CanError, ValueError, OSError) as exc:
            self.tx_errors += 1
            if now_ns - self._last_log_ns >= _LOG_INTERVAL_NS:  # rate-limited: at most 1/s
                self._last_log_ns = now_ns
                log.warning("send %s failed (%d so far): %s", name, self.tx_errors, exc)

    def _send_outputs(self, out: core.Outputs, now_ns: int) -> None:
        en = 1 if out.enable else 0
        f = self._tq_f
        f["RB_TorqueReq_F_Enable"] = en
        f["RB_TorqueReq_F_Left"] = out.torque_front_nm
        f["RB_TorqueReq_F_Right"] = out.torque_front_nm
        r = self._tq_r
        r["RB_TorqueReq_R_Enable"] = en
        r["RB_TorqueReq_R_Left"] = out.torque_rear_nm
        r["RB_TorqueReq_R_Right"] = out.torque_rear_nm
        # Timer mode: torque first (least latency). Lockstep: torque last, because the plant steps
        # on the second torque frame; anything sent after it would race the plant's next frames
        # and the log order would differ from run to run.
        if not self.lockstep:
            self._send_torque(now_ns)
        if now_ns >= self._next_status_ns:
            self._next_status_ns = max(self._next_status_ns + STATUS_PERIOD_NS, now_ns)
            k = out.k_hat if out.k_hat_valid else 0.0
            self._send_safe("RB_Status", {
                "RB_Status_State": out.state,
                "RB_Status_GainMode": out.gain_mode,
                "RB_Status_RoadClass": out.road_class,
                "RB_Status_KHat": min(max(k, 0.0), 12.7),
                "RB_Status_Kp": min(max(out.kp, 0.0), 6500.0),
                "RB_Status_Faults": out.faults & _U16,
            }, now_ns)
        if now_ns >= self._next_diag_ns:
            self._next_diag_ns = max(self._next_diag_ns + DIAG_PERIOD_NS, now_ns)
            self._send_diag(now_ns)
        if self.lockstep:
            self._send_torque(now_ns)

    def _send_torque(self, now_ns: int) -> None:
        self._send_safe("RB_TorqueReq_F", self._tq_f, now_ns)
        self._send_safe("RB_TorqueReq_R", self._tq_r, now_ns)

    def _send_diag(self, now_ns: int) -> None:
        d = self.state.monitor.diag
        self._send_safe("RB_DiagTiming", {
            "RB_DiagTiming_StepTime": min(self.step_ns_last // 1000, _U16),
            "RB_DiagTiming_StepTimeMax": min(self.step_ns_max_window // 1000, _U16),
            "RB_DiagTiming_LatenessMax": min(self.lateness_ns_max_window // 1000, _U16),
            "RB_DiagTiming_Overruns": self.overruns & _U16,
        }, now_ns)
        self.step_ns_max_window = 0
        self.lateness_ns_max_window = 0
        self._send_safe("RB_DiagRejects", {
            "RB_DiagRejects_Crc": d.crc & _U16, "RB_DiagRejects_Counter": d.counter & _U16,
            "RB_DiagRejects_Timeout": d.timeout & _U16, "RB_DiagRejects_Range": d.range & _U16,
        }, now_ns)
        self._send_safe("RB_DiagRejects2", {
            "RB_DiagRejects2_Dlc": d.dlc & _U16, "RB_DiagRejects2_Frozen": d.frozen & _U16,
            "RB_DiagRejects2_UnknownId": d.unknown_id & _U16, "RB_DiagRejects2_Sna": d.sna & _U16,
        }, now_ns)

    # -- receiving --------------------------------------------------------------------------
    def ingest(self, msg: can.Message) -> bool:
        """Decode one received frame into the Inputs; True if it was an RB_IMU frame."""
        inp = self.inputs
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            inp.rej_unknown_id += 1
            return False
        d = self.codec.decode(msg.arbitration_id, msg.data)
        fault = d.fault
        if fault is DecodeFault.UNKNOWN_ID:
            inp.rej_unknown_id += 1
            return False
        if fault is DecodeFault.DLC:
            inp.rej_dlc += 1
            return False
        name = d.name
        sig = d.signals
        e2e_ok = bool(d.e2e_ok)
        if name == "RB_IMU":
            inp.imu_new = True
            inp.imu_e2e_ok = e2e_ok
            inp.imu_counter = d.counter
            st = sig.get("RB_IMU_Status", 2)
            inp.imu_status = int(st) if st == st else 15
            zb = sig.get("RB_IMU_ZbDdot", math.nan)
            # a value outside the DBC range is implausible: the core counts it as a range reject
            inp.imu_zb_ddot_mps2 = math.inf if fault is DecodeFault.RANGE else zb
            inp.imu_pitch_rate_radps = sig.get("RB_IMU_PitchRate", math.nan)
            return True
        if name == "ESC_VehSpeed":
            inp.speed_new = True
            inp.speed_e2e_ok = e2e_ok
            inp.speed_counter = d.counter
            v = sig.get("ESC_VehSpeed_Speed", math.nan)
            inp.speed_mps = math.inf if fault is DecodeFault.RANGE else v
            return False
        i = _INV_INDEX.get(name)
        if i is not None:
            inp.inv_new[i] = True
            inp.inv_e2e_ok[i] = e2e_ok
            inp.inv_counter[i] = d.counter
            stv = sig.get(f"{name}_State", math.nan)
            # out-of-range content from an inverter is treated like an inverter fault
            inp.inv_state[i] = int(stv) if stv == stv and fault is None else 255
            inp.inv_tq_actual_nm[i] = sig.get(f"{name}_TqActual", math.nan)
            inp.inv_tq_avail_nm[i] = sig.get(f"{name}_TqAvail", math.nan)
            inp.inv_temp_degc[i] = sig.get(f"{name}_Temp", math.nan)
            fl = sig.get(f"{name}_Faults", 0)
            inp.inv_faults[i] = int(fl) if fl == fl else 0
        # our own frames (or a second RBC) are known IDs that the controller does not consume
        return False

    def _drain(self, one_imu_per_cycle: bool = False) -> None:
        """Ingest the frames queued now, within a time budget (a flood must not stretch the cycle:
        what is left stays queued for the next cycle, and the IMU timeout then withdraws torque).

        ``one_imu_per_cycle`` (IMU-triggered and lockstep runs): a second RB_IMU frame is held for
        the next cycle, which runs at once, so every IMU frame gets its own CRC/counter/range checks.
        The timer mode keeps the newest sample of a period (latest wins).
        """
        recv = self.bus.recv
        clock = self.clock_ns
        t_end = clock() + self._drain_budget_ns
        inp = self.inputs
        for _ in range(MAX_DRAIN_PER_CYCLE):
            msg = recv(timeout=0.0)
            if msg is None:
                return
            if one_imu_per_cycle and inp.imu_new and msg.arbitration_id == IMU_ID and not msg.is_extended_id:
                self._held = msg
                return
            self.ingest(msg)
            if clock() >= t_end:
                return

    def _next_msg(self, timeout_s: float) -> can.Message | None:
        """The held RB_IMU frame if there is one, else the bus's next frame."""
        held = self._held
        if held is not None:
            self._held = None
            return held
        return self.bus.recv(timeout=timeout_s)

    # -- one cycle --------------------------------------------------------------------------
    def cycle(self, now_ns: int, lateness_ns: int = 0) -> core.Outputs:
        """Step the core with the Inputs gathered so far and send the outputs."""
        inp = self.inputs
        inp.overrun = self._overrun_flag
        self._overrun_flag = False
        t0 = time.monotonic_ns()
        _, out = core.step(self.state, inp, now_ns)
        dt = time.monotonic_ns() - t0
        inp.clear()
        self.cycles += 1
        self.step_ns_last = dt
        b = dt // 1000
        self._step_hist[b if b < STEP_HIST_BINS else STEP_HIST_BINS - 1] += 1
        if dt > self.step_ns_max_window:
            self.step_ns_max_window = dt
        if dt > self.step_ns_max:
            self.step_ns_max = dt
        if lateness_ns > self.lateness_ns_max_window:
            self.lateness_ns_max_window = lateness_ns
        if lateness_ns > self.lateness_ns_max:
            self.lateness_ns_max = lateness_ns
        self._send_outputs(out, now_ns)
        if out.state != self._last_state:  # state changes are rare: no rate limit needed
            log.info("state %s -> %s (faults 0x%03x%s)",
                     STATE_NAMES[self._last_state] if self._last_state >= 0 else "-",
                     STATE_NAMES[out.state], out.faults,
                     f", {self.state.monitor.latch_reason}" if out.state == 4 else "")
            self._last_state = out.state
        return out

    # -- loops ------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, max_cycles: int | None = None) -> dict:
        """Run until ``duration_s`` (wall time), ``max_cycles``, or :meth:`stop`; returns
        :meth:`snapshot`. Use inside ``with Runner(...)`` so zero torque follows."""
        self._stop = False
        if self.lockstep:
            self._run_lockstep(duration_s, max_cycles)
        elif self.trigger == "imu":
            self._run_imu(duration_s, max_cycles)
        else:
            self._run_timer(duration_s, max_cycles)
        return self.snapshot()

    def _run_timer(self, duration_s: float | None, max_cycles: int | None) -> None:
        period = self.period_ns
        clock = self.clock_ns
        start = clock()
        end = start + int(duration_s * 1e9) if duration_s is not None else None
        deadline = start + period
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = clock()
            if now < deadline:
                self.sleep_s((deadline - now) * 1e-9)
                now = clock()
            if end is not None and now >= end:
                break
            lateness = now - deadline
            if lateness < 0:  # woke early (coarse sleep): the deadline is still the reference
                lateness = 0
            self._drain()
            self.cycle(deadline, lateness)
            n += 1
            deadline = self._next_deadline(deadline, now, lateness)

    def _next_deadline(self, deadline: int, now: int, lateness: int) -> int:
        """The deadline after ``deadline``. Late by more than a period: count one overrun and skip
        to the next future deadline (missed cycles are not replayed, the grid does not drift)."""
        period = self.period_ns
        deadline += period
        if lateness > period:
            self.overruns += 1
            self._overrun_flag = True
            missed = (now - deadline) // period + 1
            if missed > 0:
                deadline += missed * period
        return deadline

    def _run_imu(self, duration_s: float | None, max_cycles: int | None) -> None:
        period = self.period_ns
        clock = self.clock_ns
        watchdog_ns = period + period // 2
        now = clock()
        end = now + int(duration_s * 1e9) if duration_s is not None else None
        deadline = now + watchdog_ns  # watchdog: absolute, re-armed by every IMU cycle
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = clock()
            if end is not None and now >= end:
                break
            if now >= deadline and self._held is None:
                # No IMU frame in time: run on the timer (the core counts the missing frames).
                lateness = now - deadline
                self._drain(one_imu_per_cycle=True)
                self.cycle(now, lateness)
                self.watchdog_cycles += 1
                n += 1
                deadline = self._next_deadline(deadline, now, lateness)
                continue
            wait_ns = deadline - now
            if end is not None and end - now < wait_ns:
                wait_ns = end - now
            msg = self._next_msg(wait_ns * 1e-9)
            if msg is None:
                continue
            t_rx = clock()
            if self.ingest(msg):
                self._drain(one_imu_per_cycle=True)  # frames that came with it (speed, status) join this cycle
                t = clock()
                # lateness: from taking the IMU frame off the bus to starting the step
                self.cycle(t, t - t_rx)
                n += 1
                deadline = t + watchdog_ns

    def _run_lockstep(self, duration_s: float | None, max_cycles: int | None) -> None:
        period = self.period_ns
        clock = self.clock_ns
        now = clock()
        end = now + int(duration_s * 1e9) if duration_s is not None else None
        # The plant is the time master. The guard (step without an IMU frame, so the core times
        # out when the plant dies) is armed only once the plant has been heard, and is generous
        # in wall time: a loaded machine stalling the plant for a few periods must not inject
        # extra cycles, or lockstep runs would stop being reproducible.
        guard_ns = max((self.cal.monitor.imu_timeout_cycles + 1) * period, LOCKSTEP_GUARD_NS)
        next_guard: int | None = None
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = clock()
            if end is not None and now >= end:
                break
            if next_guard is not None and now >= next_guard:
                # The plant is silent: keep stepping once per period so the core times out.
                n += 1
                self.cycle(n * period, 0)
                next_guard = now + period
                continue
            wait_ns = (next_guard - now) if next_guard is not None else 100_000_000
            if end is not None and end - now < wait_ns:
                wait_ns = end - now
            msg = self.bus.recv(timeout=wait_ns * 1e-9)
            if msg is not None and self.ingest(msg):
                # one cycle per RB_IMU frame, at simulated time n * period
                n += 1
                self.cycle(n * period, 0)
                next_guard = clock() + guard_ns

    def step_percentiles_us(self) -> dict:
        """p50/p99 of every cycle's step time (1-us resolution) and the exact max, in us."""
        hist = self._step_hist
        total = sum(hist)
        out = {"p50": None, "p99": None, "max": self.step_ns_max / 1000.0, "cycles": total}
        if total:
            for key, q in (("p50", 0.50), ("p99", 0.99)):
                need = q * total
                acc = 0
                for i, c in enumerate(hist):
                    acc += c
                    if acc >= need:
                        out[key] = i + 0.5  # bin centre
                        break
        return out

    def snapshot(self) -> dict:
        """Counters and timing, with the names of the diagnostic frames' signals."""
        d = self.state.monitor.diag
        out = self.state.outputs
        return {
            "cycles": self.cycles,
            "state": STATE_NAMES[out.state],
            "faults": out.faults,
            "kp": out.kp,
            "k_hat": out.k_hat if out.k_hat_valid else None,
            "road_class": out.road_class,
            "RB_DiagTiming_StepTime": self.step_ns_last // 1000,
            "RB_DiagTiming_StepTimeMax": self.step_ns_max // 1000,
            "RB_DiagTiming_LatenessMax": self.lateness_ns_max // 1000,
            "RB_DiagTiming_Overruns": self.overruns,
            "RB_DiagRejects_Crc": d.crc, "RB_DiagRejects_Counter": d.counter,
            "RB_DiagRejects_Timeout": d.timeout, "RB_DiagRejects_Range": d.range,
            "RB_DiagRejects2_Dlc": d.dlc, "RB_DiagRejects2_Frozen": d.frozen,
            "RB_DiagRejects2_UnknownId": d.unknown_id, "RB_DiagRejects2_Sna": d.sna,
            "tx_errors": self.tx_errors, "tx_blocked": self.tx_blocked,
            "watchdog_cycles": self.watchdog_cycles,
            "step_us": self.step_percentiles_us(),
        }

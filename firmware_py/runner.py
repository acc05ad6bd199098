"""Runner: the thin I/O shell around the pure step core.

Per cycle: drain the received frames (non-blocking, within a time budget), decode them into
:class:`~firmware_py.core.Inputs` (:class:`~firmware_py.frames.FrameReader`), call
:func:`~firmware_py.core.step` (timed with ``monotonic_ns``), then send RB_TorqueReq_F/R every
cycle, RB_Status and the three diagnostic frames at their DBC cycle times (20 ms, 100 ms)
(:class:`~firmware_py.frames.FrameWriter`), all through the transmit allow-list. The Runner is a
context manager: on exit -- normal, Ctrl-C or error -- it sends Enable = 0 with zero torque.

What starts a cycle (:data:`TRIGGERS`; the default, :data:`DEFAULT_TRIGGER`, is the same for this
class and for ``rideblend controller --trigger``):

* ``"imu"`` (default): each cycle runs as soon as an RB_IMU frame arrives, with a timer watchdog:
  when no IMU frame has come for 1.5 periods the cycle runs on absolute deadlines (``last IMU
  cycle + 1.5 T``, then every period) until frames return, so the torque frames and every timeout
  keep their cadence when the IMU is silent -- the case the safety layer exists for. Why it is the
  default on a bus: the plant's and the controller's clocks are not aligned, and a free-running
  timer adds a random 0..T (mean T/2) between an IMU sample and the torque computed from it;
  triggered, the sample-to-request latency is the processing time alone (the HIL goal is
  p50 <= 0.5 ms at T = 2 ms), and a slightly slow or fast plant clock cannot beat against the
  controller's. Every IMU frame gets its own cycle and checks: a second one that arrives while a
  cycle drains is held for the next cycle, which runs at once.
* ``"timer"``: a free-running timer on absolute deadlines ``t0 + n * period``; a period's frames
  are taken together (the newest IMU sample of the period wins).

Both pace with :class:`rideblend_dbc.timing.Pacer`: sleep to the deadline (never spin), lateness
measured every cycle, a cycle later than one full period counts an overrun, runs once, and the
schedule skips to the next deadline in the future (missed cycles are not replayed).

Outside lockstep every received frame is judged by its bus timestamp against the wall clock
(``wall_s``): a frame older than its source's receive timeout is stale and discarded, never replayed,
so after a stall (SIGSTOP, a starved process) the backlog is dropped and the first cycle sees the
timeout before anything is sent (the core also restarts its torque from 0 Nm after a gap longer than
the IMU timeout; the IMU timeout runs from when the frame was taken off the bus, so a stop between
then and its cycle does not make the sample look younger). Then, just before each axle's torque frame
is sent, a request that asks for torque (Enable = 1 or a nonzero torque) goes out as 0 Nm instead
(counted in ``tx_stale``) if

* more than the IMU timeout has passed, on the monotonic clock, since the oldest of: the first frame
  taken for this cycle, the cycle's start and the cycle's own time (a timer cycle that runs late after
  a stall is stepped at its missed deadline, where the core cannot see the IMU timeout yet): the
  process was stopped or starved inside the cycle -- in the drain, in the step, between the axles;
* or the core still permits torque and the sample its law holds (the last one it judged good) was on
  the bus more than the IMU timeout plus one period ago (two on the timer trigger, where a frame also
  waits up to a period in the queue for its deadline): a stop shorter than the timeout after the core
  judged a sample that was already old (held through an IMU dropout, or taken off the bus late). The
  period is the slack of a core that judged the sample just in time; with it, a plain dropout keeps
  its withdrawal ramp unless the IMU frames came about a period late (bus latency plus the step's
  own time).

The next step then starts again from the 0 Nm the inverters were sent (``Inputs.withheld_front`` /
``withheld_rear``, also after a torque frame whose send failed; the torque check compares the front
inverters with that too -- it keeps the front request only, so a rear request withheld alone, by a stop
between the axles, can count a mismatch on the rear inverters), never from the request that was
withheld. The ramp that withdraws torque after an IMU timeout (the core no longer permits: rate-limited
towards 0 from what the inverters hold) is judged by the first rule only. What no check before a send
can close: a stop inside the send itself (microseconds of encoding and the write): the request may
then leave late, so when the send took longer than the IMU timeout, 0 Nm for that axle follows it at
once (counted in ``tx_late``). A frame without a bus timestamp (python-can's 0.0) is never judged by
its age (:class:`~firmware_py.frames.FrameReader`).

``lockstep=True`` (``--lockstep``) is for deterministic HIL instead: one cycle per received
RB_IMU frame (the plant paces the loop), with the cycle time ``now_ns`` taken as ``n * period``
(simulated time, not the wall clock), so a run is reproducible whatever the load. The runner never
steps without the plant: once the plant has been heard, silence for :data:`LOCKSTEP_PEER_TIMEOUT_S`
of wall time ends the run with :class:`LockstepError` (zero torque on the way out), because a
lockstep run that went on without its partner would no longer be the run it claims to be.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable

import can

from firmware_py import core
from firmware_py.calibration import Calibration
from firmware_py.frames import FrameReader, FrameWriter
from firmware_py.safety import tx_allowed
from rideblend_dbc.busconfig import send_batch
from rideblend_dbc.codec import Codec, default_codec
from rideblend_dbc.enums import WHEELS, ControllerState
from rideblend_dbc.timing import Histogram, Pacer

log = logging.getLogger(__name__)

#: Most frames handled per cycle: a flooded bus cannot stretch a cycle without bound.
MAX_DRAIN_PER_CYCLE = 256
#: Step-time histogram: 1-us bins, the last one collects everything longer.
STEP_HIST_BINS = 4096
#: Fraction of the period that draining received frames may take per cycle.
DRAIN_BUDGET_FRACTION = 0.25
_LOG_INTERVAL_NS = 1_000_000_000
#: Cycle triggers outside lockstep: a free-running timer, or each RB_IMU frame with a timer watchdog.
TRIGGERS = ("timer", "imu")
#: The trigger of the Runner and of ``rideblend controller`` unless told otherwise.
DEFAULT_TRIGGER = "imu"
#: Lockstep: wall time without an RB_IMU frame, once the plant has been heard, after which the run
#: fails (a dead peer, not a slow one: a loaded 2-core machine stalls a process for tens of ms).
LOCKSTEP_PEER_TIMEOUT_S = 10.0


class LockstepError(RuntimeError):
    """A lockstep run lost its partner: no RB_IMU frame for the peer timeout."""


class Runner:
    """Runs the controller on ``bus`` (any ``can.BusABC``; the caller owns and closes it).

    ``clock_ns``, ``sleep_s`` and ``wall_s`` are injectable for tests (defaults: ``time.monotonic_ns``,
    ``time.sleep``, ``time.time``: the clock bus timestamps are on); ``peer_timeout_s`` is the lockstep
    peer timeout.
    """

    def __init__(self, bus: can.BusABC, cal: Calibration, *, codec: Codec | None = None,
                 lockstep: bool = False, trigger: str = DEFAULT_TRIGGER,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_s: Callable[[float], None] = time.sleep,
                 wall_s: Callable[[], float] = time.time,
                 peer_timeout_s: float = LOCKSTEP_PEER_TIMEOUT_S) -> None:
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger: expected one of {', '.join(TRIGGERS)}, got {trigger!r}")
        self.bus = bus
        self.cal = cal
        self.codec = codec or default_codec()
        self.lockstep = lockstep
        self.trigger = trigger
        m = cal.monitor
        # a frame older than its source's receive timeout is stale (by its bus timestamp)
        self.reader = FrameReader(self.codec, {
            "RB_IMU": m.imu_timeout_ms * 1e-3, "ESC_VehSpeed": m.speed_timeout_ms * 1e-3,
            **{f"INV_{w}_Status": m.inverter_timeout_ms * 1e-3 for w in WHEELS}})
        self.wall_s = wall_s
        self.peer_timeout_s = peer_timeout_s
        self.writer = FrameWriter(self.codec)
        self.watchdog_cycles = 0
        self._held: can.Message | None = None
        # step-time histogram, 1-us bins (preallocated: no allocation per cycle)
        self.step_hist = Histogram(STEP_HIST_BINS, 1.0)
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
        #: torque request frames (one per axle) that asked for torque from data too old by the time they
        #: were to be sent (module docstring), sent as 0 Nm instead
        self.tx_stale = 0
        #: torque request frames whose send itself took longer than the IMU timeout (a stop inside it):
        #: each followed at once by 0 Nm for that axle
        self.tx_late = 0
        #: monotonic time the first frame of this cycle was taken off the bus (accepted or not; None
        #: until one is): with the cycle's start and time, the data's age when a request is sent
        self._data_since_ns: int | None = None
        self._cycle_start_ns = 0
        self._stale_tx_ns = int(round(cal.monitor.imu_timeout_ms * 1e6))
        # a sample the core still acts on may be one period past the timeout when it is sent (a core that
        # judged it just in time, then the step and the send), on the timer two (a frame also waits up to
        # a period in the queue for the deadline that takes it): beyond that it was stopped in between
        self._stale_held_ns = self._stale_tx_ns + self.period_ns * (2 if trigger == "timer" else 1)
        self._imu_readin_ns = 0  # when the last accepted RB_IMU frame was taken off the bus
        self._imu_sample_ns = 0  # ... and when it was on the bus (taken off minus its bus age)
        #: when the sample the law holds was on the bus (the last one the core judged good)
        self._held_sample_ns: int | None = None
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
        self._ids = {name: self.codec.spec(name).frame_id for name in
                     ("RB_TorqueReq_F", "RB_TorqueReq_R", "RB_Status", "RB_DiagTiming",
                      "RB_DiagRejects", "RB_DiagRejects2", "RB_DiagRejects3")}
        # the slower frames at their DBC cycle times (the diagnostic frames share one)
        self._status_period_ns = self.codec.cycle_ms["RB_Status"] * 1_000_000
        self._diag_period_ns = self.codec.cycle_ms["RB_DiagTiming"] * 1_000_000
        #: called with this runner after each cycle that sent the diagnostic frames (the DBC's 100 ms), once
        #: that cycle's frames are out: a status display (one that raises is switched off)
        self.on_diag: Callable[["Runner"], None] | None = None
        self._diag_sent = False

    # -- context manager: zero torque on every exit -----------------------------------------
    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.send_zero_torque()

    def send_zero_torque(self) -> None:
        """Enable = 0, 0 Nm on both axles (never raises: it runs on the way out of errors)."""
        front, rear = self.writer.zero_torque()
        for name, sig in (("RB_TorqueReq_F", front), ("RB_TorqueReq_R", rear)):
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

    def _send_safe(self, name: str, signals: dict, now_ns: int) -> bool:
        """Send; a failure is counted and logged (at most once a second), never raised. True if sent."""
        try:
            self._send(name, signals)
        except (can.CanError, ValueError, OSError) as exc:
            self.tx_errors += 1
            if now_ns - self._last_log_ns >= _LOG_INTERVAL_NS:  # rate-limited: at most 1/s
                self._last_log_ns = now_ns
                log.warning("send %s failed (%d so far): %s", name, self.tx_errors, exc)
            return False
        return True

    def _send_outputs(self, out: core.Outputs, now_ns: int) -> None:
        if not self.lockstep:
            self._send_cycle_frames(out, now_ns)
            return
        # Lockstep: the cycle's frames leave together (one message to the embedded bus's broker, so
        # the plant and the recorder wake once for them); outside lockstep each frame goes at once
        # (the torque first: least latency).
        try:
            with send_batch(self.bus):
                self._send_cycle_frames(out, now_ns)
        except (can.CanError, OSError) as exc:  # the batch's transmit: counted like a frame's
            self.tx_errors += 1
            if now_ns - self._last_log_ns >= _LOG_INTERVAL_NS:
                self._last_log_ns = now_ns
                log.warning("send of the cycle's frames failed (%d so far): %s", self.tx_errors, exc)

    def _send_torque(self, name: str, signals: dict, now_ns: int) -> None:
        """Send one axle's request, or 0 Nm if it asks for torque from data stale by now (outside
        lockstep; module docstring).

        Checked just before each axle's frame, not once per cycle: a process stopped between the two
        axles would otherwise send the second one, after it resumes, from data older than the timeout.
        """
        withheld = False
        judged = not self.lockstep and any(v != 0 for v in signals.values())  # (Enable = 0, 0 Nm: nothing to judge)
        if judged:
            now = self.clock_ns()
            mon = self.state.monitor
            held = self._held_sample_ns
            if (now - self._cycle_start_ns > self._stale_tx_ns
                    or (mon.permitted and held is not None and now - held > self._stale_held_ns)):
                signals = self.writer.zero_axle(signals)
                self.tx_stale += 1
                withheld = True
                judged = False
        sent = self._send_safe(name, signals, now_ns)
        if judged and sent and self.clock_ns() - now > self._stale_tx_ns:
            # stopped inside the send itself, after the check: the request may have left late, so 0 Nm
            # follows it at once (the one window no check before a send can close; counted)
            self.tx_late += 1
            self._send_safe(name, self.writer.zero_axle(signals), now_ns)
            withheld = True
        # a request withheld, or one that did not leave (a failed send): the next step starts again from
        # the 0 Nm the inverters hold (they drop a request that stops coming), not from this one
        if (not sent or withheld) and not self.lockstep:
            if name == "RB_TorqueReq_F":
                self.inputs.withheld_front = True
            else:
                self.inputs.withheld_rear = True

    def _send_cycle_frames(self, out: core.Outputs, now_ns: int) -> None:
        front, rear = self.writer.torque(out)
        # Timer/IMU trigger: torque first (least latency). Lockstep: torque last, because the plant
        # steps on the second torque frame; anything sent after it would race the plant's next
        # frames and the log order would differ from run to run.
        if not self.lockstep:
            self._send_torque("RB_TorqueReq_F", front, now_ns)
            self._send_torque("RB_TorqueReq_R", rear, now_ns)
        if now_ns >= self._next_status_ns:
            self._next_status_ns = max(self._next_status_ns + self._status_period_ns, now_ns)
            self._send_safe("RB_Status", self.writer.status_signals(out), now_ns)
        if now_ns >= self._next_diag_ns:
            self._next_diag_ns = max(self._next_diag_ns + self._diag_period_ns, now_ns)
            self._send_diag(now_ns)
        if self.lockstep:
            self._send_safe("RB_TorqueReq_F", front, now_ns)
            self._send_safe("RB_TorqueReq_R", rear, now_ns)

    def _send_diag(self, now_ns: int) -> None:
        w = self.writer
        self._send_safe("RB_DiagTiming", w.timing_signals(self.step_ns_last // 1000, self.step_ns_max_window // 1000,
                                                          self.lateness_ns_max_window // 1000, self.overruns), now_ns)
        self.step_ns_max_window = 0
        self.lateness_ns_max_window = 0
        rejects, rejects2, rejects3 = w.reject_signals(self.state.monitor.diag)
        self._send_safe("RB_DiagRejects", rejects, now_ns)
        self._send_safe("RB_DiagRejects2", rejects2, now_ns)
        self._send_safe("RB_DiagRejects3", rejects3, now_ns)
        self._diag_sent = True

    # -- receiving --------------------------------------------------------------------------
    def ingest(self, msg: can.Message) -> bool:
        """Decode one received frame into the Inputs; True if it was an accepted RB_IMU frame.
        Outside lockstep a frame older than its source's timeout (bus timestamp) is discarded."""
        t = self.clock_ns()
        if self._data_since_ns is None:
            self._data_since_ns = t  # (before the age check: a stall after it counts too)
        wall = None if self.lockstep else self.wall_s()
        ok = self.reader.ingest(msg, self.inputs, wall)
        if ok and wall is not None:
            self._imu_readin_ns = t
            self._imu_sample_ns = t - self.reader.last_age_ns
        return ok

    def _drain(self, one_imu_per_cycle: bool = False) -> None:
        """Ingest the frames queued now, within a time budget (a flood must not stretch the cycle:
        what is left stays queued for the next cycle, and the IMU timeout then withdraws torque).

        ``one_imu_per_cycle`` (IMU-triggered runs): a second RB_IMU frame is held for the next
        cycle, which runs at once, so every IMU frame gets its own CRC/counter/range checks.
        The timer mode keeps the newest sample of a period (latest wins).
        """
        recv = self.bus.recv
        clock = self.clock_ns
        t_end = clock() + self._drain_budget_ns
        inp = self.inputs
        imu_id = self.reader.imu_id
        for _ in range(MAX_DRAIN_PER_CYCLE):
            msg = recv(timeout=0.0)
            if msg is None:
                return
            if (one_imu_per_cycle and inp.imu_new and msg.arbitration_id == imu_id and not msg.is_extended_id
                    and not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd)):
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
        # What this cycle's request is judged from when it is sent (with the held IMU sample's time):
        # the first frame taken for it (a stall in the drain counts), the cycle's time now_ns (a timer
        # cycle that runs late after a stall is stepped at its missed deadline, where the core cannot
        # see the IMU timeout yet), and this call.
        start = self.clock_ns()
        since = self._data_since_ns
        self._data_since_ns = None
        if since is not None and since < start:
            start = since
        if not self.lockstep and now_ns < start:
            start = now_ns
        self._cycle_start_ns = start
        inp = self.inputs
        if inp.imu_new and not self.lockstep:
            # the IMU timeout runs from when the frame was taken off the bus (a timer cycle stepped at its
            # deadline took it later: from the deadline then, as before)
            inp.imu_age_ns = max(0, now_ns - self._imu_readin_ns)
        inp.overrun = self._overrun_flag
        self._overrun_flag = False
        t0 = time.monotonic_ns()
        _, out = core.step(self.state, inp, now_ns)
        if inp.imu_new and self.state.monitor.imu_good and not self.lockstep:
            self._held_sample_ns = self._imu_sample_ns  # the sample the law acts on from now on
        dt = time.monotonic_ns() - t0
        inp.clear()
        self.cycles += 1
        self.step_ns_last = dt
        self.step_hist.add(dt / 1000.0)
        if dt > self.step_ns_max_window:
            self.step_ns_max_window = dt
        if dt > self.step_ns_max:
            self.step_ns_max = dt
        if lateness_ns > self.lateness_ns_max_window:
            self.lateness_ns_max_window = lateness_ns
        if lateness_ns > self.lateness_ns_max:
            self.lateness_ns_max = lateness_ns
        self._send_outputs(out, now_ns)
        if self._diag_sent:
            self._diag_sent = False
            if self.on_diag is not None:
                self._show_status()
        if out.state != self._last_state:  # state changes are rare: no rate limit needed
            log.info("state %s -> %s (faults 0x%03x%s)",
                     ControllerState(self._last_state).name if self._last_state >= 0 else "-",
                     ControllerState(out.state).name, out.faults,
                     f", {self.state.monitor.latch_reason}" if out.state == ControllerState.FAULT else "")
            self._last_state = out.state
        return out

    def _show_status(self) -> None:
        """Call the status display, after the cycle's frames are out (it never delays or costs a frame); one
        that fails (a terminal gone: EIO) is logged once and switched off, and the loop runs on."""
        try:
            self.on_diag(self)
        except Exception:
            log.exception("status display failed: switched off (the controller runs on)")
            self.on_diag = None

    def _paced(self, pacer: Pacer, now_ns: int) -> None:
        """Move ``pacer`` past a cycle that started at ``now_ns``; a skipped deadline is an overrun."""
        if pacer.advance(now_ns):
            self.overruns += 1
            self._overrun_flag = True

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
        clock = self.clock_ns
        start = clock()
        end = start + int(duration_s * 1e9) if duration_s is not None else None
        pacer = Pacer(self.period_ns, start_ns=start, clock_ns=clock, sleep_s=self.sleep_s)
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = pacer.wait()
            if end is not None and now >= end:
                break
            self._drain()
            self.cycle(pacer.deadline_ns, pacer.lateness_ns(now))
            n += 1
            self._paced(pacer, now)

    def _run_imu(self, duration_s: float | None, max_cycles: int | None) -> None:
        period = self.period_ns
        clock = self.clock_ns
        watchdog_ns = period + period // 2
        now = clock()
        end = now + int(duration_s * 1e9) if duration_s is not None else None
        # watchdog: absolute deadlines, re-armed by every IMU cycle
        pacer = Pacer(period, start_ns=now - period, clock_ns=clock, sleep_s=self.sleep_s)
        pacer.rearm(now + watchdog_ns)
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = clock()
            if end is not None and now >= end:
                break
            if now >= pacer.deadline_ns and self._held is None:
                # No IMU frame in time: run on the timer (the core counts the missing frames).
                lateness = now - pacer.deadline_ns
                self._drain(one_imu_per_cycle=True)
                self.cycle(now, lateness)
                self.watchdog_cycles += 1
                n += 1
                self._paced(pacer, now)
                continue
            wait_ns = pacer.deadline_ns - now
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
                pacer.rearm(t + watchdog_ns)

    def _run_lockstep(self, duration_s: float | None, max_cycles: int | None) -> None:
        period = self.period_ns
        clock = self.clock_ns
        now = clock()
        end = now + int(duration_s * 1e9) if duration_s is not None else None
        # The plant is the time master: one cycle per RB_IMU frame and never one without it, so a
        # loaded machine that stalls either side only slows the run down. A plant silent for the peer
        # timeout (once heard) is dead: the run fails rather than go on as something else.
        peer_ns = int(self.peer_timeout_s * 1e9)
        heard_ns: int | None = None
        n = 0
        while not self._stop and (max_cycles is None or n < max_cycles):
            now = clock()
            if end is not None and now >= end:
                break
            if heard_ns is not None and now - heard_ns >= peer_ns:
                raise LockstepError(
                    f"lockstep: no RB_IMU frame for {self.peer_timeout_s:g} s after cycle {n} "
                    "(the plant died or was stopped); the run is not complete")
            wait_ns = peer_ns if heard_ns is None else heard_ns + peer_ns - now
            if end is not None and end - now < wait_ns:
                wait_ns = end - now
            msg = self.bus.recv(timeout=min(wait_ns, 100_000_000) * 1e-9)
            if msg is not None and self.ingest(msg):
                # one cycle per RB_IMU frame, at simulated time n * period
                n += 1
                self.cycle(n * period, 0)
                heard_ns = clock()

    def step_percentiles_us(self) -> dict:
        """p50/p99 of every cycle's step time (1-us bins, nearest rank), the exact max and the count, us."""
        out = self.step_hist.percentiles()
        out["max"] = self.step_ns_max / 1000.0
        out["cycles"] = self.step_hist.total
        return out

    def status(self) -> dict:
        """What a status line shows: state, k_hat, Kp, the torque requests, faults, rejections, cycles."""
        out = self.state.outputs
        d = self.state.monitor.diag
        return {"state": ControllerState(out.state).name, "k_hat": out.k_hat if out.k_hat_valid else None,
                "kp": out.kp, "torque_front_nm": out.torque_front_nm, "torque_rear_nm": out.torque_rear_nm,
                "faults": out.faults, "cycles": self.cycles,
                "rejected": sum((d.crc, d.counter, d.timeout, d.range, d.dlc, d.frozen, d.unknown_id, d.sna, d.stale,
                                 d.foreign, d.frame_kind, d.mismatch))}

    def snapshot(self) -> dict:
        """Counters and timing, with the names of the diagnostic frames' signals."""
        d = self.state.monitor.diag
        out = self.state.outputs
        return {
            "cycles": self.cycles,
            "state": ControllerState(out.state).name,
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
            "RB_DiagRejects3_Stale": d.stale, "RB_DiagRejects3_Foreign": d.foreign,
            "RB_DiagRejects3_FrameKind": d.frame_kind, "RB_DiagRejects3_Mismatch": d.mismatch,
            "tx_errors": self.tx_errors, "tx_blocked": self.tx_blocked, "tx_stale": self.tx_stale,
            "tx_late": self.tx_late,
            "watchdog_cycles": self.watchdog_cycles,
            "step_us": self.step_percentiles_us(),
        }

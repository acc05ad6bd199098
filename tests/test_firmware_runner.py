"""Runner shell on python-can's in-process `virtual` interface, with a fake clock."""
from __future__ import annotations

import itertools
import math

import can
import pytest

from rideblend_dbc.codec import default_codec
from firmware_py.runner import LockstepError, Runner
from test_firmware_support import cal_with, default_cal

_chan = itertools.count()
CODEC = default_codec()


def buses():
    ch = f"rb_runner_test_{next(_chan)}"
    return (can.Bus(interface="virtual", channel=ch, receive_own_messages=False),
            can.Bus(interface="virtual", channel=ch, receive_own_messages=False))


class FakeClock:
    """Monotonic ns clock whose sleep advances time (optionally oversleeping on given calls)."""

    def __init__(self, oversleep_ns: dict[int, int] | None = None) -> None:
        self.t = 1_000_000_000
        self.sleeps = 0
        self.oversleep_ns = oversleep_ns or {}

    def __call__(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += int(round(s * 1e9)) + self.oversleep_ns.get(self.sleeps, 0)
        self.sleeps += 1


class Plant:
    """Sends well-formed sensor frames (its own Codec instance: its own alive counters)."""

    def __init__(self, bus: can.BusABC) -> None:
        from rideblend_dbc.codec import Codec
        self.bus = bus
        self.codec = Codec()
        self.n = 0

    def send(self, name: str, signals: dict, data: bytes | None = None) -> None:
        payload = data if data is not None else self.codec.encode(name, signals)
        fid = self.codec.spec(name).frame_id
        self.bus.send(can.Message(arbitration_id=fid, data=payload, is_extended_id=False))

    def imu(self, zb: float) -> None:
        self.send("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": zb, "RB_IMU_PitchRate": 0.0})

    def tick(self, zb: float) -> None:
        """One 2-ms plant step: IMU always, speed every 5th, inverter status every 10th."""
        if self.n % 5 == 0:
            self.send("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0})
        if self.n % 10 == 0:
            for inv in ("FL", "FR", "RL", "RR"):
                m = f"INV_{inv}_Status"
                self.send(m, {f"{m}_State": 2, f"{m}_TqActual": 0.0, f"{m}_TqAvail": 1500.0,
                              f"{m}_Temp": 40.0, f"{m}_Faults": 0})
        self.imu(zb)
        self.n += 1


def received(bus: can.BusABC) -> list:
    out = []
    while (m := bus.recv(timeout=0.0)) is not None:
        out.append((m.arbitration_id, CODEC.decode(m.arbitration_id, m.data)))
    return out


def torque_frames(frames):
    f = [d.signals for fid, d in frames if fid == 0x0B0]
    r = [d.signals for fid, d in frames if fid == 0x0B1]
    return f, r


def test_lockstep_loop_actuates_mirrored_and_reports():
    ctrl_bus, plant_bus = buses()
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    plant = Plant(plant_bus)
    n = 300
    for i in range(n):
        plant.tick(0.5 if i % 2 else 0.49)
    with Runner(ctrl_bus, cal, lockstep=True, clock_ns=FakeClock(), sleep_s=lambda s: None) as r:
        snap = r.run(max_cycles=n)
    frames = received(plant_bus)
    front, rear = torque_frames(frames)
    assert len(front) == n + 1 and len(rear) == n + 1  # one per cycle, plus the zero on exit
    active = [s for s in front if s["RB_TorqueReq_F_Enable"] == 1]
    assert active, "controller never actuated"
    for fs, rs in zip(front, rear):
        assert rs["RB_TorqueReq_R_Left"] == -fs["RB_TorqueReq_F_Left"]  # mirrored on the wire too
        assert fs["RB_TorqueReq_F_Left"] == fs["RB_TorqueReq_F_Right"]
    # Eq. (28): -300 kg * 0.5 m/s^2 * 0.364 m / 2 = -27.3 Nm per front motor (0.1 Nm LSB)
    assert active[-2]["RB_TorqueReq_F_Left"] in (pytest.approx(-27.3, abs=0.051),
                                                pytest.approx(-26.754, abs=0.051))
    # last frame: zero torque, Enable off
    assert front[-1] == {"RB_TorqueReq_F_Enable": 0, "RB_TorqueReq_F_Left": 0.0, "RB_TorqueReq_F_Right": 0.0}
    status = [d.signals for fid, d in frames if fid == 0x200]
    assert len(status) == pytest.approx(n * 2 / 20, abs=1)  # every 20 ms of simulated time
    assert status[-1]["RB_Status_State"] == 2 and status[-1]["RB_Status_Kp"] == 300.0
    diag = [d for fid, d in frames if fid in (0x210, 0x211, 0x212)]
    # cycles run at t = 2 .. 600 ms: diag frames at 2, 100, 200, ..., 600 ms
    assert len(diag) == 3 * (1 + n * 2 // 100)
    assert all(d.ok for _, d in frames)
    assert snap["state"] == "ACTIVE" and snap["cycles"] == n
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_rejections_are_counted_and_reported():
    ctrl_bus, plant_bus = buses()
    plant = Plant(plant_bus)
    plant.tick(0.1)
    plant.bus.send(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False))  # unknown
    plant.bus.send(can.Message(arbitration_id=0x0A0, data=b"\x00" * 3, is_extended_id=False))  # DLC
    bad = bytearray(plant.codec.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.1,
                                                   "RB_IMU_PitchRate": 0.0}))
    bad[0] ^= 0xFF
    plant.send("RB_IMU", {}, data=bytes(bad))  # CRC
    plant.send("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": float("nan"), "RB_IMU_PitchRate": 0.0})
    clock = FakeClock()
    with Runner(ctrl_bus, default_cal(), trigger="timer", clock_ns=clock, sleep_s=clock.sleep) as r:
        r.run(max_cycles=1)  # timer mode: one cycle drains all of them (latest IMU frame wins)
        snap = r.snapshot()
    assert snap["RB_DiagRejects2_UnknownId"] == 1
    assert snap["RB_DiagRejects2_Dlc"] == 1
    # the last IMU frame of the cycle (SNA) is the one the core judged
    assert snap["RB_DiagRejects2_Sna"] == 1
    frames = received(plant_bus)
    d2 = [d.signals for fid, d in frames if fid == 0x212][-1]
    assert d2["RB_DiagRejects2_UnknownId"] == 1 and d2["RB_DiagRejects2_Dlc"] == 1
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_crc_rejection_counted():
    ctrl_bus, plant_bus = buses()
    plant = Plant(plant_bus)
    bad = bytearray(plant.codec.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.1,
                                                   "RB_IMU_PitchRate": 0.0}))
    bad[0] ^= 0xFF
    plant.send("RB_IMU", {}, data=bytes(bad))
    with Runner(ctrl_bus, default_cal(), lockstep=True, clock_ns=FakeClock(), sleep_s=lambda s: None) as r:
        snap = r.run(max_cycles=1)
    assert snap["RB_DiagRejects_Crc"] == 1
    ctrl_bus.shutdown()
    plant_bus.shutdown()


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_zero_torque_on_exception_exit(exc):
    ctrl_bus, plant_bus = buses()
    with pytest.raises(type(exc)):
        with Runner(ctrl_bus, default_cal(), clock_ns=FakeClock(), sleep_s=lambda s: None):
            raise exc
    front, rear = torque_frames(received(plant_bus))
    assert front == [{"RB_TorqueReq_F_Enable": 0, "RB_TorqueReq_F_Left": 0.0, "RB_TorqueReq_F_Right": 0.0}]
    assert rear == [{"RB_TorqueReq_R_Enable": 0, "RB_TorqueReq_R_Left": 0.0, "RB_TorqueReq_R_Right": 0.0}]
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_zero_torque_when_the_loop_itself_fails():
    ctrl_bus, plant_bus = buses()

    class Boom(Exception):
        pass

    calls = {"n": 0}

    def sleep(_s):
        calls["n"] += 1
        if calls["n"] == 5:
            raise Boom()

    clock = FakeClock()

    def sleeper(s):
        clock.sleep(s)
        sleep(s)

    with pytest.raises(Boom):
        with Runner(ctrl_bus, default_cal(), trigger="timer", clock_ns=clock, sleep_s=sleeper) as r:
            r.run()
    front, _ = torque_frames(received(plant_bus))
    assert len(front) == 5 and front[-1]["RB_TorqueReq_F_Enable"] == 0 and front[-1]["RB_TorqueReq_F_Left"] == 0.0
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_timer_uses_absolute_deadlines_and_counts_overruns():
    ctrl_bus, plant_bus = buses()
    period = 2_000_000
    # sleep call 10 oversleeps by 2.5 periods (an overrun), call 20 by half a period (late only)
    clock = FakeClock({10: 5_000_000, 20: 1_000_000})
    start = clock.t
    seen = []
    with Runner(ctrl_bus, default_cal(), trigger="timer", clock_ns=clock, sleep_s=clock.sleep) as r:
        orig = r.cycle

        def spy(now_ns, lateness_ns=0):
            seen.append((now_ns, lateness_ns))
            return orig(now_ns, lateness_ns)

        r.cycle = spy
        r.run(max_cycles=40)
        snap = r.snapshot()
    assert snap["RB_DiagTiming_Overruns"] == 1
    # every cycle runs at a deadline start + k*period: no drift from the late wake-ups
    ks = [(t - start) / period for t, _ in seen]
    assert all(k == int(k) for k in ks)
    # the overrun skipped the missed deadlines: one gap of 3 periods after it, otherwise 1
    gaps = [b - a for a, b in zip(ks, ks[1:])]
    assert sorted(set(gaps)) == [1, 3] and gaps.count(3) == 1
    assert max(lat for _, lat in seen) == 5_000_000
    assert snap["RB_DiagTiming_LatenessMax"] == 5000
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def _silent_bus(clock, sender, first_frames=()):
    class SilentBus:
        """recv() returns ``first_frames``, then waits out its timeout on the fake clock."""

        def __init__(self):
            self.pending = list(first_frames)

        def recv(self, timeout=None):
            if self.pending:
                return self.pending.pop(0)
            clock.t += int(round((timeout or 0) * 1e9))
            return None

        def send(self, msg, timeout=None):
            sender.send(msg)

    return SilentBus()


def test_lockstep_never_steps_without_the_plant_and_fails_when_it_is_gone():
    # One IMU frame, then silence: the runner must not step on its own (that made lockstep runs
    # differ under load); after the peer timeout it ends the run with a clear error instead.
    ctrl_bus, plant_bus = buses()
    cal = default_cal()
    clock = FakeClock()
    from rideblend_dbc.codec import Codec

    imu = can.Message(arbitration_id=0x0A0, is_extended_id=False, data=Codec().encode(
        "RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.1, "RB_IMU_PitchRate": 0.0}))
    with Runner(_silent_bus(clock, ctrl_bus, [imu]), cal, lockstep=True, clock_ns=clock, sleep_s=clock.sleep,
                peer_timeout_s=3.0) as r:
        t0 = clock.t
        with pytest.raises(LockstepError, match="no RB_IMU frame for 3 s after cycle 1"):
            r.run(max_cycles=20)
        assert r.snapshot()["cycles"] == 1
        assert clock.t - t0 >= 3_000_000_000  # it waited the whole peer timeout first
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_lockstep_waits_for_the_plant_before_the_first_step():
    # Until the first RB_IMU frame the plant has not started: stepping on the guard then would add
    # a start-up-dependent number of cycles and make lockstep runs irreproducible.
    ctrl_bus, plant_bus = buses()
    clock = FakeClock()
    with Runner(_silent_bus(clock, ctrl_bus), default_cal(), lockstep=True, clock_ns=clock, sleep_s=clock.sleep) as r:
        r.run(duration_s=5.0)
        assert r.snapshot()["cycles"] == 0
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_only_allowed_ids_are_sent():
    ctrl_bus, plant_bus = buses()
    with Runner(ctrl_bus, default_cal(), trigger="timer", clock_ns=FakeClock(), sleep_s=lambda s: None) as r:
        r._ids["RB_Status"] = 0x0A0  # corrupt the table: the allow-list must stop the frame
        r.run(max_cycles=3)
        assert r.tx_blocked >= 1
    ids = {fid for fid, _ in received(plant_bus)}
    assert 0x0A0 not in ids and ids <= {0x0B0, 0x0B1, 0x200, 0x210, 0x211, 0x212, 0x213}
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def _imu_msg(counter_codec):
    return can.Message(arbitration_id=0x0A0, is_extended_id=False, data=counter_codec.encode(
        "RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.1, "RB_IMU_PitchRate": 0.0}))


def test_imu_trigger_runs_one_cycle_per_frame_at_once():
    ctrl_bus, plant_bus = buses()
    clock = FakeClock()
    from rideblend_dbc.codec import Codec

    codec = Codec()
    t0 = clock.t
    # an IMU frame every 2 ms, 0.3 ms after the start: (arrival time, frame)
    frames = [(t0 + 300_000 + i * 2_000_000, _imu_msg(codec)) for i in range(5)]
    sent_at = []

    class Bus:
        def recv(self, timeout=None):
            limit = clock.t + int(round((timeout or 0) * 1e9))
            if frames and frames[0][0] <= limit:
                arrival, msg = frames.pop(0)
                clock.t = max(clock.t, arrival)
                return msg
            clock.t = limit
            return None

        def send(self, msg, timeout=None):
            sent_at.append((clock.t, msg.arbitration_id))

    with Runner(Bus(), default_cal(), trigger="imu", clock_ns=clock, sleep_s=clock.sleep) as r:
        r.run(max_cycles=5)
        snap = r.snapshot()
    assert snap["cycles"] == 5 and snap["watchdog_cycles"] == 0
    # each torque request leaves at the instant of its IMU frame (the fake clock does not move)
    tq_times = [t for t, fid in sent_at if fid == 0x0B0][:5]
    assert tq_times == [t0 + 300_000 + i * 2_000_000 for i in range(5)]
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_imu_trigger_watchdog_keeps_the_cadence_when_the_imu_is_silent():
    ctrl_bus, plant_bus = buses()
    clock = FakeClock()
    cal = default_cal()
    period = int(cal.control.period_ms * 1e6)
    with Runner(_silent_bus(clock, ctrl_bus), cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep) as r:
        r.run(max_cycles=10)
        snap = r.snapshot()
    assert snap["cycles"] == 10 and snap["watchdog_cycles"] == 10
    assert snap["RB_DiagRejects_Timeout"] >= 1  # the core saw the IMU timeout
    # watchdog cycles on absolute deadlines: 1.5 T, then every T
    t_start = 1_000_000_000  # FakeClock's origin
    assert clock.t - t_start == pytest.approx(period * 1.5 + 9 * period, abs=period)
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def test_unknown_trigger_is_rejected():
    with pytest.raises(ValueError, match="trigger"):
        Runner(None, default_cal(), trigger="sometimes")


def test_the_trigger_default_is_one_constant_for_the_class_and_the_cli():
    import inspect

    from firmware_py.runner import DEFAULT_TRIGGER, TRIGGERS
    from rideblend import cli

    assert DEFAULT_TRIGGER in TRIGGERS
    assert inspect.signature(Runner).parameters["trigger"].default == DEFAULT_TRIGGER
    assert cli.build_parser().parse_args(["controller"]).trigger == DEFAULT_TRIGGER


class ScriptedPlant:
    """A bus whose plant side is simulated on the fake clock: RB_IMU every 2 ms (speed every 10 ms,
    inverter status every 20 ms reporting the torque last requested of each motor), each frame stamped
    with the wall-clock time it was put on the bus. ``stall(at_ns, for_ns)``: the controller process is
    stopped from ``at_ns`` for ``for_ns`` (the plant keeps sending; the backlog waits in the queue).

    Options (attributes, set before the run): ``latency_ns``, frames delivered that long after their
    bus time; ``imu_off_ns``, the IMU silent from then (the other frames go on); ``imu_status_from``
    (t_ns, status), the IMU's status from then; ``ts_mode`` "bus" | "zero" | "nan", the timestamps
    the frames carry; ``inverters_idle`` (from_ns, to_ns), the inverters report 0 Nm then (they
    dropped a request that timed out). :meth:`sent_at` is a frame's bus time."""

    WALL0_S = 1_700_000_000.0
    latency_ns = 0
    imu_off_ns: int | None = None
    imu_status_from: tuple[int, int] | None = None
    ts_mode = "bus"
    inverters_idle: tuple[int, int] | None = None

    def __init__(self, clock, t_end_ns: int) -> None:
        from rideblend_dbc.codec import Codec

        self.clock = clock
        self.codec = Codec()
        self.t0 = clock.t
        self.t_end = t_end_ns
        self.n = 0  # plant frames generated so far (by period)
        self.queue: list[tuple[int, can.Message]] = []
        self.front_nm = 0.0
        self.sent: list[tuple[int, dict]] = []  # (time, RB_TorqueReq_F signals)
        self._stall: tuple[int, int] | None = None
        self._bus_time: dict[int, int] = {}  # id(message) -> the time it was put on the bus

    def wall_s(self) -> float:
        return self.WALL0_S + (self.clock.t - self.t0) * 1e-9

    def stall(self, at_ns: int, for_ns: int) -> None:
        self._stall = (at_ns, for_ns)

    def sent_at(self, msg) -> int | None:
        """The fake-clock time *msg* was put on the bus (None: not one of ours)."""
        return self._bus_time.get(id(msg))

    def _generate_until(self, t_ns: int) -> None:
        while self.t0 + self.n * 2_000_000 <= min(t_ns, self.t_end):
            t = self.t0 + self.n * 2_000_000
            ts = {"bus": self.WALL0_S + (t - self.t0) * 1e-9, "zero": 0.0, "nan": math.nan}[self.ts_mode]
            frames = []
            if self.n % 5 == 0:
                frames.append(("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0}))
            if self.n % 10 == 0:
                idle = self.inverters_idle is not None and self.inverters_idle[0] <= t < self.inverters_idle[1]
                for w in ("FL", "FR", "RL", "RR"):
                    m = f"INV_{w}_Status"
                    act = 0.0 if idle else (self.front_nm if w[0] == "F" else -self.front_nm)
                    frames.append((m, {f"{m}_State": 2, f"{m}_TqActual": act, f"{m}_TqAvail": 1500.0,
                                       f"{m}_Temp": 40.0, f"{m}_Faults": 0}))
            if self.imu_off_ns is None or t < self.imu_off_ns:
                status = 0 if self.imu_status_from is None or t < self.imu_status_from[0] else self.imu_status_from[1]
                frames.append(("RB_IMU", {"RB_IMU_Status": status, "RB_IMU_ZbDdot": -2.0 + 0.01 * math.sin(self.n),
                                          "RB_IMU_PitchRate": 0.0}))
            for name, sig in frames:
                msg = can.Message(arbitration_id=self.codec.spec(name).frame_id, timestamp=ts,
                                  data=self.codec.encode(name, sig), is_extended_id=False)
                self._bus_time[id(msg)] = t
                self.queue.append((t + self.latency_ns, msg))
            self.n += 1

    def recv(self, timeout=None):
        clock = self.clock
        if self._stall and clock.t >= self._stall[0]:
            clock.t += self._stall[1]  # SIGSTOP ... SIGCONT: time passed, the queue filled up
            self._stall = None
        limit = clock.t + int(round((timeout or 0) * 1e9))
        self._generate_until(limit)
        if self.queue and self.queue[0][0] <= limit:
            t, msg = self.queue.pop(0)
            clock.t = max(clock.t, t)
            return msg
        clock.t = limit
        return None

    def send(self, msg, timeout=None):
        if msg.arbitration_id == 0x0B0:
            s = CODEC.decode(msg.arbitration_id, msg.data).signals
            self.front_nm = s["RB_TorqueReq_F_Left"]
            self.sent.append((self.clock.t, s))


@pytest.mark.parametrize("trigger", ["imu", "timer"])
def test_after_a_stall_the_backlog_is_discarded_and_nothing_is_enabled_before_the_recovery_window(trigger):
    # The issue: SIGSTOP the controller 0.5 s, SIGCONT: it was still ACTIVE and within 3.5 ms sent 8
    # Enable=1 frames (up to -515 Nm) computed from IMU samples 0.48-0.50 s old. On the timer the first
    # cycle after the stop runs at its missed deadline, where the core cannot see the IMU timeout yet:
    # it sent one Enable = 1 frame with the torque held from before the stop, until its send was judged
    # by the cycle's time too.
    clock = FakeClock()
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    plant = ScriptedPlant(clock, t_end_ns=clock.t + 2_000_000_000)
    stall_at = clock.t + 1_000_000_000
    plant.stall(stall_at, 500_000_000)
    with Runner(plant, cal, trigger=trigger, clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.9)
        snap = r.snapshot()
    before = [(t, s) for t, s in plant.sent if t < stall_at]
    after = [(t, s) for t, s in plant.sent if t >= stall_at + 500_000_000]
    assert before[-1][1]["RB_TorqueReq_F_Enable"] == 1 and abs(before[-1][1]["RB_TorqueReq_F_Left"]) > 100.0
    # the first request after SIGCONT already says Enable = 0, zero torque: the timeout came first
    t_first, first = after[0]
    assert first["RB_TorqueReq_F_Enable"] == 0 and first["RB_TorqueReq_F_Left"] == 0.0
    # the backlog (frames 0.5 s old) was discarded, not replayed
    assert snap["RB_DiagRejects3_Stale"] >= 200
    enabled = [t for t, s in after if s["RB_TorqueReq_F_Enable"] == 1]
    assert enabled, "it never re-armed on fresh data"
    # re-armed only after the full recovery window of fresh data
    assert enabled[0] - t_first >= cal.monitor.recovery_ms * 1e6
    assert all(s["RB_TorqueReq_F_Left"] == 0.0 for t, s in after if t < enabled[0])


def test_a_cycle_stalled_between_its_data_and_its_send_sends_zero_torque(monkeypatch):
    # the attack test found it: a controller stopped inside its step sent, after SIGCONT, the request it
    # had computed before the stop (Enable = 1, fresh on the bus)
    from firmware_py import core as core_mod

    clock = FakeClock()
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    plant = ScriptedPlant(clock, t_end_ns=clock.t + 2_000_000_000)
    real_step = core_mod.step
    stall = {"at": clock.t + 1_000_000_000, "done": False}

    def step(state, inp, now_ns):
        out = real_step(state, inp, now_ns)
        if not stall["done"] and clock.t >= stall["at"]:
            stall["done"] = True
            clock.t += 20_000_000  # stopped for 20 ms right after computing, before sending
        return out

    monkeypatch.setattr(core_mod, "step", step)
    with Runner(plant, cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.2)
        snap = r.snapshot()
    assert snap["tx_stale"] == 2  # the cycle's front and rear request
    stalled = [s for t, s in plant.sent if stall["at"] + 20_000_000 <= t < stall["at"] + 21_000_000]
    assert stalled and stalled[0]["RB_TorqueReq_F_Enable"] == 0 and stalled[0]["RB_TorqueReq_F_Left"] == 0.0
    before = [s for t, s in plant.sent if t < stall["at"]]
    assert before[-1]["RB_TorqueReq_F_Enable"] == 1  # it was actuating just before


def test_a_cycle_stalled_after_taking_its_imu_frame_before_its_step_sends_zero_torque(monkeypatch):
    # CI found it in the attack test: SIGSTOP landed after the IMU frame had been judged fresh but before
    # the cycle began (in the drain of the frames that came with it); after SIGCONT the request computed
    # from the 0.5 s old sample went out with Enable = 1.
    clock = FakeClock()
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    plant = ScriptedPlant(clock, t_end_ns=clock.t + 2_000_000_000)
    stall = {"at": clock.t + 1_000_000_000, "done": False}
    real_drain = Runner._drain

    def drain(self, one_imu_per_cycle=False):
        real_drain(self, one_imu_per_cycle)
        if not stall["done"] and clock.t >= stall["at"] and self.inputs.imu_new:
            stall["done"] = True
            clock.t += 500_000_000  # stopped here, between the fresh IMU frame and the step

    monkeypatch.setattr(Runner, "_drain", drain)
    with Runner(plant, cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.9)
    assert stall["done"]
    before = [s for t, s in plant.sent if t < stall["at"]]
    assert before[-1]["RB_TorqueReq_F_Enable"] == 1  # it was actuating just before
    after = [(t, s) for t, s in plant.sent if t >= stall["at"] + 500_000_000]
    assert after[0][1]["RB_TorqueReq_F_Enable"] == 0 and after[0][1]["RB_TorqueReq_F_Left"] == 0.0, after[0]


def test_a_stall_between_the_two_axles_sends_the_rear_request_as_zero_torque():
    # each axle's frame is judged when it is sent: stopped right after the front frame left, the rear
    # frame computed before the stop must not go out after it
    clock = FakeClock()
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    rear: list[tuple[int, dict]] = []

    class Plant(ScriptedPlant):
        stalled = False

        def send(self, msg, timeout=None):
            super().send(msg, timeout)
            if msg.arbitration_id == CODEC.spec("RB_TorqueReq_R").frame_id:
                rear.append((self.clock.t, CODEC.decode(msg.arbitration_id, msg.data).signals))
            elif (msg.arbitration_id == CODEC.spec("RB_TorqueReq_F").frame_id and not self.stalled
                  and self.clock.t >= self.t0 + 1_000_000_000):
                self.stalled = True
                self.clock.t += 20_000_000  # stopped between the two axles

    plant = Plant(clock, t_end_ns=clock.t + 2_000_000_000)
    with Runner(plant, cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.2)
        snap = r.snapshot()
    assert plant.stalled and snap["tx_stale"] == 1
    t_stop = plant.t0 + 1_000_000_000
    stalled = [s for t, s in rear if t >= t_stop][0]
    assert stalled["RB_TorqueReq_R_Enable"] == 0 and stalled["RB_TorqueReq_R_Left"] == 0.0, stalled
    assert [s for t, s in rear if t < t_stop][-1]["RB_TorqueReq_R_Enable"] == 1

"""The plant shell against hostile and slow peers: frame kinds, lockstep pacing, a dead controller.

No wall clock: a fake monotonic clock and a scripted in-process bus (a peer that answers every
RB_IMU after a given latency, or never).
"""
from collections import deque

import can
import numpy as np
import pytest

from plant_sim import process
from rideblend_dbc.codec import Codec

CODEC = Codec()
ID_IMU = CODEC.spec("RB_IMU").frame_id
ID_F = CODEC.spec("RB_TorqueReq_F").frame_id
ID_R = CODEC.spec("RB_TorqueReq_R").frame_id


def request(axle: str, torque_nm: float, counter: int, enable: int = 1) -> bytes:
    name = f"RB_TorqueReq_{axle}"
    return CODEC.encode(name, {f"{name}_Enable": enable, f"{name}_Left": torque_nm, f"{name}_Right": torque_nm},
                        counter=counter & 0x0F)


class Clock:
    """Fake monotonic ns clock; only the bus's waits advance it."""

    def __init__(self):
        self.t = 10**9

    def now(self):
        return self.t


class ScriptedBus:
    """Bus whose peer answers each RB_IMU with ``answer(step)`` frames after ``latency_ns``.

    ``recv(timeout)`` returns the next frame once it is due; else it advances the clock by the
    wait (up to the frame's due time) and returns None when nothing came.
    """

    def __init__(self, clock, answer, latency_ns=0):
        self.clock, self.answer, self.latency_ns = clock, answer, latency_ns
        self.queue = deque()
        self.sent = []
        self.recv_timeouts = []
        self.imu = 0

    def send(self, msg, timeout=None):
        self.sent.append((msg.arbitration_id, bytes(msg.data)))
        if msg.arbitration_id == ID_IMU:
            for m in self.answer(self.imu):
                self.queue.append((self.clock.t + self.latency_ns, m))
            self.imu += 1

    def recv(self, timeout=None):
        self.recv_timeouts.append(timeout)
        wait_ns = int(round(timeout * 1e9))
        if self.queue:
            due, msg = self.queue[0]
            if due <= self.clock.t + wait_ns:
                self.clock.t = max(self.clock.t, due)
                self.queue.popleft()
                return msg
        self.clock.t += wait_ns
        return None


def good_pair(step, torque_nm=20.0):
    return [can.Message(arbitration_id=ID_F, data=request("F", torque_nm, step), is_extended_id=False),
            can.Message(arbitration_id=ID_R, data=request("R", -torque_nm, step), is_extended_id=False)]


def hostile(step, torque_nm=1500.0):
    """Every frame that is not a request, each carrying a 1500 N m request with a valid CRC."""
    f, r = request("F", torque_nm, step), request("R", torque_nm, step)
    return [
        can.Message(arbitration_id=ID_F, data=f, is_extended_id=False, is_fd=True),
        can.Message(arbitration_id=ID_R, data=r, is_extended_id=False, is_fd=True, bitrate_switch=True),
        can.Message(arbitration_id=ID_F, data=f, is_extended_id=False, is_error_frame=True),
        can.Message(arbitration_id=0, data=b"", is_extended_id=False, is_error_frame=True),
        can.Message(arbitration_id=ID_R, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(arbitration_id=ID_F, data=f, is_extended_id=True),
        can.Message(arbitration_id=ID_R, data=r, is_extended_id=True),
    ]


def make(opts, bus, clock):
    plant = process.make_plant(opts)
    return process.PlantProcess(plant, bus, opts, clock_ns=clock.now, sleep_s=lambda s: None)


def test_only_classic_data_frames_of_the_dbc_length_are_requests():
    clock = Clock()
    opts = process.PlantOptions(mode="realtime", seconds=0.1, seed=1)
    proc = make(opts, ScriptedBus(clock, lambda n: []), clock)
    for step in range(5):
        for m in hostile(step):
            assert proc.handle(m) is False
        proc.plant.step()
    assert proc.ignored_frames == {"error": 10, "remote": 5, "fd": 10, "extended": 10}
    assert proc.frames_received == 0 and not proc._got_f and not proc._got_r
    for inv in proc.plant.inverters:
        assert inv.accepted == 0 and inv.last_accept_ns is None and inv.torque_nm == 0.0
    # a request ID's frame of the wrong length: judged by the inverters (dlc), never a pace
    short = can.Message(arbitration_id=ID_F, data=request("F", 1500.0, 5)[:-1], is_extended_id=False)
    assert proc.handle(short) is False
    assert [i.rejected["dlc"] for i in proc.plant.inverters] == [1, 1, 0, 0]
    # and the one kind that is a request
    assert all(proc.handle(m) for m in good_pair(6))
    assert all(i.accepted == 1 for i in proc.plant.inverters)
    s = proc.summary()
    assert s["ignored_frames"] == proc.ignored_frames and s["rejected"]["dlc"] == 2


@pytest.mark.parametrize("latency_ms", [0.0, 1500.0])
def test_lockstep_waits_for_the_reply_however_slow_and_is_deterministic(latency_ms):
    # 1.5 s per reply: far beyond the old 200 ms timeout that stepped on without the requests.
    # The frames the plant sends (RB_IMU ...) do not depend on the peer's latency at all.
    runs = []
    for lat in (0.0, latency_ms):
        clock = Clock()
        bus = ScriptedBus(clock, lambda n: [*hostile(n), *good_pair(n, 50.0)], latency_ns=int(lat * 1e6))
        proc = make(process.PlantOptions(mode="lockstep", seconds=0.05, seed=3), bus, clock)
        s = proc.run()
        assert s["steps"] == 25 and s["lockstep_timeouts"] == 0 and s["error"] is None and s["completed"]
        assert s["accepted"] == 4 * 25 and sum(s["rejected"].values()) == 0
        assert s["ignored_frames"] == {"error": 50, "remote": 25, "fd": 50, "extended": 50}
        assert max(bus.recv_timeouts) <= process.STOP_POLL_S  # a stop request is seen within 0.1 s
        assert s["lockstep_wait_us"]["max"] == pytest.approx(lat * 1e3)  # the peer's latency, measured
        runs.append(bus.sent)
    assert runs[0] == runs[1]


def test_non_request_frames_never_pace_lockstep():
    clock = Clock()
    bus = ScriptedBus(clock, hostile)
    opts = process.PlantOptions(mode="lockstep", seconds=0.01, seed=1, lockstep_timeout_ms=50.0,
                                on_lockstep_timeout="step")
    proc = make(opts, bus, clock)
    t0 = clock.t
    s = proc.run()
    # each of the 5 steps waited the whole timeout: the hostile frames did not end the wait
    assert s["steps"] == 5 and s["lockstep_timeouts"] == 5 and s["accepted"] == 0
    assert clock.t - t0 == 5 * 50_000_000
    assert s["max_abs_torque_nm"] == 0.0 and s["error"] is None


@pytest.mark.parametrize("answer,missing", [
    (lambda n: good_pair(n) if n < 3 else [], "no RB_TorqueReq_F and RB_TorqueReq_R"),
    (lambda n: good_pair(n) if n < 3 else good_pair(n)[:1], "no RB_TorqueReq_R within"),
])
def test_dead_controller_fails_the_run_with_record_and_summary(tmp_path, answer, missing):
    clock = Clock()
    bus = ScriptedBus(clock, answer)
    rec = tmp_path / "rec.npz"
    proc = make(process.PlantOptions(mode="lockstep", seconds=1.0, seed=1, record=str(rec)), bus, clock)
    t0 = clock.t
    s = proc.run()
    assert s["steps"] == 3 and s["lockstep_timeouts"] == 1 and not s["completed"]
    assert missing in s["error"] and "step 3 (t = 0.006 s)" in s["error"] and "\n" not in s["error"]
    # it waited the whole default timeout (5 s on the fake clock), in slices of at most STOP_POLL_S
    assert clock.t - t0 == pytest.approx(process.LOCKSTEP_TIMEOUT_MS_DEFAULT * 1e6, abs=1)
    assert max(bus.recv_timeouts) <= process.STOP_POLL_S
    data = dict(np.load(rec))
    assert data["t_s"].size == 3 and not bool(data["completed"]) and str(data["error"]) == s["error"]


def test_stop_request_during_the_lockstep_wait_is_no_timeout():
    clock = Clock()
    calls = []

    class StoppingBus(ScriptedBus):
        def recv(self, timeout=None):
            calls.append(timeout)
            if len(calls) == 3:
                proc.stop_requested = True  # SIGTERM arrives while waiting
            return super().recv(timeout)

    bus = StoppingBus(clock, lambda n: [])
    proc = make(process.PlantOptions(mode="lockstep", seconds=1.0, seed=1), bus, clock)
    s = proc.run()
    assert s["steps"] == 0 and s["lockstep_timeouts"] == 0 and s["error"] is None and not s["completed"]
    assert len(calls) == 3


def test_bad_on_lockstep_timeout_is_a_clear_error():
    with pytest.raises(ValueError, match="--on-lockstep-timeout: expected one of fail, step, got 'skip'"):
        process.make_plant(process.PlantOptions(mode="lockstep", on_lockstep_timeout="skip"))


def test_the_issues_attack_through_the_shell_is_a_conflict_on_the_bus(tmp_path):
    # a fourth node answers every RB_IMU right after the controller: RB_TorqueReq_F/R with a
    # valid CRC, counter = controller's + 1, 1500 N m, the same sign front and rear
    def answer(n):
        intruder = [can.Message(arbitration_id=fid, data=request(axle, 1500.0, n + 1), is_extended_id=False)
                    for fid, axle in ((ID_F, "F"), (ID_R, "R"))]
        return [*good_pair(n, 20.0), *(intruder if n >= 50 else [])]

    clock = Clock()
    bus = ScriptedBus(clock, answer)
    rec = tmp_path / "attack.npz"
    proc = make(process.PlantOptions(mode="lockstep", seconds=0.4, seed=2, record=str(rec)), bus, clock)
    s = proc.run()
    assert s["completed"] and s["sender_conflicts"] == {"FL": 1, "FR": 1, "RL": 1, "RR": 1}
    cfg = proc.plant.cfg
    # one period of the intruder's request at most (rate limited), never 1500 N m
    assert s["max_abs_torque_nm"] <= 20.0 + cfg.inverter.rate_limit_nm_per_s * cfg.sim.period_s
    data = dict(np.load(rec))
    # Lockstep steps on the controller's pair; the intruder's pair behind it is read in the next
    # step's wait (and paces it: valid data frames), so step 51 uses the intruder's request and
    # the controller's next frame (a repeat with other data) reveals the conflict in step 52.
    state = data["inverter_state"]
    first = int(np.argmax((state == 4).all(axis=1)))
    assert (state[:first] == 2).all() and first == 52
    assert (state[first:] == 4).all() and (data["inverter_faults"][first:] & (1 << 5)).all()
    # the status frames on the bus say so: FAULT with the sender-conflict bit
    sent = [CODEC.decode(fid, d) for fid, d in bus.sent if fid == CODEC.spec("INV_FL_Status").frame_id]
    assert sent[-1].signals["INV_FL_Status_State"] == 4 and sent[-1].signals["INV_FL_Status_Faults"] & (1 << 5)


def test_a_request_whose_dlc_field_is_not_the_dbcs_never_reaches_the_inverters():
    # the review's phase 5: a valid 1500 N m payload of the DBC's length, but the DLC field says
    # 8; and the DLC field right but the data one byte short or long. Each is counted as dlc by
    # both inverters of its axle and never decoded (accepted stays 0, no counter is tracked)
    clock = Clock()
    proc = make(process.PlantOptions(mode="realtime", seconds=0.1, seed=1), ScriptedBus(clock, lambda n: []), clock)
    dbc_dlc = CODEC.spec("RB_TorqueReq_F").dlc
    good = request("F", 1500.0, 1)
    assert len(good) == dbc_dlc != 8
    bad = [can.Message(arbitration_id=ID_F, data=good, dlc=8, is_extended_id=False, check=False),
           can.Message(arbitration_id=ID_F, data=good, dlc=dbc_dlc - 1, is_extended_id=False, check=False),
           can.Message(arbitration_id=ID_F, data=good + b"\0", is_extended_id=False)]
    for m in bad:
        assert proc.handle(m) is False
    fl, fr, rl, rr = proc.plant.inverters
    assert [i.rejected["dlc"] for i in proc.plant.inverters] == [3, 3, 0, 0]
    assert fl.accepted == fr.accepted == 0 and fl.prev_counter is None and not proc._got_f
    # the same payload with the right DLC field is a request
    assert proc.handle(can.Message(arbitration_id=ID_F, data=good, is_extended_id=False))
    assert fl.accepted == fr.accepted == 1


class Wall:
    """Fake time.time() for the age of a bus timestamp."""

    def __init__(self, t_s):
        self.t_s = t_s

    def __call__(self):
        return self.t_s


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_a_request_older_than_the_request_timeout_is_not_used_in_realtime(mode):
    clock, wall = Clock(), Wall(1.7e9)
    opts = process.PlantOptions(mode=mode, seconds=0.1, seed=1)
    plant = process.make_plant(opts)
    proc = process.PlantProcess(plant, ScriptedBus(clock, lambda n: []), opts, clock_ns=clock.now,
                                sleep_s=lambda s: None, wall_s=wall)
    timeout_s = plant.cfg.inverter.request_timeout_ms * 1e-3
    fl = plant.inverters[0]

    def req(counter, age_s, torque_nm=-255.0):
        ts = 0.0 if age_s is None else wall.t_s - age_s
        return can.Message(arbitration_id=ID_F, data=request("F", torque_nm, counter), is_extended_id=False,
                           timestamp=ts)

    # held in a stalled broker for 2 s (the review), and just beyond the timeout (0.5 ms over:
    # the check is strict, floats of this size resolve ~1e-7 s)
    old = [req(1, 2.0), req(2, timeout_s + 5e-4)]
    used = [proc.handle(m) for m in old]
    if mode == "realtime":
        assert used == [False, False] and proc.stale_requests == 2 and fl.accepted == 0
        assert fl.last_valid_ns is None and fl.last_accept_ns is None  # never a valid request
        assert fl.prev_counter == 2  # but its counter is tracked (no gap in the sequence)
    else:  # simulated time: the wall-clock age means nothing
        assert used == [True, True] and proc.stale_requests == 0 and fl.accepted == 2
    # fresh enough (just inside the timeout), and no timestamp at all (0.0: not judged)
    n0 = fl.accepted
    assert proc.handle(req(3, timeout_s - 5e-4)) and proc.handle(req(4, None))
    assert fl.accepted == n0 + 2
    assert proc.summary()["stale_requests"] == proc.stale_requests


def test_a_stalled_plant_drops_the_old_requests_of_its_backlog_without_a_false_conflict():
    """Realtime, the plant stalls 40 ms (its process was not scheduled): 20 requests wait, stamped
    2 ms apart. Those older than request_timeout_ms are not used, the fresh ones are, and the
    sequence the inverters see has no gap, so the controller alone is no sender conflict."""
    clock, wall = Clock(), Wall(1.7e9)
    opts = process.PlantOptions(mode="realtime", seconds=1.0, seed=1)
    plant = process.make_plant(opts)
    proc = process.PlantProcess(plant, ScriptedBus(clock, lambda n: []), opts, clock_ns=clock.now,
                                sleep_s=lambda s: None, wall_s=wall)
    period_s = plant.cfg.sim.period_s
    timeout_s = plant.cfg.inverter.request_timeout_ms * 1e-3

    def pair(counter, ts):
        return [can.Message(arbitration_id=fid, data=request(ax, 30.0, counter), is_extended_id=False, timestamp=ts)
                for fid, ax in ((ID_F, "F"), (ID_R, "R"))]

    counter = 0
    for _ in range(20):  # on time: each pair taken 0.3 ms after it was on the bus
        for m in pair(counter, wall.t_s):
            wall.t_s += 3e-4
            assert proc.handle(m)
        counter += 1
        plant.step()
        wall.t_s += period_s - 6e-4
    stamps = [wall.t_s + k * period_s for k in range(20)]  # the backlog of a 40 ms stall
    wall.t_s = stamps[-1] + 5e-4
    used = [proc.handle(m) for k, ts in enumerate(stamps) for m in pair(counter + k, ts)]
    plant.step()
    n_old = sum(wall.t_s - ts > timeout_s for ts in stamps)
    assert n_old >= 14 and proc.stale_requests == 2 * n_old
    assert used == [False] * (2 * n_old) + [True] * (2 * (20 - n_old))
    assert all(inv.conflicts == 0 and inv.rejected["counter"] == 0 for inv in plant.inverters)
    assert all(inv.accepted == 20 + 20 - n_old for inv in plant.inverters)

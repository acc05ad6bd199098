"""Stalls of the controller process at any point of its cycle, injected on a fake clock (no sleeps).

The invariant (:func:`violations`): no RB_TorqueReq frame that asks for torque (Enable = 1 or nonzero
torque) leaves computed from an RB_IMU sample whose bus timestamp is older than
``monitor.imu_timeout_ms`` when it is sent, except the withdrawal ramp after an IMU timeout -- after
one long stop anywhere, after stops each shorter than the timeout, during an IMU dropout
(firmware_py/runner.py, module docstring). The clock here stands still while the process works;
tests/test_firmware_runner_timing.py adds bus latency and processing time. These tests came from a
review that attacked the first form of the rules: it judged the request from the cycle alone, so a
sample held through a dropout, or one taken off the bus already 8 ms old, could add its age to a stop's.
"""
from __future__ import annotations

import pytest

from firmware_py import core as core_mod
from firmware_py.runner import Runner
from test_firmware_runner import CODEC, FakeClock, ScriptedPlant
from test_firmware_support import cal_with

#: the bound of the invariant: the IMU timeout of the calibration the runs use
TIMEOUT_NS = int(round(cal_with(gain=dict(mode="fixed", kp_initial=300.0)).monitor.imu_timeout_ms * 1e6))
F_ID = CODEC.spec("RB_TorqueReq_F").frame_id
R_ID = CODEC.spec("RB_TorqueReq_R").frame_id
IMU_ID = CODEC.spec("RB_IMU").frame_id


class StallClock(FakeClock):
    """FakeClock whose every read is also a possible stop point (the stop lands just before the read)."""

    def __init__(self):
        super().__init__()
        self.events = 0
        self.arm_ns = None
        self.stalls = {}   # event index after arming -> ns
        self.log = []

    def point(self, where):
        if self.arm_ns is not None and self.t >= self.arm_ns:
            k = self.events
            self.events += 1
            d = self.stalls.pop(k, 0)
            if d:
                self.log.append((k, where, self.t, d))
                self.t += d

    def __call__(self):
        self.point("clock")
        return self.t


class Plant(ScriptedPlant):
    """ScriptedPlant that records every torque frame with the age of the IMU sample the core used."""

    def __init__(self, clock, t_end_ns):
        super().__init__(clock, t_end_ns)
        self.torque = []  # (t, id, signals, data_age_ns)
        self.used_ts = None
        #: whether the core permitted torque in the step before each torque frame (None: not watched)
        self.permitted: bool | None = None
        self.permitted_at = []  # one per entry of torque

    def wall_s(self):
        self.clock.point("wall")
        return super().wall_s()

    def recv(self, timeout=None):
        self.clock.point("recv")
        return super().recv(timeout)

    def send(self, msg, timeout=None):
        super().send(msg, timeout)
        if msg.arbitration_id in (F_ID, R_ID):
            s = CODEC.decode(msg.arbitration_id, msg.data).signals
            wall = self.WALL0_S + (self.clock.t - self.t0) * 1e-9
            age = None if self.used_ts is None else int(round((wall - self.used_ts) * 1e9))
            self.torque.append((self.clock.t, msg.arbitration_id, s, age))
            self.permitted_at.append(self.permitted)
        self.clock.point("after-send")  # stop after the frame has left


def run(trigger="imu", stalls=None, arm_after_ns=1_000_000_000, duration_s=1.3, cal=None, patch=None):
    clock = StallClock()
    cal = cal or cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    plant = Plant(clock, t_end_ns=clock.t + 3_000_000_000)
    clock.arm_ns = clock.t + arm_after_ns
    clock.stalls = dict(stalls or {})
    state = {"last_imu_ts": None}
    real_ingest = Runner.ingest
    real_step = core_mod.step

    def ingest(self, msg):
        ok = real_ingest(self, msg)
        if ok and msg.arbitration_id == IMU_ID:
            state["last_imu_ts"] = msg.timestamp
        return ok

    def step(st, inp, now_ns):
        r = real_step(st, inp, now_ns)
        if st.monitor.imu_good:  # the sample the law acts on from now on
            plant.used_ts = state["last_imu_ts"]
        plant.permitted = st.monitor.permitted
        clock.point("after-step")
        return r

    snap, _ = run_runner(plant, cal, trigger, clock, duration_s, ((Runner, "ingest", ingest), (core_mod, "step", step)),
                         patch)
    return plant, snap, clock


def run_runner(plant, cal, trigger, clock, duration_s, swaps, patch=None):
    """Run a Runner on *plant* for *duration_s* of the fake *clock*, with each (object, name, value) of
    *swaps* set for the run and restored after it, and *patch(clock, plant)* called first; returns
    (snapshot, runner)."""
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in swaps]
    for obj, name, value in swaps:
        setattr(obj, name, value)
    try:
        if patch:
            patch(clock, plant)
        with Runner(plant, cal, trigger=trigger, clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
            r.run(duration_s=duration_s)
            snap = r.snapshot()
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)
    return snap, r


def strict_violations(recs, limit_ns=TIMEOUT_NS):
    """Of *recs* -- per torque frame (t, id, signals, age of the IMU sample the core used when it was
    sent (None: unknown), whether the core permitted torque in its step) -- the frames that ask for
    torque from a sample older than *limit_ns*, except a withdrawal: while the core no longer permits
    torque, a torque not above the axle's previous frame (the core's rate-limited ramp towards 0 after
    an IMU timeout)."""
    out = []
    prev: dict[int, float] = {}
    for t, fid, s, age, permitted in recs:
        p = "RB_TorqueReq_F_" if fid == F_ID else "RB_TorqueReq_R_"
        tq = abs(s[p + "Left"])
        active = s[p + "Enable"] == 1 or s[p + "Left"] != 0.0 or s[p + "Right"] != 0.0
        withdrawing = not permitted and tq <= prev.get(fid, 0.0)
        if active and age is not None and age > limit_ns and not withdrawing:
            out.append((t, p, s[p + "Enable"], round(s[p + "Left"], 1), age, permitted))
        prev[fid] = tq
    return out


def violations(plant, limit_ns=TIMEOUT_NS):
    """:func:`strict_violations` of the frames *plant* recorded (a frame whose step was not watched
    counts as permitted)."""
    return strict_violations([(*rec, permitted is not False) for rec, permitted in zip(plant.torque, plant.permitted_at)],
                             limit_ns)


@pytest.mark.parametrize("trigger", ["imu", "timer"])
def test_a_sample_held_through_an_imu_dropout_and_a_short_stop_asks_for_no_torque(trigger, monkeypatch):
    # The IMU goes silent (the case the safety layer exists for): the core holds the last sample, Enable = 1,
    # until its own timeout, judged at the cycle time now_ns. One stop of 9 ms (< the timeout, 'starved')
    # right after now_ns was taken (here: at the start of the drain): judged from the cycle alone, a
    # request from a ~18 ms old sample went out with Enable = 1.
    clock = StallClock()
    plant = Plant(clock, t_end_ns=clock.t + 3_000_000_000)
    plant.imu_off_ns = clock.t + 1_000_000_000
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    last = {"ts": None, "t": None}
    real_ingest, real_drain, real_step = Runner.ingest, Runner._drain, core_mod.step
    stall = {"done": False}

    def ingest(self, msg):
        ok = real_ingest(self, msg)
        if ok and msg.arbitration_id == IMU_ID:
            last["ts"], last["t"] = msg.timestamp, clock.t
        return ok

    def drain(self, one_imu_per_cycle=False):
        if (not stall["done"] and clock.t >= plant.imu_off_ns and not self.inputs.imu_new
                and clock.t - last["t"] >= 7_000_000):
            stall["done"] = True
            clock.t += 9_000_000  # stopped 9 ms (shorter than the IMU timeout) at the start of the drain
        return real_drain(self, one_imu_per_cycle)

    def step(st, inp, now_ns):
        plant.used_ts = last["ts"]
        return real_step(st, inp, now_ns)

    monkeypatch.setattr(Runner, "ingest", ingest)
    monkeypatch.setattr(Runner, "_drain", drain)
    monkeypatch.setattr(core_mod, "step", step)
    with Runner(plant, cal, trigger=trigger, clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.1)
    assert stall["done"]
    before = [s for t, fid, s, age in plant.torque if t < plant.imu_off_ns and "RB_TorqueReq_F_Enable" in s]
    assert before[-1]["RB_TorqueReq_F_Enable"] == 1  # it was actuating
    assert violations(plant) == []


@pytest.mark.parametrize("trigger", ["imu", "timer"])
def test_an_imu_dropout_alone_withdraws_torque_by_the_ramp_and_replaces_no_request(trigger):
    # No stall: the core holds the sample until the IMU timeout (from the sample's time on the bus), then
    # ramps towards 0 at the rate limit from what the inverters hold. None of it is withheld.
    clock = StallClock()
    plant = Plant(clock, t_end_ns=clock.t + 3_000_000_000)
    plant.imu_off_ns = clock.t + 1_000_000_000
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    last = {"ts": None}
    real_ingest = Runner.ingest

    def ingest(self, msg):
        ok = real_ingest(self, msg)
        if ok and msg.arbitration_id == IMU_ID:
            last["ts"] = msg.timestamp
            plant.used_ts = msg.timestamp
        return ok

    Runner.ingest = ingest
    try:
        with Runner(plant, cal, trigger=trigger, clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
            r.run(duration_s=1.1)
            snap = r.snapshot()
    finally:
        Runner.ingest = real_ingest
    assert snap["tx_stale"] == 0
    front = [(t, s) for t, fid, s, age in plant.torque if fid == F_ID and t >= plant.imu_off_ns - 2_000_000]
    held = abs(front[0][1]["RB_TorqueReq_F_Left"])
    assert held > 100.0  # it was actuating when the IMU fell silent
    tq = [abs(s["RB_TorqueReq_F_Left"]) for t, s in front]
    step = cal.limits.max_torque_rate_nm_per_s * cal.control.period_s
    assert all(b <= a for a, b in zip(tq, tq[1:]))  # never up again
    assert all(a - b <= step + 0.1 + 1e-9 for a, b in zip(tq, tq[1:]))  # the ramp, no step to 0
    assert tq[-1] == 0.0
    # it lets go within the timeout plus the ramp (from the sample's time on the bus)
    t_zero = next(t for t, s in front if s["RB_TorqueReq_F_Left"] == 0.0)
    assert t_zero - plant.imu_off_ns <= TIMEOUT_NS + (held / step + 2) * 2_000_000
    assert violations(plant) == []


def test_a_frame_8ms_old_when_taken_then_an_8ms_stop_in_the_step_asks_for_no_torque(monkeypatch):
    # Two stops, each shorter than the IMU timeout (a starved process): the first, while the loop waits in
    # _next_msg, leaves 8 ms old frames in the queue (accepted: younger than the timeout by their bus
    # timestamp); the second, right after the step of the cycle that took the oldest IMU frame, is judged
    # only from the moment that frame was taken off the bus (8 ms): the request went out with
    # Enable = 1 from a ~16 ms old sample.
    st = {"stop1": False, "stop2": False}

    def patch(clock, plant):
        real_next, real_step = Runner._next_msg, core_mod.step

        def next_msg(self, timeout_s):
            if (not st["stop1"] and self._held is None and self._data_since_ns is None
                    and clock.t >= plant.t0 + 1_000_000_000):
                st["stop1"] = True
                clock.t += 8_000_000  # stop 1: 8 ms while waiting for the next frame
            return real_next(self, timeout_s)

        def step(s, inp, now_ns):
            r = real_step(s, inp, now_ns)
            if st["stop1"] and not st["stop2"] and inp.imu_new:
                st["stop2"] = True
                clock.t += 8_000_000  # stop 2: 8 ms after the step of the first IMU cycle after stop 1
            return r

        monkeypatch.setattr(Runner, "_next_msg", next_msg)
        monkeypatch.setattr(core_mod, "step", step)

    plant, snap, clock = run("imu", patch=patch, arm_after_ns=10**12, duration_s=1.1)
    assert st["stop1"] and st["stop2"]
    assert violations(plant) == []


def test_one_half_second_stop_anywhere_in_the_loop_asks_for_no_torque_from_old_data():
    # one 0.5 s stop before each of the first 48 clock/wall/recv/send points after t = 0.3 s (more than
    # two cycles: every place in a cycle), once the controller is actuating
    bad = []
    for trigger in ("imu", "timer"):
        for k in range(48):
            plant, snap, clock = run(trigger, {k: 500_000_000}, arm_after_ns=300_000_000, duration_s=0.9)
            assert clock.log, (trigger, k)
            t_stop = clock.log[0][2]
            assert any(s.get("RB_TorqueReq_F_Enable") == 1 for t, fid, s, age in plant.torque if t < t_stop)
            assert any(t > t_stop + 500_000_000 for t, fid, s, age in plant.torque)  # it went on after
            if violations(plant):
                bad.append((trigger, k, clock.log, violations(plant)[:1]))
    assert bad == []


def test_an_unstalled_run_replaces_no_request():
    for trigger in ("imu", "timer"):
        plant, snap, clock = run(trigger, {}, duration_s=1.5)
        assert snap["tx_stale"] == 0
        assert sum(1 for t, fid, s, age in plant.torque if s.get("RB_TorqueReq_F_Enable") == 1) > 500


def _stop_at_cycle_entry(monkeypatch, clock, plant):
    """Stop 0.5 s after the IMU cycle's now_ns was taken (t = clock() in _run_imu), before the step."""
    real_cycle = Runner.cycle
    st = {"done": False}

    def cycle(self, now_ns, lateness_ns=0):
        if not st["done"] and clock.t >= plant.t0 + 1_000_000_000 and self.inputs.imu_new:
            st["done"] = True
            clock.t += 500_000_000
        return real_cycle(self, now_ns, lateness_ns)

    monkeypatch.setattr(Runner, "cycle", cycle)
    return st


def test_stop_between_now_ns_and_the_step_is_caught_on_the_wire(monkeypatch):
    # with the stop *after* the cycle's now_ns was taken the core cannot see it: only the send's check
    # keeps Enable = 1 off the bus
    clock = StallClock()
    plant = Plant(clock, t_end_ns=clock.t + 3_000_000_000)
    st = _stop_at_cycle_entry(monkeypatch, clock, plant)
    with Runner(plant, cal_with(gain=dict(mode="fixed", kp_initial=300.0)), trigger="imu", clock_ns=clock,
                sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.6)
    assert st["done"]
    after = [s for t, fid, s, age in plant.torque if t >= plant.t0 + 1_500_000_000 and "RB_TorqueReq_F_Enable" in s]
    assert after[0]["RB_TorqueReq_F_Enable"] == 0 and after[0]["RB_TorqueReq_F_Left"] == 0.0


def test_after_a_withheld_request_the_command_starts_again_from_the_zero_sent(monkeypatch):
    # A sample taken off the bus 5 ms late, then a 6 ms stop after the core judged it: its request is
    # withheld (5 + 6 ms > the timeout) although the gap between two cycles stays under the timeout, so
    # the limiter does not restart by itself. The next requests must ramp up from the 0 Nm the inverters
    # were sent, not jump back to the torque the core had computed (here the core has timed the IMU out
    # by then: its withdrawal ramp would have started from the withheld torque, up from the 0 sent).
    clock = StallClock()
    plant = Plant(clock, t_end_ns=clock.t + 3_000_000_000)
    cal = cal_with(gain=dict(mode="fixed", kp_initial=2000.0))  # (a torque several rate-limit steps high)
    st = {"late": False, "stop": False}
    real_next, real_cycle = Runner._next_msg, Runner.cycle

    def next_msg(self, timeout_s):
        if not st["late"] and self._held is None and clock.t >= plant.t0 + 1_000_000_000:
            st["late"] = True
            clock.t += 5_000_000  # the frames come 5 ms late
        return real_next(self, timeout_s)

    def cycle(self, now_ns, lateness_ns=0):
        if st["late"] and not st["stop"] and self.inputs.imu_new:
            st["stop"] = True
            clock.t += 6_000_000  # stopped 6 ms after the cycle's time was taken
        return real_cycle(self, now_ns, lateness_ns)

    monkeypatch.setattr(Runner, "_next_msg", next_msg)
    monkeypatch.setattr(Runner, "cycle", cycle)
    with Runner(plant, cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.2)
        snap = r.snapshot()
    assert st["stop"] and snap["tx_stale"] == 2  # that cycle's two requests
    front = [abs(s["RB_TorqueReq_F_Left"]) for t, fid, s, age in plant.torque if fid == F_ID]
    step = cal.limits.max_torque_rate_nm_per_s * cal.control.period_s
    i = next(k for k in range(1, len(front)) if front[k] == 0.0 and front[k - 1] > 3 * step)  # the withheld one
    after = front[i:i + 100]
    assert all(b - a <= step + 0.1 + 1e-9 for a, b in zip(after, after[1:])), after  # up at the rate limit
    assert max(after) > 0.0  # it did take up torque again


def test_a_stop_inside_the_send_itself_is_followed_at_once_by_zero_torque():
    # The one window no check before a send can close: stopped inside the send (here before the frame is
    # written, so it leaves 20 ms late). The runner sees the send took longer than the timeout, counts
    # it and sends 0 Nm for that axle at once; the next step starts from 0.
    clock = StallClock()

    class SlowSend(Plant):
        stopped_at: int | None = None

        def send(self, msg, timeout=None):
            if (self.stopped_at is None and msg.arbitration_id == F_ID and clock.t >= self.t0 + 1_000_000_000
                    and CODEC.decode(F_ID, msg.data).signals["RB_TorqueReq_F_Enable"] == 1):
                self.stopped_at = clock.t
                clock.t += 20_000_000  # stopped inside the send, before the write
            super().send(msg, timeout)

    plant = SlowSend(clock, t_end_ns=clock.t + 3_000_000_000)
    cal = cal_with(gain=dict(mode="fixed", kp_initial=300.0))
    with Runner(plant, cal, trigger="imu", clock_ns=clock, sleep_s=clock.sleep, wall_s=plant.wall_s) as r:
        r.run(duration_s=1.2)
        snap = r.snapshot()
    assert plant.stopped_at is not None and snap["tx_late"] == 1
    front = [(t, s) for t, fid, s, age in plant.torque if fid == F_ID and t >= plant.stopped_at]
    (t_late, late), (t_zero, zero) = front[0], front[1]
    assert late["RB_TorqueReq_F_Enable"] == 1  # the one that left late
    assert t_zero == t_late and zero["RB_TorqueReq_F_Enable"] == 0 and zero["RB_TorqueReq_F_Left"] == 0.0

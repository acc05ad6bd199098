"""The stale-request rules of the runner against a fake clock with bus latency and processing time.

Where tests/test_firmware_runner_stalls.py stops the process at chosen points, these runs also give
the bus a latency and the step a processing time (a real clock moves while the core works), and judge
every torque frame strictly (:func:`strict_violations`): no request for torque from a sample older than
the IMU timeout when sent, except a withdrawal (the core no longer permits, the torque not above the
axle's previous frame). They came from a second review of the rules (firmware_py/runner.py, module
docstring), each reproducing what an earlier form of them got wrong.
"""
from __future__ import annotations

import random

import pytest

from firmware_py import core as core_mod
from firmware_py.runner import Runner
from test_firmware_runner_stalls import (CODEC, F_ID, IMU_ID, R_ID, Plant, StallClock, run_runner, strict_violations,
                                         violations)
from test_firmware_support import cal_with

CAL = cal_with(gain=dict(mode="fixed", kp_initial=2000.0))  # ~726 Nm: several rate-limit steps high
STEP_NM = CAL.limits.max_torque_rate_nm_per_s * CAL.control.period_s  # 200 Nm per cycle
OFF = 1_000_000_000


def run2(trigger="imu", *, latency_ns=0, step_ns=0, imu_off_ns=None, imu_status_from=None, ts_mode="bus",
         duration_s=1.2, cal=None, patch=None, stall=None, kp=300.0):
    """Returns (plant, runner snapshot, records, runner). records: per torque frame
    (t, fid, signals, sample_age_ns at send or None, permitted_at_step)."""
    clock = StallClock()
    cal = cal or cal_with(gain=dict(mode="fixed", kp_initial=kp))
    plant = Plant(clock, t_end_ns=clock.t + 10_000_000_000)
    plant.latency_ns = latency_ns
    plant.ts_mode = ts_mode
    if imu_off_ns is not None:
        plant.imu_off_ns = plant.t0 + imu_off_ns
    if imu_status_from is not None:
        plant.imu_status_from = (plant.t0 + imu_status_from[0], imu_status_from[1])
    if stall:
        plant.stall(plant.t0 + stall[0], stall[1])
        plant.inverters_idle = (plant.t0 + stall[0] + 20_000_000, plant.t0 + stall[0] + stall[1] + 20_000_000)
    st = {"pending_ts": None, "used_ts": None, "permitted": False, "used_gen_t": None, "pending_gen": None}
    recs = []
    real_ingest, real_step, real_send = Runner.ingest, core_mod.step, Plant.send

    def ingest(self, msg):
        ok = real_ingest(self, msg)
        if ok and msg.arbitration_id == IMU_ID:
            st["pending_ts"] = msg.timestamp
            st["pending_gen"] = plant.sent_at(msg)
        return ok

    def step(s, inp, now_ns):
        r = real_step(s, inp, now_ns)
        if s.monitor.imu_good:
            st["used_ts"] = st["pending_ts"]
            st["used_gen_t"] = st["pending_gen"]
            ts = st["pending_ts"]
            plant.used_ts = ts if ts and ts == ts else None  # (for violations() on plant.torque)
        st["permitted"] = plant.permitted = s.monitor.permitted
        clock.t += step_ns  # processing time of the step
        return r

    def send(self, msg, timeout=None):
        if msg.arbitration_id in (F_ID, R_ID):  # recorded when it leaves (before the after-send stop point)
            s = CODEC.decode(msg.arbitration_id, msg.data).signals
            g = st["used_gen_t"]
            age = None if g is None else clock.t - g
            recs.append((clock.t, msg.arbitration_id, s, age, st["permitted"]))
        real_send(self, msg, timeout)

    snap, r = run_runner(plant, cal, trigger, clock, duration_s,
                         ((Runner, "ingest", ingest), (core_mod, "step", step), (Plant, "send", send)), patch)
    return plant, snap, recs, r


def front(recs):
    return [(t, s["RB_TorqueReq_F_Enable"], s["RB_TorqueReq_F_Left"], age, perm)
            for t, fid, s, age, perm in recs if fid == F_ID]


def _drops(recs, t_from):
    tq = [abs(x[2]) for x in front(recs) if x[0] >= t_from]
    return max(a - b for a, b in zip(tq, tq[1:]))


# -- a plain IMU dropout, no stall, a step that takes 0.3 ms: the ramp is kept (not cut to a step) ----
@pytest.mark.parametrize("trigger,latency_ns", [("imu", 800_000), ("timer", 0)])
def test_a_plain_dropout_with_a_real_step_time_keeps_its_withdrawal_ramp(trigger, latency_ns):
    p, snap, recs, r = run2(trigger, duration_s=1.06, latency_ns=latency_ns, step_ns=300_000,
                               imu_off_ns=OFF, cal=CAL)
    assert max(abs(x[2]) for x in front(recs) if p.t0 + OFF - 10_000_000 <= x[0] < p.t0 + OFF) > 700.0
    assert snap["tx_stale"] == 0
    assert _drops(recs, p.t0 + OFF - 10_000_000) <= STEP_NM + 0.1


# -- the sample's time is when it was taken off the bus, not the cycle's now_ns (a stop in between) ----
def _drain_stops(stops_ns, when):
    """Stop the process for stops_ns[i] at the end of the drain of the i-th IMU cycle for which when(clock, plant)."""
    st = {"i": 0}
    real_drain = Runner._drain

    def patch(clock, plant):
        def drain(self, one_imu_per_cycle=False):
            real_drain(self, one_imu_per_cycle)
            if st["i"] < len(stops_ns) and self.inputs.imu_new and when(clock, plant):
                clock.t += stops_ns[st["i"]]  # starved after the IMU frame was judged, before t = clock()
                st["i"] += 1
        Runner._drain = drain
    return st, patch, real_drain


def test_an_8ms_stop_in_the_drain_before_a_dropout_asks_for_no_torque_from_an_old_sample():
    st, patch, real = _drain_stops([8_000_000], lambda c, p: c.t >= p.t0 + OFF - 2_000_000)
    try:
        p, snap, recs, r = run2("imu", patch=patch, duration_s=1.06, imu_off_ns=OFF, cal=CAL)
    finally:
        Runner._drain = real
    assert st["i"] == 1
    assert violations(p) == []
    assert strict_violations(recs) == []


def test_two_7ms_stops_in_consecutive_drains_ask_for_no_torque_from_an_old_sample():
    st, patch, real = _drain_stops([7_000_000, 7_000_000], lambda c, p: c.t >= p.t0 + OFF)
    try:
        p, snap, recs, r = run2("imu", patch=patch, duration_s=1.1, cal=CAL)
    finally:
        Runner._drain = real
    assert st["i"] == 2
    assert strict_violations(recs) == []


# -- IMU Status = INIT: the core holds its last good sample; no torque is asked on it past the bound --
@pytest.mark.parametrize("trigger", ["imu", "timer"])
def test_an_imu_reporting_init_gets_no_torque_asked_on_its_last_good_sample(trigger):
    p, snap, recs, r = run2(trigger, duration_s=1.3, imu_status_from=(OFF, 1), cal=CAL)
    active = [x for x in front(recs) if x[0] >= p.t0 + OFF + 50_000_000 and x[1] == 1]
    assert active == [], (snap["state"], len(active), active[-1])
    # and the core itself says so: an IMU that gives no usable sample is timed out, not ACTIVE
    assert snap["state"] == "DEGRADED" and snap["faults"] & 1, (snap["state"], snap["faults"])


# -- timer, one wake-up 5 ms late, frames 4 ms late: nothing withheld, no IMU timeout ---------------
def test_a_late_timer_wake_withholds_no_fresh_request_and_times_nothing_out():
    st = {"done": False}

    def patch(clock, plant):
        real_sleep = clock.sleep

        def sleep(s):
            real_sleep(s)
            if not st["done"] and clock.t >= plant.t0 + OFF:
                st["done"] = True
                clock.t += 5_000_000  # woken 5 ms late (half the timeout)
        clock.sleep = sleep

    p, snap, recs, r = run2("timer", patch=patch, duration_s=1.2, latency_ns=4_000_000, step_ns=300_000, cal=CAL)
    withheld = [x for x in front(recs) if x[4] and x[1] == 0]
    assert st["done"]
    # the withheld request's sample was 5.3 ms old when it was to be sent
    assert snap["tx_stale"] == 0, [(round(x[3] / 1e6, 2)) for x in withheld]
    assert snap["RB_DiagRejects_Timeout"] == 0


# -- a constant bus latency of 8.5 ms (each request from a sample < 10 ms old) arms -----------------
@pytest.mark.parametrize("trigger,latency_ns", [("imu", 8_500_000), ("timer", 7_500_000)])
def test_a_constant_bus_latency_below_the_timeout_arms(trigger, latency_ns):
    p, snap, recs, r = run2(trigger, duration_s=1.0, latency_ns=latency_ns, step_ns=200_000)
    assert max(x[3] for x in front(recs)[:-1] if x[3] is not None) < 10_000_000  # never an old sample
    assert snap["state"] == "ACTIVE", (snap["state"], snap["RB_DiagRejects_Timeout"])


# -- the torque check compares with the 0 Nm sent, not with the withheld request -----------------------
def test_a_withheld_request_is_no_torque_mismatch():
    st = {"phase": 0}
    real_next, real_cycle = Runner._next_msg, Runner.cycle

    def patch(clock, plant):
        def next_msg(self, timeout_s):
            if st["phase"] == 0 and self._held is None and clock.t >= plant.t0 + OFF + 10_000_000:
                st["phase"] = 1
                clock.t += 5_000_000  # frames come 5 ms late
            return real_next(self, timeout_s)

        def cycle(self, now_ns, lateness_ns=0):
            if st["phase"] == 1 and self.inputs.imu_new:
                st["phase"] = 2
                clock.t += 6_000_000  # then a 6 ms stop (the project's own withheld scenario)
            return real_cycle(self, now_ns, lateness_ns)
        Runner._next_msg, Runner.cycle = next_msg, cycle

    try:
        p, snap, recs, r = run2("imu", patch=patch, duration_s=1.2, cal=CAL)
    finally:
        Runner._next_msg, Runner.cycle = real_next, real_cycle
    assert snap["tx_stale"] == 2
    assert snap["RB_DiagRejects3_Mismatch"] == 0


# -- a timestamp that is no time gives no age: refused as stale (0.0, "no timestamp", is not judged) ----
@pytest.mark.parametrize("ts_mode,refused", [("nan", True), ("zero", False)])
def test_a_frame_whose_timestamp_is_no_time_is_refused_as_stale(ts_mode, refused):
    p, snap, recs, r = run2("imu", duration_s=0.3, ts_mode=ts_mode, cal=CAL)
    if refused:
        assert snap["RB_DiagRejects3_Stale"] > 100 and snap["state"] != "ACTIVE"
        assert all(x[1] == 0 and x[2] == 0.0 for x in front(recs))  # nothing asked on frames of unknown age
    else:
        assert snap["RB_DiagRejects3_Stale"] == 0 and snap["state"] == "ACTIVE"


# -- a plain IMU dropout on the timer, small bus latency, 0.3 ms step: the ramp is kept ----------------
# (a review found it cut to a step: on the timer a frame also waits up to a period for its deadline)
@pytest.mark.parametrize("latency_ns", [100_000, 500_000, 1_000_000])
def test_a_plain_dropout_on_the_timer_with_some_latency_keeps_its_ramp(latency_ns):
    p, snap, recs, r = run2("timer", duration_s=1.06, latency_ns=latency_ns, step_ns=300_000,
                            imu_off_ns=OFF, cal=CAL)
    assert max(abs(x[2]) for x in front(recs) if p.t0 + OFF - 10_000_000 <= x[0] < p.t0 + OFF) > 700.0
    assert snap["tx_stale"] == 0, [(x[0] - p.t0 - OFF, x[1], round(x[2]), x[3], x[4])
                                   for x in front(recs) if x[0] >= p.t0 + OFF][:8]
    assert _drops(recs, p.t0 + OFF - 10_000_000) <= STEP_NM + 0.1


# same, latency 0 but the plant's clock out of phase with the controller's timer (frames arrive just
# after a deadline and wait 1.9 ms in the queue) -- the docstring's own argument for the IMU trigger
def test_a_plain_dropout_on_the_timer_out_of_phase_keeps_its_ramp():
    def patch(clock, plant):
        plant.t0 += 100_000  # frames 0.1 ms after each timer deadline
    p, snap, recs, r = run2("timer", duration_s=1.06, latency_ns=0, step_ns=300_000, imu_off_ns=OFF, cal=CAL,
                            patch=patch)
    assert snap["tx_stale"] == 0
    assert _drops(recs, p.t0 + OFF - 10_000_000) <= STEP_NM + 0.1


# IMU trigger for comparison (docstring: kept unless the frames come more than a period late)
@pytest.mark.parametrize("latency_ns", [0, 1_000_000, 2_000_000])
def test_a_plain_dropout_on_the_imu_trigger_with_some_latency_keeps_its_ramp(latency_ns):
    p, snap, recs, r = run2("imu", duration_s=1.06, latency_ns=latency_ns, step_ns=500_000,
                            imu_off_ns=OFF, cal=CAL)
    assert snap["tx_stale"] == 0
    assert _drops(recs, p.t0 + OFF - 10_000_000) <= STEP_NM + 0.1


# -- normal operation: jittered latency 0..5 ms (in order) and step time 0..0.5 ms ----------------------
class JPlant(Plant):
    rng = None

    def _generate_until(self, t_ns):
        before = len(self.queue)
        lat = self.latency_ns
        self.latency_ns = 0
        super()._generate_until(t_ns)
        self.latency_ns = lat
        # re-time the new frames: one latency per period's frames, never overtaking (a bus is in order)
        last = self.queue[before - 1][0] if before else 0
        out = self.queue[:before]
        cur_t, cur_lat = None, 0
        for t, msg in self.queue[before:]:
            if t != cur_t:
                cur_t, cur_lat = t, self.rng.randint(0, 5_000_000)
            last = max(last, t + cur_lat)
            out.append((last, msg))
        self.queue[:] = out


@pytest.mark.parametrize("trigger", ["imu", "timer"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jittered_latency_and_step_time_withholds_nothing_and_times_nothing_out(trigger, seed, monkeypatch):
    rng = random.Random(seed)
    JPlant.rng = rng
    import test_firmware_runner_timing as tm  # (run2 builds its plant from this module's Plant)
    from firmware_py import core as core_mod
    monkeypatch.setattr(tm, "Plant", JPlant)
    clk = {}
    real_step = core_mod.step

    def step(s, inp, now_ns):
        r = real_step(s, inp, now_ns)
        clk["c"].t += rng.randint(0, 500_000)  # processing time 0..0.5 ms
        return r
    monkeypatch.setattr(core_mod, "step", step)
    p, snap, recs, r = run2(trigger, duration_s=1.5, cal=CAL, patch=lambda clock, plant: clk.update(c=clock))
    assert snap["state"] == "ACTIVE"
    assert snap["tx_stale"] == 0
    assert snap["RB_DiagRejects_Timeout"] == 0
    assert strict_violations(recs) == []


# -- the torque check in the step right after a withheld request compares with the 0 Nm sent ----------
@pytest.mark.parametrize("inverter_frame_next", [False, True])
def test_the_step_after_a_withheld_request_compares_the_inverters_with_the_0nm_sent(inverter_frame_next):
    """One request is withheld (by the runner's own rule (b) path, forced for one cycle); the inverters'
    status frames report the 0 Nm they were sent. When those frames are checked in the very next step,
    that step's torque check runs (Monitor.update) before core.step amends the history (amend_last)."""
    st = {"done": False}
    real_cycle = Runner.cycle

    def patch(clock, plant):
        def cycle(self, now_ns, lateness_ns=0):
            # plant.n is the index of the next period's frames: % 10 == 0 -> they carry INV_xx_Status
            due = (plant.n % 10 == 0) == inverter_frame_next
            force = (not st["done"] and clock.t >= plant.t0 + OFF and self.inputs.imu_new and due
                     and self.state.monitor.permitted)
            if force:
                st["done"] = True
                saved, self._stale_held_ns = self._stale_held_ns, -(1 << 62)  # rule (b) fires this cycle
            try:
                return real_cycle(self, now_ns, lateness_ns)
            finally:
                if force:
                    self._stale_held_ns = saved
        Runner.cycle = cycle

    try:
        p, snap, recs, r = run2("imu", patch=patch, duration_s=1.1, cal=CAL)
    finally:
        Runner.cycle = real_cycle
    assert st["done"] and snap["tx_stale"] == 2
    assert snap["RB_DiagRejects3_Mismatch"] == 0


# -- a torque frame whose send failed: the next step starts from the 0 Nm the inverters hold ------------
def test_after_a_failed_torque_send_the_command_starts_again_from_zero():
    import can

    st = {"done": False}

    def patch(clock, plant):
        cls_send = type(plant).send  # (run2's recording wrapper)

        def send(msg, timeout=None):
            if (not st["done"] and msg.arbitration_id == F_ID and clock.t >= plant.t0 + OFF
                    and CODEC.decode(F_ID, msg.data).signals["RB_TorqueReq_F_Enable"] == 1):
                st["done"] = True
                raise can.CanOperationError("[Errno 105] No buffer space available")  # it did not leave
            return cls_send(plant, msg, timeout)
        plant.send = send

    p, snap, recs, r = run2("imu", patch=patch, duration_s=1.1, cal=CAL)
    assert st["done"] and snap["tx_errors"] == 1
    tq = [abs(x[2]) for x in front(recs) if x[0] >= p.t0 + OFF]
    assert tq[0] <= STEP_NM + 0.1, tq[:3]  # from 0, not from the ~726 Nm that never left
    assert max(tq) > 700.0  # and back up at the rate limit

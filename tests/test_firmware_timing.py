"""Safety in time: the core judged with arbitrary frame *timings*, not only contents.

The controller runs one cycle per RB_IMU frame, so a burst (a flood, a backlog replayed after a stall)
runs many cycles inside one period. Every window of the safety layer is a duration on the monotonic
clock; these tests drive the pure core with cycles at arbitrary times and check that no burst shortens
a window and no gap lets stale torque through. ``RB_FUZZ_EXAMPLES`` sets the property tests' example
count (3000 by default, as in CI; 10^4 or more for a long run).
"""
from __future__ import annotations

import math
import os

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import core
from firmware_py.frames import FrameReader
from firmware_py.safety import ALLOWED_TX_IDS
from rideblend_dbc.codec import Codec, default_codec
from rideblend_dbc.enums import ControllerFault, ControllerState, InverterState
from test_firmware_support import Feeder, cal_with, default_cal, wiggle

INIT, STANDBY, ACTIVE, DEGRADED, FAULT = ControllerState
CAL = default_cal()
MON = CAL.monitor
PERIOD_NS = int(round(CAL.control.period_ms * 1e6))
RATE = CAL.limits.max_torque_rate_nm_per_s
STEP = RATE * CAL.control.period_s
MS = 1_000_000
FUZZ = int(os.environ.get("RB_FUZZ_EXAMPLES", "3000"))


class TimedFeeder(Feeder):
    """A Feeder whose cycles come at times the test chooses, each with speed and inverter frames
    unless told otherwise."""

    def __init__(self, cal=None, **kw) -> None:
        super().__init__(cal, **kw)
        self.t_ns = 0

    def at(self, t_ns: int, zb: float | None = 0.1, *, speed=True, inverters=True, **kw) -> core.Outputs:
        self.t_ns = t_ns
        return self.cycle(zb, speed=speed, inverters=inverters, now_ns=t_ns, **kw)


def fixed(kp: float = 300.0, **sections):
    return cal_with(gain=dict(mode="fixed", kp_initial=kp), **sections)


def armed(kp: float = 300.0, zb: float = -2.0, **sections) -> TimedFeeder:
    """ACTIVE at t = 0.8 s (with a clearly nonzero torque unless ``zb`` is small), on a 2-ms cadence so far."""
    f = TimedFeeder(fixed(kp, **sections))
    t = 0
    for i in range(400):
        t = i * PERIOD_NS
        f.at(t, wiggle(i, zb))
    assert f.out.state == ACTIVE and (abs(zb) < 1.0 or abs(f.out.torque_front_nm) > 100.0)
    f.t_ns = t
    return f


# --- the rate limit is a rate in time -----------------------------------------------------------

def test_a_burst_of_imu_frames_moves_the_torque_no_faster_than_the_rate():
    # The attack: a burst of valid IMU frames with a large zb_ddot moved the request by 800 Nm
    # within 2 ms (4x the calibrated 200 Nm per 2 ms). 60 frames 10 us apart: 0.6 ms in all (few enough
    # that the 0.5-s mean of zb_ddot stays plausible: the rate limit is what is under test).
    f = armed(zb=0.01)
    t0, t_start = f.t_ns, f.out.torque_front_nm
    for i in range(1, 61):
        out = f.at(t0 + i * 10_000, 30.0 if i % 2 else 29.9)
    assert out.state == ACTIVE
    moved = abs(out.torque_front_nm - t_start)
    assert moved <= RATE * 0.6e-3 * (1 + 1e-9)  # rate x 0.6 ms, not 60 steps
    assert moved > 0.5 * RATE * 0.6e-3  # and it did move: the law asked for far more


def test_the_core_does_not_ramp_400_nm_in_0_2_ms():
    f = armed(zb=0.01)
    t0, start = f.t_ns, f.out.torque_front_nm
    for i in range(1, 21):  # 20 cycles, 10 us apart: 0.2 ms
        out = f.at(t0 + i * 10_000, -30.0 if i % 2 else -29.9)
    assert abs(out.torque_front_nm - start) <= RATE * 0.2e-3 * (1 + 1e-9)


# --- timeouts, recovery and latch windows are durations --------------------------------------------

def test_a_flood_cannot_shorten_the_recovery_window():
    # The issue measured recovery after a flood in ~6 ms instead of 100 ms (it counted cycles).
    f = armed()
    t = f.t_ns + PERIOD_NS
    out = f.at(t, math.nan)  # one implausible sample: DEGRADED
    assert out.state == DEGRADED
    for i in range(1, 1001):  # 1000 good frames within 10 ms
        out = f.at(t + i * 10_000, wiggle(i))
        assert out.state == DEGRADED and not out.enable or out.torque_front_nm != 0.0
    assert out.state == DEGRADED
    # it re-arms once recovery_ms has passed since the bad sample, and not a cycle earlier
    t_bad = t
    for i in range(1, 200):
        tt = t + 10 * MS + i * PERIOD_NS
        out = f.at(tt, wiggle(i))
        if out.state == ACTIVE:
            break
    assert tt - t_bad >= MON.recovery_ms * MS
    assert tt - t_bad < MON.recovery_ms * MS + PERIOD_NS


def test_a_burst_without_imu_frames_cannot_time_the_imu_out_early_nor_hide_a_timeout():
    f = armed()
    t_last = f.t_ns
    # 500 cycles (watchdog or other frames) within 5 ms: not a timeout, the IMU is 5 ms old
    for i in range(1, 501):
        out = f.at(t_last + i * 10_000, None)
    assert out.state == ACTIVE
    # one cycle just past the timeout in time: the timeout, however few cycles ran
    out = f.at(t_last + int(MON.imu_timeout_ms * MS) + 1, None)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    out = f.at(t_last + int(MON.imu_timeout_ms * MS), None)  # (time never runs backwards in the shell)


def test_the_fault_latch_is_a_duration():
    f = armed()
    t0 = f.t_ns
    # a peer sending bad CRCs at 10 kHz: 0.9 s of it is 9000 cycles, still not latched
    for i in range(1, 9001):
        out = f.at(t0 + i * 100_000, 0.1, imu_e2e_ok=False)
    assert out.state == DEGRADED
    for i in range(9001, 10_100):
        out = f.at(t0 + i * 100_000, 0.1, imu_e2e_ok=False)
        if out.state == FAULT:
            break
    assert out.state == FAULT
    # latched when fault_latch_ms had passed since the last cycle without the fault
    assert (i - 0) * 100_000 >= MON.fault_latch_ms * MS - 100_000


def test_the_frozen_window_is_a_duration():
    f = armed()
    t0 = f.t_ns
    for i in range(1, 2001):  # 2000 identical samples within 20 ms: not frozen
        out = f.at(t0 + i * 10_000, 0.123)
    assert out.state == ACTIVE
    out = f.at(t0 + int(MON.frozen_ms * MS) + PERIOD_NS, 0.123)
    assert out.faults & ControllerFault.IMU_FROZEN


# --- no actuation on stale data -------------------------------------------------------------------

def test_after_a_stall_the_first_cycle_sends_zero_and_rearms_only_after_the_recovery_window():
    f = armed()
    assert f.out.enable and abs(f.out.torque_front_nm) > 100.0
    t_stall = f.t_ns + 500 * MS  # SIGSTOP for 0.5 s: the next cycle is the first after SIGCONT
    out = f.at(t_stall, None)  # the watchdog cycle (the backlog was discarded by the shell)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    assert out.torque_front_nm == 0.0 and not out.enable
    t = t_stall
    enabled_at = None
    for i in range(1, 200):
        t = t_stall + i * PERIOD_NS
        out = f.at(t, wiggle(i, -2.0))
        if out.enable:
            enabled_at = t
            break
        assert out.torque_front_nm == 0.0
    assert enabled_at is not None and enabled_at - t_stall >= MON.recovery_ms * MS


def test_a_silent_inverter_whose_last_status_was_fault_never_latches_and_comes_back():
    f = armed()
    t = f.t_ns
    f.inv_state = InverterState.FAULT
    out = f.at(t + PERIOD_NS, wiggle(1))  # one FAULT status, then the plant stops
    assert out.state == DEGRADED
    for i in range(2, 1500):  # 3 s of IMU frames, no inverter status at all
        out = f.at(t + i * PERIOD_NS, wiggle(i), inverters=False)
    assert out.state == DEGRADED and out.faults & ControllerFault.INVERTER
    f.inv_state = InverterState.RUNNING
    for i in range(1500, 1700):  # the plant restarts
        out = f.at(t + i * PERIOD_NS, wiggle(i))
    assert out.state == ACTIVE


# --- the bus is shared --------------------------------------------------------------------------

def test_a_foreign_sender_on_our_ids_drops_the_torque_at_once_and_latches_if_it_goes_on():
    f = armed()
    t = f.t_ns + PERIOD_NS
    out = f.at(t, wiggle(1), foreign=1)
    assert out.torque_front_nm == 0.0 and not out.enable
    assert out.state == DEGRADED and out.faults & ControllerFault.TX_CONFLICT
    assert f.state.monitor.diag.foreign == 1
    for i in range(2, 700):  # it keeps sending: FAULT after fault_latch_ms
        out = f.at(t + i * PERIOD_NS, wiggle(i), foreign=1)
        assert out.torque_front_nm == 0.0
    assert out.state == FAULT


def test_an_inverter_that_applies_what_nobody_requested_is_a_mismatch():
    f = armed()
    f.tq_actual_nm = 1500.0  # every motor at +1500 Nm: the same sign front and rear
    t = f.t_ns
    states = []
    for i in range(1, 40):
        out = f.at(t + i * PERIOD_NS, wiggle(i, -2.0), inverters=(i % 10 == 0))
        states.append(out.state)
    assert out.state == DEGRADED and out.faults & ControllerFault.TORQUE_MISMATCH
    # the bit needs the mismatch on every status frame for torque_mismatch_ms (three 20-ms frames)
    first = states.index(DEGRADED) + 1
    assert first * PERIOD_NS >= MON.torque_mismatch_ms * MS


def test_a_perfect_inverter_is_never_a_mismatch_on_a_rough_road():
    f = armed(kp=600.0)
    t = f.t_ns
    for i in range(1, 3000):  # the command swings at the rate limit; TqActual follows with its frames
        out = f.at(t + i * PERIOD_NS, 30.0 * math.sin(i * 0.7), inverters=(i % 10 == 0))
        assert not out.faults & ControllerFault.TORQUE_MISMATCH, i
    assert out.state == ACTIVE


def test_an_imu_square_wave_at_the_range_limit_is_implausible():
    # alternating +-39.9 m/s^2 at 500 Hz is within the range but not a body's motion behind a 100 Hz
    # anti-alias filter: the jerk check refuses it
    f = armed()
    t = f.t_ns
    out = f.at(t + PERIOD_NS, 39.9)
    out = f.at(t + 2 * PERIOD_NS, -39.9)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_RANGE
    assert abs(out.torque_front_nm) < abs(f.state.monitor.history.torque_nm[0]) + STEP


def test_a_lost_frame_doubles_the_allowed_change():
    f = armed(monitor=dict(zb_ddot_jerk_max_mps3=2500.0))  # 5 m/s^2 per period: room within +-40
    step = 2500.0 * CAL.control.period_s
    t = f.t_ns
    x0 = 0.5
    f.at(t + PERIOD_NS, x0)
    f.imu_counter = (f.imu_counter + 1) & 15  # one frame lost: two sample periods apart
    out = f.at(t + 2 * PERIOD_NS, x0 + 1.9 * step)
    assert out.state == ACTIVE
    out = f.at(t + 3 * PERIOD_NS, x0 + 1.9 * step - 1.1 * step)
    assert out.state == DEGRADED


# --- the frame reader: frame kinds, foreign senders, stale frames --------------------------------------

def _imu_frame(codec: Codec, **kw) -> can.Message:
    data = codec.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.1, "RB_IMU_PitchRate": 0.0})
    return can.Message(arbitration_id=codec.frame_ids["RB_IMU"], data=data, is_extended_id=False, **kw)


@pytest.mark.parametrize("kind", [dict(is_fd=True), dict(is_error_frame=True), dict(is_remote_frame=True),
                                  dict(is_extended_id=True)])
def test_only_classic_11_bit_data_frames_are_frames(kind):
    codec = Codec()
    reader = FrameReader(default_codec())
    inp = core.Inputs()
    msg = _imu_frame(codec)
    for k, v in kind.items():
        setattr(msg, k, v)
    assert reader.ingest(msg, inp) is False
    assert not inp.imu_new and inp.rej_frame_kind == 1


def test_a_frame_on_our_own_id_from_someone_else_is_foreign_our_echo_is_not():
    reader = FrameReader(default_codec())
    inp = core.Inputs()
    for fid in sorted(ALLOWED_TX_IDS):
        reader.ingest(can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False), inp)
    assert inp.rej_foreign == len(ALLOWED_TX_IDS)
    echo = can.Message(arbitration_id=min(ALLOWED_TX_IDS), data=bytes(6), is_extended_id=False, is_rx=False)
    reader.ingest(echo, inp)
    assert inp.rej_foreign == len(ALLOWED_TX_IDS)


def test_a_frame_older_than_its_sources_timeout_is_discarded_not_replayed():
    codec = Codec()
    reader = FrameReader(default_codec(), {"RB_IMU": MON.imu_timeout_ms * 1e-3})
    inp = core.Inputs()
    now = 1_700_000_000.0
    old = _imu_frame(codec, timestamp=now - MON.imu_timeout_ms * 1e-3 - 1e-4)
    assert reader.ingest(old, inp, now) is False and not inp.imu_new and inp.rej_stale == 1
    fresh = _imu_frame(codec, timestamp=now - 0.5 * MON.imu_timeout_ms * 1e-3)
    assert reader.ingest(fresh, inp, now) is True and inp.imu_new
    # lockstep (no wall clock) and python-can's "no timestamp" are not judged by age
    inp.clear()
    assert reader.ingest(_imu_frame(codec, timestamp=1.0), inp, None) is True
    assert reader.ingest(_imu_frame(codec, timestamp=0.0), inp, now) is True and inp.rej_stale == 0


# --- properties over arbitrary timings and contents --------------------------------------------------

garbage = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1.0, -39.9, 39.9]))
cycle_event = st.tuples(
    # time to the next cycle: bursts (0 .. 50 us), normal periods, late cycles, stalls (0.5 s)
    st.one_of(st.integers(0, 50_000), st.integers(1_900_000, 2_100_000), st.integers(2_000_000, 30_000_000),
              st.just(500_000_000)),
    st.sampled_from(["ok", "ok", "ok", "drop", "crc", "repeat", "randctr"]),
    garbage,  # zb_ddot
    st.integers(0, 20),  # random counter
    st.booleans(),  # speed frame
    st.one_of(st.none(), st.floats(-2000.0, 2000.0), st.just(math.nan)),  # inverter TqActual (None: no frame)
    st.integers(-1, 5),  # inverter state
    st.integers(0, 2),  # foreign frames this cycle
)

PROP_CAL = cal_with(gain=dict(mode="fixed", kp_initial=600.0),
                    monitor=dict(recovery_ms=10.0, fault_latch_ms=50.0, frozen_ms=20.0, torque_mismatch_ms=0.0),
                    limits=dict(peak_duration_s=0.02))


@settings(max_examples=FUZZ, deadline=None)
@given(st.lists(cycle_event, min_size=1, max_size=120))
def test_command_invariants_for_any_timing_and_content(events):
    cal = PROP_CAL
    state = core.make_state(cal)
    inp = core.Inputs()
    peak = cal.limits.torque_peak_nm
    rate = cal.limits.max_torque_rate_nm_per_s
    step = rate * cal.control.period_s
    stall_ns = cal.monitor.imu_timeout_ms * MS
    t = 1_000_000_000
    times, torques = [], []
    prev = 0.0
    ctr = 0
    for gap, kind, zb, rctr, speed, tq_act, inv_state, foreign in events:
        inp.clear()
        if kind != "drop":
            inp.imu_new = True
            inp.imu_e2e_ok = kind != "crc"
            inp.imu_zb_ddot_mps2 = zb
            inp.imu_status = 0
            inp.imu_counter = rctr if kind == "randctr" else ((ctr - 1) & 15 if kind == "repeat" else ctr)
            if kind not in ("randctr", "repeat"):
                ctr = (ctr + 1) & 15
        if speed:
            inp.speed_new, inp.speed_counter, inp.speed_mps = True, rctr & 15, 30.0
        if tq_act is not None:
            for i in range(4):
                inp.inv_new[i], inp.inv_counter[i] = True, (rctr + i) & 15
                inp.inv_state[i], inp.inv_tq_avail_nm[i], inp.inv_tq_actual_nm[i] = inv_state, 1500.0, tq_act
        inp.rej_foreign = foreign
        t += gap
        _, out = core.step(state, inp, t)
        front, rear = out.torque_front_nm, out.torque_rear_nm
        assert rear == -front  # exact mirror: no net longitudinal force
        assert -peak <= front <= peak
        if foreign:  # another sender on our IDs: the request drops to zero at once (no ramp)
            assert front == 0.0 and not out.enable
        if gap > stall_ns or foreign:
            prev = 0.0  # after a stall (or that drop) the command starts again from zero
            times, torques = [], []
        allowed = rate * min(gap, cal.control.period_s * 1e9) * 1e-9
        assert abs(front - prev) <= allowed * (1 + 1e-9) + 1e-9
        if out.state != ACTIVE:
            assert abs(front) <= abs(prev) + 1e-9  # outside ACTIVE the torque only ramps down
            if front == 0.0:
                assert not out.enable  # and Enable = 1 only while that ramp is above zero
        # over any window: |dT| <= rate * dt + one period's step
        for tj, qj in zip(times, torques):
            assert abs(front - qj) <= rate * (t - tj) * 1e-9 + step + 1e-6
        times.append(t)
        torques.append(front)
        prev = front


def test_a_second_imu_sender_one_counter_ahead_is_caught_on_the_real_senders_next_frame():
    # An intruder that answers each real RB_IMU frame with counter + 1 would make every real frame
    # look like a stale repeat and take the sensor over. A repeat that carries another payload than
    # the frame it repeats is two senders: an E2E error (and it latches if it goes on).
    codec = default_codec()
    reader = FrameReader(codec)
    state = core.make_state(fixed())
    inp = core.Inputs()
    real, fake = Codec(), Codec()
    speed, invs = Codec(), Codec()
    t = 0
    out = None

    def imu(c: Codec, zb: float, counter: int) -> can.Message:
        data = c.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": zb, "RB_IMU_PitchRate": 0.0}, counter=counter)
        return can.Message(arbitration_id=codec.frame_ids["RB_IMU"], data=data, is_extended_id=False)

    def background(n: int) -> None:
        if n % 5 == 0:
            reader.ingest(can.Message(arbitration_id=codec.frame_ids["ESC_VehSpeed"], is_extended_id=False,
                                      data=speed.encode("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0})), inp)
        if n % 10 == 0:
            for w in ("FL", "FR", "RL", "RR"):
                m = f"INV_{w}_Status"
                act = state.limiter.torque_nm * (1 if w[0] == "F" else -1)
                reader.ingest(can.Message(arbitration_id=codec.frame_ids[m], is_extended_id=False, data=invs.encode(
                    m, {f"{m}_State": 2, f"{m}_TqActual": act, f"{m}_TqAvail": 1500.0, f"{m}_Temp": 40.0,
                        f"{m}_Faults": 0})), inp)

    for n in range(300):  # clean: ACTIVE
        inp.clear()
        background(n)
        reader.ingest(imu(real, math.sin(n / 5.0), n & 15), inp)
        t += PERIOD_NS
        _, out = core.step(state, inp, t)
    assert out.state == ACTIVE, hex(out.faults)
    for n in range(300, 303):  # the intruder joins: its frame right after each real one
        for msg in (imu(real, math.sin(n / 5.0), n & 15), imu(fake, 39.0, (n + 1) & 15)):
            inp.clear()
            background(n)
            reader.ingest(msg, inp)
            t += PERIOD_NS // 2
            _, out = core.step(state, inp, t)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_E2E
    assert abs(out.torque_front_nm) < abs(-300.0 * 39.0 * CAL.control.wheel_radius_m / 2)


@pytest.mark.parametrize("gap_ms", [10.5, 12.0, 15.0, 20.0])
def test_a_stall_just_over_the_imu_timeout_is_a_timeout_even_if_a_fresh_frame_comes_with_it(gap_ms):
    # review: with the frames of the cycle taken before the silence was judged, a 10.5-20 ms gap followed
    # by one fresh IMU frame stayed ACTIVE and sent Enable = 1 at once
    f = armed()
    t = f.t_ns + int(gap_ms * MS)
    out = f.at(t, wiggle(1, -2.0))
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    assert out.torque_front_nm == 0.0 and not out.enable
    for i in range(1, 100):
        out = f.at(t + i * PERIOD_NS, wiggle(i, -2.0))
        if out.enable:
            break
    assert out.enable and i * PERIOD_NS >= MON.recovery_ms * MS


def _mismatching(f: TimedFeeder, seconds: float, actual) -> list:
    """Cycles with status frames every 20 ms whose TqActual is ``actual(requested front torque, i)``."""
    states = []
    t = f.t_ns
    for i in range(1, int(seconds * 1e3 / CAL.control.period_ms)):
        f.tq_actual_nm = None
        if i % 10 == 0:
            f.tq_actual_nm = actual(f.state.limiter.torque_nm, i)
        # 10 Hz, +-6 m/s^2: +-330 Nm per motor at Kp 300, well above the 100 Nm tolerance
        out = f.at(t + i * PERIOD_NS, 6.0 * math.sin(2 * math.pi * 10.0 * i * 2e-3), inverters=(i % 10 == 0))
        states.append(out.state)
    return states


def test_an_inverter_that_applies_the_wrong_sign_latches_fault_despite_short_recoveries():
    # review: a wrong-sign inverter made the controller cycle DEGRADED <-> ACTIVE for 10 s (each recovery
    # cleared the latch); and at 10 Hz a 40 ms window covered both signs, so b12 never set
    f = armed()
    states = _mismatching(f, 3.0, lambda front, i: -front)
    assert FAULT in states
    first_degraded = states.index(DEGRADED)
    latched = states.index(FAULT)
    assert (latched - first_degraded) * PERIOD_NS <= MON.fault_latch_ms * MS + 200 * MS
    assert f.state.monitor.diag.mismatch > 0


def test_intermittent_bad_data_latches_a_silent_pause_does_not():
    f = armed()
    t = f.t_ns
    # one CRC-bad IMU frame every 120 ms (each followed by a recovery): FAULT within the latch window
    latched_at = None
    for i in range(1, 1000):
        out = f.at(t + i * PERIOD_NS, wiggle(i), imu_e2e_ok=(i % 60 != 0))
        if out.state == FAULT:
            latched_at = i * PERIOD_NS
            break
    first_bad = 60 * PERIOD_NS
    # latched at the first bad frame after fault_latch_ms (bad frames come every 120 ms)
    assert latched_at is not None and latched_at - first_bad <= MON.fault_latch_ms * MS + 120 * MS
    # the same bad frames with a pause longer than the latch window between two bursts: no FAULT
    g = armed()
    t = g.t_ns
    for i in range(1, 1500):
        bad = i % 60 == 0 and not (240 <= i < 1000)  # bad every 120 ms, but silent (good) for 1.5 s
        out = g.at(t + i * PERIOD_NS, wiggle(i), imu_e2e_ok=not bad)
        if i < 240 or i >= 1000 + 400:
            continue
        assert out.state != FAULT, i


def test_a_dlc_field_that_is_not_the_payloads_length_is_malformed():
    codec = Codec()
    reader = FrameReader(default_codec())
    inp = core.Inputs()
    msg = _imu_frame(codec)
    msg.dlc = 8  # six data bytes, DLC 8
    assert reader.ingest(msg, inp) is False and not inp.imu_new and inp.rej_dlc == 1


def test_a_sensor_that_holds_a_large_value_with_a_dither_is_implausible():
    # review: a ramp to 39.9 m/s^2 held with a 1-LSB dither passed every check (the frozen check needs
    # equal values) and held -1500 Nm; a body cannot keep a mean acceleration of 10 m/s^2 for 0.5 s
    f = armed()
    t = f.t_ns
    lsb = 0.002
    states = []
    for i in range(1, 400):
        x = min(39.9, 0.5 * i) + (lsb if i % 2 else 0.0)  # within the jerk bound all the way
        out = f.at(t + i * PERIOD_NS, x)
        states.append(out.state)
    assert DEGRADED in states and out.state != ACTIVE
    assert out.faults & ControllerFault.IMU_RANGE
    # a rough road's own mean stays below the bound (6.1 m/s^2 measured at k = 7, 40 m/s)
    g = armed()
    for i in range(1, 1000):
        out = g.at(g.t_ns + PERIOD_NS, 6.0 + 20.0 * math.sin(i * 0.3))
    assert out.state == ACTIVE


def test_two_overruns_around_one_long_stall_do_not_latch_a_loop_that_misses_its_period_does():
    # the hog CI found it: a starved controller (plant restarting beside two CPU-bound processes) had two
    # overrun cycles 30 ms apart and latched FAULT; that is a stall (the timeouts handle it), not a loop
    # that cannot keep its period
    f = armed()
    t = f.t_ns
    out = f.at(t + 30 * MS, wiggle(1), overrun=True)
    out = f.at(t + 60 * MS, wiggle(2), overrun=True)
    assert out.state != FAULT
    g = armed()
    t = g.t_ns
    n = math.ceil(MON.overrun_latch_ms / CAL.control.period_ms)
    for i in range(1, n + 1):  # every cycle more than a period late, for the whole window
        out = g.at(t + i * 2 * PERIOD_NS + PERIOD_NS // 2, wiggle(i), overrun=True)
    assert out.state == FAULT and g.state.monitor.latch_reason == "consecutive overruns"

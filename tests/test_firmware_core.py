"""Pure step core: control law, fault handling/state machine, gain schedule, invariants."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import core
from firmware_py.estimator import classify
from firmware_py.gain import GainSchedule
from rideblend_dbc.enums import ControllerFault, ControllerState, ImuStatus, InverterState
from test_firmware_support import Feeder, cal_with, default_cal, wiggle

INIT, STANDBY, ACTIVE, DEGRADED, FAULT = ControllerState
CAL = default_cal()
MON = CAL.monitor
R_W = CAL.control.wheel_radius_m
PERIOD_MS = CAL.control.period_ms
STEP = CAL.limits.max_torque_rate_nm_per_s * CAL.control.period_s
RAMP_CYCLES = math.ceil(CAL.limits.torque_peak_nm / STEP)  # worst case to reach zero torque


def cycles_within(ms: float) -> int:
    """Cycles of the 2-ms feeder that fit in a window of ``ms`` (a timeout fires on the next one)."""
    return int(math.floor(ms / PERIOD_MS + 1e-9))


def cycles_to_fill(ms: float) -> int:
    """Cycles of the 2-ms feeder until a window of ``ms`` has passed (a recovery or latch completes)."""
    return int(math.ceil(ms / PERIOD_MS - 1e-9))


IMU_TIMEOUT_CYCLES = cycles_within(MON.imu_timeout_ms)
SPEED_TIMEOUT_CYCLES = cycles_within(MON.speed_timeout_ms)
INVERTER_TIMEOUT_CYCLES = cycles_within(MON.inverter_timeout_ms)
RECOVERY_CYCLES = cycles_to_fill(MON.recovery_ms)
FROZEN_CYCLES = cycles_to_fill(MON.frozen_ms)
LATCH_CYCLES = cycles_to_fill(MON.fault_latch_ms)
OVERRUN_CYCLES = cycles_to_fill(MON.overrun_latch_ms)


def fixed(kp: float, **sections):
    gain = dict(mode="fixed", kp_initial=kp)
    gain.update(sections.pop("gain", {}))
    return cal_with(gain=gain, **sections)


def active_feeder(kp: float = 300.0, **sections) -> Feeder:
    f = Feeder(fixed(kp, **sections))
    f.until_active()
    return f


# --- control law --------------------------------------------------------------------------

def test_starts_in_init_with_zero_torque():
    f = Feeder()
    out = f.cycle(None, speed=False, inverters=False)
    assert out.state == INIT and out.torque_front_nm == 0.0 and not out.enable


def test_init_standby_active_sequence_takes_recovery_frames():
    f = Feeder(fixed(300.0))
    out = f.cycle(0.1)
    assert out.state == STANDBY  # every source delivered a frame in cycle 0
    n = f.until_active()
    # the first good frame already counts: ACTIVE after recovery_good_frames good cycles in total
    assert n + 1 == RECOVERY_CYCLES


@pytest.mark.parametrize("zb", [0.5, -0.5, 2.0, -3.0])
def test_eq28_torque_per_motor(zb):
    kp = 300.0
    f = active_feeder(kp)
    out = f.run(20, zb)  # 20 cycles: far more than the rate limit needs for < 200 Nm
    expected_front = -kp * zb * R_W / 2.0  # F_xf = -Kp zb_ddot; two motors: T = F R_w / 2
    # exact arithmetic of the same formula, so only float rounding of one product differs
    assert out.torque_front_nm == pytest.approx(expected_front, rel=1e-12, abs=0)
    assert out.torque_rear_nm == -out.torque_front_nm
    assert out.enable and out.state == ACTIVE


def test_torque_saturates_at_peak_and_keeps_mirror():
    f = active_feeder(600.0)
    out = f.run(RAMP_CYCLES + 2, -30.0)  # request 600*30*0.182 = 3276 Nm > 1500 Nm peak
    assert out.torque_front_nm == CAL.limits.torque_peak_nm
    assert out.torque_rear_nm == -CAL.limits.torque_peak_nm


def test_inverter_available_torque_limits_command():
    f = active_feeder(600.0)
    f.tq_avail_nm = 400.0
    out = f.run(RAMP_CYCLES + 20, -30.0)
    assert out.torque_front_nm == 400.0 and out.torque_rear_nm == -400.0


# --- faults: entry within the stated cycles, ramp to zero, recovery ----------------------------

def _assert_ramps_to_zero(f: Feeder, zb=None, **kw):
    out = f.run(RAMP_CYCLES, zb, **kw)
    assert out.torque_front_nm == 0.0 and out.torque_rear_nm == 0.0


def _recover(f: Feeder, slack: int = 1) -> int:
    """Recovery takes recovery_good_frames good cycles once the cause is gone (+ slack for a
    slow source whose next frame must first report the cause gone)."""
    n = f.until_active()
    assert n <= RECOVERY_CYCLES + slack
    return n


def test_imu_timeout_enters_degraded_after_stated_cycles_and_recovers():
    f = active_feeder()
    f.run(10, -2.0)
    for i in range(IMU_TIMEOUT_CYCLES):
        out = f.cycle(None)
        assert out.state == ACTIVE, f"degraded too early at missing cycle {i + 1}"
    out = f.cycle(None)  # imu_timeout_cycles + 1 cycles without a frame
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    _assert_ramps_to_zero(f, None)
    assert not f.out.enable
    assert f.state.monitor.diag.timeout == 1
    _recover(f)
    assert f.out.faults == 0


def test_bad_crc_degrades_in_the_same_cycle():
    f = active_feeder()
    f.run(10, -2.0)
    out = f.cycle(-2.0, imu_e2e_ok=False)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_E2E
    assert f.state.monitor.diag.crc == 1
    assert abs(out.torque_front_nm) < 2.0 * 300 * R_W / 2  # already ramping down
    _recover(f)


def test_counter_jump_over_limit_degrades_and_within_limit_does_not():
    f = active_feeder()
    f.imu_counter = (f.imu_counter + MON.counter_max_jump - 1) & 15  # delta == max jump: accepted
    out = f.cycle(wiggle(1))
    assert out.state == ACTIVE
    f.imu_counter = (f.imu_counter + MON.counter_max_jump) & 15  # delta == max jump + 1
    out = f.cycle(wiggle(2))
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_E2E
    assert f.state.monitor.diag.counter == 1


def test_repeated_counter_is_ignored_then_times_out():
    f = active_feeder()
    ctr = f.imu_counter
    f.cycle(wiggle(0), imu_counter=ctr)  # new frame, accepted
    for i in range(IMU_TIMEOUT_CYCLES):
        out = f.cycle(wiggle(i), imu_counter=ctr)  # repeats: stale data, no fault by itself
        assert out.state == ACTIVE
    out = f.cycle(wiggle(9), imu_counter=ctr)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    assert not out.faults & ControllerFault.IMU_E2E
    assert f.state.monitor.diag.counter == IMU_TIMEOUT_CYCLES + 1


@pytest.mark.parametrize("value, counter_attr", [
    (math.nan, "sna"),  # SNA decodes to NaN
    (math.inf, "range"),
    (MON.zb_ddot_max_mps2 * 1.0001, "range"),  # just over the plausibility bound
    (-1e300, "range"),
])
def test_bad_value_degrades_immediately(value, counter_attr):
    f = active_feeder()
    out = f.cycle(value)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_RANGE
    assert getattr(f.state.monitor.diag, counter_attr) == 1
    _recover(f)


def test_value_at_plausibility_bound_is_accepted():
    f = active_feeder(50.0)
    out = f.cycle(MON.zb_ddot_max_mps2)
    assert out.state == ACTIVE


def test_frozen_sensor_detected_at_stated_frame():
    f = active_feeder()
    for i in range(FROZEN_CYCLES - 1):
        out = f.cycle(0.123)
        assert out.state == ACTIVE, f"frozen too early at {i + 1}"
    out = f.cycle(0.123)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_FROZEN
    assert f.state.monitor.diag.frozen == 1
    _recover(f)


def test_speed_low_withdraws_and_hysteresis_rearms():
    f = active_feeder()
    f.speed_mps = MON.speed_min_mps  # at the threshold: still fine (below is low)
    out = f.run_varying(5, speed=True)
    assert out.state == ACTIVE
    f.speed_mps = MON.speed_min_mps - 0.01
    out = f.cycle(wiggle(4), speed=True)  # withdrawn on the first low-speed frame
    assert out.state == DEGRADED and out.faults & ControllerFault.SPEED_LOW
    f.speed_mps = MON.speed_min_mps + 0.5 * MON.speed_hysteresis_mps  # inside the hysteresis
    out = f.run_varying(RECOVERY_CYCLES + 10)
    assert out.state == DEGRADED
    f.speed_mps = MON.speed_min_mps + MON.speed_hysteresis_mps
    _recover(f, slack=5)  # the next ESC frame (10 ms) must report the speed first
    # speed low never latches FAULT, however long it lasts
    f.speed_mps = 0.0
    out = f.run_varying(LATCH_CYCLES * 2)
    assert out.state == DEGRADED


def test_speed_timeout():
    f = active_feeder()
    f.cycle(wiggle(0), speed=True)
    for i in range(SPEED_TIMEOUT_CYCLES):
        out = f.cycle(wiggle(i), speed=False)
    assert out.state == ACTIVE
    out = f.cycle(wiggle(2), speed=False)
    assert out.state == DEGRADED and out.faults & ControllerFault.SPEED_TIMEOUT


def test_inverter_fault_state_degrades():
    f = active_feeder()
    f.inv_state = InverterState.FAULT
    out = f.cycle(wiggle(1), inverters=True)
    assert out.state == DEGRADED and out.faults & ControllerFault.INVERTER
    f.inv_state = InverterState.RUNNING
    _recover(f, slack=10)  # the next status frame (20 ms) must report RUNNING first


def test_persistent_data_fault_latches_and_never_recovers():
    f = active_feeder()
    # bad CRC on every frame: b1 is set from the first one and latches fault_latch_cycles later
    out = f.run(LATCH_CYCLES - 1, 0.1, imu_e2e_ok=False)
    assert out.state == DEGRADED
    out = f.cycle(0.1, imu_e2e_ok=False)
    assert out.state == FAULT
    out = f.run_varying(RECOVERY_CYCLES * 4)
    assert out.state == FAULT and out.torque_front_nm == 0.0 and not out.enable


def test_silent_imu_degrades_but_never_latches_and_recovers():
    # A stopped plant or IMU (timeouts) is recoverable however long it lasts: the issue asks that
    # restarting a peer brings the system back to ACTIVE.
    f = active_feeder()
    out = f.run(IMU_TIMEOUT_CYCLES + 3 * LATCH_CYCLES, None)
    assert out.state == DEGRADED and out.faults & ControllerFault.IMU_TIMEOUT
    assert out.torque_front_nm == 0.0 and not out.enable
    _recover(f)


def test_imu_status_fault_latches_immediately():
    f = active_feeder()
    out = f.cycle(wiggle(1), imu_status=ImuStatus.FAULT)
    assert out.state == FAULT
    out = f.run_varying(RECOVERY_CYCLES * 2)
    assert out.state == FAULT


def test_consecutive_overruns_latch_single_ones_warn():
    f = active_feeder()
    out = f.cycle(wiggle(1), overrun=True)
    assert out.state == ACTIVE and out.faults & ControllerFault.OVERRUN
    out = f.run_varying(RECOVERY_CYCLES)
    assert not out.faults & ControllerFault.OVERRUN
    out = f.run_varying(OVERRUN_CYCLES - 1, overrun=True)
    assert out.state == ACTIVE
    out = f.cycle(wiggle(4), overrun=True)
    assert out.state == FAULT


def test_shell_rejections_end_in_diagnostics():
    f = Feeder()
    f.inp.clear()
    f.cycle(0.1)
    inp = f.inp
    inp.clear()
    inp.rej_dlc, inp.rej_unknown_id = 3, 2
    core.step(f.state, inp, 10**9)
    d = f.state.monitor.diag
    assert (d.dlc, d.unknown_id) == (3, 2)


# --- gain schedule ------------------------------------------------------------------------

def target_kp(mode: str, k: float, cal=None) -> float:
    """The schedule the loop runs (GainSchedule.target_for), in a given mode."""
    return GainSchedule(cal_with(cal, gain=dict(mode=mode))).target_for(k)


@pytest.mark.parametrize("k, kp", [(3.0, 300.0), (4.0, 150.0), (5.0, 75.0)])
def test_table_mode_reproduces_table9(k, kp):
    # Table 9 is the calibration's breakpoints: exact at the breakpoints
    assert target_kp("table", k, CAL) == kp
    # budget mode gives the same at the breakpoints (Kp 2^k = 2400), up to pow rounding
    assert target_kp("budget", k, CAL) == pytest.approx(kp, rel=1e-12)


def test_table_mode_interpolates_and_clamps():
    assert target_kp("table", 3.5, CAL) == pytest.approx(225.0, rel=1e-12)
    assert target_kp("table", 1.0, CAL) == 300.0
    assert target_kp("table", 9.0, CAL) == 75.0


def test_budget_mode_clamps_to_kp_range():
    assert target_kp("budget", 0.0, CAL) == min(CAL.gain.budget_kp_times_2k, CAL.gain.kp_max)
    assert target_kp("budget", 0.0, cal_with(gain=dict(kp_max=600.0))) == 600.0
    assert target_kp("budget", 12.0, CAL) == CAL.gain.kp_min


def test_gain_changes_are_rate_limited():
    cal = cal_with(gain=dict(mode="table", kp_initial=75.0))
    g = GainSchedule(cal)
    step = CAL.gain.kp_rate_kg_per_s * CAL.control.period_s
    kps = [g.update(3.0, True, CAL.control.period_s) for _ in range(2000)]
    diffs = [b - a for a, b in zip([75.0] + kps, kps)]
    assert max(diffs) <= step * (1 + 1e-12)
    assert kps[-1] == 300.0
    n_expected = math.ceil((300.0 - 75.0) / step)
    assert kps[n_expected - 2] < 300.0


def test_gain_slew_is_a_rate_in_time_not_per_cycle():
    # a burst of cycles 0.1 ms apart slews Kp by rate * 0.1 ms each, never by a period's step
    g = GainSchedule(cal_with(gain=dict(mode="table", kp_initial=75.0)))
    kps = [g.update(3.0, True, 1e-4) for _ in range(100)]  # 10 ms of cycles
    assert kps[-1] - 75.0 == pytest.approx(CAL.gain.kp_rate_kg_per_s * 100 * 1e-4, rel=1e-9)
    assert g.update(3.0, True, -1.0) == kps[-1]  # time going backwards allows no step
    assert g.update(3.0, True, 5.0) - kps[-1] == pytest.approx(step_kg := CAL.gain.kp_rate_kg_per_s
                                                               * CAL.control.period_s, rel=1e-9)
    assert step_kg > 0  # a stall allows one period's step, not 5 s of slew


def test_gain_holds_initial_until_estimator_valid():
    g = GainSchedule(cal_with(gain=dict(mode="budget")))
    assert g.update(math.nan, False, CAL.control.period_s) == CAL.gain.kp_initial


@pytest.mark.parametrize("k, prev, expected", [
    (2.9, 15, 0), (3.0, 15, 1), (4.5, 15, 2), (9.5, 15, 7),
    (3.1, 0, 0),    # inside the hysteresis above the A|B boundary: stays A
    (3.15, 0, 1),   # at boundary + hysteresis: moves
    (2.9, 1, 1),    # inside hysteresis below: stays B
    (2.84, 1, 0),   # below boundary - hysteresis: moves
    (5.5, 0, 3),    # jumps several classes at once
])
def test_road_class_hysteresis(k, prev, expected):
    assert classify(k, prev, CAL.road_class.boundaries_k, CAL.road_class.hysteresis_k) == expected


# --- property tests: invariants for any input sequence ---------------------------------------

garbage = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(-50.0, 50.0),
    st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, math.nan]),
)
event = st.tuples(
    st.sampled_from(["good", "good", "good", "drop", "repeat", "crc", "randctr", "status"]),
    garbage,  # zb value
    st.integers(0, 20),  # random counter (also out of the 4-bit range)
    st.one_of(st.none(), garbage),  # speed frame value (None: no frame)
    st.one_of(st.none(), garbage),  # inverter available torque (None: no frame)
    st.integers(-2, 9),  # inverter state (also invalid)
    st.booleans(),  # overrun
)

# Fast arming, high gain, tiny thermal budget and fast latching so short sequences reach every
# regime: saturation, derating, degraded ramps and latched faults.
PROP_CAL = cal_with(
    gain=dict(mode="fixed", kp_initial=600.0),
    monitor=dict(recovery_ms=4.0, slow_recovery_ms=0.0, frozen_ms=6.0,
                 fault_latch_ms=80.0, imu_timeout_ms=4.0),
    limits=dict(peak_duration_s=0.02),
)


@settings(max_examples=2500, deadline=None)
@given(st.lists(event, min_size=1, max_size=80))
def test_command_invariants_for_any_input_sequence(events):
    cal = PROP_CAL
    state = core.make_state(cal)
    inp = core.Inputs()
    peak = cal.limits.torque_peak_nm
    step_nm = cal.limits.max_torque_rate_nm_per_s * cal.control.period_s
    prev = 0.0
    ctr = 0
    t_ns = 0
    for kind, zb, rctr, speed, avail, inv_state, overrun in events:
        inp.clear()
        if kind != "drop":
            inp.imu_new = True
            inp.imu_e2e_ok = kind != "crc"
            inp.imu_zb_ddot_mps2 = zb
            inp.imu_status = 1 if kind == "status" else 0
            if kind == "randctr":
                inp.imu_counter = rctr
            elif kind == "repeat":
                inp.imu_counter = (ctr - 1) & 15
            else:
                inp.imu_counter = ctr
                ctr = (ctr + 1) & 15
        if speed is not None:
            inp.speed_new = True
            inp.speed_counter = rctr & 15
            inp.speed_mps = abs(speed) if speed == speed else speed
        if avail is not None:
            for i in range(4):
                inp.inv_new[i] = True
                inp.inv_counter[i] = (rctr + i) & 15
                inp.inv_state[i] = inv_state
                inp.inv_tq_avail_nm[i] = avail
        inp.overrun = overrun
        t_ns += 2_000_000
        _, out = core.step(state, inp, t_ns)
        front, rear = out.torque_front_nm, out.torque_rear_nm
        assert rear == -front  # exact mirror: no net longitudinal force
        assert -peak <= front <= peak
        assert abs(front - prev) <= step_nm * (1 + 1e-12)
        assert abs(front) <= max(out.soft_limit_nm, abs(prev) - step_nm) + 1e-9
        if out.state != ACTIVE:
            assert abs(front) <= max(0.0, abs(prev) - step_nm) + 1e-9  # only ramping down
            if front == 0.0:
                assert not out.enable
        assert math.isfinite(out.kp) and out.state in (INIT, STANDBY, ACTIVE, DEGRADED, FAULT)
        prev = front


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-5.0, 5.0), min_size=60, max_size=200))
def test_good_inputs_follow_the_law_when_unsaturated(values):
    f = Feeder(fixed(100.0, monitor=dict(recovery_ms=4.0, frozen_ms=10_000.0)))
    f.until_active()
    prev = f.out.torque_front_nm
    for zb in values:
        out = f.cycle(zb)
        want = -100.0 * zb * R_W / 2.0
        if abs(want - prev) <= STEP:  # reachable within one rate step: followed exactly
            assert out.torque_front_nm == pytest.approx(want, rel=1e-12, abs=1e-12)
        prev = out.torque_front_nm


def test_silent_inverters_degrade_without_latching_but_a_faulty_one_latches():
    f = active_feeder()
    n = INVERTER_TIMEOUT_CYCLES + 2 * LATCH_CYCLES
    for _ in range(n):  # no INV_xx_Status at all: a stopped plant
        out = f.cycle(wiggle(f.n), inverters=False)
    assert out.state == DEGRADED and out.faults & ControllerFault.INVERTER
    _recover(f, slack=INVERTER_TIMEOUT_CYCLES)
    f.inv_state = InverterState.FAULT  # a live inverter that keeps reporting FAULT
    for _ in range(LATCH_CYCLES + 10):
        out = f.cycle(wiggle(f.n), inverters=True)
    assert out.state == FAULT


@pytest.mark.parametrize("garbage", [[2], 2.5, "RUNNING", None, 99])
def test_an_inverter_state_of_any_value_is_a_fault_never_an_exception(garbage):
    f = Feeder()
    inp = f.inp
    inp.clear()
    inp.inv_new[0], inp.inv_e2e_ok[0], inp.inv_counter[0], inp.inv_state[0] = True, True, 0, garbage
    _, out = core.step(f.state, inp, 0)
    assert f.state.monitor.inv_state[0] == InverterState.FAULT and out.torque_front_nm == 0.0


@pytest.mark.parametrize("kind", ["float", "numpy", "bool"])
def test_an_inverter_state_equal_to_a_state_in_another_type_never_raises(kind):
    """A state that equals a valid one (2.0, a numpy int, True == 1) is taken as that state, as Python's ``==``
    says, and never raises: compiled, a list typed for ints checked each item where it was read (review)."""
    import numpy as np

    state = {"float": float(InverterState.RUNNING), "numpy": np.int64(InverterState.RUNNING), "bool": True}[kind]
    f = Feeder()
    inp = f.inp
    inp.clear()
    inp.inv_new[0], inp.inv_e2e_ok[0], inp.inv_counter[0], inp.inv_state[0] = True, True, 0, state
    core.step(f.state, inp, 0)
    assert f.state.monitor.inv_state[0] == state

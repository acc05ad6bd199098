"""Safety layer on its own: allow-list, mirroring, torque clamp, rate limit and I^2t budget."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cantools

import rideblend_dbc
from firmware_py import safety
from firmware_py.safety import TorqueLimiter
from test_firmware_support import default_cal

CAL = default_cal()
LIM = CAL.limits
DT = CAL.control.period_s
STEP = LIM.max_torque_rate_nm_per_s * DT  # Nm per cycle
PEAK = LIM.torque_peak_nm
CONT = LIM.torque_cont_nm
BUDGET = LIM.thermal_budget_nm2s


STALL_S = CAL.monitor.imu_timeout_ms * 1e-3


def limiter() -> TorqueLimiter:
    return TorqueLimiter(LIM, DT, STALL_S)


def settle(lim: TorqueLimiter, request: float, cycles: int = 100, avail: float = math.nan) -> float:
    """Steps of one period towards ``request``; the thermal budget is left as it was before."""
    out = 0.0
    energy, derated = lim.energy_nm2s, lim.derated
    for _ in range(cycles):
        out = lim.step(request, True, avail, DT)
        lim.energy_nm2s, lim.derated = energy, derated
    return out


def test_allow_list_is_exactly_the_frames_the_dbc_gives_the_controller():
    # against the DBC read by cantools itself, not against the codec that derives the list
    db = cantools.database.load_file(str(rideblend_dbc.DBC_PATH), strict=True)
    rbc = {m.frame_id for m in db.messages if m.senders == ["RBC"]}
    assert safety.ALLOWED_TX_IDS == rbc
    # and that is the contract's seven frames: torque requests, status, diagnostics
    assert rbc == {0x0B0, 0x0B1, 0x200, 0x210, 0x211, 0x212, 0x213}
    for fid in rbc:
        assert safety.tx_allowed(fid)
    # received frames (IMU, ESC, inverter status) and neighbours must never be sent by the RBC
    for fid in (0x0A0, 0x0C0, 0x1A0, 0x1A1, 0x1A2, 0x1A3, 0x0B2, 0x201, 0x214, 0x7FF, 0):
        assert not safety.tx_allowed(fid)


@given(st.floats(allow_nan=False, allow_infinity=False, width=64))
def test_mirror_is_exact(front):
    f, r = safety.mirror(front)
    assert f == front and r == -front and safety.is_mirrored(f, r)
    assert f + r == 0.0


def test_is_mirrored_rejects_any_difference():
    assert not safety.is_mirrored(100.0, -100.0000000001)
    assert not safety.is_mirrored(100.0, 100.0)


@pytest.mark.parametrize("request_nm, expected", [
    (PEAK - 0.001, PEAK - 0.001),  # just under: passes unchanged
    (PEAK, PEAK),                  # at
    (PEAK + 0.001, PEAK),          # just over: clamped
    (1e9, PEAK),
    (-(PEAK + 0.001), -PEAK),
])
def test_peak_clamp_boundaries(request_nm, expected):
    assert settle(limiter(), request_nm) == pytest.approx(expected, rel=0, abs=1e-9)


@pytest.mark.parametrize("request_nm, expected", [
    (STEP - 0.001, STEP - 0.001),  # just under the per-cycle rate limit: one step gets there
    (STEP, STEP),
    (STEP + 0.001, STEP),          # just over: limited to one rate step
    (-(STEP + 5.0), -STEP),
])
def test_rate_limit_boundaries(request_nm, expected):
    lim = limiter()
    assert lim.step(request_nm, True, math.nan, DT) == pytest.approx(expected, rel=0, abs=1e-9)


def test_rate_limited_ramp_takes_the_expected_cycles():
    lim = limiter()
    n = math.ceil(PEAK / STEP)
    outs = [lim.step(PEAK, True, math.nan, DT) for _ in range(n)]
    assert outs[-2] < PEAK and outs[-1] == PEAK
    # withdrawal of permission ramps back to zero at the same rate, never jumps
    outs = [lim.step(PEAK, False, math.nan, DT) for _ in range(n)]
    assert outs[0] == pytest.approx(PEAK - STEP, abs=1e-9) and outs[-1] == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300])
def test_non_finite_request_means_zero(bad):
    lim = limiter()
    settle(lim, 500.0)
    out = lim.step(bad, True, math.nan, DT)
    assert out == pytest.approx(500.0 - STEP, abs=1e-9)


@pytest.mark.parametrize("avail, expected", [
    (CONT - 0.1, CONT - 0.1), (CONT, CONT), (PEAK + 100.0, PEAK), (0.0, 0.0),
    (math.nan, PEAK),  # unknown availability is not a limit (the monitor turns live NaN into 0)
    (-5.0, PEAK),      # negative garbage is ignored here; the monitor maps it to 0
])
def test_inverter_available_torque_limits(avail, expected):
    assert settle(limiter(), 2 * PEAK, avail=avail) == pytest.approx(expected, abs=1e-9)


def test_thermal_budget_boundaries():
    # just under the budget: still peak; at: derated to continuous; recovery below the fraction
    lim = limiter()
    settle(lim, CONT)  # at exactly continuous torque the budget neither fills nor drains
    lim.energy_nm2s = BUDGET * (1 - 1e-9)
    lim.step(CONT, True, math.nan, DT)  # T == T_cont: budget unchanged
    assert not lim.derated
    lim.energy_nm2s = BUDGET
    lim.step(CONT, True, math.nan, DT)
    assert lim.derated
    assert settle(lim, PEAK, cycles=200) == pytest.approx(CONT, abs=1e-9)  # held at continuous
    lim.energy_nm2s = LIM.thermal_recover_fraction * BUDGET * (1 + 1e-9)
    lim.step(CONT, True, math.nan, DT)  # command is CONT here (held at the derated limit)
    assert lim.derated  # just above the recovery level
    lim.step(0.0, True, math.nan, DT)  # cools by T_cont^2 * dt
    assert not lim.derated
    assert settle(lim, PEAK) == PEAK


def test_thermal_budget_peak_duration():
    """Full peak from cold lasts peak_duration_s, then derates (I^2t: budget / (Tp^2 - Tc^2))."""
    lim = limiter()
    ramp = math.ceil(PEAK / STEP)
    settle(lim, PEAK, ramp)
    n_peak = int(LIM.peak_duration_s / DT)
    for _ in range(n_peak - 2):
        lim.step(PEAK, True, math.nan, DT)
    assert not lim.derated  # 2 cycles (4 ms) before the budget is spent
    for _ in range(4):
        lim.step(PEAK, True, math.nan, DT)
    assert lim.derated


def test_continuous_torque_never_derates_and_just_over_does():
    lim = limiter()
    settle(lim, CONT)
    for _ in range(50_000):  # 100 s at exactly continuous
        lim.step(CONT, True, math.nan, DT)
    assert not lim.derated and lim.energy_nm2s == 0.0
    over = CONT + 50.0
    settle(lim, over)
    cycles = BUDGET / ((over ** 2 - CONT ** 2) * DT)
    for _ in range(int(cycles) - 5):
        lim.step(over, True, math.nan, DT)
    assert not lim.derated
    for _ in range(10):
        lim.step(over, True, math.nan, DT)
    assert lim.derated


def test_stalled_loop_dt_is_capped():
    lim = limiter()
    lim.stall_s = math.inf  # the thermal cap on its own (the stall reset is tested below)
    settle(lim, PEAK)
    lim.step(PEAK, True, math.nan, 1e6)  # a huge dt must not spend the budget at once
    assert lim.energy_nm2s == pytest.approx((PEAK ** 2 - CONT ** 2) * 10 * DT, rel=1e-12)
    lim.step(PEAK, True, math.nan, -1.0)  # clock going backwards: no integration
    assert lim.energy_nm2s == pytest.approx((PEAK ** 2 - CONT ** 2) * 10 * DT, rel=1e-12)


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=2000, deadline=None)
@given(st.lists(st.tuples(floats, st.booleans(), floats, st.floats(-1.0, 1.0)), min_size=1, max_size=60))
def test_limiter_invariants_for_any_sequence(seq):
    lim = TorqueLimiter(LIM, DT, STALL_S)
    lim.budget_nm2s = 1e4  # a tiny budget so derating happens inside short sequences
    lim.recover_nm2s = 5e3
    prev = 0.0
    for request, permitted, avail, dt in seq:
        out = lim.step(request, permitted, avail, dt)
        if dt > STALL_S:
            prev = 0.0  # a stall: the command starts again from zero
        # the step this cycle may take: rate * dt, at most one period's, none for dt <= 0
        allowed = LIM.max_torque_rate_nm_per_s * min(max(dt, 0.0), DT)
        assert -PEAK <= out <= PEAK
        assert abs(out - prev) <= allowed * (1 + 1e-12) + 1e-12
        soft = lim.soft_limit_nm
        assert abs(out) <= max(soft, abs(prev) - allowed) + 1e-9
        if not permitted:
            assert abs(out) <= max(0.0, abs(prev) - allowed) + 1e-9
        prev = out


def test_rate_limit_is_in_time_and_a_stall_restarts_from_zero():
    lim = limiter()
    settle(lim, 500.0)
    assert lim.torque_nm == 500.0
    # a burst: ten cycles 0.1 ms apart move the command by rate * 1 ms in all, not ten steps
    for _ in range(10):
        out = lim.step(-PEAK, True, math.nan, 1e-4)
    assert out == pytest.approx(500.0 - LIM.max_torque_rate_nm_per_s * 1e-3, rel=1e-12)
    # a gap longer than the stall time (the IMU timeout): the inverters dropped the old request, so the
    # command starts again from zero instead of ramping down from a torque computed before the stall
    out = lim.step(400.0, True, math.nan, STALL_S * 1.01)
    assert out == pytest.approx(min(400.0, STEP), rel=1e-12)
    lim2 = limiter()
    settle(lim2, 500.0)
    assert lim2.step(500.0, False, math.nan, STALL_S * 1.01) == 0.0


def test_the_receive_check_table_covers_every_frame_the_dbc_sends_to_the_controller():
    db = cantools.database.load_file(str(rideblend_dbc.DBC_PATH), strict=True)
    received = {m.name for m in db.messages if any("RBC" in s.receivers for s in m.signals)}
    rows = safety.rx_checks(CAL.monitor)
    assert {r.msg for r in rows} == received and len(rows) == len(received)
    for r in rows:  # every row is an E2E-protected source with a timeout
        assert "E2EDataIDBase" in db.get_message_by_name(r.msg).dbc.attributes
        # a timeout longer than the source's cycle time and at most the stated maximum
        cycle_ns = db.get_message_by_name(r.msg).cycle_time * 1_000_000
        assert cycle_ns < r.timeout_ns <= 100_000_000
        assert 1 <= r.max_counter_jump and r.timeout_bit and r.e2e_bit

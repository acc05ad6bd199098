"""Sender conflicts at the inverter: a second node on RB_TorqueReq_x never takes the motors over.

Pure: the inverter gets decoded frames with the time they arrive (``now_ns``) and is stepped
per plant period; time is simulated, nothing sleeps.
"""
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_sim.config import load_plant_config
from plant_sim.inverter import FAULT, FAULT_CONFLICT, FAULT_TIMEOUT, READY, RUNNING, Inverter
from rideblend_dbc.codec import Codec
from rideblend_dbc.enums import InverterFault

CFG = load_plant_config()
IC = CFG.inverter
PNS = CFG.sim.period_ns
DT = CFG.sim.period_s
HOLD_NS = int(round(IC.conflict_hold_ms * 1e6))
CODEC = Codec()
ID_F = CODEC.spec("RB_TorqueReq_F").frame_id
#: the lag's factor per period: after a zero target, |torque| shrinks by this per step
LAG = math.exp(-DT / (IC.torque_tau_ms * 1e-3))


def frame(torque_nm, counter, enable=1, right_nm=None):
    data = CODEC.encode("RB_TorqueReq_F", {"RB_TorqueReq_F_Enable": enable, "RB_TorqueReq_F_Left": torque_nm,
                                           "RB_TorqueReq_F_Right": torque_nm if right_nm is None else right_nm},
                        counter=counter & 0x0F)
    return CODEC.decode(ID_F, data)


def bad_crc(torque_nm, counter):
    """A request whose CRC byte is wrong (flipped bits: never the right one by chance)."""
    data = bytearray(CODEC.encode("RB_TorqueReq_F", {"RB_TorqueReq_F_Enable": 1, "RB_TorqueReq_F_Left": torque_nm,
                                                     "RB_TorqueReq_F_Right": torque_nm}, counter=counter & 0x0F))
    data[0] ^= 0x5A
    return CODEC.decode(ID_F, bytes(data))


def fl():
    return Inverter(IC, DT, "FL")


def run_controller(inv, steps, torque_nm=10.0, start=0, counter0=0):
    """The controller alone: one request per period, counter + 1 each."""
    for k in range(steps):
        n = start + k
        inv.receive(frame(torque_nm, counter0 + k), n * PNS)
        inv.step(n * PNS)
    return start + steps, counter0 + steps


def test_fault_bit_is_the_contracts():
    assert FAULT_CONFLICT == InverterFault.SENDER_CONFLICT == 1 << 5


@pytest.mark.parametrize("offset", [1, 2, 8, 15])
def test_intruder_with_a_valid_crc_takes_over_nothing(offset):
    # the issue's attack (offset 1: counter = controller's + 1, 1500 N m), and interleavings
    # further ahead or one behind (15): each is a conflict by the second intruder frame at most
    inv = fl()
    n, c = run_controller(inv, 50)
    assert inv.state == RUNNING and inv.torque_nm == pytest.approx(10.0, rel=1e-6)
    t_attack = n * PNS
    torques, first_conflict = [], None
    for k in range(100):  # 200 ms: the controller's frame, then the intruder's, in every period
        now = (n + k) * PNS
        inv.receive(frame(10.0, c + k), now)
        inv.receive(frame(1500.0, c + k + offset), now)
        before = inv.torque_nm
        inv.step(now)
        torques.append(inv.torque_nm)
        if inv.conflict_held(now):
            first_conflict = first_conflict if first_conflict is not None else now
            assert inv.state == FAULT and inv.faults & FAULT_CONFLICT and inv.target_nm == 0.0
            assert abs(inv.torque_nm) <= abs(before) * LAG + 1e-9  # decays with the motor lag, never rises
    # revealed by the intruder's first frame (its counter continues or repeats the sequence)
    # or, for offset 1, by the controller's next one: at most one period of the intruder's request
    assert first_conflict is not None and first_conflict - t_attack <= PNS
    exposure = IC.rate_limit_nm_per_s * DT  # one rate-limited period towards 1500 N m
    assert max(abs(t) for t in torques) <= 10.0 + exposure
    assert inv.conflicts == 1 and inv.rejected["conflict"] >= 99
    assert abs(inv.torque_nm) < 1e-6  # 200 ms of zero target: e^-100 of the start


def test_conflict_holds_for_the_hold_time_then_clears_to_zero_until_a_fresh_request():
    inv = fl()
    n, c = run_controller(inv, 20, torque_nm=300.0)
    now = n * PNS
    inv.receive(frame(300.0, c), now)
    inv.receive(frame(900.0, c), now)  # the same counter with other data
    t_c = now
    assert inv.conflict_held(now) and inv.conflicts == 1
    # the controller goes on alone: conflict-free requests, each still held off until t_c + hold
    k = 0
    while True:
        k += 1
        now = (n + k) * PNS
        accepted = inv.receive(frame(300.0, c + k), now)
        inv.step(now)
        if now - t_c < HOLD_NS:
            assert not accepted and inv.state == FAULT and inv.target_nm == 0.0
            assert inv.faults & FAULT_CONFLICT and not inv.faults & FAULT_TIMEOUT  # requests do come
        else:
            break
    # the first request at t_c + hold is used again
    assert now - t_c == HOLD_NS and accepted and inv.state == RUNNING and not inv.faults & FAULT_CONFLICT
    assert inv.rejected["conflict"] == k - 1 + 1  # the revealing frame + the held-off ones
    # without a request after the hold: READY at zero torque, never the last request before it
    inv2 = fl()
    n, c = run_controller(inv2, 20, torque_nm=300.0)
    inv2.receive(frame(300.0, c), n * PNS)
    inv2.receive(frame(-900.0, c), n * PNS)
    for k in range(HOLD_NS // PNS + 3):
        inv2.step((n + k) * PNS)
    assert inv2.state == FAULT and inv2.faults == FAULT_TIMEOUT and inv2.target_nm == 0.0  # silent since: timeout


def test_a_conflict_that_goes_on_never_clears():
    inv = fl()
    n, c = run_controller(inv, 10)
    for k in range(1000):  # 2 s, ten holds long; the intruder sends every 10th period only
        now = (n + k) * PNS
        inv.receive(frame(10.0, c + k), now)
        if k % 10 == 0:
            inv.receive(frame(1500.0, c + k + 1), now)
        inv.step(now)
        if k >= 1:  # the intruder's first frame is used for one period; the controller's next reveals it
            assert inv.state == FAULT and inv.target_nm == 0.0, k
    assert inv.conflicts == 1


def test_stale_repeats_lost_frames_and_restarts_are_no_conflict():
    inv = fl()
    n, c = run_controller(inv, 10)
    now = n * PNS
    same = frame(10.0, c - 1)  # the last frame again: stale, not a second sender
    assert not inv.receive(same, now) and inv.rejected["counter"] == 1
    # lost frames: up to the timeout's worth of periods (5 at 10 ms / 2 ms) between two frames
    for gap in (2, 3, 4, 5):
        c += gap
        n += gap
        inv.receive(frame(20.0, c), n * PNS)
        inv.step(n * PNS)
    assert inv.conflicts == 0
    # a controller restart after a silence: its counter starts at 0 with other data
    n += int(IC.request_timeout_ms * 1e6 / PNS) + 2
    run_controller(inv, 10, torque_nm=5.0, start=n, counter0=c - 1)  # c - 1: would be a "repeat" before
    assert inv.conflicts == 0 and inv.state == RUNNING
    # a restart without silence whose counter lands ahead (here 12 -> 0: 4 steps, beyond
    # max_counter_delta) is a single wrong sequence (resynchronised), not two sequences
    inv = fl()
    n, c = run_controller(inv, 10, counter0=3)
    n, c = run_controller(inv, 10, start=n, counter0=16)
    assert inv.conflicts == 0 and inv.rejected["counter"] == 1 and inv.state == RUNNING


@pytest.mark.parametrize("back", range(1, IC.max_counter_delta + 1))
def test_a_counter_that_steps_back_within_the_timeout_is_a_conflict(back):
    # one sender never steps backwards: 1..max_counter_delta behind the last frame is a second
    # sequence (a restart without a silence that lands there cannot be told from one); after a
    # silence of request_timeout_ms the same step is a fresh start
    inv = fl()
    n, c = run_controller(inv, 10, counter0=3)
    inv.receive(frame(10.0, c - 1 - back), n * PNS)
    assert inv.conflicts == 1 and inv.conflict_held(n * PNS)
    inv = fl()
    n, c = run_controller(inv, 10, counter0=3)
    n += int(IC.request_timeout_ms * 1e6 / PNS) + 1
    assert inv.receive(frame(10.0, c - 1 - back), n * PNS) and inv.conflicts == 0


def test_the_review_attack_two_frames_ahead_per_period_is_caught_in_the_first_period():
    # the reviewer's attack: after the controller's counter c, the intruder's c+1 and c+2 at
    # 1500 N m; c+1 from the controller then steps back behind c+2
    inv = fl()
    n, c = run_controller(inv, 50)
    torques = []
    for k in range(40):
        now = (n + k) * PNS
        inv.receive(frame(10.0, c + k), now)
        inv.receive(frame(1500.0, c + k + 1), now + PNS // 20)
        inv.receive(frame(1500.0, c + k + 2), now + PNS // 10)
        inv.step(now + PNS // 2)
        torques.append(inv.torque_nm)
        if k >= 1:
            assert inv.conflict_held(now) and inv.state == FAULT and inv.target_nm == 0.0
    assert max(torques) <= 10.0 + IC.rate_limit_nm_per_s * DT and inv.conflicts == 1


# ------------------------------------------------------------------ property

#: the controller in one period: (sends?, enable, torque, bad-CRC frames beside it); a lost burst
#: of k frames is ("lose", k): k periods in which its counter advances but nothing arrives
_CTRL = st.one_of(
    st.tuples(st.booleans(), st.booleans(), st.floats(-1500.0, 1500.0), st.integers(0, 2)),
    st.tuples(st.just("lose"), st.integers(1, 8)),
    st.integers(1, 60),  # a silence of that many periods (the controller sends nothing)
)
#: intruder frames of one period: (counter offset from the controller's, enable, torque, right = left?)
_INTR = st.lists(st.tuples(st.integers(0, 15), st.booleans(), st.floats(-3000.0, 3000.0), st.booleans()),
                 max_size=2)


@settings(max_examples=200, deadline=None)
@given(prefix=st.lists(_CTRL, max_size=30),
       attack=st.lists(st.tuples(_CTRL, _INTR, st.booleans()), max_size=30),
       tail=st.lists(_CTRL, max_size=90))
def test_torque_within_limits_and_zero_from_a_conflict_until_it_clears(prefix, attack, tail):
    """Arbitrary requests of the controller and of an intruder, at arbitrary times (silences of
    up to 120 ms, bursts of lost frames, bad CRCs, either order within a period): the controller
    alone, then both, then the controller alone for long enough to clear a conflict."""
    inv = fl()
    state = {"n": 0, "counter": 0, "intruded": False}

    def period(frames):
        now = state["n"] * PNS
        for who, d in frames:
            state["intruded"] |= who == "intr"
            inv.receive(d, now)
        before = inv.torque_nm
        inv.step(now)
        state["n"] += 1
        # limits, always
        assert abs(inv.torque_nm) <= IC.peak_torque_nm
        assert abs(inv.target_nm) <= inv.tq_avail_nm <= IC.peak_torque_nm
        if inv.conflict_held(now):
            assert inv.state == FAULT and inv.faults & FAULT_CONFLICT and inv.target_nm == 0.0
            assert abs(inv.torque_nm) <= abs(before) * LAG + 1e-9
        if inv.last_conflict_ns is not None and inv.target_nm != 0.0:
            # nonzero only from a request accepted after the conflict cleared
            assert inv.last_accept_ns >= inv.last_conflict_ns + HOLD_NS
        if inv.state == READY:
            assert inv.target_nm == 0.0

    def controller(c, intr=None, intruder_first=False):
        if isinstance(c, int):
            for _ in range(c):
                period([])
            return
        if c[0] == "lose":
            for _ in range(c[1]):
                state["counter"] += 1
                period([])
            return
        sends, enable, tq, bad = c
        frames = []
        if sends:
            state["counter"] += 1
            frames.append(("ctrl", frame(tq, state["counter"], int(enable))))
        frames += [("bad", bad_crc(1500.0, state["counter"] + 1))] * bad
        intr_frames = [("intr", frame(t, state["counter"] + off, int(en), right_nm=t if same else -t))
                       for off, en, t, same in intr or ()]
        period(intr_frames + frames if intruder_first else frames + intr_frames)

    for c in prefix:
        controller(c)
    assert inv.conflicts == 0  # no false alarm: the controller alone is never a conflict
    for c, intr, first in attack:
        controller(c, intr, first)
    if not state["intruded"]:
        assert inv.conflicts == 0
    for c in tail:
        controller(c)


#: one period of an intruder: 1..3 frames, each (counter offset from the controller's frame of
#: that period, enable, |torque| (never the controller's 10 N m), sign, its place among the frames)
_ATTACK = st.lists(st.tuples(st.integers(0, 15), st.booleans(), st.floats(20.0, 1500.0), st.booleans(),
                             st.integers(0, 3)), min_size=1, max_size=3)


@settings(max_examples=300, deadline=None)
@given(periods=st.lists(_ATTACK, min_size=1, max_size=40), warmup=st.integers(1, 30))
def test_any_interleaving_intruder_is_caught_within_one_period(periods, warmup):
    """An intruder with valid CRCs and in-range values: 1..3 frames in each period, at any
    counter offsets, before, between or after the controller's frame. Caught (conflict held) by
    the end of its first period's successor at the latest, and the torque never goes beyond the
    one rate-limited period towards the intruder's request (the attack is shorter than the
    hold, so one detection covers it)."""
    assert len(periods) * PNS < HOLD_NS
    inv = fl()
    n, c = run_controller(inv, warmup)
    t_attack = n * PNS
    exposure = IC.rate_limit_nm_per_s * DT
    caught = None
    for k, intr in enumerate(periods):
        now = (n + k) * PNS
        frames = [frame(10.0, c + k)]
        for off, en, tq, neg, place in intr:
            frames.insert(min(place, len(frames)), frame(-tq if neg else tq, c + k + off, int(en)))
        for d in frames:
            inv.receive(d, now)
        inv.step(now)
        if caught is None and inv.conflict_held(now):
            caught = now
        assert abs(inv.torque_nm) <= 10.0 + exposure + 1e-9, k
        if k >= 1:
            assert caught is not None and caught - t_attack <= PNS, k
            assert inv.state == FAULT and inv.target_nm == 0.0
    assert inv.conflicts <= 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 8), st.integers(0, 8), st.floats(-1500.0, 1500.0), st.booleans(),
                          st.integers(0, 2), st.integers(0, 15)),
                min_size=1, max_size=60))
def test_the_controller_alone_is_never_a_conflict(bursts):
    """One sender: bursts of lost frames (its counter runs on), silences, any values and enables,
    stale repeats (the same frame again), restarts (any counter) after a silence of at least the
    request timeout. Lost frames beyond max_counter_delta are counter rejections
    (resynchronised), never a conflict, as long as fewer than 13 frames are lost within the
    request timeout (here at most 5 periods fit in it, so the counter cannot alias)."""
    inv = fl()
    n = counter = 0
    timeout_periods = int(IC.request_timeout_ms * 1e6 / PNS)
    for lost, silence, tq, enable, repeats, restart_at in bursts:
        counter += lost + 1
        n += lost + silence
        if lost + silence > timeout_periods:
            counter = restart_at  # silent for longer than the timeout: may have restarted
        d = frame(tq, counter, int(enable))
        for _ in range(1 + repeats):
            inv.receive(d, n * PNS)
        inv.step(n * PNS)
        n += 1
        assert inv.conflicts == 0 and inv.rejected["conflict"] == 0
        assert not inv.faults & FAULT_CONFLICT

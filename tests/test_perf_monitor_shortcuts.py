"""The monitor's per-cycle shortcuts change nothing: a core whose monitor takes them and one whose monitor
always runs the whole inverter loop give the same outputs, state, fault bits and counters, cycle for
cycle, on random traffic (frames that come, go missing, repeat or jump their counters, fail their CRC,
report FAULT or nonsense, time out, a clock that stalls or steps back).

The shortcut (:meth:`firmware_py.safety.monitor.Monitor._inverters`): without a new INV_xx_Status frame
the last verdict holds until the first live inverter's timeout. Exact equality is asserted: the
shortcut returns the very values the loop computed, so there is no tolerance to state.
"""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import core
from firmware_py.core import N_INVERTERS
from firmware_py.safety.monitor import Monitor
from rideblend_dbc.enums import InverterState
from rideblend_native import slot_names
from test_firmware_support import default_cal

CAL = default_cal()
PERIOD_NS = int(round(CAL.control.period_ms * 1e6))


def shortcut_off(monitor: Monitor) -> None:
    """Take the monitor's shortcut away for its next cycle, which then runs the whole inverter loop: a span
    of the last verdict that holds no time, whichever bound the shortcut compares with (set from outside
    before each step, not by a subclass: the compiled core calls the compiled monitor's method directly)."""
    monitor._inv_from_ns, monitor._inv_until_ns = 1 << 126, -(1 << 126)


def _outputs(state: core.State) -> tuple:
    out = state.outputs
    mon = state.monitor
    d = mon.diag
    return (tuple(getattr(out, k) for k in slot_names(core.Outputs)),
            mon.state, mon.faults, mon.permitted, mon.imu_good, mon.drop_torque, mon.latch_reason,
            mon.avail_nm, tuple(mon.inv_state), tuple(mon.mismatch_active),
            tuple(getattr(d, k) for k in slot_names(type(d))))


# time steps: mostly one period; none (a burst), a little, gaps past the timeouts, a step back
dts = st.sampled_from([PERIOD_NS] * 12 + [0, PERIOD_NS // 2, 3 * PERIOD_NS, 15_000_000, 45_000_000,
                                          130_000_000, -PERIOD_NS])
inverter_frame = st.one_of(
    st.none(),  # no frame of this inverter this cycle
    st.tuples(st.sampled_from([True] * 9 + [False]),  # CRC verdict
              st.sampled_from([1] * 8 + [0, 2, 6]),  # counter step (0: a repeat)
              st.sampled_from([InverterState.RUNNING.value] * 6 + [s.value for s in InverterState] + [9]),
              st.sampled_from([1500.0] * 4 + [700.0, 0.0, -3.0, math.nan]),
              st.sampled_from(["follows"] * 5 + ["zero", "wrong sign", "nan"])),
)
cycle = st.tuples(dts, st.sampled_from([True] * 9 + [False]), st.floats(-3.0, 3.0),
                  st.booleans(), st.lists(inverter_frame, min_size=N_INVERTERS, max_size=N_INVERTERS),
                  st.sampled_from([0] * 30 + [1]))


@settings(max_examples=30, deadline=None)
@given(st.lists(cycle, min_size=50, max_size=300), st.integers(0, 5))
def test_monitor_shortcut_gives_what_the_whole_loop_gives(cycles, every_status):
    fast = core.make_state(CAL)
    full = core.make_state(CAL)
    inp = core.Inputs()
    now = 0
    imu_ctr = speed_ctr = 0
    inv_ctr = [0] * N_INVERTERS
    for n, (dt, imu, zb, speed, invs, foreign) in enumerate(cycles):
        now += dt
        inp.clear()
        if imu:
            inp.imu_new, inp.imu_counter, inp.imu_zb_ddot_mps2 = True, imu_ctr, zb
            imu_ctr = (imu_ctr + 1) % 16
        if speed:
            inp.speed_new, inp.speed_counter, inp.speed_mps = True, speed_ctr, 30.0
            speed_ctr = (speed_ctr + 1) % 16
        # the contract's 20 ms status cadence (some runs: every cycle), with the drawn frames' content
        if every_status == 0 or n % (10 * every_status) == 0:
            front = fast.limiter.torque_nm
            for i, frame in enumerate(invs):
                if frame is None:
                    continue
                e2e_ok, step, inv_state, avail, actual = frame
                inv_ctr[i] = (inv_ctr[i] + step) % 16
                sign = 1.0 if i < N_INVERTERS // 2 else -1.0
                inp.inv_new[i] = True
                inp.inv_e2e_ok[i] = e2e_ok
                inp.inv_counter[i] = inv_ctr[i]
                inp.inv_state[i] = inv_state
                inp.inv_tq_avail_nm[i] = avail
                inp.inv_tq_actual_nm[i] = {"follows": sign * front, "zero": 0.0, "wrong sign": -sign * front,
                                           "nan": math.nan}[actual]
        inp.rej_foreign = foreign
        core.step(fast, inp, now)
        shortcut_off(full.monitor)
        core.step(full, inp, now)
        a, b = _outputs(fast), _outputs(full)
        assert repr(a) == repr(b), f"cycle {n}: {a} != {b}"  # repr: NaN equal to NaN, -0.0 apart from 0.0

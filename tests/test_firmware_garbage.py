"""Property test through the whole receive path: raw frames -> codec -> runner -> core -> frames.

Hypothesis feeds any sequence of frames — valid IMU frames with any value (NaN, inf, huge), garbage
bytes of any length under known and unknown IDs, dropped, repeated and reordered frames — and the
torque requests the runner puts on the bus must stay within the limits and the rate limit, with
front = -rear exactly (no net longitudinal force), and the runner must never raise.
"""
from __future__ import annotations

import math

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rideblend_dbc.codec import Codec
from firmware_py.runner import Runner
from test_firmware_support import default_cal

CAL = default_cal()
CODEC = Codec()
IDS = dict(CODEC.frame_ids)
PERIOD_NS = int(CAL.control.period_ms * 1e6)


class Clock:
    def __init__(self) -> None:
        self.t = 10**9

    def __call__(self) -> int:
        return self.t


class CaptureBus:
    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None


def _imu(value: float, counter: int) -> bytes:
    zb = value if (math.isnan(value) or abs(value) <= 65.0) else math.copysign(65.0, value)
    return CODEC.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": zb, "RB_IMU_PitchRate": 0.0}, counter=counter)


def _good_background(n: int) -> list[can.Message]:
    """Speed and inverter status at their rates, so that the controller can arm."""
    out = []
    if n % 5 == 0:
        out.append(can.Message(arbitration_id=IDS["ESC_VehSpeed"], is_extended_id=False,
                               data=CODEC.encode("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0}, counter=(n // 5) & 15)))
    if n % 10 == 0:
        for w in ("FL", "FR", "RL", "RR"):
            p = f"INV_{w}_Status"
            out.append(can.Message(arbitration_id=IDS[p], is_extended_id=False, data=CODEC.encode(p, {
                f"{p}_State": 2, f"{p}_TqActual": 0.0, f"{p}_TqAvail": 1500.0, f"{p}_Temp": 40.0, f"{p}_Faults": 0},
                counter=(n // 10) & 15)))
    return out


values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-30, 30), st.sampled_from([0.0, 1e9, -1e9]))
frame = st.one_of(
    st.tuples(st.just("imu"), values, st.integers(0, 15)),  # any value, any counter (repeats, skips)
    st.tuples(st.just("raw"), st.sampled_from(sorted(IDS.values()) + [0x123, 0x7FF]), st.binary(max_size=8)),
    st.tuples(st.just("drop"), st.none(), st.none()),
)


@settings(max_examples=int(__import__("os").environ.get("RB_FUZZ_EXAMPLES", "300")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(frame, max_size=4), min_size=1, max_size=160))
def test_any_frames_keep_torque_within_limits_and_mirrored(cycles):
    clock = Clock()
    bus = CaptureBus()
    lim = CAL.limits
    max_step_nm = lim.max_torque_rate_nm_per_s * CAL.control.period_s
    counter = 0
    dropped = [False] * 80  # per cycle: a foreign frame was seen (arming cycles: never)
    with Runner(bus, CAL, clock_ns=clock, sleep_s=lambda s: None) as r:
        # arm first on clean data, so the fuzzed part starts from a nonzero command
        for n in range(80):
            for m in _good_background(n):
                r.ingest(m)
            r.ingest(can.Message(arbitration_id=IDS["RB_IMU"], is_extended_id=False,
                                 data=_imu(2.0 * math.sin(n / 5.0), counter)))
            counter = (counter + 1) & 15
            clock.t += PERIOD_NS
            r.cycle(clock.t)
        for n, frames in enumerate(cycles, start=80):
            for m in _good_background(n):
                r.ingest(m)
            for kind, a, b in frames:
                if kind == "imu":
                    r.ingest(can.Message(arbitration_id=IDS["RB_IMU"], is_extended_id=False, data=_imu(a, b)))
                elif kind == "raw":
                    r.ingest(can.Message(arbitration_id=a, is_extended_id=False, data=b, dlc=len(b)))
            foreign_before = r.state.monitor.diag.foreign
            clock.t += PERIOD_NS
            r.cycle(clock.t)
            # a frame on our own ID from another sender drops the request to zero at once (no ramp)
            dropped.append(r.state.monitor.diag.foreign > foreign_before)
        n_in_loop = len(bus.sent)
    # The exit frames (zero torque, Enable = 0, sent by the context manager) are a deliberate step:
    # check them apart.
    exit_frames = bus.sent[n_in_loop:]
    assert exit_frames
    for m in exit_frames:
        if m.arbitration_id in (IDS["RB_TorqueReq_F"], IDS["RB_TorqueReq_R"]):
            s = CODEC.decode(m.arbitration_id, m.data).signals
            assert all(v == 0 for v in s.values())
    bus.sent = bus.sent[:n_in_loop]
    prev = None
    for m in bus.sent:
        if m.arbitration_id not in (IDS["RB_TorqueReq_F"], IDS["RB_TorqueReq_R"]):
            continue
        d = CODEC.decode(m.arbitration_id, m.data)
        assert d.ok, d.error
    pairs = []
    f_last = None
    for m in bus.sent:
        if m.arbitration_id == IDS["RB_TorqueReq_F"]:
            f_last = CODEC.decode(m.arbitration_id, m.data).signals
        elif m.arbitration_id == IDS["RB_TorqueReq_R"] and f_last is not None:
            pairs.append((f_last, CODEC.decode(m.arbitration_id, m.data).signals))
            f_last = None
    assert len(pairs) == len(dropped)  # one pair per cycle
    for (f, rr), drop in zip(pairs, dropped):
        tf, tr = f["RB_TorqueReq_F_Left"], rr["RB_TorqueReq_R_Left"]
        assert f["RB_TorqueReq_F_Left"] == f["RB_TorqueReq_F_Right"] and rr["RB_TorqueReq_R_Left"] == rr["RB_TorqueReq_R_Right"]
        assert abs(tf) <= lim.torque_peak_nm and tf == -tr  # mirrored exactly (0.1 Nm frame LSB is symmetric)
        if drop:
            assert tf == 0.0 and f["RB_TorqueReq_F_Enable"] == 0
        elif prev is not None:
            # rate limit per cycle, plus one frame LSB of rounding on each side
            assert abs(tf - prev) <= max_step_nm + 0.1 + 1e-9
        prev = tf

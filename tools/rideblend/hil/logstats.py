"""What a HIL run's candump log says: frames, bits on the wire, latencies, torques, diagnostics.

:func:`analyze_log` decodes the log with the DBC (the recorder, not a process, is the record) and
returns :class:`LogStats`, the numbers the report needs.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from pathlib import Path

import can

from firmware_py.safety.transmit import CONTROLLER_NODE
from rideblend.busload import frame_bits_worst
from rideblend_dbc.codec import Codec
from rideblend_dbc.enums import WHEELS



@dataclass
class LogStats:
    """What :func:`analyze_log` measured in one candump log."""

    frames: int
    span_s: float
    bits_worst: int
    #: worst-case bits of the frames between the first and the last RB_IMU frame, and that span (s):
    #: the plant and the controller both on the bus
    bits_worst_imu_span: int
    imu_span_s: float
    tx_controller: int
    rx_controller: int
    torque_cmd_max_nm: float
    torque_actual_max_nm: float
    latency_us: list[float]
    step_us: list[float]
    step_us_max: float
    overruns: int
    lateness_us_max: float
    rejects: dict[str, int]
    kp_values: list[float]
    states: list[int]
    e2e_bad: int


def analyze_log(path: Path, latency_match_max_s: float) -> LogStats:
    """Decode a candump log with the DBC and measure what the HIL report needs.

    ``latency_match_max_s``: an IMU frame older than this when a torque request comes is taken as
    never answered (the controller's IMU timeout: it dropped or missed that frame).
    """
    codec = Codec()
    ids = dict(codec.frame_ids)
    controller_ids = codec.sent_by(CONTROLLER_NODE)
    tq_ids = {ids["RB_TorqueReq_F"], ids["RB_TorqueReq_R"]}
    inv_ids = {fid for w in WHEELS for fid in codec.sent_by(f"INV_{w}")}
    diag_cycle_s = codec.cycle_ms["RB_DiagTiming"] * 1e-3
    overrun_wrap = codec.signal("RB_DiagTiming_Overruns").raw_max
    imu_id, status_id, timing_id = ids["RB_IMU"], ids["RB_Status"], ids["RB_DiagTiming"]
    rej_ids = {ids["RB_DiagRejects"], ids["RB_DiagRejects2"]}
    frames = bits = tx = rx = e2e_bad = 0
    t_first = t_last = None
    tq_max = act_max = 0.0
    pending_imu: collections.deque[float] = collections.deque()
    frame_bits: list[tuple[float, int]] = []
    imu_first = imu_last = None
    latency, step_us, kp_values, states = [], [], [], []
    step_max = late_max = 0.0
    overrun_samples: list[tuple[float, int]] = []
    rejects: dict[str, int] = {}
    for msg in can.LogReader(str(path)):
        frames += 1
        t = msg.timestamp
        t_first = t if t_first is None else t_first
        t_last = t
        fbits = frame_bits_worst(msg.dlc)
        bits += fbits
        frame_bits.append((t, fbits))
        fid = msg.arbitration_id
        if fid in controller_ids:
            tx += 1
        else:
            rx += 1
        d = codec.decode(fid, msg.data)
        if d.e2e_ok is False:
            e2e_bad += 1
        if not d.ok:
            continue
        sig = d.signals
        if fid == imu_id:
            pending_imu.append(t)
            imu_first = t if imu_first is None else imu_first
            imu_last = t
        elif fid in tq_ids:
            for name, v in sig.items():
                if name.endswith(("_Left", "_Right")) and not math.isnan(v):
                    tq_max = max(tq_max, abs(v))
            if fid == ids["RB_TorqueReq_F"]:
                # In order: the oldest unanswered IMU frame, unless it is older than an IMU
                # timeout (its reply never came: the controller dropped or missed it).
                while pending_imu and t - pending_imu[0] > latency_match_max_s:
                    pending_imu.popleft()
                if pending_imu:
                    latency.append((t - pending_imu.popleft()) * 1e6)
        elif fid in inv_ids:
            for name, v in sig.items():
                if name.endswith("_TqActual") and not math.isnan(v):
                    act_max = max(act_max, abs(v))
        elif fid == status_id:
            kp_values.append(sig["RB_Status_Kp"])
            states.append(int(sig["RB_Status_State"]))
        elif fid == timing_id:
            step_us.append(sig["RB_DiagTiming_StepTime"])
            step_max = max(step_max, sig["RB_DiagTiming_StepTimeMax"])
            late_max = max(late_max, sig["RB_DiagTiming_LatenessMax"])
            overrun_samples.append((t, int(sig["RB_DiagTiming_Overruns"])))
        elif fid in rej_ids:
            for name, v in sig.items():
                rejects[name.split("_", 2)[-1]] = int(v)
    # Deadline misses while the plant runs (first to last IMU frame): a controller that waits for
    # a plant still starting up is not missing the loop's deadlines.
    inside = [ov for t, ov in overrun_samples if imu_first is not None and imu_first <= t <= imu_last + diag_cycle_s]
    before = [ov for t, ov in overrun_samples if imu_first is not None and t < imu_first]
    if inside:
        base = before[-1] if before else inside[0]
        overruns = (inside[-1] - base) & overrun_wrap
    else:
        overruns = 0
    imu_bits = sum(b for t, b in frame_bits if imu_first is not None and imu_first <= t <= imu_last)
    imu_span = (imu_last - imu_first) if imu_first is not None else 0.0
    return LogStats(frames, (t_last - t_first) if frames else 0.0, bits, imu_bits, imu_span, tx, rx, tq_max, act_max, latency,
                    step_us, step_max, overruns, late_max, rejects, kp_values, states, e2e_bad)

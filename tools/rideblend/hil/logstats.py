"""What a HIL run's candump log says: frames, bits on the wire, latencies, torques, diagnostics,
and whether the log is complete.

:func:`analyze_log` decodes the log with the DBC (the recorder, not a process, is the record) and
returns :class:`LogStats`, the numbers the report needs. A log that lost frames must say so:
every E2E source's alive counter is followed (:class:`CounterTrack`; counters are 4-bit, so a gap
in time longer than a counter wrap is counted from the time and the DBC cycle time as well), and
:func:`frames_missing` compares a sender's own count of frames sent with the frames logged.
IMU-to-torque latencies are paired in time order (:func:`pair_latencies`), not in the order the
frames were written.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import can

from firmware_py.safety.transmit import CONTROLLER_NODE
from rideblend.busload import frame_bits_worst
from rideblend_dbc import e2e
from rideblend_dbc.codec import Codec
from rideblend_dbc.enums import WHEELS

#: How early (in cycles) a frame after a gap may come and still count a whole counter wrap: the
#: log's stamps and a paced sender's wake-ups jitter by a cycle or two; senders are otherwise only
#: ever late. A sender that stalls more than 16 - 2 = 14 cycles without losing a frame reads as 16
#: lost (time cannot tell the two apart): such losses are kept apart as ``lost_in_gaps``.
GAP_EARLY_TOLERANCE_CYCLES = 2.0
#: The plant's frames (every sender but the controller), for :func:`frames_missing`.
PLANT_NODES = ("IMU", "ESC", *(f"INV_{w}" for w in WHEELS))


@dataclass
class CounterTrack:
    """One E2E source's alive-counter sequence in a log: frames, frames lost, repeats, gaps.

    Between two consecutive good frames the counter step d (1..15) says d - 1 frames are
    missing, modulo :data:`rideblend_dbc.e2e.COUNTER_MODULO`; the same counter again is a repeat,
    or, a wrap's time or more later, a step of 16 (15 missing and the wraps the time says). When the time between them is longer
    than a counter wrap (16 cycles), the time says how many wraps went by as well: the missing count
    is the one ≡ d - 1 (mod 16) that fits the gap's length in cycles, taking frames as late, never
    early (a paced sender wakes late), beyond :data:`GAP_EARLY_TOLERANCE_CYCLES`. ``cycle_s`` is the frame's
    DBC cycle time in log seconds (None: counters only, for a log whose clock is not the frames'
    pace, as in lockstep). The wraps inferred from time are also kept apart (``lost_in_gaps``):
    time cannot tell a sender that stalled for more than 16 cycles without losing a frame from one
    whose 16 frames were lost; the senders' own counts (:func:`frames_missing`) can.
    """

    cycle_s: float | None
    frames: int = 0
    #: frames missing in total (counter steps, and wraps inferred from time)
    lost: int = 0
    #: the part of ``lost`` inferred from time (whole counter wraps in gaps longer than a wrap)
    lost_in_gaps: int = 0
    repeated: int = 0
    #: (log time of the last frame before the gap [s], gap [s], frames missing, of which inferred
    #: from time) for every gap
    gaps: list[tuple[float, float, int, int]] = field(default_factory=list)
    _prev: tuple[float, int] | None = None

    def add(self, t: float, counter: int) -> None:
        """A frame with a good CRC at log time *t* [s] with alive counter *counter*."""
        self.frames += 1
        if self._prev is None:
            self._prev = (t, counter)
            return
        t0, c0 = self._prev
        self._prev = (t, counter)
        d = e2e.counter_delta(c0, counter)
        if d == 0:
            # the same counter again: a repeat, unless a wrap's time or more has passed (a gap of
            # 16k frames leaves the counter where it was; a constant signal then repeats the payload too)
            if self.cycle_s is None or (t - t0) / self.cycle_s < e2e.COUNTER_MODULO - GAP_EARLY_TOLERANCE_CYCLES:
                self.repeated += 1
                return
            d = e2e.COUNTER_MODULO
        missing = inferred = 0
        if self.cycle_s is not None:
            # cycles the gap spans beyond what the counter step explains; longer than a wrap: the
            # counter alone cannot tell
            beyond = (t - t0) / self.cycle_s - d
            wraps = max(0, math.floor((beyond + GAP_EARLY_TOLERANCE_CYCLES) / e2e.COUNTER_MODULO))
            inferred = e2e.COUNTER_MODULO * wraps
        missing = d - 1 + inferred
        if missing:
            self.lost += missing
            self.lost_in_gaps += inferred
            self.gaps.append((t0, t - t0, missing, inferred))


def pair_latencies(imu_t: Iterable[float], reply_t: Iterable[float], match_max_s: float) -> list[float]:
    """IMU frame -> reply latencies [µs], in time order: each reply answers the oldest IMU frame
    before it not yet answered, unless that one is older than *match_max_s* (its reply never came:
    the controller dropped or missed it; it is passed over).

    Both inputs are sorted first, so the pairing depends on the frames' times only, not on the order
    they reached the log.
    """
    imus = sorted(imu_t)
    out: list[float] = []
    i = 0  # oldest IMU frame not yet answered or passed over
    for t in sorted(reply_t):
        while i < len(imus) and t - imus[i] > match_max_s:
            i += 1
        if i < len(imus) and imus[i] <= t:
            out.append((t - imus[i]) * 1e6)
            i += 1
    return out


def frames_missing(stats: "LogStats", sent: Mapping[str, int]) -> dict[str, int]:
    """Frames a sender counted as sent minus the frames of that sender in the log, per sender name
    (only where positive); *sent* maps a key of :attr:`LogStats.frames_by_sender` (``"plant"`` for
    :data:`PLANT_NODES`, ``"torque_requests"``) to how many at least passed the bus."""
    out = {}
    for name, n_sent in sent.items():
        logged = stats.frames_by_sender.get(name, 0)
        if n_sent is not None and n_sent > logged:
            out[name] = int(n_sent - logged)
    return out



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
    #: every E2E source's counter track, by frame name
    tracks: dict[str, CounterTrack] = field(default_factory=dict)
    #: frames in the log per sender: "controller", "plant"; and "torque_requests" (both axles)
    frames_by_sender: dict[str, int] = field(default_factory=dict)
    error_frames: int = 0
    remote_frames: int = 0
    #: CAN FD frames (foreign on this classic CAN bus: counted, not decoded, not in the bus load)
    fd_frames: int = 0
    #: frames written out of time order (a log of the embedded bus has none: the broker stamps)
    out_of_order: int = 0

    @property
    def lost_by_source(self) -> dict[str, int]:
        """Frames lost per E2E source (from counters and gaps), only sources that lost some."""
        return {name: tr.lost for name, tr in self.tracks.items() if tr.lost}

    @property
    def frames_lost(self) -> int:
        return sum(tr.lost for tr in self.tracks.values())


def analyze_log(path: Path, latency_match_max_s: float, *, time_scale: float | None = 1.0) -> LogStats:
    """Decode a candump log with the DBC and measure what the HIL report needs.

    ``latency_match_max_s``: an IMU frame older than this when a torque request comes is taken as
    never answered (the controller's IMU timeout: it dropped or missed that frame).
    ``time_scale``: log seconds per cycle-time second, for counting the frames lost in a gap
    longer than a counter wrap (1 in real time; None in lockstep, where the log's clock is not the
    frames' pace: counters only there, the senders' counts do the rest, :func:`frames_missing`).
    """
    codec = Codec()
    ids = dict(codec.frame_ids)
    controller_ids = codec.sent_by(CONTROLLER_NODE)
    tq_ids = {ids["RB_TorqueReq_F"], ids["RB_TorqueReq_R"]}
    inv_ids = {fid for w in WHEELS for fid in codec.sent_by(f"INV_{w}")}
    diag_cycle_s = codec.cycle_ms["RB_DiagTiming"] * 1e-3
    overrun_wrap = codec.signal("RB_DiagTiming_Overruns").raw_max
    imu_id, status_id, timing_id = ids["RB_IMU"], ids["RB_Status"], ids["RB_DiagTiming"]
    # every rejection-count frame of the controller (RB_DiagRejects, ...2, ...3), from the DBC
    rej_ids = {fid for name, fid in ids.items() if name.startswith("RB_DiagRejects") and fid in controller_ids}
    frames = bits = tx = rx = e2e_bad = n_err = n_rtr = n_fd = out_of_order = 0
    t_first = t_last = None
    tq_max = act_max = 0.0
    imu_times: list[float] = []
    tqf_times: list[float] = []
    tracks = {
        name: CounterTrack(None if time_scale is None else codec.cycle_ms[name] * 1e-3 * time_scale)
        for name, fid in ids.items() if codec.spec(name).counter_signal is not None
    }
    plant_ids = {fid for node in PLANT_NODES for fid in codec.sent_by(node)}
    by_sender = {"controller": 0, "plant": 0, "torque_requests": 0}
    frame_bits: list[tuple[float, int]] = []
    imu_first = imu_last = None
    latency, step_us, kp_values, states = [], [], [], []
    step_max = late_max = 0.0
    overrun_samples: list[tuple[float, int]] = []
    rejects: dict[str, int] = {}
    for msg in can.LogReader(str(path)):
        frames += 1
        t = msg.timestamp
        if t_last is not None and t < t_last:
            out_of_order += 1
        t_first = t if t_first is None else min(t_first, t)
        t_last = t if t_last is None else max(t_last, t)
        if msg.is_error_frame or msg.is_fd:
            # counted, not in the bus load: an error frame is no data frame, and an FD frame's data
            # phase runs at another bitrate than the DBC's classic CAN
            n_err += msg.is_error_frame
            n_fd += msg.is_fd and not msg.is_error_frame
            continue
        # a remote frame carries no data field, whatever its DLC says
        fbits = frame_bits_worst(0 if msg.is_remote_frame else min(msg.dlc, 8), msg.is_extended_id)
        bits += fbits
        frame_bits.append((t, fbits))
        if msg.is_remote_frame:  # on the wire, from no sender the DBC knows
            n_rtr += 1
            continue
        fid = msg.arbitration_id
        if fid in controller_ids and not msg.is_extended_id:
            tx += 1
            by_sender["controller"] += 1
        else:
            rx += 1
            by_sender["plant"] += fid in plant_ids and not msg.is_extended_id
        if msg.is_extended_id:
            continue  # the rideblend bus has 11-bit IDs only: never alias a 29-bit ID onto one
        d = codec.decode(fid, msg.data)
        if d.e2e_ok is False:
            e2e_bad += 1
        elif d.e2e_ok and d.name in tracks and d.counter is not None:
            tracks[d.name].add(t, d.counter)
        if not d.ok:
            continue
        sig = d.signals
        if fid == imu_id:
            imu_times.append(t)
            imu_first = t if imu_first is None else min(imu_first, t)
            imu_last = t if imu_last is None else max(imu_last, t)
        elif fid in tq_ids:
            by_sender["torque_requests"] += 1
            for name, v in sig.items():
                if name.endswith(("_Left", "_Right")) and not math.isnan(v):
                    tq_max = max(tq_max, abs(v))
            if fid == ids["RB_TorqueReq_F"]:
                tqf_times.append(t)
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
    latency = pair_latencies(imu_times, tqf_times, latency_match_max_s)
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
                    step_us, step_max, overruns, late_max, rejects, kp_values, states, e2e_bad,
                    tracks=tracks, frames_by_sender=by_sender, error_frames=n_err, remote_frames=n_rtr, fd_frames=n_fd,
                    out_of_order=out_of_order)

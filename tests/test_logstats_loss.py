"""The log analysis never lies about a log: frames lost per E2E source (counters and time gaps),
the senders' counts against the log, latencies paired in time order, incomplete logs marked.

The logs are synthetic candump -L files built with the codec on an exact time grid (the DBC's
cycle times), so every expected count is exact: no tolerance.
"""
from __future__ import annotations

import random

import pytest

from rideblend.hil import logstats, report
from rideblend.hil.logstats import CounterTrack, analyze_log, frames_missing, pair_latencies
from rideblend_dbc.codec import Codec
from rideblend_dbc.enums import WHEELS

PERIOD_S = 0.002
REPLY_S = 0.0003  # torque requests 300 µs after the IMU frame
MATCH_S = 0.01


def _session(seconds: float) -> list[tuple[float, int, bytes]]:
    """(t, id, data) of a realtime run on the DBC's cycle times: IMU and both torque requests every
    2 ms, ESC every 10 ms, the four inverters every 20 ms. Counters from the codec (0, 1, 2, ...)."""
    codec = Codec()
    ids = codec.frame_ids
    out = []
    imu = {"RB_IMU_Status": "OK", "RB_IMU_ZbDdot": 0.1, "RB_IMU_PitchRate": 0.0}
    steps = round(seconds / PERIOD_S)
    for n in range(steps):
        t = 1000.0 + n * PERIOD_S
        if n % 5 == 0:
            out.append((t, ids["ESC_VehSpeed"], codec.encode("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0})))
        if n % 10 == 0:
            for w in WHEELS:
                name = f"INV_{w}_Status"
                sig = {s: 0 for s in codec.signal_names(name)}
                out.append((t, ids[name], codec.encode(name, sig)))
        out.append((t, ids["RB_IMU"], codec.encode("RB_IMU", imu)))
        for axle in ("F", "R"):
            name = f"RB_TorqueReq_{axle}"
            sig = {f"{name}_Enable": "On", f"{name}_Left": 10.0, f"{name}_Right": -10.0}
            out.append((t + REPLY_S, ids[name], codec.encode(name, sig)))
    return out


def _write(path, frames) -> None:
    """candump -L lines, written as given (the order and the stamps are the test's)."""
    with open(path, "w") as fh:
        for t, fid, data in frames:
            fh.write(f"({t:.6f}) can0 {fid:03X}#{data.hex().upper()}\n")


def test_complete_log_has_no_loss(tmp_path):
    frames = _session(1.0)
    _write(tmp_path / "a.log", frames)
    st = analyze_log(tmp_path / "a.log", MATCH_S)
    assert st.frames_lost == 0 and st.lost_by_source == {}
    assert st.tracks["RB_IMU"].frames == 500 and st.tracks["INV_FL_Status"].frames == 50
    assert len(st.latency_us) == 500 and all(abs(x - 300.0) < 1e-3 for x in st.latency_us)
    assert st.frames_by_sender == {"controller": 1000, "plant": 500 + 100 + 200, "torque_requests": 1000}
    assert st.out_of_order == 0


def test_a_few_frames_lost_are_counted_per_source(tmp_path):
    codec = Codec()
    imu_id, inv_id = codec.frame_ids["RB_IMU"], codec.frame_ids["INV_RR_Status"]
    frames = _session(1.0)
    imu_idx = [i for i, f in enumerate(frames) if f[1] == imu_id]
    inv_idx = [i for i, f in enumerate(frames) if f[1] == inv_id]
    drop = set(imu_idx[100:103]) | {imu_idx[200]} | set(inv_idx[7:9])
    _write(tmp_path / "b.log", [f for i, f in enumerate(frames) if i not in drop])
    st = analyze_log(tmp_path / "b.log", MATCH_S)
    assert st.lost_by_source == {"RB_IMU": 4, "INV_RR_Status": 2}
    assert st.frames_lost == 6
    assert [g[2:] for g in st.tracks["RB_IMU"].gaps] == [(3, 0), (1, 0)]
    assert len(st.latency_us) == 496  # the torque replies to the lost IMU frames pair with nothing


def test_gap_longer_than_a_counter_wrap_is_counted_from_time(tmp_path):
    """A broker killed and restarted: 2.8 s with no frame at all. The 4-bit counter alone would say
    1400 mod 16 = 8 IMU frames; the time and the DBC cycle time say 1400."""
    frames = _session(4.0)
    t_cut0, t_cut1 = 1000.5, 1000.5 + 2.8
    kept = [f for f in frames if not (t_cut0 <= f[0] < t_cut1)]
    lost_expected = {}
    codec = Codec()
    names = {fid: name for name, fid in codec.frame_ids.items()}
    for f in frames:
        if t_cut0 <= f[0] < t_cut1:
            lost_expected[names[f[1]]] = lost_expected.get(names[f[1]], 0) + 1
    assert lost_expected["RB_IMU"] == 1400
    _write(tmp_path / "c.log", kept)
    st = analyze_log(tmp_path / "c.log", MATCH_S)
    assert st.lost_by_source == lost_expected
    (t0, gap_s, n, inferred), = st.tracks["RB_IMU"].gaps
    assert n == 1400 and gap_s == pytest.approx(2.802, abs=1e-6)
    assert st.tracks["RB_IMU"].lost_in_gaps == inferred == 1400 - 1400 % 16
    # without the time (lockstep: the log's clock is not the frames' pace) only the counter speaks...
    st_ls = analyze_log(tmp_path / "c.log", MATCH_S, time_scale=None)
    assert st_ls.lost_by_source["RB_IMU"] == 1400 % 16
    # ...and the plant's own count of frames sent tells the whole loss
    sent = sum(1 for f in frames if names[f[1]] not in ("RB_TorqueReq_F", "RB_TorqueReq_R"))
    missing = frames_missing(st_ls, {"plant": sent})
    assert missing == {"plant": sum(v for k, v in lost_expected.items() if not k.startswith("RB_TorqueReq"))}


def test_counter_track_wrap_rule():
    tr = CounterTrack(cycle_s=0.002)
    tr.add(0.0, 3)
    tr.add(0.002, 4)      # ok
    tr.add(0.002 * 18, 4 + 1)  # 17 cycles later, counter +1: 16 lost (one wrap), not 0
    tr.add(0.002 * 18, 5)  # repeated
    assert (tr.frames, tr.lost, tr.lost_in_gaps, tr.repeated) == (4, 16, 16, 1)
    # a frame 2 cycles early still closes a wrap; one 13 cycles late does not add one
    early = CounterTrack(cycle_s=1.0)
    early.add(0.0, 0)
    early.add(16 + 1 - 2, 1)  # 17 cycles expected for 16 lost + 1, came 2 early
    assert early.lost == 16
    late = CounterTrack(cycle_s=1.0)
    late.add(0.0, 0)
    late.add(1 + 13, 1)  # counter +1, 13 cycles late: a stall, not a wrap
    assert late.lost == 0
    no_time = CounterTrack(cycle_s=None)
    for t, c in ((0.0, 3), (1.0, 4)):
        no_time.add(t, c)
    assert no_time.lost == 0
    # the same counter after exactly k wraps (a broker down for 608 cycles, seen in a restart test)
    # is a gap of 16 k - 1 frames, not a repeat; a same counter within a wrap is a repeat
    same = CounterTrack(cycle_s=0.002)
    same.add(0.0, 4)
    same.add(0.002 * 608, 4)
    same.add(0.002 * 608 + 0.0001, 4)
    assert (same.lost, same.repeated, same.gaps[0][2]) == (607, 1, 607)
    edge = CounterTrack(cycle_s=1.0)
    edge.add(0.0, 4)
    edge.add(16 - 2, 4)  # a wrap, 2 cycles early: still a wrap
    edge.add(16 - 2 + 13.9, 4)  # 13.9 cycles later: a repeat (a stall), as a counter +0 within a wrap
    assert (edge.lost, edge.repeated) == (15, 1)


def test_latency_pairing_does_not_depend_on_log_order(tmp_path):
    frames = _session(0.5)
    _write(tmp_path / "sorted.log", frames)
    shuffled = frames[:]
    random.Random(8).shuffle(shuffled)
    _write(tmp_path / "shuffled.log", shuffled)
    a = analyze_log(tmp_path / "sorted.log", MATCH_S)
    b = analyze_log(tmp_path / "shuffled.log", MATCH_S)
    assert sorted(a.latency_us) == sorted(b.latency_us) and len(a.latency_us) == 250
    assert b.out_of_order > 0 and a.out_of_order == 0
    assert pair_latencies([3.0, 1.0, 2.0], [2.5, 1.5, 3.5], 0.6) == pytest.approx([5e5, 5e5, 5e5])
    # an IMU frame older than the match window is passed over, not paired with a late reply
    assert pair_latencies([0.0, 1.0], [1.2], 0.5) == pytest.approx([2e5])


def test_error_and_remote_frames_are_counted_not_decoded(tmp_path):
    path = tmp_path / "e.log"
    frames = _session(0.1)
    _write(path, frames)
    with open(path, "a") as fh:
        fh.write(f"({1000.2:.6f}) can0 20000080#0000000000000000\n")  # candump error frame
        fh.write(f"({1000.3:.6f}) can0 123#R\n")
        fh.write(f"({1000.4:.6f}) can0 0A0#R\n")  # a remote frame with the IMU's id is not an IMU frame
    st = analyze_log(path, MATCH_S)
    assert (st.error_frames, st.remote_frames) == (1, 2)
    assert st.tracks["RB_IMU"].frames == 50 and st.frames_lost == 0


def test_loss_summary_and_the_lockstep_guard():
    good = logstats.LogStats(10, 1.0, 0, 0, 0.0, 0, 0, 0.0, 0.0, [], [], 0.0, 0, 0.0, {}, [], [], 0,
                             frames_by_sender={"controller": 5, "plant": 5})
    summary = report.loss_summary(good, {"plant": 5})
    assert summary == {"complete": True, "frames_lost": 0, "lost_by_source": {}, "lost_in_gaps_by_source": {},
                       "missing_by_sender": {},
                       "error_frames": 0, "remote_frames": 0, "fd_frames": 0,
                       "out_of_order": 0}
    report.require_complete_log({"mode": "lockstep", "log_loss": {"closed": summary, "open": summary}})
    bad = report.loss_summary(good, {"plant": 9})
    assert bad["complete"] is False and bad["missing_by_sender"] == {"plant": 4}
    with pytest.raises(report.IncompleteLogError, match=r"closed.*4 frames.*plant sent 4 more than logged"):
        report.require_complete_log({"mode": "lockstep", "log_loss": {"open": summary, "closed": bad}})
    # lockstep: the plant waited for both torque requests of every step it did not time out on
    assert report.expected_frames("lockstep", {"frames_sent": 7, "steps": 10, "lockstep_timeouts": 1}) == {
        "plant": 7, "torque_requests": 18}
    assert report.expected_frames("realtime", {"frames_sent": 7, "steps": 10, "lockstep_timeouts": 0}) == {"plant": 7}
    # in real time a loss is reported (and marked), not fatal
    report.require_complete_log({"mode": "realtime", "log_loss": {"closed": bad}})


def test_every_rejection_frame_of_the_controller_reaches_the_report(tmp_path):
    # review: RB_DiagRejects3 (stale, foreign, frame kind, mismatch) was left out of the HIL report
    codec = Codec()
    ids = codec.frame_ids
    frames = _session(0.2)
    counts = {"RB_DiagRejects": dict(Crc=1, Counter=2, Timeout=3, Range=4),
              "RB_DiagRejects2": dict(Dlc=5, Frozen=6, UnknownId=7, Sna=8),
              "RB_DiagRejects3": dict(Stale=9, Foreign=10, FrameKind=11, Mismatch=12)}
    for name, c in counts.items():
        frames.append((1000.1, ids[name], codec.encode(name, {f"{name}_{k}": v for k, v in c.items()})))
    frames.sort(key=lambda f: f[0])
    _write(tmp_path / "r.log", frames)
    st = analyze_log(tmp_path / "r.log", MATCH_S)
    want = {k: v for c in counts.values() for k, v in c.items()}
    assert st.rejects == want

"""`rideblend record`: python-can's writers by suffix, every frame kind recorded, a complete log after SIGTERM.

The first tests run the recorder in a thread on an in-process broker (its loop stops on a flag:
no signals, no sleeps); the SIGTERM test (marked ``hil``) runs ``rideblend record`` as a process.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import can
import pytest

from rideblend import dump, record
from rideblend_dbc.codec import Codec
from rideblend_vbus import RideblendBus, start_broker
from test_contract import FakeClock  # a monotonic clock that only the sleeps move

CHILD_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _kinds() -> list[can.Message]:
    """One frame of every kind the recorder must keep: data, error, remote, 29-bit, CAN FD (BRS)."""
    codec = Codec()
    imu = codec.encode("RB_IMU", {"RB_IMU_Status": "OK", "RB_IMU_ZbDdot": -1.5, "RB_IMU_PitchRate": 0.0})
    return [
        can.Message(arbitration_id=codec.frame_ids["RB_IMU"], data=imu, is_extended_id=False),
        can.Message(is_error_frame=True, arbitration_id=0, dlc=0, is_extended_id=False),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=0, is_extended_id=False),
        can.Message(arbitration_id=0x18DAF110, data=b"\x02\x10\x03", is_extended_id=True),
        can.Message(arbitration_id=0x321, data=bytes(range(12)), is_fd=True, bitrate_switch=True, dlc=12,
                    is_extended_id=False),
    ]


def _record_in_thread(channel: str, path, sent: list[can.Message]) -> dict:
    with RideblendBus(channel, fd=True) as rx:
        stop = record._StopFlag()
        out: dict = {}
        th = threading.Thread(target=lambda: out.update(record.record(rx, path, None, stop, "can0")))
        with RideblendBus(channel, fd=True) as tx:
            th.start()
            for m in sent:
                tx.send(m)
            tx.flush_tx_buffer()  # every frame past the broker (and queued at rx) before the stop
        stop.stop = True
        th.join(10)
        assert not th.is_alive()
    return out


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv", ".blf"])
def test_every_frame_kind_is_recorded_in_every_format(tmp_path, suffix):
    """The error frame that crashed the recorder (python-can 4.6 has no can.CAN_ERR_FLAG), a remote,
    a 29-bit and an FD frame: all written by python-can's own writer for the suffix, all read back."""
    sent = _kinds()
    path = tmp_path / f"kinds{suffix}"
    with start_broker(port=0) as b:
        summary = _record_in_thread(b.channel, path, sent)
    assert summary["frames"] == len(sent) and summary["unwritable"] == 0
    assert (summary["error"], summary["remote"], summary["extended"], summary["fd"]) == (1, 1, 1, 1)
    got = list(can.LogReader(path))
    assert len(got) == len(sent)
    # an error frame has no identifier of its own (readers differ on its 11/29-bit flag)
    by_kind = sorted("error" if m.is_error_frame else "remote" if m.is_remote_frame else "ext" if m.is_extended_id
                     else "fd" if m.is_fd else "data" for m in got)
    if suffix == ".csv":  # python-can's CSV has no FD columns: the FD frame's 12 bytes stay, its flags do not
        assert by_kind == ["data", "data", "error", "ext", "remote"]
    else:
        assert by_kind == ["data", "error", "ext", "fd", "remote"]
        fd = next(m for m in got if m.is_fd)
        assert fd.bitrate_switch
    assert any(bytes(m.data) == bytes(range(12)) for m in got)
    ext = next(m for m in got if m.is_extended_id and not m.is_error_frame)
    assert ext.arbitration_id == 0x18DAF110
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)


def test_candump_log_default_and_dump_reads_every_kind(tmp_path, capsys):
    path = tmp_path / "kinds.log"
    with start_broker(port=0) as b:
        _record_in_thread(b.channel, path, _kinds())
    lines = path.read_text().splitlines()
    assert all(ln.startswith("(") and " can0 " in ln for ln in lines)  # candump -L, our channel name
    assert any("#R" in ln for ln in lines) and any("##" in ln for ln in lines)  # remote, FD
    assert any(ln.split()[2].startswith("200000") for ln in lines)  # error frame: CAN_ERR_FLAG id
    parser = __import__("argparse").ArgumentParser()
    dump.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["dump", "--json", str(path)])
    assert args.func(args) == 0
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert len(recs) == 5
    errors = sorted(r["error"] or "" for r in recs)
    assert "error frame" in errors and "remote frame" in errors
    assert any(r["name"] == "RB_IMU" and r["e2e"] == "first" for r in recs)


def test_hil_log_analysis_reads_every_kind_the_recorder_writes(tmp_path):
    from rideblend.hil.logstats import analyze_log

    path = tmp_path / "kinds.log"
    with start_broker(port=0) as b:
        _record_in_thread(b.channel, path, _kinds())
    st = analyze_log(path, 0.01)
    assert st.frames == 5 and (st.error_frames, st.remote_frames, st.fd_frames) == (1, 1, 1)
    assert st.tracks["RB_IMU"].frames == 1 and st.frames_lost == 0
    assert st.rx_controller == 2 and st.frames_by_sender["plant"] == 1  # IMU and the (foreign) 29-bit frame


def test_unwritable_frame_is_counted_not_fatal(tmp_path):
    class _Bad:
        calls = 0

        def __call__(self, timeout):
            self.calls += 1
            if self.calls == 1:
                return can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False)
            if self.calls == 2:
                m = can.Message(arbitration_id=0x11, data=b"\x02", is_extended_id=False)
                m.data = None  # no writer can format this: counted, the recording goes on
                return m
            if self.calls == 3:
                return can.Message(arbitration_id=0x12, data=b"\x03", is_extended_id=False)
            stop.stop = True
            return None

    stop = record._StopFlag()
    path = tmp_path / "x.log"
    summary = record.record(None, path, None, stop, recv=_Bad())  # type: ignore[arg-type]
    assert summary["frames"] == 2 and summary["unwritable"] == 1
    assert [m.arbitration_id for m in can.LogReader(path)] == [0x10, 0x12]


def test_out_of_order_frames_are_counted():
    s = record.new_summary()
    for t, last in ((1.0, None), (2.0, 1.0), (1.5, 2.0)):
        record.count_frame(s, can.Message(timestamp=t), last)
    assert s["out_of_order"] == 1


def test_unknown_suffix_is_one_clear_error(tmp_path):
    # -f as can.logger; checked before the bus (port 1 has none) is opened
    path = tmp_path / "x.foo"
    proc = subprocess.run([sys.executable, "-m", "rideblend.cli", "record", "-f", str(path), "-i", "rideblend",
                           "-c", "127.0.0.1:1"], capture_output=True, text=True, timeout=60, env=CHILD_ENV)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith(f"error: -f {path}: unknown log format '.foo'") and ".log" in proc.stderr


def test_socketcan_ancillary_parsing():
    """SO_TIMESTAMPNS and the SO_RXQ_OVFL drop counter, as the kernel delivers them (the part of the
    SocketCAN drop reader that runs without AF_CAN)."""
    ts = struct.pack("@ll", 1700000000, 250_000_000)
    anc = [(socket.SOL_SOCKET, record._SO_TIMESTAMPNS, ts), (socket.SOL_SOCKET, record._SO_RXQ_OVFL, struct.pack("@I", 73))]
    assert record.parse_ancillary(anc) == (pytest.approx(1700000000.25), 73)
    assert record.parse_ancillary(anc[:1]) == (pytest.approx(1700000000.25), None)
    assert record.parse_ancillary([(socket.SOL_IP, record._SO_RXQ_OVFL, struct.pack("@I", 5))]) == (None, None)
    assert record.parse_ancillary([(socket.SOL_SOCKET, record._SO_RXQ_OVFL, b"\x01")]) == (None, None)  # truncated


def test_socketcan_drop_reader_on_vcan0():
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
    except (OSError, AttributeError) as exc:
        pytest.skip(f"SocketCAN unavailable: kernel has no AF_CAN ({exc}); the drop reader needs vcan0")
    try:
        bus = can.Bus(interface="socketcan", channel="vcan0")
    except Exception as exc:
        pytest.skip(f"vcan0 unavailable ({exc})")
    with bus, can.Bus(interface="socketcan", channel="vcan0") as tx:
        reader = record.SocketcanDropReader(bus)
        assert reader.rcvbuf_bytes > 0
        tx.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
        m = reader.recv(1.0)
        assert m is not None and m.arbitration_id == 0x42 and reader.kernel_drops == 0


@pytest.mark.hil
def test_sigterm_leaves_a_complete_flushed_log(tmp_path):
    n = 5000
    path = tmp_path / "run.log"
    ready = tmp_path / "ready"
    with start_broker(port=0) as b:
        rec = subprocess.Popen([sys.executable, "-m", "rideblend.cli", "record", str(path), "-i", "rideblend", "-c",
                                b.channel, "--ready-file", str(ready)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=CHILD_ENV)
        try:
            deadline = time.monotonic() + 30
            while not ready.exists():
                assert rec.poll() is None and time.monotonic() < deadline, "recorder did not come up"
                time.sleep(0.02)
            with RideblendBus(b.channel) as tx:
                tx.send(can.Message(is_error_frame=True, dlc=0))  # the frame that killed the old recorder
                for i in range(n):
                    tx.send(can.Message(arbitration_id=0x0A0, data=i.to_bytes(4, "little"), is_extended_id=False))
            # every frame has passed the broker (shutdown's round trip); SIGTERM at once: what the
            # recorder's queue still holds must be written before it exits
            rec.send_signal(signal.SIGTERM)
            out, err = rec.communicate(timeout=30)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait()
    assert rec.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])["record"]
    assert summary["frames"] == n + 1 and summary["error"] == 1
    text = path.read_text()
    assert text.endswith("\n")  # no half line
    got = list(can.LogReader(path))
    assert got[0].is_error_frame
    assert [int.from_bytes(bytes(m.data), "little") for m in got[1:]] == list(range(n))
    assert f"{n + 1} frames" in err


def test_a_format_that_drops_frame_kinds_counts_them_unwritable(tmp_path):
    # review: python-can's .trc writer drops error, remote and CAN FD frames with only a warning, while
    # the recorder counted them as written
    with start_broker(port=0) as broker:
        summary = _record_in_thread(broker.channel, tmp_path / "k.trc", _kinds())
    back = list(can.LogReader(tmp_path / "k.trc"))
    assert summary["frames"] == len(back) == 2  # the data frame and the 29-bit one
    assert summary["unwritable"] == 3  # error, remote, FD: counted, never silently lost


def test_batch_recorder_sleeps_to_deadlines_and_never_waits_in_recv(tmp_path):
    """--batch-ms: the recorder sleeps to absolute deadlines (every 10 ms here) and then takes what is
    queued with recv(0) only -- never a blocking recv, so a frame that arrives wakes no one -- and every
    frame queued meanwhile is written, in order."""
    ft = FakeClock(0)
    arrivals = {1: [0x10, 0x11, 0x12], 3: [0x13]}  # the frames queued by the n-th wake-up
    queue: list[can.Message] = []
    wakes = 0
    timeouts: list[float] = []
    stop = record._StopFlag()

    def recv(timeout: float):
        nonlocal wakes
        timeouts.append(timeout)
        if not queue:
            if len(ft.sleeps) != wakes:  # a new wake-up: what came meanwhile is queued now
                wakes = len(ft.sleeps)
                queue.extend(can.Message(arbitration_id=i, data=b"\x01", is_extended_id=False, timestamp=i)
                             for i in arrivals.get(wakes, []))
                if wakes >= 4:
                    stop.stop = True
            if not queue:
                return None
        return queue.pop(0)

    path = tmp_path / "x.log"
    summary = record.record(None, path, None, stop, recv=recv, batch_s=0.01,  # type: ignore[arg-type]
                            clock_ns=ft, sleep_s=ft.sleep)
    assert set(timeouts) == {0}, "a batching recorder only polls"
    assert ft.sleeps == pytest.approx([0.01] * 4, abs=1e-12)  # one period each: deadlines, no drift
    assert summary["frames"] == 4
    assert [m.arbitration_id for m in can.LogReader(path)] == [0x10, 0x11, 0x12, 0x13]


def test_batch_recorder_skips_deadlines_it_slept_through(tmp_path):
    """A turn late by several periods (a stopped or starved recorder) is followed by one turn at once
    (what queued meanwhile) and then the next deadline on the grid, not a burst of catch-up turns."""
    ft = FakeClock(0)
    stop = record._StopFlag()
    calls = 0

    def recv(timeout: float):
        nonlocal calls
        calls += 1
        if calls == 1:
            ft.t += 35_000_000  # the first turn's work took 3.5 periods
        if calls == 3:
            stop.stop = True
        return None

    record.record(None, tmp_path / "x.log", None, stop, recv=recv, batch_s=0.01,  # type: ignore[arg-type]
                  clock_ns=ft, sleep_s=ft.sleep)
    # 10 ms to the first deadline, 3.5 periods of work, one turn at once (no sleep), then the grid's
    # next deadline at 50 ms, 5 ms away
    assert calls == 4  # the three turns and the drain after the stop
    assert ft.sleeps == pytest.approx([0.01, 0.005], abs=1e-12)


@pytest.mark.parametrize("value", ["-1", "nan", "201", "inf", "0.5", "1e-300", "200.0000001"])
def test_a_bad_batch_period_is_one_line_naming_the_flag(tmp_path, value):
    """Besides 0, a period under 1 ms would wake the recorder all the time (a spin by another name; review:
    1e-300 took 98 % of a core); the value is shown as given, not rounded (200.0000001 is not "200")."""
    proc = subprocess.run([sys.executable, "-m", "rideblend.cli", "record", "-f", str(tmp_path / "x.log"),
                           "--batch-ms", value, "-i", "rideblend", "-c", "127.0.0.1:1"],
                          capture_output=True, text=True, timeout=60, env=CHILD_ENV)
    assert proc.returncode != 0
    err = proc.stderr.strip()
    assert err.splitlines() == [err], err
    assert err.startswith("error: --batch-ms: must be 0 (wake for every frame) or in [1, 200] ms"), err
    assert err.endswith(f"got {float(value)!r}"), err


def test_batches_are_refused_where_they_would_lose_frames_or_move_stamps(tmp_path):
    """Review: on a bus with receive filters python-can's recv(0) returns None at the first frame they drop
    (the batch ended there, 43 of 1000 frames logged); a bus that stamps frames when they are read
    (timestamps=receive) would stamp them up to a batch late. Both are refused, by name."""
    stop = record._StopFlag()
    with start_broker(port=0) as broker:
        with RideblendBus(broker.channel, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}]) as filtered:
            with pytest.raises(ValueError, match=r"^batch_s: a bus with receive filters"):
                record.record(filtered, tmp_path / "f.log", None, stop, batch_s=0.01)
        with RideblendBus(broker.channel, timestamps="receive") as late:
            with pytest.raises(ValueError, match=r"^batch_s: a bus that stamps frames when they are read"):
                record.record(late, tmp_path / "r.log", None, stop, batch_s=0.01)
        with RideblendBus(broker.channel) as fine:
            assert record.batch_refusal(fine) is None
        proc = subprocess.run([sys.executable, "-m", "rideblend.cli", "record", "-f", str(tmp_path / "x.log"),
                               "--batch-ms", "10", "-i", "rideblend", "-c", broker.channel,
                               "--bus-kwargs", "timestamps=receive"],
                              capture_output=True, text=True, timeout=60, env=CHILD_ENV)
    err = proc.stderr.strip()
    assert proc.returncode != 0 and err.splitlines() == [err], err
    assert err.startswith("error: --batch-ms 10: a bus that stamps frames when they are read"), err


def test_the_last_drain_of_a_filtered_bus_takes_every_frame_it_passes(tmp_path):
    """Review: the drain after a stop read with recv(0), which python-can ends at the first frame the
    bus's filters drop: frames queued behind one were lost. Three dropped frames before every kept one."""
    with start_broker(port=0) as broker:
        with RideblendBus(broker.channel, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}]) as rx:
            with RideblendBus(broker.channel) as tx:
                for i in range(200):
                    for fid in (0x200, 0x201, 0x202, 0x100):
                        tx.send(can.Message(arbitration_id=fid, data=bytes([i % 256]), is_extended_id=False))
                tx.flush_tx_buffer()  # all of it queued at rx before the recorder starts
            stop = record._StopFlag()
            stop.stop = True  # straight to the last drain
            summary = record.record(rx, tmp_path / "d.log", None, stop)
    assert summary["frames"] == 200
    assert [m.data[0] for m in can.LogReader(tmp_path / "d.log")] == [i % 256 for i in range(200)]

"""`rideblend dump`: candump logs written by python-can, decoded by our tool and by `cantools decode`."""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import can
import pytest

import rideblend_dbc
from rideblend_dbc.codec import Codec
from rideblend import dump
from rideblend.bench.loops import codec_bench

IMU = {"RB_IMU_Status": "OK", "RB_IMU_ZbDdot": -1.5, "RB_IMU_PitchRate": math.nan}
TORQUE = {"RB_TorqueReq_F_Enable": "On", "RB_TorqueReq_F_Left": 812.3, "RB_TorqueReq_F_Right": -812.3}


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    dump.register(sub)
    args = parser.parse_args(["dump", *argv])
    return args.func(args)


def _messages() -> list[can.Message]:
    """A short session with every E2E situation the dump must tell apart."""
    codec = Codec()
    t = 1700000000.0
    out = []

    def add(name, signals, counter=None, flip_byte=None, frame_id=None, data=None):
        nonlocal t
        payload = bytearray(codec.encode(name, signals, counter=counter)) if data is None else bytearray(data)
        if flip_byte is not None:
            payload[flip_byte] ^= 0x01
        out.append(can.Message(timestamp=t, arbitration_id=frame_id or codec.frame_ids[name],
                               data=bytes(payload), is_extended_id=False, channel="vcan0"))
        t += 0.002

    add("RB_IMU", IMU)                      # ctr 0: first
    add("RB_IMU", IMU)                      # ctr 1: ok
    add("RB_TorqueReq_F", TORQUE)           # own ctr 0: first (tracked per ID)
    add("RB_IMU", IMU, counter=1)           # repeated
    add("RB_IMU", IMU, counter=4)           # skipped 2
    add("RB_IMU", IMU, counter=5, flip_byte=3)  # bad CRC
    add("RB_IMU", IMU, counter=6)           # delta 2 from last good (4): skipped 1
    add("", {}, frame_id=0x7FF, data=b"\x01\x02")   # unknown ID
    add("", {}, frame_id=0x0A0, data=b"\x01\x02")   # wrong DLC
    return out


@pytest.fixture()
def log_path(tmp_path):
    path = tmp_path / "session.log"
    writer = can.CanutilsLogWriter(path, channel="vcan0")
    for msg in _messages():
        writer.on_message_received(msg)
    writer.stop()
    return path


def test_log_is_candump_L_format(log_path):
    first = log_path.read_text().splitlines()[0]
    assert first.startswith("(1700000000.000000) vcan0 0A0#")


def test_dump_text(log_path, capsys):
    assert _run([str(log_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 9
    assert "RB_IMU" in lines[0] and "ZbDdot=-1.5 m/s^2" in lines[0] and "PitchRate=SNA" in lines[0]
    assert "Status=OK" in lines[0] and lines[0].endswith("[ctr  0 first]")
    assert lines[1].endswith("[ctr  1 ok]")
    assert "RB_TorqueReq_F" in lines[2] and "Left=812.3 Nm" in lines[2] and "Enable=On" in lines[2]
    assert lines[2].endswith("first]")
    assert lines[3].endswith("repeated]")
    assert lines[4].endswith("skipped 2]")
    assert lines[5].endswith("bad CRC]")
    assert lines[6].endswith("skipped 1]")  # the bad-CRC frame's counter was not trusted
    assert "unknown frame ID 0x7FF" in lines[7] and "0102" in lines[7]
    assert "DLC 2, expected 6" in lines[8]


def test_dump_json_lines(log_path, capsys):
    assert _run(["--json", "--max-frames", "6", str(log_path)]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["e2e"] for r in recs] == ["first", "ok", "first", "repeated", "skipped 2", "bad CRC"]
    assert recs[0]["signals"]["RB_IMU_PitchRate"] == "SNA"
    assert recs[0]["signals"]["RB_IMU_ZbDdot"] == pytest.approx(-1.5, abs=1e-12)  # exact in 0.002 steps
    assert recs[0]["units"]["RB_IMU_ZbDdot"] == "m/s^2"
    assert recs[2]["signals"]["RB_TorqueReq_F_Right"] == pytest.approx(-812.3, abs=0.05)  # 0.1 Nm steps


def test_cantools_decode_reads_the_same_log(log_path):
    # cantools decode takes candump output on stdin: the -L log format ("(t) ch ID#DATA") among others
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "-s", str(rideblend_dbc.DBC_PATH)],
                          stdin=log_path.open(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 9
    assert ":: RB_IMU(" in lines[0] and "RB_IMU_ZbDdot: -1.5 m/s^2" in lines[0] and "RB_IMU_PitchRate: SNA" in lines[0]
    assert "RB_TorqueReq_F_Left: 812.3" in lines[2]  # cantools prints 8123 * 0.1 = 812.3000000000001
    assert "Unknown frame id 2047" in lines[7]


def test_dump_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        _run([str(tmp_path / "missing.log")])
    with pytest.raises(ValueError, match="LOG"):
        _run([])
    with pytest.raises(ValueError, match="either LOG or --live"):
        _run(["--live", str(tmp_path / "x.log")])


def test_error_remote_and_extended_frames_shown_raw():
    codec, tracker = Codec(), dump.E2ETracker()
    ext = dump.decode_record(can.Message(arbitration_id=0x0A0, data=b"\x00" * 6, is_extended_id=True), codec, tracker)
    assert ext["name"] is None and "29-bit" in ext["error"]  # never aliased onto the 11-bit RB_IMU
    rtr = dump.decode_record(can.Message(arbitration_id=0x0A0, is_remote_frame=True, is_extended_id=False),
                             codec, tracker)
    assert rtr["error"] == "remote frame"
    err = dump.decode_record(can.Message(is_error_frame=True), codec, tracker)
    assert err["error"] == "error frame"
    assert "remote frame" in dump.format_line(rtr)


class _NoFrames(can.BusABC):
    """A bus that never delivers: lets the live deadline be tested with a fake clock."""

    def __init__(self, clock):
        self._clock = clock
        self.timeouts = []
        super().__init__(channel="none")

    def send(self, msg, timeout=None):
        raise NotImplementedError

    def recv(self, timeout=None):
        self.timeouts.append(timeout)
        self._clock.now += timeout  # a blocking recv lets time pass
        return None


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_live_stops_at_absolute_deadline():
    clock = _Clock()
    bus = _NoFrames(clock)
    assert list(dump.live_messages(bus, duration_s=0.5, clock=clock)) == []
    assert clock.now == pytest.approx(100.5, abs=1e-9)
    assert max(bus.timeouts) <= dump.LIVE_RECV_TIMEOUT_S and all(t > 0 for t in bus.timeouts)
    bus.shutdown()


def test_live_dump_over_virtual_bus(monkeypatch, capsys):
    # python-can's in-process virtual bus: frames sent after the receiver exists are queued for it
    rx = can.Bus(interface="virtual", channel="rideblend-test-dump")
    tx = can.Bus(interface="virtual", channel="rideblend-test-dump")
    codec = Codec()
    for _ in range(3):
        tx.send(can.Message(arbitration_id=0x0A0, data=codec.encode("RB_IMU", IMU), is_extended_id=False))
    tx.shutdown()
    opened = {}

    def fake_bus(**kwargs):
        opened.update(kwargs)
        return rx

    monkeypatch.setattr(dump.can, "Bus", fake_bus)
    assert _run(["--live", "-i", "virtual", "-c", "rideblend-test-dump", "--max-frames", "3", "--duration", "5"]) == 0
    assert opened == {"interface": "virtual", "channel": "rideblend-test-dump"}
    lines = capsys.readouterr().out.splitlines()
    assert [line.rsplit(" ", 1)[-1] for line in lines] == ["first]", "ok]", "ok]"]


def test_bench_codec_quick_reports_microseconds():
    result = codec_bench(quick=True)["codec"]
    assert result["encode_imu_us"] > 0 and result["decode_imu_us"] > 0
    assert set(result) >= {"encode_torque_req_us", "decode_inv_status_us", "cycle_4_frames_us"}

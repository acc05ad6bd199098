"""`rideblend busload`: the worst-case frame formula and the total for the rideblend DBC."""
from __future__ import annotations

import argparse
import json

import pytest

import rideblend_dbc
from rideblend import busload


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    busload.register(sub)
    args = parser.parse_args(["busload", *argv])
    return args.func(args)


def test_frame_bits_hand_computed():
    # DLC 6, 11-bit ID: 44 overhead + 48 data + floor((34 + 48 - 1)/4) = 20 stuff + 3 IFS = 115
    assert busload.frame_bits_worst(6) == 44 + 48 + 20 + 3 == 115
    assert busload.frame_bits_worst(8) == 135  # from the frame contract
    assert busload.frame_bits_worst(4) == 44 + 32 + 16 + 3
    assert busload.frame_bits_worst(0) == 44 + 0 + 8 + 3
    # 29-bit ID: 64 overhead, 54 stuffable header bits
    assert busload.frame_bits_worst(8, extended=True) == 64 + 64 + (54 + 64 - 1) // 4 + 3
    with pytest.raises(ValueError, match="dlc"):
        busload.frame_bits_worst(9)


def test_total_at_defaults_is_under_50_percent():
    report = busload.compute_load(rideblend_dbc.DBC_PATH)
    assert report["bitrate"] == 500_000  # from the DBC Baudrate attribute
    assert report["total_pct"] <= 50.0
    # hand sum: 3 x 115 bit / 2 ms + 95 bit / 10 ms + 5 x 135 bit / 20 ms + 4 x 135 bit / 100 ms
    hand_bps = 3 * 115 * 500 + 95 * 100 + 5 * 135 * 50 + 4 * 135 * 10
    assert report["total_pct"] == pytest.approx(100 * hand_bps / 500_000, rel=1e-12)  # 44.23 %
    imu = next(f for f in report["frames"] if f["name"] == "RB_IMU")
    assert (imu["id"], imu["dlc"], imu["cycle_ms"], imu["bits_worst"]) == (0x0A0, 6, 2, 115)
    assert imu["load_pct"] == pytest.approx(100 * 115 * 500 / 500_000, rel=1e-12)
    assert len(report["frames"]) == 13 and report["skipped"] == []


def test_period_rescale_only_touches_control_frames():
    base = busload.compute_load(rideblend_dbc.DBC_PATH)
    fast = busload.compute_load(rideblend_dbc.DBC_PATH, period_ms=1.0)
    by_name = {f["name"]: f for f in fast["frames"]}
    assert by_name["RB_TorqueReq_F"]["cycle_ms"] == 1.0 and by_name["RB_Status"]["cycle_ms"] == 20
    control_pct = sum(f["load_pct"] for f in base["frames"] if f["cycle_ms"] == 2)
    # halving the period doubles the control frames' share, everything else unchanged
    assert fast["total_pct"] == pytest.approx(base["total_pct"] + control_pct, rel=1e-12)
    assert fast["total_pct"] > 50.0  # 1 ms does not fit the 50 % budget


def test_bitrate_scales_load():
    slow = busload.compute_load(rideblend_dbc.DBC_PATH, bitrate_bps=1_000_000)
    assert slow["total_pct"] == pytest.approx(busload.compute_load(rideblend_dbc.DBC_PATH)["total_pct"] / 2)
    with pytest.raises(ValueError, match="--bitrate"):
        busload.compute_load(rideblend_dbc.DBC_PATH, bitrate_bps=0)
    with pytest.raises(ValueError, match="--period-ms"):
        busload.compute_load(rideblend_dbc.DBC_PATH, period_ms=0)


def test_cli_table_and_json(tmp_path, capsys):
    out = tmp_path / "load.json"
    assert _run(["--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "0x0A0  RB_IMU" in text and "44.23" in text
    data = json.loads(out.read_text())
    assert set(data) >= {"bitrate", "frames", "total_pct"}
    assert set(data["frames"][0]) >= {"id", "name", "dlc", "cycle_ms", "bits_worst", "load_pct"}
    with pytest.raises(ValueError, match="no such file"):
        _run(["--dbc", str(tmp_path / "missing.dbc")])


def test_frames_without_cycle_time_are_skipped(tmp_path):
    text = rideblend_dbc.DBC_PATH.read_text().replace('BA_ "GenMsgCycleTime" BO_ 528 100;', "")
    path = tmp_path / "event.dbc"
    path.write_text(text)
    report = busload.compute_load(path)
    assert report["skipped"] == ["RB_DiagTiming"] and len(report["frames"]) == 12

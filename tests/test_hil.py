"""Virtual-bus HIL: bus, plant and controller as separate processes (``pytest -m hil``).

These tests run the system the way its users run it. They use the embedded loopback bus (no
SocketCAN here); each test starts its own broker on a free port.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil_runs_support import none_left, start_hil_and_wait_for_children
from rideblend_dbc.codec import Codec
from rideblend import hil
from rideblend_vbus import Broker

pytestmark = pytest.mark.hil

TORQUE_PEAK_NM = 1500.0


def _torques_in_log(path: Path) -> tuple[float, float]:
    """(max |requested|, max |actual|) torque over the whole log, Nm."""
    codec = Codec()
    req = act = 0.0
    for msg in can.LogReader(str(path)):
        d = codec.decode(msg.arbitration_id, msg.data)
        if not d.ok:
            continue
        for name, v in d.signals.items():
            if math.isnan(v):
                continue
            if name.endswith(("_Left", "_Right")):
                req = max(req, abs(v))
            elif name.endswith("_TqActual"):
                act = max(act, abs(v))
    return req, act


@pytest.fixture(scope="module")
def lockstep_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("hil_lockstep")
    cfg = hil.HilConfig(road_k=3, speed_mps=30, seconds=30, seed=5, mode="lockstep", gain_mode="fixed", kp=300,
                        out=out, json_path=out / "hil.json", progress=False)
    return hil.run_hil(cfg), out


def test_lockstep_closed_loop_matches_prediction(lockstep_report):
    report, out = lockstep_report
    # The criteria: >= 5 % a_w decrease, within 1 pp of the frequency-domain model of the
    # same chain (sampling, anti-alias filter, loop delay, motor lag). 1 pp covers what the linear
    # prediction leaves out: aliasing of the rigid-wheel broadband z_b_ddot at the 500 Hz IMU
    # rate, sensor noise and the DBC quantization.
    assert report["aw_decrease_pct"] >= 5.0
    assert abs(report["aw_decrease_pct"] - report["predicted_aw_decrease_pct"]) <= 1.0
    json_keys = {"road_k", "speed_mps", "seconds", "mode", "bus", "open_loop", "closed_loop", "aw_decrease_pct",
                 "predicted_aw_decrease_pct", "timing", "frames", "bus_load_pct", "log"}
    saved = json.loads((out / "hil.json").read_text())
    assert json_keys <= set(saved)
    assert {"aw_mps2", "rms_mps2"} <= set(saved["open_loop"])
    assert {"aw_mps2", "rms_mps2", "force_front_rms_n", "force_front_max_n", "torque_cmd_max_nm",
            "torque_actual_max_nm"} <= set(saved["closed_loop"])
    assert {"period_ms", "cycles", "deadline_misses", "latency_us", "step_us"} <= set(saved["timing"])
    assert set(saved["timing"]["latency_us"]) == {"p50", "p99", "max"}
    assert {"tx", "rx", "rejected"} <= set(saved["frames"])
    assert saved["timing"]["cycles"] >= 30 / 0.002 * 0.99
    assert 0 < saved["bus_load_pct"] <= 50.0
    assert (out / "report.md").exists() and len(list(out.glob("*.png"))) == 5  # PSD, torque, estimator, force, latency


def test_no_torque_beyond_limits_in_the_whole_log(lockstep_report):
    report, _ = lockstep_report
    for log in report["logs"].values():
        req, act = _torques_in_log(Path(log))
        assert req <= TORQUE_PEAK_NM and act <= TORQUE_PEAK_NM
    assert report["closed_loop"]["torque_cmd_max_nm"] <= TORQUE_PEAK_NM
    assert report["closed_loop"]["torque_actual_max_nm"] <= TORQUE_PEAK_NM
    assert report["closed_loop"]["torque_cmd_max_nm"] > 10.0  # the controller did actuate


def test_log_round_trips_through_cantools_and_logreader(lockstep_report):
    report, _ = lockstep_report
    log = Path(report["log"])
    n_lines = sum(1 for _ in log.open())
    n_reader = sum(1 for _ in can.LogReader(str(log)))
    assert n_reader == n_lines > 10_000
    dbc = Path(__file__).resolve().parents[1] / "dbc" / "rideblend.dbc"
    head = "".join(log.open().readlines()[:400])
    res = subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc)], input=head, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "RB_IMU(" in res.stdout and "RB_TorqueReq_F(" in res.stdout


def test_lockstep_runs_are_deterministic(tmp_path):
    logs = []
    for i in range(2):
        out = tmp_path / f"run{i}"
        cfg = hil.HilConfig(road_k=4, speed_mps=25, seconds=4, seed=9, mode="lockstep", gain_mode="table",
                            phases=("closed",), out=None, log_dir=out, progress=False)
        report = hil.run_hil(cfg)
        # Ignoring timestamps and RB_DiagTiming, whose payload is the measured wall-clock step time.
        logs.append([line.split(" ", 1)[1] for line in Path(report["log"]).read_text().splitlines()
                     if " 210#" not in line])
    assert len(logs[0]) > 1000
    assert logs[0] == logs[1]


def test_realtime_run_completes_within_2pp(tmp_path):
    cfg = hil.HilConfig(road_k=3, speed_mps=30, seconds=12, seed=5, mode="realtime", gain_mode="fixed", kp=300,
                        json_path=tmp_path / "rt.json", progress=False)
    report = hil.run_hil(cfg)
    # 2 pp: the tolerance in real time (scheduling jitter changes the loop delay per cycle). The
    # message carries the run's own timing: a miss with many plant deadline misses is a starved machine (a
    # host taking tens of % as steal time made both this and the base tree fail here), not a wrong model
    t = report["timing"]
    assert abs(report["aw_decrease_pct"] - report["predicted_aw_decrease_pct"]) <= 2.0, (
        f"measured {report['aw_decrease_pct']:.2f} %, predicted {report['predicted_aw_decrease_pct']:.2f} %; "
        f"plant deadline misses {t.get('plant_deadline_misses')} of {t.get('plant_steps')}, controller "
        f"{t.get('deadline_misses')} of {t.get('cycles')}, latency {t.get('latency_us')}")
    assert report["timing"]["latency_us"]["p50"] is not None


def test_log_is_complete_after_sigterm(tmp_path):
    # a burst from the process that runs the broker's thread: under load its frames can wait longer
    # than the stale bound (MAX_FRAME_AGE_S) and be dropped, counted (tests/test_vbus.py's flood);
    # this test is about the recorder's log, so the bound is off
    with Broker(port=0, max_frame_age_s=None) as broker:
        log = tmp_path / "r.log"
        ready = tmp_path / "ready"
        rec = subprocess.Popen(hil.rideblend_argv("record", str(log), "-i", "rideblend", "-c", broker.channel,
                                                  "--ready-file", str(ready)))
        try:
            t_end = time.monotonic() + 20
            while not ready.exists():
                assert time.monotonic() < t_end and rec.poll() is None
                time.sleep(0.02)
            with can.Bus(interface="rideblend", channel=broker.channel) as bus:
                for i in range(3000):
                    bus.send(can.Message(arbitration_id=0x300, data=i.to_bytes(2, "little"), is_extended_id=False))
                bus.flush_tx_buffer()
            time.sleep(0.2)
            rec.send_signal(signal.SIGTERM)
            assert rec.wait(10) == 0
        finally:
            if rec.poll() is None:
                rec.kill()
    msgs = list(can.LogReader(str(log)))
    assert [int.from_bytes(m.data, "little") for m in msgs] == list(range(3000))


def _vcan0_missing_reason() -> str | None:
    import socket

    if not hasattr(socket, "AF_CAN"):
        return "Python has no socket.AF_CAN on this platform"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"kernel has no SocketCAN ({exc})"
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)"
    return None


@pytest.mark.vcan
@pytest.mark.skipif(_vcan0_missing_reason() is not None, reason=f"SocketCAN vcan0 unavailable: {_vcan0_missing_reason()}")
def test_the_same_hil_runs_unchanged_on_socketcan_vcan0(tmp_path):
    # Only the bus configuration changes: no embedded broker is started when a bus is given.
    cfg = hil.HilConfig(road_k=3, speed_mps=30, seconds=4, seed=5, mode="lockstep", gain_mode="fixed", kp=300,
                        phases=("closed",), interface="socketcan", channel="vcan0", log_dir=tmp_path, progress=False)
    report = hil.run_hil(cfg)
    assert report["bus"] == "socketcan:vcan0"
    assert report["timing"]["cycles"] >= 4 / 0.002 * 0.99


def _env_with_tmpdir(tmpdir: Path) -> dict:
    """The environment with a private system temp dir: what a run leaves there is its own (other runs share /tmp)."""
    tmpdir.mkdir(exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmpdir)}


def _start_hil_and_wait_for_children(tmp_path):
    env = _env_with_tmpdir(tmp_path / "systmp")
    return start_hil_and_wait_for_children(["--seconds", "120", "--mode", "realtime", "--log-dir", str(tmp_path / "logs"),
                                            "--json", str(tmp_path / "x.json"), "-q"], env)


def _left_in(tmp_path: Path) -> list[str]:
    """What a stopped run left: anything in its temp dir, its JSON, its log dir (created for the run,
    so removed again when it ends with nothing kept), staging or lock files."""
    return [str(p) for p in (tmp_path / "systmp").iterdir()] + [str(p) for p in tmp_path.iterdir() if p.name != "systmp"]


def test_ctrl_c_stops_every_child(tmp_path):
    proc, kids = _start_hil_and_wait_for_children(tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "error: interrupted"
    assert none_left(kids) == []
    assert _left_in(tmp_path) == []  # no temp dir, no cut-off log, no JSON, no lock file


def test_a_dying_child_stops_the_run_and_the_others(tmp_path):
    proc, kids = _start_hil_and_wait_for_children(tmp_path)
    plant = next(p for p, c in kids.items() if " plant " in c)
    os.kill(plant, signal.SIGKILL)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and err.strip().splitlines()[-1].startswith("error: plant")
    assert none_left(kids) == []
    assert _left_in(tmp_path) == []

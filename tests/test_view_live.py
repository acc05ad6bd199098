"""`rideblend view` as a process on the embedded bus: it keeps up with 2800 frames/s, serves only
127.0.0.1 and only its own pages' websockets, and its CLI errors are one line.

The keep-up test runs the broker, a sender of HIL-like traffic (valid DBC frames with E2E counters,
2800 frames/s on absolute 2 ms deadlines) and the real ``rideblend view`` CLI as three processes,
and reads the view's ``/status.json``. "Keeps up" means: every frame the sender sent reached the
view (count and the view's own E2E counter check), and the receive lag (wall time at the view's
receipt minus the broker's stamp) stayed bounded over the whole run instead of growing: a view that
could not keep up would fall behind by the excess every second (the broker queues 2^20 frames for a
slow subscriber, so its backlog would show as lag, not as loss).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from vbus_support import BrokerProcess

CHILD_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
#: How long the sender sends, s (a few seconds at the full HIL rate).
SEND_S = 4.0
#: The largest receive lag accepted at any time of the run, ms. Measured here beside the other
#: engineers' work (load average 8-13 on 2 cores): 184-388 ms at worst, back to 10-40 ms within a
#: second (the view is off the CPU for whole scheduler slices, then catches up). A view that did not
#: keep up would lag by the excess traffic, seconds after 4 s; 1 s keeps a margin of 2.5x over the
#: worst seen and still fails a view that falls behind by a quarter of the traffic.
LAG_BOUND_MS = 1000.0

SENDER = r"""
import sys, time
from rideblend_dbc.codec import Codec
from rideblend_dbc.timing import Pacer
from rideblend_vbus import RideblendBus
import can

channel, seconds = sys.argv[1], float(sys.argv[2])
codec = Codec()
def msg(name, signals):
    return can.Message(arbitration_id=codec.frame_ids[name], data=codec.encode(name, signals), is_extended_id=False)
imu = {"RB_IMU_Status": "OK", "RB_IMU_ZbDdot": 0.5, "RB_IMU_PitchRate": 0.0}
tq = lambda a: {f"RB_TorqueReq_{a}_Enable": "On", f"RB_TorqueReq_{a}_Left": 10.0, f"RB_TorqueReq_{a}_Right": 10.0}
inv = lambda w: {f"INV_{w}_Status_State": "RUNNING", f"INV_{w}_Status_TqActual": 9.0, f"INV_{w}_Status_TqAvail": 1500.0,
                 f"INV_{w}_Status_Temp": 40.0, f"INV_{w}_Status_Faults": 0}
status = {"RB_Status_State": "ACTIVE", "RB_Status_GainMode": "table", "RB_Status_RoadClass": "A", "RB_Status_Law": "p",
          "RB_Status_KHat": 3.0, "RB_Status_Kp": 300.0, "RB_Status_Faults": 0}
sent = 0
with RideblendBus(channel) as bus:
    print("ready", flush=True)
    ticks = round(seconds / 0.002)
    pacer = Pacer(2_000_000)
    for i in range(ticks):
        pacer.wait()
        # 5.6 frames per 2 ms tick on average: 2800 frames/s
        frames = [msg("RB_IMU", imu), msg("RB_TorqueReq_F", tq("F")), msg("RB_TorqueReq_R", tq("R")),
                  msg("ESC_VehSpeed", {"ESC_VehSpeed_Speed": 30.0}), msg(f"INV_{'FL FR RL RR'.split()[i % 4]}_Status",
                  inv('FL FR RL RR'.split()[i % 4]))]
        if i % 5 < 3:
            frames.append(msg("RB_Status", status))
        for m in frames:
            bus.send(m)
        sent += len(frames)
        pacer.advance()  # no deadline skipped: a late tick is caught up, the count stays exact
    bus.flush_tx_buffer()
print("sent", sent, flush=True)
"""


def _start_view(*args: str) -> tuple[subprocess.Popen, str]:
    # In the suite's session: a new one (start_new_session) is a new scheduler autogroup on Linux, and
    # there, beside two CPU-bound processes, the view was off the CPU for 1-3.7 s at a time (5-10 ms in
    # the suite's own group, at either priority)
    proc = subprocess.Popen([sys.executable, "-m", "rideblend.cli", "view", "--no-browser", "--port", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
    line = proc.stdout.readline()  # the URL line comes once the bus is open and the server listens
    if "http://" not in line:
        proc.kill()
        raise AssertionError(f"view printed {line!r}: {proc.stderr.read()}")
    return proc, line.split("rideblend view: ", 1)[1].split()[0]


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for s in (proc.stdout, proc.stderr):
        if s:
            s.close()
    return proc.returncode


def _status(url: str) -> dict:
    with urllib.request.urlopen(url + "status.json", timeout=10) as r:
        return json.load(r)


@pytest.mark.hil
def test_view_keeps_up_with_2800_frames_per_second_on_the_embedded_bus():
    with BrokerProcess(port=0) as broker:
        view, url = _start_view("-i", "rideblend", "-c", broker.channel)
        sender = subprocess.Popen([sys.executable, "-c", SENDER, broker.channel, str(SEND_S)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
        try:
            assert sender.stdout.readline().strip() == "ready"
            lags = []
            t_end = time.monotonic() + SEND_S + 30.0
            line = ""
            while sender.poll() is None and time.monotonic() < t_end:
                lags.append(_status(url)["lag_ms"]["max"])  # the last second's, while it runs
                time.sleep(0.5)  # polling interval of an integration test, not a wait for a result
            line = sender.stdout.readline()
            assert sender.wait(30) == 0, sender.stderr.read()
            sent = int(line.split()[1])
            deadline = time.monotonic() + 20.0
            st = _status(url)
            while st["frames"] < sent and time.monotonic() < deadline:
                time.sleep(0.1)
                st = _status(url)
        finally:
            if sender.poll() is None:
                sender.kill()
            sender.stdout.close()
            sender.stderr.close()
            rc = _stop(view)
    assert sent == round(SEND_S / 0.002) * 5 + sum(1 for i in range(round(SEND_S / 0.002)) if i % 5 < 3)
    assert st["frames"] == sent, st
    assert st["e2e_seen"] == {"crc": 0, "repeated": 0, "lost": 0}
    assert st["kinds"]["unknown_id"] == 0 and st["kinds"]["dlc"] == 0
    print(f"view: {sent} frames in {SEND_S} s, lag max over the run {st['lag_ms_max_run']:.1f} ms, "
          f"per-second maxima {[round(x, 1) for x in lags if x is not None]}")
    assert st["lag_ms_max_run"] is not None and st["lag_ms_max_run"] < LAG_BOUND_MS
    assert st["controller"]["state"] == "ACTIVE" and st["values"]["zb_ddot"] == pytest.approx(0.5)
    assert rc == 0  # SIGTERM is the normal way to stop it


@pytest.mark.hil
def test_view_serves_127_0_0_1_only_and_refuses_foreign_websocket_origins(tmp_path):
    import can

    log = tmp_path / "x.log"
    with can.CanutilsLogWriter(log, channel="can0") as w:
        w.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
    view, url = _start_view("--replay", str(log), "--rate", "max")
    try:
        port = int(url.rsplit(":", 1)[1].strip("/"))
        assert url == f"http://127.0.0.1:{port}/"
        out = subprocess.run(["ss", "-ltnH", f"sport = :{port}"], capture_output=True, text=True)
        if out.returncode == 0:  # ss (iproute2) is there: the only listener is on 127.0.0.1
            addrs = {ln.split()[3] for ln in out.stdout.splitlines() if ln.strip()}
            assert addrs == {f"127.0.0.1:{port}"}, addrs
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "/static/js/bokeh" in page and "cdn." not in page  # Bokeh's JS from the package, no network
        st = _status(url)
        assert st["kinds"]["unknown_id"] == 1 and st["frames"] == 1
        # a websocket from a page of another origin is refused (403), one from the view's own is not
        from tornado.httpclient import HTTPClientError, HTTPRequest
        from tornado.ioloop import IOLoop
        from tornado.websocket import websocket_connect

        def ws(origin: str):
            async def go():
                req = HTTPRequest(f"ws://127.0.0.1:{port}/ws", headers={"Origin": origin})
                conn = await websocket_connect(req)
                conn.close()
            IOLoop.current().run_sync(go, timeout=10)

        with pytest.raises(HTTPClientError, match="403"):
            ws(f"http://evil.example:{port}")
        ws(f"http://127.0.0.1:{port}")
    finally:
        assert _stop(view) == 0


@pytest.mark.parametrize("argv, message", [
    (["--replay", "/nonexistent.log"], "error: --replay /nonexistent.log: no such file"),
    (["--rate", "10"], "error: --rate: only with --replay LOG"),
    (["--port", "80"], "error: --port: must be 0 (a free port) or in [1024, 65535], got 80"),
    (["--replay", "x.log", "-i", "rideblend"], "error: --replay: give either a LOG to replay or a bus"),
    (["--replay", "x.log"], "error: --replay x.log: no frames in the log"),
    (["--replay", "garbage.log"], "error: --replay garbage.log: not a .log log python-can reads (first frame: "),
    (["--replay", "x.unknownsuffix"], "error: --replay x.unknownsuffix: not a log python-can reads"),
    (["--replay", "."], "error: --replay .: not a file (a log is a file)"),
])
def test_view_cli_errors_are_one_line(argv, message, tmp_path, monkeypatch, capsys):
    """In-process through the CLI's main (the one-line error rule lives there); no server starts."""
    from rideblend.cli import main

    (tmp_path / "x.log").write_text("")
    (tmp_path / "garbage.log").write_text("hello world\nnot a log\n")
    (tmp_path / "x.unknownsuffix").write_text("(1.0) can0 123#00\n")
    monkeypatch.chdir(tmp_path)
    assert main(["view", "--no-browser", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and err.startswith(message), err


def test_hil_prints_the_attach_command_and_keeps_the_view_off_the_loops_cpu(capsys):
    from rideblend.hil.processes import cpus_beside
    from rideblend.view.attach import attach_argv, attach_view

    assert attach_argv("rideblend", "127.0.0.1:4000") == ["view", "-i", "rideblend", "-c", "127.0.0.1:4000"]
    assert attach_argv("socketcan", None) == ["view", "-i", "socketcan"]
    attach_view(False, True, None, None, "rideblend", "127.0.0.1:4000")  # no --view: only the hint
    assert capsys.readouterr().err == "live view: rideblend view -i rideblend -c 127.0.0.1:4000\n"
    attach_view(False, False, None, None, "rideblend", "127.0.0.1:4000")  # -q: nothing
    assert capsys.readouterr().err == ""
    allowed = set(os.sched_getaffinity(0))
    assert cpus_beside(None) is None and cpus_beside(allowed) is None  # unpinned run, or no CPU left: no pinning
    if len(allowed) > 1:
        loop_cpu = {max(allowed)}
        assert cpus_beside(loop_cpu) == allowed - loop_cpu


def test_hil_view_flag_reaches_the_config():
    import argparse

    from rideblend import hil

    parser = argparse.ArgumentParser()
    hil.register(parser.add_subparsers(dest="command"))
    assert hil.config_from_args(parser.parse_args(["hil", "--view"])).view is True
    assert hil.config_from_args(parser.parse_args(["hil"])).view is False


def test_a_port_in_use_is_a_one_line_error(tmp_path, capsys):
    import can
    import socket

    from rideblend.cli import main

    log = tmp_path / "x.log"
    with can.CanutilsLogWriter(log, channel="can0") as w:
        w.on_message_received(can.Message(timestamp=1.0, arbitration_id=0xA0, data=b"\x01", is_extended_id=False))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]  # an ephemeral port: >= 1024, so --port accepts it
        assert main(["view", "--no-browser", "--port", str(port), "--replay", str(log)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and err.startswith(f"error: --port {port}: cannot listen on 127.0.0.1:{port}"), err

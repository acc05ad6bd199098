"""A broker killed and restarted in the middle of a recording: the log analysis counts the gap.

Multi-process (marked ``hil``): ``rideblend bus`` and ``rideblend record`` as processes, an
IMU-like sender in the test paced on absolute monotonic deadlines every 2 ms (the DBC cycle
time). The broker is down for ~1 s, far longer than a counter wrap (32 ms), so the 4-bit counter
alone would say almost nothing; the analysis must find every frame the sender sent and the log
lacks. The count is exact as long as the sender's wake-up jitter stays below 8 cycles (16 ms)
either side of the gap; measured here it stays below 2 ms with two CPU-bound processes beside it.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from rideblend.hil.logstats import analyze_log, frames_missing
from rideblend_dbc.codec import Codec
from rideblend_vbus import RideblendBus
from vbus_support import BrokerProcess

CHILD_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.mark.hil
def test_broker_restart_gap_is_counted_in_the_log(tmp_path):
    codec = Codec()
    imu_id = codec.frame_ids["RB_IMU"]
    period_s = codec.cycle_ms["RB_IMU"] * 1e-3
    log_path, ready = tmp_path / "restart.log", tmp_path / "ready"
    b = BrokerProcess(port=0)
    port, channel = b.port, b.channel
    rec = subprocess.Popen([sys.executable, "-m", "rideblend.cli", "record", str(log_path), "-i", "rideblend", "-c",
                            channel, "--ready-file", str(ready)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env=CHILD_ENV)
    sent = 0
    stop = threading.Event()
    b2 = None
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert rec.poll() is None and time.monotonic() < deadline, "recorder did not come up"
            time.sleep(0.02)
        tx = RideblendBus(channel)

        def send_loop() -> None:
            nonlocal sent
            t_next = time.monotonic()
            sig = {"RB_IMU_Status": "OK", "RB_IMU_ZbDdot": 0.0, "RB_IMU_PitchRate": 0.0}
            while not stop.is_set():
                tx.send(can.Message(arbitration_id=imu_id, data=codec.encode("RB_IMU", sig), is_extended_id=False))
                sent += 1
                t_next += period_s
                time.sleep(max(0.0, t_next - time.monotonic()))  # absolute deadlines, no catch-up burst needed

        th = threading.Thread(target=send_loop, daemon=True)
        th.start()
        time.sleep(1.0)
        b._proc.kill()  # the broker dies: frames sent now go nowhere (IMMEDIATE: no queue without a peer)
        b._proc.wait()
        b.close()
        time.sleep(1.0)
        b2 = BrokerProcess(port=port)  # same port: every bus reconnects by itself
        time.sleep(1.5)
        stop.set()
        th.join(5)
        tx.shutdown()
        rec.send_signal(signal.SIGTERM)
        out, err = rec.communicate(timeout=30)
    finally:
        stop.set()
        if rec.poll() is None:
            rec.kill()
            rec.wait()
        if b2 is not None:
            b2.close()
        b.close()
    assert rec.returncode == 0, err
    logged = json.loads(out.strip().splitlines()[-1])["record"]["frames"]
    st = analyze_log(log_path, 0.01, time_scale=1.0)
    track = st.tracks["RB_IMU"]
    assert track.frames == logged
    missing = sent - logged
    assert missing > 0.9 / period_s  # about a second of frames really went missing
    (_, gap_s, n), = track.gaps
    assert gap_s > 0.9
    assert track.lost == n == missing  # the log alone tells how many: counter + time
    assert track.lost_in_gaps > 0
    assert frames_missing(st, {"plant": sent}) == {"plant": missing}

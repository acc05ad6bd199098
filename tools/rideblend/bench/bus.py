"""`rideblend bench` section "bus": round trip, loss and frame rate of the embedded virtual bus.

The issue's setup, three separate (spawned) processes on one bus: a **sender** puts a 2-frame
burst (IMU-like 0x0A0, torque-like 0x0B0) on the bus every 2 ms, paced by
:class:`rideblend_dbc.timing.Pacer` on the monotonic clock (a deadline already past when a burst
is done is skipped and counted, not caught up); an **echoer** answers each 0x0A0 with one 0x1A0,
as the controller answers the IMU; a **logger** counts every frame per id. The sender times each
echo's round trip (``time.perf_counter``); percentiles follow the contract's nearest-rank rule
(:func:`rideblend_dbc.timing.percentiles`), reported in µs. The same run on python-can-remote, if
installed, is reported beside it under ``bus_alternatives``.

``bus_flood`` measures the most the bus carries: two sender processes put their frames on the bus
back to back, a logger process counts them; the rate is the logger's (frames over the time from
its first to its last frame), loss and out-of-order bus stamps are counted.
"""
from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from typing import Any

import can
from can import BusABC, Message

from rideblend_dbc.timing import Pacer, percentiles
from rideblend_vbus import DEFAULT_HOST, Broker

#: Bench frame ids: the 2-frame burst (IMU-like, torque-like), the echo, and the stop frame.
_B_BURST_A, _B_BURST_B, _B_ECHO, _B_STOP = 0x0A0, 0x0B0, 0x1A0, 0x7FF
_B_PERIOD_S = 0.002
_B_PERIOD_NS = round(_B_PERIOD_S * 1e9)
#: The sender's first deadline is this long after it is ready [ns].
_B_LEAD_NS = 10_000_000


def _bench_open(interface: str, channel: str) -> BusABC:
    return can.Bus(interface=interface, channel=channel)


def _seq_of(msg: Message) -> int:
    return int.from_bytes(bytes(msg.data[:4]), "little")


def _bench_echoer(interface: str, channel: str, ready: Any, results: Any) -> None:
    """Echo one frame (0x1A0, same data) per burst, as the controller answers the IMU."""
    bus = _bench_open(interface, channel)
    ready.put("echo")
    seen = echoed = 0
    try:
        while True:
            msg = bus.recv(5.0)
            if msg is None or msg.arbitration_id == _B_STOP:
                break
            if msg.arbitration_id == _B_BURST_A:
                seen += 1
                bus.send(Message(arbitration_id=_B_ECHO, is_extended_id=False, data=msg.data))
                echoed += 1
    finally:
        bus.shutdown()
    results.put(("echo", {"seen": seen, "echoed": echoed}))


def _bench_logger(interface: str, channel: str, ready: Any, results: Any) -> None:
    """Count every frame on the bus, per id, until the stop frame and a 0.5 s quiet spell."""
    bus = _bench_open(interface, channel)
    ready.put("log")
    counts: dict[int, int] = {}
    try:
        timeout = 10.0
        while True:
            msg = bus.recv(timeout)
            if msg is None:
                break
            if msg.arbitration_id == _B_STOP:
                timeout = 0.5  # echoes may still trail the stop frame: they come from another sender
                continue
            counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1
    finally:
        bus.shutdown()
    results.put(("log", counts))


def _bench_sender(interface: str, channel: str, duration_s: float, results: Any) -> None:
    """Every 2 ms (absolute deadlines on the monotonic clock, a :class:`Pacer`) send a 2-frame burst;
    a receive thread timestamps the echoes (round trip through broker, echoer and broker again)."""
    bus = _bench_open(interface, channel)
    sent_at: dict[int, float] = {}
    rtt_s: list[float] = []
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == _B_ECHO:
                t_rx = time.perf_counter()
                t_tx = sent_at.get(_seq_of(msg))
                if t_tx is not None:
                    rtt_s.append(t_rx - t_tx)

    rx = threading.Thread(target=receive, name="bench-rx", daemon=True)
    rx.start()
    n_bursts = int(round(duration_s / _B_PERIOD_S))
    lateness_s: list[float] = []
    t0_ns = time.monotonic_ns() + _B_LEAD_NS  # the first deadline
    pacer = Pacer(_B_PERIOD_NS, start_ns=t0_ns - _B_PERIOD_NS, clock_ns=time.monotonic_ns)
    k = 0  # bursts sent (and their sequence number)
    while k < n_bursts:
        now_ns = pacer.wait()
        lateness_s.append(pacer.lateness_ns(now_ns) * 1e-9)
        data = k.to_bytes(4, "little") + bytes(4)
        sent_at[k] = time.perf_counter()
        bus.send(Message(arbitration_id=_B_BURST_A, is_extended_id=False, data=data))
        bus.send(Message(arbitration_id=_B_BURST_B, is_extended_id=False, data=data))
        k += 1
        # overrun: deadlines already past after this burst are skipped (and counted), not caught up
        pacer.advance(time.monotonic_ns())
    elapsed = (time.monotonic_ns() - t0_ns) * 1e-9
    t_end = time.monotonic() + 1.0
    while len(rtt_s) < k and time.monotonic() < t_end:
        stop.wait(0.01)  # bounded wait for the last echoes; the rx thread does the work
    stop.set()
    rx.join()
    bus.send(Message(arbitration_id=_B_STOP, is_extended_id=False))
    bus.shutdown()
    results.put(("send", {"bursts": k, "skipped": pacer.skipped, "elapsed_s": elapsed, "rtt_s": rtt_s,
                          "lateness_s": lateness_s}))


def _in_us(stats_s: dict[str, float | None]) -> dict[str, float | None]:
    """A :func:`~rideblend_dbc.timing.percentiles` result in seconds, in µs rounded to 0.1 (None stays None)."""
    return {k: None if v is None else round(1e6 * v, 1) for k, v in stats_s.items()}


def _bench_run(interface: str, channel: str, duration_s: float) -> dict[str, Any]:
    """One sender / echoer / logger run as three separate (spawned) processes."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # the parent holds a broker thread: never fork it
    ready, results = ctx.Queue(), ctx.Queue()
    helpers = [ctx.Process(target=_bench_echoer, args=(interface, channel, ready, results), daemon=True),
               ctx.Process(target=_bench_logger, args=(interface, channel, ready, results), daemon=True)]
    for p in helpers:
        p.start()
    try:
        for _ in helpers:
            ready.get(timeout=30)
        sender = ctx.Process(target=_bench_sender, args=(interface, channel, duration_s, results), daemon=True)
        sender.start()
        got: dict[str, Any] = {}
        while len(got) < 3:
            name, value = results.get(timeout=duration_s + 60)
            got[name] = value
        for p in (sender, *helpers):
            p.join(10)
    finally:
        for p in helpers:
            if p.is_alive():
                p.kill()
    send, echo, logc = got["send"], got["echo"], got["log"]
    n = send["bursts"]
    lost = {
        "burst_a_at_echoer": n - echo["seen"],
        "burst_a_at_logger": n - logc.get(_B_BURST_A, 0),
        "burst_b_at_logger": n - logc.get(_B_BURST_B, 0),
        "echo_at_logger": echo["echoed"] - logc.get(_B_ECHO, 0),
        "echo_at_sender": echo["echoed"] - len(send["rtt_s"]),
    }
    return {
        "rtt_us": _in_us(percentiles(send["rtt_s"])),
        "frames_lost": sum(lost.values()),
        "frames_lost_detail": lost,
        "frames_per_s": round((2 * n + echo["echoed"]) / send["elapsed_s"], 1),
        "bursts": n,
        "bursts_skipped_overrun": send["skipped"],
        "sender_wake_lateness_us": _in_us(percentiles(send["lateness_s"])),
        "duration_s": round(send["elapsed_s"], 3),
    }


_FLOOD_A, _FLOOD_B = 0x0A1, 0x0B1


def _flood_sender(interface: str, channel: str, arb: int, n: int, ready: Any, go: Any) -> None:
    """Send *n* frames back to back (sequence number in the data) once *go* is set."""
    bus = _bench_open(interface, channel)
    ready.put("send")
    go.wait(30)
    try:
        for i in range(n):
            bus.send(Message(arbitration_id=arb, is_extended_id=False, data=i.to_bytes(4, "little")))
    finally:
        bus.shutdown()  # on the embedded bus: returns once every frame has passed the broker


def _flood_logger(interface: str, channel: str, n_total: int, ready: Any, results: Any) -> None:
    """Count the flood's frames; rate from the first to the last one, out-of-order stamps counted."""
    bus = _bench_open(interface, channel)
    ready.put("log")
    got = backwards = 0
    t_first = t_last = None
    last_stamp = None
    try:
        while got < n_total:
            msg = bus.recv(2.0)
            if msg is None:
                break  # 2 s of silence after the senders: the rest is lost
            if msg.arbitration_id not in (_FLOOD_A, _FLOOD_B):
                continue
            now = time.perf_counter()
            t_first = now if t_first is None else t_first
            t_last = now
            if last_stamp is not None and msg.timestamp < last_stamp:
                backwards += 1
            last_stamp = msg.timestamp if last_stamp is None else max(last_stamp, msg.timestamp)
            got += 1
    finally:
        bus.shutdown()
    span = (t_last - t_first) if got > 1 else 0.0
    results.put(("flood", {"received": got, "span_s": span, "out_of_order": backwards}))


def _bench_flood(interface: str, channel: str, n_per_sender: int) -> dict[str, Any]:
    """Two senders flood *n_per_sender* frames each at once; one logger counts (spawned processes)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    n_total = 2 * n_per_sender
    procs = [ctx.Process(target=_flood_logger, args=(interface, channel, n_total, ready, results), daemon=True)]
    procs += [ctx.Process(target=_flood_sender, args=(interface, channel, arb, n_per_sender, ready, go), daemon=True)
              for arb in (_FLOOD_A, _FLOOD_B)]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready.get(timeout=30)
        go.set()
        _, res = results.get(timeout=120)
        for p in procs:
            p.join(10)
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
    return {
        "frames": n_total,
        "frames_lost": n_total - res["received"],
        "frames_per_s": round(res["received"] / res["span_s"], 0) if res["span_s"] > 0 else None,
        "out_of_order_stamps": res["out_of_order"],
    }


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind((DEFAULT_HOST, 0))
        return s.getsockname()[1]


def _bench_can_remote(duration_s: float) -> dict[str, Any]:
    """The same run on python-can-remote (websocket server over a python-can virtual bus)."""
    try:
        import can_remote  # noqa: F401
    except ImportError:
        return {"skipped": "python-can-remote not installed (pip install python-can-remote)"}
    port = _free_tcp_port()
    code = ("import logging, sys\n"
            "from can_remote.server import RemoteServer\n"
            "logging.basicConfig(level=logging.WARNING)\n"
            f"s = RemoteServer('{DEFAULT_HOST}', {port}, interface='virtual', channel='rideblend_bench')\n"
            "print('ready', flush=True)\n"
            "s.serve_forever()\n")
    server = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        if "ready" not in (server.stdout.readline() if server.stdout else ""):
            return {"skipped": "python-can-remote server did not start"}
        result = _bench_run("remote", f"ws://{DEFAULT_HOST}:{port}/", duration_s)
        result["transport"] = "python-can-remote 0.3 (websocket + JSON/binary, Python threads) over interface 'virtual'"
        return result
    except Exception as exc:  # the alternative is optional: report, do not fail the bench
        return {"skipped": f"python-can-remote run failed: {exc}"}
    finally:
        server.terminate()
        try:
            server.wait(5)
        except subprocess.TimeoutExpired:
            server.kill()
        if server.stdout:
            server.stdout.close()


def bus_bench(quick: bool) -> dict[str, Any]:
    """`rideblend bench` section "bus": RTT, loss and rate of the virtual bus (20 s, quick 3 s)."""
    duration_s = 3.0 if quick else 20.0
    with Broker(port=0) as broker:
        result = _bench_run("rideblend", broker.channel, duration_s)
    # the flood measures capacity: its frames queue longer than the broker's stale-frame bound
    # (MAX_FRAME_AGE_S) whenever the senders outrun it, so the bound is off for it
    with Broker(port=0, max_frame_age_s=None) as broker:
        flood = _bench_flood("rideblend", broker.channel, 20_000 if quick else 100_000)
    result["transport"] = ("rideblend vbus: one TCP connection per bus to a broker on 127.0.0.1, a Python forwarding "
                           "loop (selectors) that stamps each frame with the broker's time")
    return {"bus": result, "bus_flood": flood, "bus_alternatives": {"python_can_remote": _bench_can_remote(duration_s)}}

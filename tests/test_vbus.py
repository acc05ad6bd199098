"""The embedded virtual CAN bus (rideblend_vbus), its bench (rideblend.bench.bus) and `rideblend bus`.

Every broker here binds port 0 (a free port) so tests never collide with a bus
someone runs on the default port. Multi-process tests are marked ``hil``.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rideblend.bench import bus as bench_bus
from rideblend_dbc.timing import percentiles
from rideblend_vbus import (
    DEFAULT_CHANNEL,
    DEFAULT_PORT,
    MAX_FRAME_AGE_S,
    Broker,
    BrokerBindError,
    NonLoopbackHostError,
    RideblendBus,
    decode_frame,
    encode_frame,
    parse_channel,
    start_broker,
)
from vbus_support import start_broker_process

CHILD_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.is_error_frame == b.is_error_frame
        and a.is_fd == b.is_fd
        and a.bitrate_switch == b.bitrate_switch
        and a.error_state_indicator == b.error_state_indicator
        and a.dlc == b.dlc
        and bytes(a.data) == bytes(b.data)
    )


def _frames(n: int) -> list[can.Message]:
    """Deterministic, varied classic frames: std/ext ids, DLC 0..8, a sequence number in the data."""
    out = []
    for i in range(n):
        ext = i % 7 == 3
        dlc = i % 9
        data = bytes((i >> (8 * (k % 4))) & 0xFF ^ k for k in range(dlc))
        arb = (i * 2654435761) & (0x1FFFFFFF if ext else 0x7FE)  # 0x7FF is the children's stop frame
        out.append(can.Message(arbitration_id=arb,
                               is_extended_id=ext, data=data, dlc=dlc))
    return out


@pytest.fixture()
def broker():
    with start_broker(port=0) as b:
        yield b


@pytest.fixture()
def free_port() -> int:
    """A port pair nobody listens on (bound once, then released)."""
    with Broker(port=0) as b:
        port = b.port
    return port


# ------------------------------------------------------------------ unit: channel and framing


def test_parse_channel_forms():
    assert parse_channel(None) == ("127.0.0.1", DEFAULT_PORT)
    assert parse_channel("127.0.0.1:30000") == ("127.0.0.1", 30000)
    assert parse_channel("localhost:30000") == ("127.0.0.1", 30000)
    assert parse_channel("tcp://127.0.0.1:30000") == ("127.0.0.1", 30000)
    assert parse_channel("127.0.0.1") == ("127.0.0.1", DEFAULT_PORT)
    assert parse_channel("[::1]:30000") == ("::1", 30000)
    with pytest.raises(ValueError, match="port"):
        parse_channel("127.0.0.1:65536")  # no such TCP port
    assert parse_channel("127.0.0.1:65535") == ("127.0.0.1", 65535)  # one port per bus: the last one is usable
    with pytest.raises(ValueError, match="bad port"):
        parse_channel("127.0.0.1:abc")


def test_non_loopback_refused_by_default():
    for host in ("0.0.0.0", "192.168.1.5", "example.com"):
        with pytest.raises(NonLoopbackHostError, match="loopback"):
            Broker(host, 0)
        with pytest.raises(NonLoopbackHostError):
            RideblendBus(f"{host}:30000")
    assert issubclass(NonLoopbackHostError, ValueError)
    assert Broker("0.0.0.0", 0, allow_remote=True).host == "0.0.0.0"  # opt-in accepted (not started)


_ids = st.integers(0, 0x7FF)
_ext_ids = st.integers(0, 0x1FFFFFFF)


@st.composite
def _messages(draw) -> can.Message:
    fd = draw(st.booleans())
    ext = draw(st.booleans())
    remote = (not fd) and draw(st.booleans())
    data = b"" if remote else draw(st.binary(max_size=64 if fd else 8))
    return can.Message(
        arbitration_id=draw(_ext_ids if ext else _ids), is_extended_id=ext, is_remote_frame=remote,
        is_error_frame=draw(st.booleans()), is_fd=fd, bitrate_switch=fd and draw(st.booleans()),
        error_state_indicator=fd and draw(st.booleans()), data=data,
        dlc=draw(st.integers(0, 8)) if remote else len(data), check=False,
    )


@settings(max_examples=300, deadline=None)
@given(msg=_messages(), sent=st.floats(0, 4e9, allow_nan=False))
def test_framing_round_trip_is_exact(msg, sent):
    own, other = b"A" * 8, b"B" * 8
    frame = decode_frame(encode_frame(msg, other, sent), receive_time_s=123.5, channel="c", own_id=own)
    assert frame.message is not None and _same_frame(frame.message, msg)
    assert frame.sent_time_s == sent and frame.sender_id == other
    assert frame.message.timestamp == 123.5 and frame.message.channel == "c" and frame.message.is_rx
    # the received message is set up slot by slot (python-can's constructor is Python, on every frame's path):
    # it must be the one the constructor makes, in every slot python-can has, types included
    made = can.Message(timestamp=123.5, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, channel="c",
                       dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd, is_rx=True, bitrate_switch=msg.bitrate_switch,
                       error_state_indicator=msg.error_state_indicator, check=False)
    for slot in (s for s in can.Message.__slots__ if not s.startswith("__")):
        got, want = getattr(frame.message, slot), getattr(made, slot)
        assert (type(got), got) == (type(want), want), slot


def test_interface_keywords_as_data_are_its_signature():
    """The contract package checks a bus configuration against RideblendBus.init_keywords (a compiled
    constructor has no signature to read): they must be the keywords its source declares."""
    import ast

    import rideblend_vbus.interface as interface_mod
    tree = ast.parse((Path(interface_mod.__file__).parent / "interface.py").read_text())  # (__file__: maybe the .so)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RideblendBus")
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    declared = {a.arg for a in init.args.args + init.args.kwonlyargs} - {"self", "channel"}
    assert RideblendBus.init_keywords == declared


def test_recv_logs_each_frame_on_python_cans_logger(broker, caplog):
    """RideblendBus.recv stands in for python-can's BusABC.recv (compiled with the bus): the same debug line."""
    with RideblendBus(broker.channel) as rx, RideblendBus(broker.channel) as tx:
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        with caplog.at_level(9, logger="can.bus"):
            m = rx.recv(1.0)
        assert m is not None and m.arbitration_id == 0x123
        assert [r.getMessage() for r in caplog.records if r.name == "can.bus"] == [f"Received: {m}"]


def test_framing_rejects_what_no_bus_carries():
    with pytest.raises(ValueError, match="data"):
        encode_frame(can.Message(arbitration_id=1, data=bytes(9), is_extended_id=False, check=False), b"x" * 8, 0.0)
    with pytest.raises(ValueError, match="arbitration_id"):
        encode_frame(can.Message(arbitration_id=0x800, is_extended_id=False, check=False), b"x" * 8, 0.0)
    with pytest.raises(ValueError):
        decode_frame(b"\x00" * 30, receive_time_s=0.0, channel="c", own_id=b"x" * 8)  # bad magic
    with pytest.raises(ValueError):
        decode_frame(b"\xb1", receive_time_s=0.0, channel="c", own_id=b"x" * 8)  # short


# ------------------------------------------------------------------ in-process buses


def test_missing_broker_gives_clear_error(free_port):
    t0 = time.monotonic()
    with pytest.raises(can.CanInitializationError) as info:
        RideblendBus(f"127.0.0.1:{free_port}", connect_timeout=0.3)
    assert f"no rideblend bus at 127.0.0.1:{free_port}" in str(info.value)
    assert "rideblend bus" in str(info.value).split("start one with", 1)[1]
    assert time.monotonic() - t0 < 2.0  # bounded by connect_timeout, not hanging


def test_broker_port_in_use(broker):
    with pytest.raises(BrokerBindError, match="cannot bind"):
        Broker(port=broker.port).start()
    assert issubclass(BrokerBindError, OSError)


def test_entry_point_and_content(broker):
    with can.Bus(interface="rideblend", channel=broker.channel, bitrate=500_000) as a, \
         can.Bus(interface="rideblend", channel=broker.channel) as b:
        assert isinstance(a, RideblendBus)
        assert a.state == can.BusState.ACTIVE
        sent = _frames(50) + [
            can.Message(arbitration_id=0x12345, is_extended_id=True, is_remote_frame=True, dlc=4),
            can.Message(arbitration_id=0x0B0, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(64))),
            can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False, dlc=0),
        ]
        before = time.time()
        for m in sent:
            a.send(m)
        got = [b.recv(1.0) for _ in sent]
        assert all(g is not None for g in got)
        assert all(_same_frame(g, m) for g, m in zip(got, sent))
        assert all(g.is_rx and g.channel == "can0" for g in got)  # an interface name in every log, not HOST:PORT
        # receive time, taken by the receiver after the sender's clock read
        assert before <= got[0].timestamp <= time.time()
        assert b.last_sent_time_s is not None and before <= b.last_sent_time_s <= got[-1].timestamp
        assert b.recv(0.05) is None


def test_interface_name_resolves_to_the_plugin_class(broker):
    """The python-can interface name ``rideblend`` is the entry point to rideblend_vbus.interface."""
    from importlib.metadata import entry_points

    from rideblend_vbus import interface

    (ep,) = [e for e in entry_points(group="can.interface") if e.name == "rideblend"]
    assert ep.value == "rideblend_vbus.interface:RideblendBus"
    assert can.interfaces.BACKENDS["rideblend"] == ("rideblend_vbus.interface", "RideblendBus")
    with can.Bus(interface="rideblend", channel=broker.channel) as bus:
        assert type(bus) is interface.RideblendBus is RideblendBus


_OURS = ("rideblend", "rideblend_dbc", "firmware_py", "plant_sim")

_PLUGIN_ONLY_CHILD = textwrap.dedent("""
    import sys, can
    import rideblend_vbus, rideblend_vbus.broker, rideblend_vbus.channel, rideblend_vbus.framing
    with rideblend_vbus.start_broker(port=0) as b, can.Bus(interface="rideblend", channel=b.channel) as bus:
        bus.send(can.Message(arbitration_id=0x10, is_extended_id=False))
    print(type(bus).__module__, sorted(m for m in sys.modules if m.split(".")[0] in sys.argv[1:]))
""")


def test_plugin_imports_nothing_of_ours(tmp_path):
    """rideblend_vbus is a python-can plugin: importing and using it loads no other package of ours."""
    out = subprocess.run([sys.executable, "-c", _PLUGIN_ONLY_CHILD, *_OURS], capture_output=True, text=True,
                         timeout=60, env=CHILD_ENV, cwd=tmp_path)  # cwd: not the source tree
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["rideblend_vbus.interface", "[]"]


def test_own_messages_suppressed_unless_asked(broker):
    with RideblendBus(broker.channel) as quiet, RideblendBus(broker.channel, receive_own_messages=True) as loud:
        quiet.send(can.Message(arbitration_id=0x10, data=b"q", is_extended_id=False))
        loud.send(can.Message(arbitration_id=0x20, data=b"l", is_extended_id=False))
        assert sorted(m.arbitration_id for m in (loud.recv(1.0), loud.recv(1.0))) == [0x10, 0x20]
        seen_quiet = quiet.recv(1.0)
        assert seen_quiet is not None and seen_quiet.arbitration_id == 0x20
        assert quiet.recv(0.1) is None  # its own 0x10 never comes back


def test_own_message_flag(broker):
    with RideblendBus(broker.channel, receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x20, data=b"l", is_extended_id=False))
        own = bus.recv(1.0)
        assert own is not None and own.arbitration_id == 0x20 and not own.is_rx


def test_filters(broker):
    flt = [{"can_id": 0x0A0, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x1A0, "can_mask": 0x7FC}]
    with RideblendBus(broker.channel, can_filters=flt) as rx, RideblendBus(broker.channel) as tx:
        for arb in (0x0A0, 0x0A1, 0x1A0, 0x1A3, 0x1A4, 0x200):
            tx.send(can.Message(arbitration_id=arb, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x0A0, data=b"\x02", is_extended_id=True))  # extended: filtered out
        got = []
        while (m := rx.recv(0.2)) is not None:
            got.append(m.arbitration_id)
        assert got == [0x0A0, 0x1A0, 0x1A3]
        rx.set_filters(None)
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        m = rx.recv(1.0)
        assert m is not None and m.arbitration_id == 0x200


def test_recv_timeout_is_honoured(broker):
    with RideblendBus(broker.channel) as bus:
        t0 = time.monotonic()
        assert bus.recv(0.15) is None
        assert 0.15 <= time.monotonic() - t0 < 1.0


def test_shutdown_flushes_everything_sent():
    """Frames sent right before shutdown() still arrive (flush round-trip). A burst: the stale bound
    is off (as in the flood test's first case), this test is about the shutdown."""
    with start_broker(port=0, max_frame_age_s=None) as broker, RideblendBus(broker.channel) as rx:
        tx = RideblendBus(broker.channel)
        sent = _frames(3000)
        for m in sent:
            tx.send(m)
        tx.shutdown()
        got = [rx.recv(2.0) for _ in sent]
        assert all(g is not None and _same_frame(g, m) for g, m in zip(got, sent))
    with pytest.raises(can.CanOperationError):
        tx.send(sent[0])


def test_60_s_of_traffic_queued_without_loss():
    """1500 frames/s x 60 s = 90 000 frames sent while nobody reads: the high-water marks hold them all.

    Sent as one burst (half a second) from the process that runs the broker's thread, so under
    load frames can wait in the broker's input longer than MAX_FRAME_AGE_S and would be dropped
    as stale (seen beside two CPU-bound processes): this test is about the queues, so the age
    bound is off here."""
    n = 90_000
    with start_broker(port=0, max_frame_age_s=None) as broker, RideblendBus(broker.channel) as rx, \
            RideblendBus(broker.channel) as tx:
        msg = can.Message(arbitration_id=0x0A0, data=bytes(6), is_extended_id=False)
        for i in range(n):
            msg.data[0:4] = i.to_bytes(4, "little")
            tx.send(msg)
        tx.flush_tx_buffer(10.0)
        seqs = []
        while (m := rx.recv(0.5)) is not None:
            seqs.append(int.from_bytes(m.data[:4], "little"))
    assert seqs == list(range(n))  # none lost, none reordered


@pytest.mark.hil
def test_bench_machinery_short_run(broker):
    """The bench's three-process run works end to end (numbers are the bench's business)."""
    result = bench_bus._bench_run("rideblend", broker.channel, 0.2)
    assert result["frames_lost"] == 0
    assert result["bursts"] >= 50  # 0.2 s / 2 ms = 100 slots, minus any overrun skips
    assert set(result["rtt_us"]) == {"p50", "p99", "max"}
    assert 0 < result["rtt_us"]["p50"] <= result["rtt_us"]["p99"] <= result["rtt_us"]["max"]


def test_bench_percentiles_are_nearest_rank_in_us():
    values = [i * 1e-6 for i in range(1, 101)]  # 1..100 us
    assert bench_bus._in_us(percentiles(values)) == {"p50": 50.0, "p99": 99.0, "max": 100.0}
    assert bench_bus._in_us(percentiles([])) == {"p50": None, "p99": None, "max": None}


def test_periodic_send(broker):
    with RideblendBus(broker.channel) as rx, RideblendBus(broker.channel) as tx:
        task = tx.send_periodic(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False), 0.005)
        got = [rx.recv(1.0) for _ in range(5)]
        task.stop()
        assert all(m is not None and m.arbitration_id == 0x200 for m in got)


def test_detect_available_configs_shape():
    configs = RideblendBus._detect_available_configs()
    assert isinstance(configs, list)
    assert all(c == {"interface": "rideblend", "channel": DEFAULT_CHANNEL} for c in configs)


def test_broker_context_manager_releases_ports():
    with Broker(port=0) as b:
        port = b.port
        assert b.alive
    assert not b.alive
    with Broker(port=port) as again:  # same pair binds again: closed for real
        assert again.port == port


# ------------------------------------------------------------------ separate processes

_ECHO_CHILD = textwrap.dedent("""
    import sys, can
    bus = can.Bus(interface="rideblend", channel=sys.argv[1])
    print("ready", flush=True)
    n = 0
    stop = "timeout"
    while True:
        m = bus.recv(5.0)
        if m is None:
            break
        if m.arbitration_id == 0x7FF and not m.is_extended_id:
            stop = "stop"
            break
        bus.send(m)
        n += 1
    bus.shutdown()
    print("echoed", n, stop, flush=True)
""")


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float = 8.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if needle in line:
            return line
    proc.kill()
    raise AssertionError(f"child never printed {needle!r}: {proc.stderr.read()}")


def _is_subsequence(got: list[can.Message], sent: list[can.Message]) -> bool:
    """*got* is *sent* with some frames left out, the rest in order and identical."""
    it = iter(sent)
    return all(any(_same_frame(g, m) for m in it) for g in got)


# The flood outruns the broker, so its frames queue for longer than the stale-frame bound
# (MAX_FRAME_AGE_S): with the bound off (as `rideblend bench`'s flood runs) nothing may be lost;
# with it on, a broker that is also stalled for longer than the bound (a loaded CI host descheduling
# its thread) drops what the stall made stale, and every frame it drops must be counted.
@pytest.mark.hil
@pytest.mark.parametrize("max_frame_age_s", [None, MAX_FRAME_AGE_S], ids=["bound-off", "bound-on"])
def test_two_processes_5000_frames_no_loss_identical(max_frame_age_s):
    sent = _frames(5000)
    with start_broker(port=0, max_frame_age_s=max_frame_age_s) as broker, RideblendBus(broker.channel) as bus:
        child = subprocess.Popen([sys.executable, "-c", _ECHO_CHILD, broker.channel], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
        try:
            _wait_line(child, "ready")
            got = []
            for i, m in enumerate(sent):
                bus.send(m)
                if i % 500 == 499:  # keep reading so neither side's queue grows without bound
                    while (r := bus.recv(0)) is not None:
                        got.append(r)
            while len(got) < len(sent) and (r := bus.recv(3.0)) is not None:
                got.append(r)
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
            _, echoed, stop = _wait_line(child, "echoed", timeout_s=15.0).split()
            echoed = int(echoed)
            assert child.wait(5) == 0
        finally:
            if child.poll() is None:
                child.kill()
            child.stdout.close()
            child.stderr.close()
        dropped = broker.frames_dropped_stale
    if max_frame_age_s is None:
        assert dropped == 0 and stop == "stop"
        assert echoed == len(sent)
        assert len(got) == len(sent)
        assert all(_same_frame(g, m) for g, m in zip(got, sent))
    else:  # on either leg (to the child, back from it): nothing lost that is not counted
        assert echoed <= len(sent)
        # the stop frame is a frame too: a stall can drop it (the child then ends on its timeout)
        assert len(got) + dropped == len(sent) + (stop == "timeout"), (len(got), dropped, stop)
        assert _is_subsequence(got, sent)


@pytest.mark.hil
def test_broker_subprocess_and_cli_signals():
    with start_broker_process(port=0) as b:
        with RideblendBus(b.channel) as x, RideblendBus(b.channel) as y:
            x.send(can.Message(arbitration_id=0x0C0, data=b"\x01\x02", is_extended_id=False))
            m = y.recv(2.0)
            assert m is not None and bytes(m.data) == b"\x01\x02"
        proc = b._proc
    assert proc.returncode == 0  # SIGTERM -> clean exit
    out = subprocess.run([sys.executable, "-m", "rideblend.bus", "--host", "0.0.0.0", "--port", "0"],
                         capture_output=True, text=True, timeout=20, env=CHILD_ENV)
    assert out.returncode == 2 and out.stderr.startswith("error: host: refusing non-loopback '0.0.0.0'")
    # Ctrl-C (SIGINT) exits cleanly as well
    proc = subprocess.Popen([sys.executable, "-m", "rideblend.bus", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        assert "channel 127.0.0.1:" in _wait_line(proc, "channel")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()


def test_cli_registers_bus():
    from rideblend import cli

    assert "bus" in cli.COMMANDS


@pytest.mark.hil
def test_python_can_logger_cli_accepts_interface(broker, tmp_path: Path):
    log_path = tmp_path / "x.log"
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "rideblend", "-c", broker.channel,
                             "-f", str(log_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=CHILD_ENV)
    sent = _frames(20)
    try:
        assert "RideblendBus" in _wait_line(proc, "Connected to")
        with RideblendBus(broker.channel) as tx:
            for m in sent:
                tx.send(m)
            # the logger receives through the same broker: once our own probe is back, so are its frames
            tx.flush_tx_buffer(1.0)
        time.sleep(0.3)  # the logger process must read them before SIGINT; no clock to inject across processes
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    lines = log_path.read_text().splitlines()
    assert lines[0].startswith("(") and ") can0 " in lines[0]  # candump -L format, an interface name (not HOST:PORT)
    back = list(can.LogReader(str(log_path)))
    assert len(back) == len(sent)
    assert all(_same_frame(g, m) for g, m in zip(back, sent))


def _vcan0_available() -> str | None:
    """None if a socketcan vcan0 can be opened, else the reason it cannot."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel has no SocketCAN (AF_CAN socket: {exc.strerror})"
    try:
        s.bind(("vcan0",))
    except OSError as exc:
        return f"no vcan0 interface ({exc.strerror}); `ip link add vcan0 type vcan` needs the vcan module"
    finally:
        s.close()
    return None


@pytest.mark.vcan
def test_same_send_receive_on_socketcan_vcan0():
    reason = _vcan0_available()
    if reason:
        pytest.skip(f"SocketCAN vcan0 unavailable: {reason}")
    sent = _frames(100)
    with can.Bus(interface="socketcan", channel="vcan0") as a, can.Bus(interface="socketcan", channel="vcan0") as b:
        for m in sent:
            a.send(m)
        got = [b.recv(1.0) for _ in sent]
    assert all(g is not None and _same_frame(g, m) for g, m in zip(got, sent))


def test_a_broker_whose_local_socket_name_is_held_refuses_to_start():
    """Buses on this machine try the broker's abstract Unix socket first, and nothing guards an
    abstract name: held by another process, it would take them, so the broker does not start."""
    from rideblend_vbus.channel import local_address

    with Broker(port=0) as b:
        port = b.port
        assert local_address(b.host, port) is not None
        with RideblendBus(b.channel) as bus:
            assert bus.transport == "unix"  # a bus on this machine takes the local socket
    squat = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        squat.bind(local_address("127.0.0.1", port))
        squat.listen(1)
        with pytest.raises(BrokerBindError, match="local socket"):
            Broker(port=port).start()
    finally:
        squat.close()
    with Broker(port=port) as again:  # the TCP port was released by the refusal
        assert again.port == port


def test_log_gate_opens_at_once_then_once_per_period():
    """The one gate of the bus's rate-limited log lines (the clock passed in)."""
    from rideblend_vbus.ratelimit import LogGate
    now = [100.0]
    gate = LogGate(1.0, clock_s=lambda: now[0])
    seen = []
    for t in (100.0, 100.5, 101.0, 101.01, 101.5, 102.0, 102.02, 105.0):
        now[0] = t
        seen.append(gate.due())
    assert seen == [True, False, False, True, False, False, True, True]


def test_transport_frames_copy_and_pickle():
    """As a codec's Decoded (tests/test_dbc.py): a DecodedFrame copies and pickles."""
    import copy
    import pickle

    msg = can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
    frame = decode_frame(encode_frame(msg, b"B" * 8, 5.0), receive_time_s=6.0, channel="c", own_id=b"A" * 8)
    for twin in (copy.copy(frame), copy.deepcopy(frame), pickle.loads(pickle.dumps(frame))):
        assert twin.kind == frame.kind and twin.sent_time_s == 5.0 and twin.sender_id == b"B" * 8
        assert twin.message is not None and twin.message.equals(frame.message)


def test_numbers_of_other_real_types_are_taken_where_python_cans_are(broker):
    """Timeouts and durations as a notebook passes them (numpy floats, a Fraction) work as floats do, in both
    builds (review: compiled, a numpy float's comparison gave a numpy bool, and float-annotated timeouts
    refused numpy floats)."""
    from fractions import Fraction

    import numpy as np

    with RideblendBus(broker.channel, silence_timeout=np.float64(2.0)) as bus:
        for timeout in (np.float64(0.01), np.float32(0.01), np.int64(0), Fraction(1, 100), 0, None):
            if timeout is None:
                continue
            assert bus.recv(timeout) is None
        bus.send(can.Message(arbitration_id=1, is_extended_id=False), timeout=np.float32(1.0))
        bus.flush_tx_buffer(np.float64(0.5))
    b = Broker(port=0, max_frame_age_s=np.float64(0.5)).start()
    try:
        assert b.alive
    finally:
        b.close(None)

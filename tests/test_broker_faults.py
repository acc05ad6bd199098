"""The broker as the wire, and as a peer that can die: bus-time stamps, SIGSTOP/SIGCONT, heartbeat.

Unit tests drive the pieces with fakes (no clocks, no sleeps); the multi-process ones (marked
``hil``) stop, kill and restart a real ``rideblend bus`` process. Their margins come from what was
measured here with two CPU-bound processes beside them: a silent broker is reported 1.0-1.3 s
after it stopped (silence timeout 1 s + one poll), a restarted one heard again within 0.5 s.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
import socket

import can
import pytest
from can import BusState

from rideblend.bus import wait_stop_signal
from rideblend_vbus import HEARTBEAT_PERIOD_S, MAX_FRAME_AGE_S, Broker, RideblendBus, start_broker
from rideblend_vbus.framing import encode_frame, restamp, decode_frame
from vbus_support import BrokerProcess, RawPeer

CHILD_ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
#: How long a test waits for something the bus should report within ~1 s (silence timeout 1 s,
#: heartbeat 0.2 s): 4x, for a machine loaded by two CPU-bound processes beside the test.
REPORT_WITHIN_S = 4.0


def _wait_state(bus: RideblendBus, state: BusState, timeout_s: float) -> float:
    """Seconds until ``bus.state`` is *state*; fails after *timeout_s*."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if bus.state == state:
            return time.monotonic() - t0
        bus.recv(0.05)  # also the way a real user keeps the bus read
    raise AssertionError(f"bus state never became {state.name} within {timeout_s} s (is {bus.state.name})")


def _wait_stopped(pid: int, timeout_s: float) -> None:
    """Until every thread of *pid* is in the stopped state (``T`` in /proc); fails after *timeout_s*."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        states = []
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                states.append(fh.read().rsplit(")", 1)[1].split()[0])
        if states and all(st == "T" for st in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"process {pid} not stopped within {timeout_s} s (thread states {states})")


# ------------------------------------------------------------------ unit


def test_only_a_stop_signal_from_the_wakeup_fd_ends_the_wait():
    """The wait reads the numbers of the signals that really came (signal.set_wakeup_fd): other
    signals (SIGCONT after a SIGSTOP, SIGCHLD) neither end it nor hide a stop signal after them."""
    r, w = socket.socketpair()
    with r, w:
        r.setblocking(False)
        w.send(bytes([signal.SIGCONT, signal.SIGCHLD, signal.SIGTERM]))
        assert wait_stop_signal(lambda: True, r, poll_s=0.0) == signal.SIGTERM
        # a dead broker thread ends the wait with None, whatever other signals came before
        w.send(bytes([signal.SIGCONT]))
        polls = []
        assert wait_stop_signal(lambda: polls.append(1) or len(polls) < 3, r, poll_s=0.0) is None
        assert len(polls) == 3  # nothing to read -> alive() asked each poll, until it is false


def test_restamp_replaces_only_the_time():
    msg = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False)
    raw = encode_frame(msg, b"S" * 8, 1.0)
    out = decode_frame(restamp(raw, 2.5), receive_time_s=0.0, channel="x", own_id=b"O" * 8)
    assert out.sent_time_s == 2.5 and out.sender_id == b"S" * 8
    assert out.message.arbitration_id == 0x123 and bytes(out.message.data) == b"\x01\x02\x03"


def test_broker_stamps_frames_with_its_own_time_whatever_the_sender_clock():
    """A sender whose clock is off by +-100 s: receivers see the broker's time, in order (the
    stale-frame bound off: a clock 100 s behind is otherwise stale, next test)."""
    with start_broker(port=0, max_frame_age_s=None) as b, RideblendBus(b.channel) as rx:
        pub = RawPeer(b.host, b.port)
        try:
            t_before = time.time()
            got = []
            deadline = time.monotonic() + REPORT_WITHIN_S
            k = 0
            while len(got) < 20 and time.monotonic() < deadline:  # until heard
                skew = 100.0 if k % 2 else -100.0
                pub.send(encode_frame(can.Message(arbitration_id=0x100 + k % 2, data=bytes([k % 256]), is_extended_id=False),
                                      b"F" * 8, time.time() + skew))
                k += 1
                m = rx.recv(0.01)
                if m is not None:
                    got.append(m)
            t_after = time.time()
        finally:
            pub.close()
        assert len(got) >= 20
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps)
        # the broker's time.time() lies between the test's reads of it (±100 s would be far outside)
        assert all(t_before <= t <= t_after for t in stamps)
        assert b.frames_forwarded >= len(got)


def test_a_broker_that_did_not_stall_forwards_late_frames_whole_restamped():
    """A broker that is merely late (a flood, a sender 0.5 s behind) drops nothing: a logger must lose no
    frame, and only a stall of the broker itself makes what it holds a stale backlog (the SIGSTOP test
    below). Every frame leaves restamped with the broker's time."""
    assert MAX_FRAME_AGE_S == pytest.approx(0.1)
    with start_broker(port=0) as b, RideblendBus(b.channel) as rx:
        pub = RawPeer(b.host, b.port)
        try:
            deadline = time.monotonic() + REPORT_WITHIN_S
            got = []
            k = 0
            while len(got) < 30 and time.monotonic() < deadline:  # until heard
                for age_s, arb in ((0.5, 0x1AA), (0.05, 0x100), (-100.0, 0x101)):
                    pub.send(encode_frame(can.Message(arbitration_id=arb, data=bytes([k % 256]), is_extended_id=False),
                                          b"F" * 8, time.time() - age_s))
                k += 1
                m = rx.recv(0.01)
                while m is not None:
                    got.append(m)
                    m = rx.recv(0.0)
        finally:
            pub.close()
        assert len(got) >= 30 and {m.arbitration_id for m in got} == {0x1AA, 0x100, 0x101}
        assert b.frames_dropped_stale == 0
        assert all(abs(m.timestamp - time.time()) < REPORT_WITHIN_S for m in got)
    with pytest.raises(ValueError, match="max_frame_age_s"):
        start_broker(port=0, max_frame_age_s=0.0)


def test_a_stall_inside_a_turn_after_its_last_check_still_marks_the_backlog_stale(monkeypatch):
    """CI found it (the SIGSTOP test below failed 2 in 7 beside two CPU hogs): a broker stopped inside a
    turn after its last check -- in the write of what it forwarded -- set its 'last seen running' time
    at the turn's end, after the stop, so the stop was never seen and the frames sent meanwhile were
    forwarded 2 s late, stamped fresh. Here the stop is a 2 s jump of the broker's clocks inside that
    write (its monotonic clock and its time.time() both move, as in a real stop)."""
    off_ns = [0]
    armed = [False]
    stopped = threading.Event()
    real_broadcast = Broker._broadcast

    def broadcast(self, sel, conns, data, n_frames, skip=None, only=None):
        fire = armed[0] and n_frames  # (not the heartbeat: a stop there is seen by the wait's check)
        armed[0] = armed[0] and not fire
        real_broadcast(self, sel, conns, data, n_frames, skip=skip, only=only)
        if fire:
            off_ns[0] += 2_000_000_000  # stopped right after writing the frame it forwarded
            stopped.set()

    monkeypatch.setattr(Broker, "_broadcast", broadcast)
    b = Broker(port=0, clock_s=lambda: time.time() + off_ns[0] * 1e-9,
               monotonic_ns=lambda: time.monotonic_ns() + off_ns[0]).start()
    try:
        with RideblendBus(b.channel) as rx:
            pub = RawPeer(b.host, b.port)
            try:
                def frame(arb: int) -> bytes:  # sent "during the stop": 2 s old by the broker's clocks
                    return encode_frame(can.Message(arbitration_id=arb, data=b"\x01", is_extended_id=False),
                                        b"F" * 8, time.time())

                armed[0] = True  # (after the buses' hellos, which are forwarded writes too)
                pub.send(frame(0x100))
                first = rx.recv(REPORT_WITHIN_S)
                assert first is not None and first.arbitration_id == 0x100
                assert stopped.wait(REPORT_WITHIN_S)  # (the broker thread is past the "stop" now)
                pub.send(*(frame(0x101) for _ in range(4)))
                deadline = time.monotonic() + REPORT_WITHIN_S
                while b.frames_dropped_stale < 4 and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert b.frames_dropped_stale == 4
                assert rx.recv(0.2) is None  # none of them forwarded
            finally:
                pub.close()
    finally:
        b.close()


# ------------------------------------------------------------------ multi-process


def _sender_proc(channel: str, n: int, arb: int) -> subprocess.Popen:
    code = (
        "import can, sys\n"
        "from rideblend_vbus import RideblendBus\n"
        f"b = RideblendBus({channel!r})\n"
        "print('ready', flush=True); sys.stdin.readline()\n"
        f"for i in range({n}):\n"
        f"    b.send(can.Message(arbitration_id={arb}, data=i.to_bytes(4, 'little'), is_extended_id=False))\n"
        "b.shutdown()\n"
        "print('done', flush=True)\n"
    )
    return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=CHILD_ENV)


@pytest.mark.hil
def test_flood_from_two_senders_gives_a_monotonic_complete_log(tmp_path):
    """Two processes flood 20 000 frames each at once; the recorder's log is complete and time-ordered
    (before the broker stamped frames, up to 34 000 of such lines were out of order)."""
    n = 20_000
    log_path = tmp_path / "flood.log"
    ready = tmp_path / "rec.ready"
    with BrokerProcess(port=0) as b:
        rec = subprocess.Popen([sys.executable, "-m", "rideblend.cli", "record", str(log_path), "-i", "rideblend",
                                "-c", b.channel, "--ready-file", str(ready)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
        senders = [_sender_proc(b.channel, n, arb) for arb in (0x0A0, 0x0B0)]
        try:
            t_end = time.monotonic() + 30
            while not ready.exists():
                assert rec.poll() is None and time.monotonic() < t_end, rec.stderr.read() if rec.poll() is not None else "timeout"
                time.sleep(0.02)
            for s in senders:
                assert s.stdout.readline().strip() == "ready"
            for s in senders:  # both at once
                s.stdin.write("go\n")
                s.stdin.flush()
            for s in senders:
                assert s.stdout.readline().strip() == "done"  # shutdown() waited until its frames passed the broker
                s.wait(30)
            # the recorder may still be reading the queue: wait until the log holds every frame
            deadline = time.monotonic() + 30
            while sum(1 for _ in open(log_path)) < 2 * n and time.monotonic() < deadline:
                time.sleep(0.1)
            rec.send_signal(signal.SIGTERM)
            out, err = rec.communicate(timeout=30)
        finally:
            for p in (rec, *senders):
                if p.poll() is None:
                    p.kill()
                    p.wait()
    assert rec.returncode == 0, err
    import json

    summary = json.loads(out.strip().splitlines()[-1])["record"]
    msgs = list(can.LogReader(str(log_path)))
    assert len(msgs) == 2 * n and summary["frames"] == 2 * n
    assert summary["out_of_order"] == 0  # counted before the writer (which would clamp a backward stamp)
    stamps = [m.timestamp for m in msgs]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))
    for arb in (0x0A0, 0x0B0):  # each sender's frames complete and in its order
        seq = [int.from_bytes(bytes(m.data), "little") for m in msgs if m.arbitration_id == arb]
        assert seq == list(range(n))


@pytest.mark.hil
def test_broker_survives_sigstop_sigcont_and_buses_report_its_silence(caplog):
    """SIGSTOP the `rideblend bus` process for 2 s: the bus reports ERROR within ~1 s (one warning);
    after SIGCONT the broker still runs, forwards frames, and the bus is ACTIVE again."""
    caplog.set_level(logging.WARNING, logger="rideblend_vbus.interface")
    with BrokerProcess(port=0) as b, RideblendBus(b.channel) as x, RideblendBus(b.channel) as y:
        assert y.state == BusState.ACTIVE
        os.kill(b._proc.pid, signal.SIGSTOP)
        try:
            t_stop = time.monotonic()
            _wait_state(y, BusState.ERROR, REPORT_WITHIN_S)
            noticed_s = time.monotonic() - t_stop
            time.sleep(max(0.0, 2.0 - (time.monotonic() - t_stop)))  # the 2 s stop
        finally:
            os.kill(b._proc.pid, signal.SIGCONT)
        assert 0.9 <= noticed_s <= 1.0 + REPORT_WITHIN_S / 2, noticed_s  # not before the timeout, soon after
        _wait_state(y, BusState.ACTIVE, REPORT_WITHIN_S)
        time.sleep(1.5)  # the old bug: the broker exited a moment after SIGCONT (sigtimedwait's next timeout)
        assert b.alive, b._proc.stderr.read()
        x.send(can.Message(arbitration_id=0x0C0, data=b"\x05", is_extended_id=False))
        m = y.recv(REPORT_WITHIN_S)
        assert m is not None and bytes(m.data) == b"\x05"
        lost = [r for r in caplog.records if "no heartbeat" in r.getMessage()]
        assert len(lost) == 1  # one warning for the whole silence, not one per receive call
    assert b._proc.returncode == 0  # and it still stops cleanly on SIGTERM


@pytest.mark.hil
def test_frames_held_by_a_stopped_broker_are_dropped_not_restamped_fresh():
    """The review: frames sent while `rideblend bus` is SIGSTOPped for 2 s wait in the sockets;
    after SIGCONT the broker drops them (2 s > MAX_FRAME_AGE_S by their sender time) instead of
    forwarding them stamped as new. Frames sent after SIGCONT go through."""
    with BrokerProcess(port=0) as b, RideblendBus(b.channel) as x, RideblendBus(b.channel) as y:
        os.kill(b._proc.pid, signal.SIGSTOP)
        try:
            # the signal takes effect when the broker is next scheduled: a frame sent before that is
            # forwarded at once (on the wire in time, not held), so wait until every thread is stopped
            _wait_stopped(b._proc.pid, REPORT_WITHIN_S)
            for k in range(5):
                x.send(can.Message(arbitration_id=0x0B0, data=bytes([k]), is_extended_id=False))
            time.sleep(2.0)  # the review's stop
        finally:
            os.kill(b._proc.pid, signal.SIGCONT)
        _wait_state(y, BusState.ACTIVE, REPORT_WITHIN_S)
        x.send(can.Message(arbitration_id=0x0C0, data=b"\x07", is_extended_id=False))
        got = []
        deadline = time.monotonic() + REPORT_WITHIN_S
        while time.monotonic() < deadline and not any(m.arbitration_id == 0x0C0 for m in got):
            m = y.recv(0.1)
            if m is not None:
                got.append(m)
        assert [m.arbitration_id for m in got] == [0x0C0]  # none of the five held ones
        x.shutdown()
        y.shutdown()
        b._proc.terminate()  # read its stderr before the handle closes it
        assert b._proc.wait(REPORT_WITHIN_S) == 0
        err = b._proc.stderr.read()
        assert "5 stale frames dropped" in err, err


@pytest.mark.hil
def test_bus_notices_a_killed_broker_and_a_restarted_one():
    b = BrokerProcess(port=0)
    port = b.port
    with RideblendBus(b.channel) as x, RideblendBus(b.channel) as y:
        try:
            b._proc.kill()
            b._proc.wait()
            t_kill = time.monotonic()
            _wait_state(y, BusState.ERROR, REPORT_WITHIN_S)
            assert time.monotonic() - t_kill <= 1.0 + REPORT_WITHIN_S / 2
            assert x.state == BusState.ERROR  # a bus that is not even reading notices too
        finally:
            b.close()
        with BrokerProcess(port=port) as b2:  # same port: the buses connect again by themselves
            _wait_state(y, BusState.ACTIVE, 2 * REPORT_WITHIN_S)
            _wait_state(x, BusState.ACTIVE, 2 * REPORT_WITHIN_S)
            deadline = time.monotonic() + REPORT_WITHIN_S
            got = None
            while got is None and time.monotonic() < deadline:  # x's reconnect may lag y's: resend
                x.send(can.Message(arbitration_id=0x0C1, data=b"\x06", is_extended_id=False))
                got = y.recv(0.1)
            assert got is not None and bytes(got.data) == b"\x06"
            assert b2.alive


def test_heartbeat_period_leaves_margin_in_the_silence_timeout():
    from rideblend_vbus import DEFAULT_SILENCE_TIMEOUT_S

    assert DEFAULT_SILENCE_TIMEOUT_S >= 4 * HEARTBEAT_PERIOD_S


@pytest.mark.hil
def test_flood_bench_carries_far_more_than_a_hil_run_in_bus_time_order():
    """The bench's flood (two senders back to back, one logger): no loss, no out-of-order stamp, and
    a rate well above a HIL run's ~2800 frames/s (measured 47 000-61 000 frames/s here with other
    work on both cores; 10 000 frames/s asserted leaves a factor of ~5 for a loaded machine).
    Capacity, not age: senders that outrun the broker make frames wait longer than its stale
    bound (MAX_FRAME_AGE_S; seen in the 200 000-frame bench beside other work), so it is off."""
    from rideblend.bench.bus import _bench_flood

    with start_broker(port=0, max_frame_age_s=None) as b:
        res = _bench_flood("rideblend", b.channel, 10_000)
    assert res["frames_lost"] == 0 and res["out_of_order_stamps"] == 0
    assert res["frames_per_s"] > 10_000


def test_a_peer_whose_stream_loses_its_framing_is_cut_off_and_the_bus_goes_on():
    """A record length no bus sends (0, or beyond MAX_RECORD_BYTES) means the stream lost its framing:
    the broker closes that connection and counts it; the other buses keep their traffic, and a
    malformed but well-delimited record still reaches them, to be counted there as malformed."""
    from rideblend_vbus.framing import MAX_RECORD_BYTES

    with start_broker(port=0) as b, RideblendBus(b.channel) as tx, RideblendBus(b.channel) as rx:
        with RawPeer(b.host, b.port) as bad:
            bad.send(b"\xb2not a frame")  # delimited, malformed: forwarded, dropped by each bus
            deadline = time.monotonic() + REPORT_WITHIN_S
            while rx._bad_frames == 0 and time.monotonic() < deadline:
                rx.recv(0.01)
            assert rx._bad_frames == 1
            bad.send_bytes((MAX_RECORD_BYTES + 1).to_bytes(2, "little") + bytes(16))
            deadline = time.monotonic() + REPORT_WITHIN_S
            while b.connections_closed_malformed == 0 and time.monotonic() < deadline:
                rx.recv(0.01)
            assert b.connections_closed_malformed == 1
            # the broker's end is closed: what the peer reads ends in EOF (b"") within the wait
            bad.sock.settimeout(REPORT_WITHIN_S)
            while bad.sock.recv(1 << 16):
                pass
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        deadline = time.monotonic() + REPORT_WITHIN_S
        got = None
        while got is None and time.monotonic() < deadline:
            got = rx.recv(0.05)
        assert got is not None and got.arbitration_id == 0x123


@pytest.mark.hil
def test_shutdown_waits_for_a_backlog_the_broker_is_still_taking():
    """A sender that outruns the broker keeps a backlog in the bus (what the socket would not take);
    shutdown must not close over it: it waits while the broker is still taking it (0.5 s from its
    last progress). Made here by stopping the broker (its stale-frame bound off) while the sender
    sends, and letting it go just before the shutdown: ~100 000 frames then take ~1.2 s to pass,
    more than the old fixed 0.5 s round trip allowed (it lost the tail)."""
    with BrokerProcess(port=0, extra_args=("--max-frame-age-ms", "0")) as b, RideblendBus(b.channel) as rx:
        tx = RideblendBus(b.channel)
        os.kill(b._proc.pid, signal.SIGSTOP)
        try:
            _wait_stopped(b._proc.pid, REPORT_WITHIN_S)
            n = 0
            while n < 100_000:
                tx.send(can.Message(arbitration_id=0x123, data=n.to_bytes(4, "little"), is_extended_id=False))
                n += 1
            assert len(tx._tx) > 0  # a backlog in the bus itself, beyond what the socket holds
        finally:
            os.kill(b._proc.pid, signal.SIGCONT)
        tx.shutdown()
        assert tx.frames_dropped_disconnected == 0
        got = 0
        last = -1
        while got < n:
            m = rx.recv(2.0)
            if m is None:
                break
            seq = int.from_bytes(m.data, "little")
            assert seq == last + 1  # in order, none missing in between
            last = seq
            got += 1
        assert got == n


@pytest.mark.hil
def test_rideblend_bus_reports_the_connections_it_cut_off_when_it_stops():
    with BrokerProcess(port=0) as b:
        with RawPeer(b.host, b.port) as bad:
            bad.send_bytes(b"\x00\x00")  # a record of length 0: no bus sends that
            bad.sock.settimeout(REPORT_WITHIN_S)  # cut off: what it reads (a heartbeat first, maybe) ends in EOF
            while bad.sock.recv(1 << 16):
                pass
        b._proc.terminate()
        assert b._proc.wait(REPORT_WITHIN_S) == 0
        err = b._proc.stderr.read()
        assert "1 connections closed whose stream lost its framing" in err, err


def _closed_by_broker(peer: RawPeer, timeout_s: float) -> bool:
    """True if the broker closed *peer*'s connection (EOF) within *timeout_s*; what it reads before
    (a heartbeat of an accepted connection) is skipped."""
    deadline = time.monotonic() + timeout_s
    try:
        while (left := deadline - time.monotonic()) > 0:  # a served peer hears heartbeats: no endless wait
            peer.sock.settimeout(left)
            if not peer.sock.recv(1 << 16):
                return True
    except socket.timeout:
        pass
    return False


def test_broker_refuses_connections_beyond_its_limit_and_serves_the_others():
    with start_broker(port=0, max_connections=2) as b:
        with RideblendBus(b.channel) as tx, RideblendBus(b.channel) as rx:
            with RawPeer(b.host, b.port) as third:
                assert _closed_by_broker(third, REPORT_WITHIN_S)
            assert b.connections_refused == 1
            tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            got = rx.recv(REPORT_WITHIN_S)
            assert got is not None and got.arbitration_id == 0x123  # the two served still talk
            # a bus that cannot get in says why, not "no bus here"
            with pytest.raises(can.CanInitializationError, match="closed the connection without a word: "
                                                                 "it may serve its --max-connections already"):
                RideblendBus(b.channel, connect_timeout=0.5)
            refused = b.connections_refused
            assert refused >= 2
        # both closed: a new one is served again (not refused, not closed: it hears the heartbeat)
        with RawPeer(b.host, b.port) as again:
            assert again.recv(REPORT_WITHIN_S) is not None
        assert b.connections_refused == refused


@pytest.mark.parametrize("bad", [0, -1, True, 2.5, "4"])
def test_broker_max_connections_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match=f"max_connections: must be an integer >= 1, got {bad!r}"):
        Broker(port=0, max_connections=bad)


def test_rideblend_bus_reports_the_connections_it_refused_when_it_stops():
    with BrokerProcess(port=0, extra_args=("--max-connections", "1")) as b:
        with RawPeer(b.host, b.port) as first, RawPeer(b.host, b.port) as second:
            assert first.recv(REPORT_WITHIN_S) is not None  # served: a heartbeat
            assert _closed_by_broker(second, REPORT_WITHIN_S)
        b._proc.terminate()
        assert b._proc.wait(REPORT_WITHIN_S) == 0
        err = b._proc.stderr.read()
        assert "1 connections refused beyond --max-connections 1" in err, err


def test_rideblend_bus_names_its_flag_for_a_bad_connection_limit():
    out = subprocess.run([sys.executable, "-m", "rideblend.bus", "--port", "0", "--max-connections", "0"],
                         capture_output=True, text=True, timeout=60, env=CHILD_ENV)
    assert out.returncode != 0
    assert "--max-connections: must be an integer >= 1, got 0" in out.stderr, out.stderr


def test_frames_nobody_reads_are_kept_up_to_a_bound_then_dropped_and_counted():
    """A bus whose `state` is watched but that is never read keeps what it pumps for recv up to
    pending_max (HWM_MSGS; 10 here), then drops the newer frames and counts them: bounded memory."""
    with start_broker(port=0) as b, RideblendBus(b.channel) as tx, RideblendBus(b.channel) as rx:
        rx.pending_max = 10
        for i in range(50):
            tx.send(can.Message(arbitration_id=0x200, data=i.to_bytes(2, "little"), is_extended_id=False))
        tx.flush_tx_buffer()
        deadline = time.monotonic() + REPORT_WITHIN_S
        while rx.frames_dropped_unread < 40 and time.monotonic() < deadline:
            assert rx.state == BusState.ACTIVE  # each look pumps what has arrived
            time.sleep(0.01)
        assert rx.frames_dropped_unread == 40
        got = [rx.recv(0) for _ in range(11)]
        assert [int.from_bytes(m.data, "little") for m in got[:10]] == list(range(10))  # the oldest, in order
        assert got[10] is None


def test_at_the_limit_a_new_connection_replaces_the_oldest_silent_one(monkeypatch):
    """Slots held by sockets that never sent a record (no bus is silent: it sends its hello at once)
    do not lock the buses out: at the limit the oldest silent one past the grace makes room."""
    import rideblend_vbus.broker as broker_mod
    monkeypatch.setattr(broker_mod, "_SILENT_GRACE_S", 0.05)
    with start_broker(port=0, max_connections=2) as b:
        with RawPeer(b.host, b.port) as idle_old, RawPeer(b.host, b.port) as idle_new:
            assert idle_old.recv(REPORT_WITHIN_S) is not None  # both served (a heartbeat)...
            assert idle_new.recv(REPORT_WITHIN_S) is not None
            time.sleep(0.1)  # ...and silent past the grace
            with RideblendBus(b.channel) as bus:  # gets in: the oldest silent one made room
                assert bus.state == BusState.ACTIVE
                assert _closed_by_broker(idle_old, REPORT_WITHIN_S)
                assert b.connections_closed_silent == 1 and b.connections_refused == 0
                time.sleep(0.1)
                with RawPeer(b.host, b.port) as third:  # the other silent one makes room in turn
                    assert _closed_by_broker(idle_new, REPORT_WITHIN_S)
                    assert third.recv(REPORT_WITHIN_S) is not None
                assert b.connections_closed_silent == 2
                # the bus (heard) is never the one to go, nor a silent peer within the grace: refused
                monkeypatch.setattr(broker_mod, "_SILENT_GRACE_S", 60.0)
                with RawPeer(b.host, b.port) as fresh:
                    assert fresh.recv(REPORT_WITHIN_S) is not None
                    with RawPeer(b.host, b.port) as one_more:
                        assert _closed_by_broker(one_more, REPORT_WITHIN_S)
                assert b.connections_refused == 1
                tx_ok = bus.state == BusState.ACTIVE
            assert tx_ok


def test_accept_takes_a_bounded_number_per_turn():
    """A connect flood must not hold the forwarding loop in accept: at most _ACCEPTS_PER_TURN per
    call (the level-triggered listener brings the rest on the next turns)."""
    import selectors
    import rideblend_vbus.broker as broker_mod
    n = broker_mod._ACCEPTS_PER_TURN + 4
    b = Broker(port=0)  # not started: its accept step alone, on a listener of our own
    with socket.create_server(("127.0.0.1", 0), backlog=64) as listener, selectors.DefaultSelector() as sel:
        listener.setblocking(False)
        clients = [socket.create_connection(listener.getsockname()) for _ in range(n)]
        try:
            conns: dict = {}  # (a loopback connect returns once the kernel queued it for accept)
            assert b._accept(sel, conns, listener)
            assert len(conns) == broker_mod._ACCEPTS_PER_TURN
            assert b._accept(sel, conns, listener)
            assert len(conns) == n
        finally:
            for c in clients:
                c.close()
            for conn in conns.values():
                conn.sock.close()

"""Own-echo filtering on the embedded bus cannot be used to hide frames (review finding B4).

The transport sender id is only a claim: an intruder reads it off the wire and sends with it.
A bus drops as its own echo only frames it really sent (sequence number and keyed echo tag,
:mod:`rideblend_vbus.framing`); anything else with its id is delivered as received, to the
controller (which then counts a foreign sender) and to a recorder's log alike.
"""
from __future__ import annotations

import collections
import time

import can
import pytest

from rideblend.record import _StopFlag, record
from rideblend_vbus import RideblendBus, start_broker
from rideblend_vbus.framing import NO_TAG, echo_of, echo_tag, encode_frame, is_frame_from
from vbus_support import RawPeer

#: Waits for something the loopback broker delivers in well under 10 ms; 2 s for a machine
#: loaded by two CPU-bound processes beside the test (measured p99 one-way latency < 10 ms).
WITHIN_S = 2.0


@pytest.fixture()
def broker():
    with start_broker(port=0) as b:
        yield b


class Wire:
    """A raw node on the broker (below python-can): reads every transport frame, sends any."""

    def __init__(self, broker):
        self.peer = RawPeer(broker.host, broker.port)

    def send(self, raw):
        self.peer.send(raw)

    def sniff(self, predicate, send_until_seen=None):
        """The first raw frame that satisfies *predicate*; *send_until_seen()* is called while
        waiting (for a frame that must first be sent, once or until it is seen)."""
        deadline = time.monotonic() + WITHIN_S
        while time.monotonic() < deadline:
            if send_until_seen is not None:
                send_until_seen()
            raw = self.peer.recv(0.01)
            if raw is not None and predicate(raw):
                return raw
        raise AssertionError("frame never seen on the wire")

    def close(self):
        self.peer.close()


def _msg(arb, data=b"\x01"):
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def _recv_all(bus, want, timeout_s=WITHIN_S):
    got = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        m = bus.recv(0.05)
        if m is not None:
            got.append(m)
    return got


@pytest.mark.parametrize("receive_own", [False, True])
def test_a_frame_with_our_id_that_we_did_not_send_is_delivered_as_received(broker, receive_own):
    wire = Wire(broker)
    try:
        with RideblendBus(broker.channel, receive_own_messages=receive_own) as victim:
            # the intruder learns the victim's id from one of its frames on the wire
            victim.send(_msg(0x0B0, b"own"))
            seen = wire.sniff(lambda raw: raw[1] == 0 and raw.endswith(b"own"))
            victim_id = bytes(seen[2:10])
            assert is_frame_from(seen, victim_id)
            # forgeries: no tag, a guessed tag for the next number, and a replay of the frame seen
            seq, tag = echo_of(seen)
            forged = [encode_frame(_msg(0x0B0, b"f1"), victim_id, time.time()),
                      encode_frame(_msg(0x0B0, b"f2"), victim_id, time.time(), seq + 1, tag),
                      seen]
            for raw in forged:
                wire.send(raw)
            got = _recv_all(victim, 3 + receive_own)
            own = [m for m in got if not m.is_rx]
            foreign = [m for m in got if m.is_rx]
            assert sorted(bytes(m.data) for m in foreign) == [b"f1", b"f2", b"own"]  # the replay too
            assert [bytes(m.data) for m in own] == ([b"own"] if receive_own else [])
            assert victim.frames_with_own_id_not_sent == 3
            # and the victim's own frames after that are still its own echoes
            victim.send(_msg(0x0B1, b"own2"))
            after = _recv_all(victim, 1, 0.3 if not receive_own else WITHIN_S)
            assert [(bytes(m.data), m.is_rx) for m in after] == ([(b"own2", False)] if receive_own else [])
            assert victim.frames_with_own_id_not_sent == 3
    finally:
        wire.close()


def test_a_lost_echo_does_not_make_a_later_one_look_foreign(broker):
    """White box: the echoes of one sender come back in order, so a gap (echoes lost to a full
    receive queue) is skipped; only numbers after the last echo and already sent, with their own
    tag, are echoes (a bus with receive_own_messages: only it gets its frames back)."""
    with RideblendBus(broker.channel, receive_own_messages=True) as bus:
        for k in range(10):
            bus.send(_msg(0x100, bytes([k])))  # numbers 0..9 are out; their echoes wait unread

        def raw(seq, tag=None):
            return encode_frame(_msg(0x100), bus._id, time.time(), seq,
                                echo_tag(bus._echo_key, seq) if tag is None else tag)

        assert bus._own_echo(raw(3))  # 0..2 lost
        assert not bus._own_echo(raw(2))  # behind the last echo: a replay
        assert not bus._own_echo(raw(3))  # the same echo twice: a replay
        assert not bus._own_echo(raw(5, NO_TAG))  # wrong tag
        assert not bus._own_echo(raw(5, echo_tag(b"k" * 16, 5)))  # another key's tag
        assert bus._own_echo(raw(5))
        assert not bus._own_echo(raw(10))  # not sent yet (a guess)
        assert bus._own_echo(raw(9))


def test_a_bus_without_receive_own_gets_none_of_its_frames_back_and_takes_none_for_its_own(broker):
    """Without receive_own_messages the broker sends a bus none of its own frames (it would only wake
    to drop them), so any frame with its id, a replay with the true tag included, is not its own."""
    with RideblendBus(broker.channel) as bus, RideblendBus(broker.channel) as other:
        bus.send(_msg(0x100, b"a"))
        got = _recv_all(other, 1)
        assert [bytes(m.data) for m in got] == [b"a"]  # it went out...
        assert bus._rx == collections.deque() and bus.recv(0.2) is None  # ...and did not come back
        raw = encode_frame(_msg(0x100), bus._id, time.time(), 0, echo_tag(bus._echo_key, 0))
        assert not bus._own_echo(raw)


def test_a_recorder_logs_the_frames_an_intruder_sends_with_its_id(broker, tmp_path):
    """The review's attack_hide: the intruder takes the recorder's id; its frames are in the log."""
    wire = Wire(broker)
    try:
        with RideblendBus(broker.channel) as rec_bus, RideblendBus(broker.channel) as other:
            # the recorder's id, as the intruder gets it from its hello probe on the wire
            rec_id = rec_bus._id
            # the PUB has joined once a frame of its own is seen on the wire
            wire.sniff(lambda r: r[1] == 0 and r.endswith(b"join"),
                       lambda: wire.send(encode_frame(_msg(0x7FF, b"join"), b"J" * 8, time.time())))
            for k in range(20):
                wire.send(encode_frame(_msg(0x0B0, bytes([0xAA, k])), rec_id, time.time()))
            rec_bus.send(_msg(0x0C1, b"rec"))  # the recorder's own frame: not logged (receive_own off)
            other.send(_msg(0x0C2, b"oth"))
            path = tmp_path / "bus.log"
            summary = record(rec_bus, path, 1.0, _StopFlag())
        lines = path.read_text().splitlines()
        forged = [ln for ln in lines if " 0B0#AA" in ln]
        assert len(forged) == 20, lines
        assert any(" 0C2#" in ln for ln in lines) and not any(" 0C1#" in ln for ln in lines)
        assert summary["frames"] >= 21
    finally:
        wire.close()

"""The transport framing: how one CAN frame (or a probe) travels between a bus and the broker.

A transport frame is a fixed little-endian header — magic, kind, sender id (8 bytes), sequence
number and echo tag (8 bytes each), flags, dlc, arbitration id, a ``time.time()`` — followed by
the CAN data bytes. Three kinds:
:data:`KIND_FRAME` carries a CAN message; :data:`KIND_PROBE` (a hello or flush marker) carries an
8-byte nonce and matters only to the bus that sent it; :data:`KIND_HEARTBEAT` is the broker's
"I am alive", sent to every bus. The time field is the sender's when a bus encodes a frame and
the broker's once the broker has forwarded it (:func:`restamp`): the broker is the wire, so its
time is when the frame was on the bus. The header layout (``struct``) lives in this module only.

**Echo tag.** The sender id is not authenticated: anyone on the broker can read it off the wire
and send with it. So a bus marks each frame it sends with a sequence number and a tag, a keyed
hash of that number (:func:`echo_tag`, key known only to that bus), and takes a frame with its
own id for its own echo only if the tag is right and the number is one it sent and has not seen
come back yet (:class:`rideblend_vbus.interface.RideblendBus`). Version 2 of the framing
(magic 0xB2); a version-1 frame is malformed to a version-2 bus.

**Stream records.** Between a bus and the broker the frames travel on one TCP connection each
way, as records: a 2-byte little-endian length, then the transport frame (:func:`pack_records`,
:class:`RecordReader`). A length outside 1..:data:`MAX_RECORD_BYTES` cannot come from a bus: the
stream has lost its framing, and the reader raises (the broker then closes that connection).

This is *not* a CAN payload: CAN payloads are still built from the DBC by signal name elsewhere.
"""
from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

from can import Message
from mypy_extensions import mypyc_attr

__all__ = [
    "KIND_FRAME", "KIND_HEARTBEAT", "KIND_PROBE", "MAX_RECORD_BYTES", "NO_TAG", "DecodedFrame", "RecordReader",
    "decode_frame", "echo_of", "echo_tag", "encode_frame", "encode_heartbeat", "encode_probe", "is_frame_from",
    "is_kind_frame", "pack_records", "probe_echo", "restamp", "time_of", "drain_backlog", "READ_BYTES", "WRITE_BYTES",
]

# Transport header (little-endian): magic, kind, sender id (8 bytes), sequence number, echo tag
# (8 bytes), flags, dlc, arbitration id, time.time() (sender's, then the broker's); the CAN data
# bytes follow.
_HEADER = struct.Struct("<BB8sQ8sBBId")
_TIME = struct.Struct("<d")
_TIME_OFFSET = _HEADER.size - _TIME.size  # the time field ends the header
_MAGIC = 0xB2  # version 2 of this framing (1 had no sequence number and tag)
#: where the sender id sits in a transport frame (after magic and kind)
_SENDER = slice(2, 10)
#: sequence number and tag, right after the sender id
_ECHO = struct.Struct("<Q8s")
_ECHO_OFFSET = 10
#: The tag of a frame that claims no echo (probes, heartbeats, tools that never check echoes).
NO_TAG = bytes(8)
#: Kind of a transport frame that carries a CAN message.
KIND_FRAME = 0
#: Kind of a hello / flush marker: data = 8-byte nonce, seen only by its sender.
KIND_PROBE = 1
#: Kind of the broker's heartbeat: no data; tells every bus the broker is alive.
KIND_HEARTBEAT = 2
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = (1 << i for i in range(6))
#: The longest record a stream may carry: a header and 64 data bytes (CAN FD), with room to spare
#: for a malformed-but-delimited frame a test or a tool sends (the receiving bus drops it).
MAX_RECORD_BYTES = 1024
_LEN = struct.Struct("<H")
#: where the flags byte sits (after magic, kind, sender id, sequence number and tag)
_FLAGS_OFFSET = 26
#: a probe's flag: "do not send my CAN frames back to me" (a bus that does not receive its own)
_P_NO_ECHO = 1
_MAX_ID_EXT = 0x1FFFFFFF
_MAX_ID_STD = 0x7FF


def echo_tag(key: bytes, seq: int) -> bytes:
    """The 8-byte tag of sequence number *seq* under *key*: keyed BLAKE2b, so a node that sees
    tags on the wire cannot make the tag of another number."""
    return hashlib.blake2b(seq.to_bytes(8, "little"), key=key, digest_size=8).digest()


def echo_of(raw: bytes) -> tuple[int, bytes]:
    """(sequence number, tag) of a transport frame (its header must be complete)."""
    return _ECHO.unpack_from(raw, _ECHO_OFFSET)


def encode_frame(msg: Message, sender_id: bytes, sent_time_s: float, seq: int = 0, tag: bytes = NO_TAG) -> bytes:
    """Serialise *msg* for the transport (*seq*, *tag*: the sender's echo mark, module docstring);
    raises ValueError for a frame no CAN bus could carry."""
    data = bytes(msg.data or b"")
    max_len = 64 if msg.is_fd else 8
    if len(data) > max_len:
        raise ValueError(f"data: {len(data)} bytes exceeds {max_len} for {'CAN FD' if msg.is_fd else 'classic CAN'}")
    max_id = _MAX_ID_EXT if msg.is_extended_id else _MAX_ID_STD
    if not 0 <= msg.arbitration_id <= max_id:
        raise ValueError(f"arbitration_id: 0x{msg.arbitration_id:X} outside 0..0x{max_id:X}")
    dlc = msg.dlc if msg.dlc is not None else len(data)
    if not 0 <= dlc <= (64 if msg.is_fd else 15):
        raise ValueError(f"dlc: {dlc} out of range")
    flags = (
        (_F_EXT if msg.is_extended_id else 0)
        | (_F_RTR if msg.is_remote_frame else 0)
        | (_F_ERR if msg.is_error_frame else 0)
        | (_F_FD if msg.is_fd else 0)
        | (_F_BRS if msg.bitrate_switch else 0)
        | (_F_ESI if msg.error_state_indicator else 0)
    )
    return _HEADER.pack(_MAGIC, KIND_FRAME, sender_id, seq, tag, flags, dlc, msg.arbitration_id, sent_time_s) + data


def encode_probe(sender_id: bytes, nonce: bytes, sent_time_s: float, *, echo: bool = True) -> bytes:
    """A probe (hello / flush marker) from *sender_id* carrying *nonce*. ``echo=False`` asks the
    broker not to send this connection's CAN frames back to it (:func:`probe_echo`)."""
    return _HEADER.pack(_MAGIC, KIND_PROBE, sender_id, 0, NO_TAG, 0 if echo else _P_NO_ECHO, 0, 0, sent_time_s) + nonce


def probe_echo(raw: bytes) -> bool | None:
    """For a probe: whether its sender wants its own CAN frames back (False: it asked the broker
    not to echo them); None if *raw* is not a probe."""
    if len(raw) < _HEADER.size or raw[0] != _MAGIC or raw[1] != KIND_PROBE:
        return None
    return not raw[_FLAGS_OFFSET] & _P_NO_ECHO


def encode_heartbeat(broker_id: bytes, sent_time_s: float) -> bytes:
    """The broker's heartbeat, stamped with its ``time.time()``."""
    return _HEADER.pack(_MAGIC, KIND_HEARTBEAT, broker_id, 0, NO_TAG, 0, 0, 0, sent_time_s)


def is_kind_frame(raw: bytes) -> bool:
    """True if *raw* looks like a CAN-message transport frame (header long enough, right magic and kind)."""
    return len(raw) >= _HEADER.size and raw[0] == _MAGIC and raw[1] == KIND_FRAME


def restamp(raw: bytes, time_s: float) -> bytes:
    """*raw* with its time field replaced by *time_s* (the broker stamps each frame it forwards)."""
    return raw[:_TIME_OFFSET] + _TIME.pack(time_s) + raw[_HEADER.size:]


def time_of(raw: bytes) -> float:
    """The time field of a transport frame (its header must be complete)."""
    return _TIME.unpack_from(raw, _TIME_OFFSET)[0]


def is_frame_from(raw: bytes, sender_id: bytes) -> bool:
    """True if *raw* is a CAN-message frame that claims *sender_id*, read off the header without
    decoding (a claim only: the echo tag tells whether that sender really sent it)."""
    return len(raw) >= _HEADER.size and raw[_SENDER] == sender_id and raw[1] == KIND_FRAME


@mypyc_attr(serializable=True)  # copy and pickle as a dataclass does (its __init__ has required arguments)
@dataclass(frozen=True, init=False)
class DecodedFrame:
    """One transport frame: the CAN message, who sent it, and its time field [s] (``time.time()``:
    the broker's when it forwarded the frame, the sender's if it never passed a broker)."""

    kind: int
    sender_id: bytes
    sent_time_s: float
    message: Message | None
    nonce: bytes

    # written out: the one dataclasses generates runs as Python even in the compiled build (every frame's path)
    def __init__(self, kind: int, sender_id: bytes, sent_time_s: float, message: Message | None,
                 nonce: bytes = b"") -> None:
        _set = object.__setattr__  # (frozen)
        _set(self, "kind", kind)
        _set(self, "sender_id", sender_id)
        _set(self, "sent_time_s", sent_time_s)
        _set(self, "message", message)
        _set(self, "nonce", nonce)


_new_message = Message.__new__


def _message(timestamp: float, arbitration_id: int, flags: int, dlc: int, data: bytes, channel: str,
             is_rx: bool) -> Message:
    """``Message(..., check=False)`` for a received frame, its attributes set here: python-can's constructor
    is Python, and this is every received frame's path (tests/test_vbus.py checks it is the constructor's
    message, every slot)."""
    msg = _new_message(Message)
    msg.timestamp = timestamp
    msg.arbitration_id = arbitration_id
    msg.is_extended_id = bool(flags & _F_EXT)
    msg.is_remote_frame = bool(flags & _F_RTR)
    msg.is_error_frame = bool(flags & _F_ERR)
    msg.channel = channel
    msg.is_fd = bool(flags & _F_FD)
    msg.is_rx = is_rx
    msg.bitrate_switch = bool(flags & _F_BRS)
    msg.error_state_indicator = bool(flags & _F_ESI)
    msg.data = bytearray() if msg.is_remote_frame else bytearray(data)
    msg.dlc = dlc
    return msg


def decode_frame(raw: bytes, *, receive_time_s: float, channel: str, own_id: bytes) -> DecodedFrame:
    """Parse one transport frame; raises ValueError on a malformed one. ``is_rx`` is False for a
    frame that claims *own_id*; the bus sets it True again for one whose echo tag is not its own."""
    if len(raw) < _HEADER.size:
        raise ValueError(f"transport frame too short ({len(raw)} bytes)")
    magic, kind, sender, _seq, _tag, flags, dlc, arb_id, sent = _HEADER.unpack_from(raw)
    if magic != _MAGIC:
        raise ValueError(f"transport frame: bad magic 0x{magic:02X}")
    payload = raw[_HEADER.size:]
    if kind in (KIND_PROBE, KIND_HEARTBEAT):
        return DecodedFrame(kind, sender, sent, None, payload)
    if kind != KIND_FRAME:
        raise ValueError(f"transport frame: unknown kind {kind}")
    msg = _message(receive_time_s, arb_id, flags, dlc, payload, channel, sender != own_id)
    return DecodedFrame(kind, sender, sent, msg)


def pack_records(raws: list[bytes] | tuple[bytes, ...]) -> bytes:
    """Transport frames as stream records (length-prefixed), ready for one ``sendall``.

    :raises ValueError: for a frame that is empty or longer than :data:`MAX_RECORD_BYTES`.
    """
    pack = _LEN.pack
    out = []
    for raw in raws:
        n = len(raw)
        if not 0 < n <= MAX_RECORD_BYTES:
            raise ValueError(f"transport frame: {n} bytes outside 1..{MAX_RECORD_BYTES}")
        out.append(pack(n))
        out.append(raw)
    return b"".join(out)


#: Bytes taken off a stream socket per read (bus and broker).
READ_BYTES = 1 << 16
#: Bytes of a backlog written per send at most (bus and broker).
WRITE_BYTES = 1 << 18


def drain_backlog(sock, backlog: bytearray) -> None:
    """Write *backlog* (stream bytes a non-blocking socket did not take before) as far as the socket
    takes it now, deleting what was written: big writes from one buffer, not one per frame, so a
    backlog drains in linear time. Raises OSError (not BlockingIOError) if the connection is gone."""
    while backlog:
        try:
            with memoryview(backlog) as view:
                sent = sock.send(view[:WRITE_BYTES])
        except (BlockingIOError, InterruptedError):
            return
        del backlog[:sent]
        if sent < WRITE_BYTES:
            return  # the socket took what it could


class RecordReader:
    """Splits a byte stream into transport frames (the records of :func:`pack_records`)."""

    __slots__ = ("_buf",)

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[bytes]:
        """The complete frames in what has arrived so far (a partial record is kept for the next call).

        :raises ValueError: on a length outside 1..MAX_RECORD_BYTES (the stream lost its framing).
        """
        buf = self._buf + data if self._buf else data
        out = []
        i, n = 0, len(buf)
        while n - i >= 2:
            k = buf[i] | (buf[i + 1] << 8)
            if not 0 < k <= MAX_RECORD_BYTES:
                self._buf = b""
                raise ValueError(f"stream record length {k} outside 1..{MAX_RECORD_BYTES}")
            j = i + 2 + k
            if j > n:
                break
            out.append(buf[i + 2 : j])
            i = j
        self._buf = buf[i:] if i < n else b""
        return out

    @property
    def pending_bytes(self) -> int:
        """Bytes of a record not yet complete."""
        return len(self._buf)

"""The python-can interface ``rideblend``: :class:`RideblendBus`, one bus on the loopback broker.

Every bus holds one connection to the broker (its abstract Unix socket on this machine, else its
TCP port), so every frame any bus sends reaches every bus, in the order the broker forwarded them
(and stamped with the broker's time), like on a real CAN wire. python-can finds the class through
the ``can.interface`` entry point ``rideblend``::

    can.Bus(interface="rideblend", channel="127.0.0.1:29536")

A new bus sends probes until one of them comes back through the broker (the hello), so a bus that
opened without error is attached in both directions; :meth:`RideblendBus.flush_tx_buffer` and
:meth:`RideblendBus.shutdown` make the same round trip, so the frames sent before it have cleared
the broker (what the socket did not take at once is queued in the bus, and waited for while the
broker is still taking it). While the broker is silent (no heartbeat, no frame) for longer than
the bus's ``silence_timeout`` the bus logs one warning and its :attr:`RideblendBus.state` is ERROR;
a lost connection is made again (every :data:`RECONNECT_PERIOD_S` while the bus is used: a
receive, a send, or a look at ``state``), and once a broker on the same channel is heard the bus is
ACTIVE again. Frames sent while there is no connection are dropped and counted
(:attr:`RideblendBus.frames_dropped_disconnected`), as a CAN controller off the bus sends nothing.
Frames read while the bus waits for something else (a flush's or shutdown's round trip, a look at
``state``) are kept for :meth:`recv`, up to :attr:`RideblendBus.pending_max` (2**16: 23 s of HIL
traffic, ~20 MB of python-can messages); beyond that a bus nobody reads drops the newer ones and
counts them (:attr:`RideblendBus.frames_dropped_unread`), as a CAN controller's full receive
buffer does.
The frames themselves are encoded by :mod:`rideblend_vbus.framing`.

**Own echoes.** A bus with ``receive_own_messages`` gets every frame it sends back through the
broker; one without asks the broker (in its probes) not to send them back, so it never wakes
just to drop them, and then every frame with its id is one it did not send. The sender id in
the header is only a claim (any node can read it off the wire and send with it), so a bus takes
a frame with its id for its own echo only if its sequence number is one it sent and has not yet
seen back, and its echo tag is that number's keyed hash under the bus's secret key
(:func:`rideblend_vbus.framing.echo_tag`; a bus without ``receive_own_messages`` sends no tag, as
it takes no frame for its echo). One sender's frames pass the broker in order, so the
echoes come back in sequence order: a lost echo (a receive queue full) just leaves a gap, and a
later genuine echo is still recognised (no search, no ring: one "last echoed" number). A replay
of an echo already seen, a guessed number or a wrong tag is a foreign frame: it is delivered as
received (``is_rx=True``) even though it carries this bus's id, and counted in
:attr:`RideblendBus.frames_with_own_id_not_sent`.
"""
from __future__ import annotations

import collections
import re
import logging
import os
import select
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any, ClassVar

import can
from can import BusABC, BusState, CanInitializationError, CanOperationError, Message
from can.bus import CanProtocol
from mypy_extensions import mypyc_attr

from .channel import (DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, HWM_MSGS, QUEUE_BYTES, channel_string, local_address,
                      parse_channel)
from .framing import (KIND_FRAME, KIND_PROBE, NO_TAG, READ_BYTES, DecodedFrame, RecordReader, decode_frame, drain_backlog,
                      echo_of, echo_tag, encode_frame, encode_probe, is_frame_from, pack_records)
from .ratelimit import LogGate

__all__ = ["DEFAULT_CONNECT_TIMEOUT_S", "DEFAULT_FLUSH_TIMEOUT_S", "DEFAULT_LOG_CHANNEL", "DEFAULT_SILENCE_TIMEOUT_S",
           "RideblendBus"]

log = logging.getLogger(__name__)
#: python-can's own logger for received frames (:meth:`RideblendBus.recv` logs there as python-can does)
_CAN_BUS_LOG = logging.getLogger("can.bus")

#: How long a new bus waits for its hello to come back through the broker [s].
DEFAULT_CONNECT_TIMEOUT_S = 2.0
#: How long shutdown() waits for the frames already sent to clear the broker [s].
DEFAULT_FLUSH_TIMEOUT_S = 0.5
#: A broker silent this long (no heartbeat, no frame) is taken as lost [s]: five of its heartbeat
#: periods (rideblend_vbus.broker.HEARTBEAT_PERIOD_S, 0.2 s), so a busy machine delaying one or two
#: beats is not a lost broker, and a dead one is noticed within the issue's second.
DEFAULT_SILENCE_TIMEOUT_S = 1.0
#: The interface name received frames carry in ``msg.channel`` (what every log writes): a CAN
#: interface name as candump and log2asc expect, not the broker's HOST:PORT.
DEFAULT_LOG_CHANNEL = "can0"
#: A CAN interface name: what Linux allows (IFNAMSIZ 16, so at most 15 characters), no spaces or colons.
_IFNAME = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,14}")
#: Hello repeat period while connecting [s].
_HELLO_PERIOD_S = 0.02
#: How often a bus that lost its connection tries to make it again [s] (while it is used).
RECONNECT_PERIOD_S = 0.1
#: The longest one such attempt may take [s]: on loopback a refused connect returns at once.
_RECONNECT_TIMEOUT_S = 0.05



@mypyc_attr(native_class=False)  # compiled methods on a regular Python class (its base is one)
class RideblendBus(BusABC):
    """python-can interface on the loopback broker (``interface="rideblend"``).

    :param channel: ``"HOST:PORT"`` of a running broker (default :data:`DEFAULT_CHANNEL`).
    :param can_filters: python-can filters, applied in software by BusABC.
    :param receive_own_messages: also receive the frames this bus sent (``is_rx=False``).
    :param connect_timeout: seconds to wait for the broker to answer the hello.
    :param allow_remote: allow a non-loopback broker host.
    :param fd: declare the bus CAN FD (frames up to 64 bytes pass either way).
    :param silence_timeout: seconds without a heartbeat or frame from the broker after which
        :attr:`state` is ERROR (and one warning is logged).
    :raises CanInitializationError: no broker answered within *connect_timeout*.

    :param log_channel: the CAN interface name received frames carry as ``msg.channel`` (default
        :data:`DEFAULT_LOG_CHANNEL`, ``can0``), so that ``can.logger``, ``rideblend record`` and the
        HIL logs all name the interface alike (``log2asc -I x.log can0`` works); set it with
        ``--bus-kwargs log_channel=can1`` or ``log_channel = can1`` in a python-can config file.
    :param timestamps: ``"bus"`` (default): a received frame's timestamp is the time it was on
        the bus (the broker's ``time.time()`` as it forwarded it; non-decreasing), so every
        receiver — a logger above all — sees the same time for it, in time order, as hardware
        receive timestamps on a real bus would; a busy or low-priority logger then cannot distort
        the latencies measured from its log. ``"receive"``: the receiver's ``time.time()`` when
        the frame was taken off the socket.

    The bus time of the latest received frame is also kept in :attr:`last_sent_time_s`
    (one-way latency: broker to this receiver). :attr:`frames_with_own_id_not_sent` counts the
    frames that claimed this bus's id but were not its own echoes (module docstring: delivered
    as received).
    ``send`` is thread-safe (periodic tasks may send concurrently); receive from one thread.
    """

    #: Received frames kept for :meth:`recv` at most while it is not called (module docstring):
    #: 2**16 (~300 bytes each as python-can messages).
    pending_max = 1 << 16

    _sock: socket.socket | None  # the connection in use (None: none): see _set_sock
    _poll: Any

    #: The keywords the constructor takes by name besides ``channel``, as data: the contract package checks a
    #: bus configuration against them, and a compiled ``__init__`` has no signature to read (tests/test_vbus.py
    #: checks they are the signature's).
    init_keywords: ClassVar[frozenset[str]] = frozenset({
        "can_filters", "receive_own_messages", "connect_timeout", "allow_remote", "fd", "timestamps",
        "silence_timeout", "log_channel"})

    def __init__(
        self,
        # Any: each is validated below (a clear CanInitializationError, where compiled code would raise a TypeError)
        channel: Any = None,
        can_filters: Any = None,
        receive_own_messages: Any = False,
        connect_timeout: Any = DEFAULT_CONNECT_TIMEOUT_S,
        allow_remote: Any = False,
        fd: Any = False,
        timestamps: Any = "bus",
        silence_timeout: Any = DEFAULT_SILENCE_TIMEOUT_S,
        log_channel: Any = DEFAULT_LOG_CHANNEL,
        **kwargs: Any,
    ) -> None:
        if not (isinstance(log_channel, str) and _IFNAME.fullmatch(log_channel)):
            raise CanInitializationError(f"log_channel: must be a CAN interface name such as {DEFAULT_LOG_CHANNEL!r} "
                                         f"(a letter, then up to 14 letters, digits, '_', '.', '-'), got {log_channel!r}")
        self.log_channel = log_channel
        # (float(): a numpy float compares to a numpy bool, which compiled code does not take for a bool)
        if not (isinstance(silence_timeout, (int, float)) and 0 < float(silence_timeout) < float("inf")):
            raise CanInitializationError(f"silence_timeout: must be a finite number of seconds > 0, got {silence_timeout!r}")
        self._silence_ns = round(float(silence_timeout) * 1e9)
        self._last_heard_ns = time.monotonic_ns()
        self._broker_lost = False
        if timestamps not in ("bus", "receive"):
            raise CanInitializationError(f"timestamps: expected 'bus' or 'receive', got {timestamps!r}")
        self._bus_timestamps = timestamps == "bus"
        host, port = parse_channel(channel, allow_remote=allow_remote)
        self.channel = channel_string(host, port)
        self.channel_info = f"rideblend bus {self.channel}"
        self._receive_own = bool(receive_own_messages)
        self._id = os.urandom(8)
        self._echo_key = os.urandom(16)  # secret: the echo tags of our frames (module docstring)
        self._next_seq = 0  # sequence number of the next frame we send (under _send_lock)
        self._echoed_seq = -1  # the last of our frames seen back through the broker
        #: frames that claimed this bus's sender id but that it did not send (delivered, is_rx=True)
        self.frames_with_own_id_not_sent = 0
        self._forged_log = LogGate()
        self._pending: collections.deque[Message] = collections.deque()
        # frames sent inside batch(): transport frames waiting to leave as one message (under _send_lock)
        self._batch_depth = 0
        self._batch: list[bytes] = []
        self._send_lock = threading.Lock()
        self._recv_lock = threading.RLock()
        self._bad_frames = 0
        self._bad_log = LogGate()
        self.last_sent_time_s: float | None = None
        if fd:
            self._can_protocol = CanProtocol.CAN_FD
        self._addr = (host, port)
        #: how the bus reaches the broker: "unix" (its local socket, same machine) or "tcp"
        self.transport = "tcp"
        # set through _set_sock, never assigned here: mypy would take the None for the attribute's type from
        # then on in this method (a narrowing it does not undo across the calls below), and compiled code checks it
        self._set_sock(None)
        self._polling_out = False
        self._connected_ns = 0
        self._reader = RecordReader()
        self._rx: collections.deque[bytes] = collections.deque()  # transport frames read, not yet taken
        self._tx = bytearray()  # stream bytes the socket did not take yet (under _send_lock)
        self._broken = False  # a send found the connection gone (repaired under _recv_lock)
        self._next_connect_ns = 0
        #: frames sent while the bus had no connection to the broker (dropped, as off the bus)
        self.frames_dropped_disconnected = 0
        #: frames read for recv while pending_max were already kept unread (dropped: nobody reads this bus)
        self.frames_dropped_unread = 0
        self._unread_log = LogGate()
        #: connections in a row that ended (EOF) before a byte came from the broker: a broker at
        #: its --max-connections closes a new one so (or anything else that accepts and closes)
        self._closed_unheard = 0
        self._heard_on_conn = False  # a byte came on the connection in use
        self._reconnect_log = LogGate()
        self._drop_log = LogGate()
        try:
            try:
                self._set_sock(self._connect(connect_timeout))
            except OSError:
                self._set_sock(None)
            if self._sock is None or not self._round_trip(connect_timeout):
                if self._closed_unheard:
                    raise CanInitializationError(
                        f"the rideblend bus at {self.channel} closed the connection without a word: "
                        "it may serve its --max-connections already")
                raise CanInitializationError(
                    f"no rideblend bus at {self.channel} — start one with `rideblend bus"
                    + (f" --port {port}" if port != DEFAULT_PORT else "")
                    + "`"
                )
        except BaseException:
            self._close_sockets()
            raise
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- the connection

    def _connect(self, timeout_s: float) -> socket.socket:
        """A new connection to the broker (non-blocking): its local socket where it has one, else
        TCP (no Nagle delay); raises OSError. :attr:`transport` says which."""
        timeout_s = max(1e-3, timeout_s)
        name = local_address(*self._addr)
        if name is not None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(timeout_s)  # a full listen backlog (a stopped broker) must not block us
            try:
                sock.connect(name)  # an abstract name: refused at once when no broker holds it
            except OSError:
                sock.close()
            else:
                sock.setblocking(False)
                self.transport = "unix"
                return sock
        sock = socket.create_connection(self._addr, timeout=timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.transport = "tcp"
        return sock

    def _set_sock(self, sock: socket.socket | None) -> None:
        """(Under _send_lock.) The connection in use, and the poll object that waits on it."""
        self._sock = sock
        self._poll = None
        if sock is not None:
            self._poll = select.poll()  # poll, not select: any descriptor number (select stops at 1024)
            self._poll.register(sock, select.POLLIN)
            self._polling_out = False
            self._connected_ns = time.monotonic_ns()
            self._heard_on_conn = False

    def _lost(self) -> None:
        """The connection is gone (under _recv_lock): close it; the next use makes a new one.
        Frames still queued in the bus for it are dropped and counted."""
        with self._send_lock:
            if self._sock is not None:
                self._sock.close()
            if self._tx:
                self._drop_count(self._tx_frames_estimate())
            self._set_sock(None)
            self._tx = bytearray()
            self._broken = False
        self._reader = RecordReader()
        # at once if the connection had lived a while; else at the usual period (a peer that
        # accepts and closes at once must not make this a loop)
        if time.monotonic_ns() - self._connected_ns > round(RECONNECT_PERIOD_S * 1e9):
            self._next_connect_ns = 0

    def _tx_frames_estimate(self) -> int:
        """Frames in the unsent queue, estimated at 50 bytes each (a classic frame's record; the
        queue may begin inside a record, after a partial write), at least one if it is not empty."""
        return max(len(self._tx) // 50, 1 if self._tx else 0)

    def _drop_count(self, n: int) -> None:
        self.frames_dropped_disconnected += n
        if self._drop_log.due():  # rate-limited: a sender at 500 Hz must not flood the log
            log.warning("%s: no connection to the broker: frames dropped (%d so far)", self.channel,
                        self.frames_dropped_disconnected)

    def _ensure_connected(self) -> bool:
        """(Under _recv_lock.) True if connected; tries again at most every RECONNECT_PERIOD_S."""
        if self._broken:
            self._lost()
        if self._sock is not None:
            return True
        if self._is_shutdown:
            return False
        now = time.monotonic_ns()
        if now < self._next_connect_ns:
            return False
        self._next_connect_ns = now + round(RECONNECT_PERIOD_S * 1e9)
        try:
            sock = self._connect(_RECONNECT_TIMEOUT_S)
        except OSError:
            return False
        with self._send_lock:
            self._set_sock(sock)
            # first on the new connection, before any frame: whether the broker echoes ours
            self._transmit([encode_probe(self._id, os.urandom(8), time.time(), echo=self._receive_own)])
        if self._reconnect_log.due():  # rate-limited: a broker that refuses us is retried at 10 Hz
            log.info("%s: connected to the broker again", self.channel)
        return True

    def _try_repair(self) -> None:
        """From the send side: reconnect if the receive side is not busy (it repairs it itself)."""
        if self._recv_lock.acquire(blocking=False):
            try:
                self._ensure_connected()
            finally:
                self._recv_lock.release()

    def _fill(self) -> None:
        """(Under _recv_lock.) Read what the socket has, without waiting, into _rx."""
        sock = self._sock
        if sock is None:
            return
        try:
            data = sock.recv(READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the connection is gone
            data = b""
        if not data:
            if not self._heard_on_conn:
                self._closed_unheard += 1
            self._lost()
            return
        if not self._heard_on_conn:
            self._heard_on_conn = True
            self._closed_unheard = 0  # heard on this connection: what came before is over
        try:
            self._rx.extend(self._reader.feed(data))
        except ValueError as exc:
            self._bad(exc)
            self._lost()

    def _wait(self, wait_s: float) -> bool:
        """(Under _recv_lock.) Wait up to *wait_s* for something to read (writing what is queued
        meanwhile); True if the socket has data. Without a connection, waits for the next attempt."""
        if not self._ensure_connected():
            until_next_s = (self._next_connect_ns - time.monotonic_ns()) * 1e-9
            time.sleep(max(0.0, min(wait_s, until_next_s if until_next_s > 0 else RECONNECT_PERIOD_S)))
            return False
        poller = self._poll
        assert poller is not None and self._sock is not None
        writing = bool(self._tx)
        if writing != self._polling_out:
            poller.modify(self._sock, select.POLLIN | (select.POLLOUT if writing else 0))
            self._polling_out = writing
        try:
            events = poller.poll(max(0, int(wait_s * 1000 + 0.999)))  # ms, rounded up: never early
        except (OSError, ValueError):
            self._lost()
            return False
        mask = events[0][1] if events else 0
        if mask & select.POLLOUT:
            with self._send_lock:
                self._flush_tx()
        return bool(mask & (select.POLLIN | select.POLLHUP | select.POLLERR))

    def _queued(self) -> bool:
        """(Under _recv_lock.) True if a transport frame from the broker is here to take."""
        if not self._rx:
            self._fill()
        return bool(self._rx)

    def _transmit(self, raws: list[bytes]) -> None:
        """(Under _send_lock.) Transport frames to the broker, in one write where the socket takes it."""
        sock = self._sock
        if sock is None or self._broken:
            self._drop_count(len(raws))
            return
        data = pack_records(raws)
        if self._tx:
            if len(self._tx) + len(data) > QUEUE_BYTES:
                raise CanOperationError(f"{self.channel}: transmit queue full ({HWM_MSGS} frames)")
            self._tx += data
            self._flush_tx()
            return
        try:
            sent = sock.send(data)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:  # the connection is gone
            self._broken = True
            self._drop_count(len(raws))
            return
        if sent < len(data):
            self._tx += data[sent:]

    def _flush_tx(self) -> None:
        """(Under _send_lock.) Write what the socket did not take before, as far as it takes it now."""
        if self._sock is not None:
            try:
                drain_backlog(self._sock, self._tx)
            except OSError:  # the connection is gone: repaired on the receive side
                self._broken = True

    # -- probes: hello on connect, flush marker before shutdown

    def _round_trip(self, timeout_s: float) -> bool:
        """Send probes until one comes back through the broker; True if one did in time.

        A probe back on our own connection proves both directions are attached at the broker, so
        nothing sent before it is still queued here and nothing sent after it is lost.
        Frames from other senders seen meanwhile are kept for recv(). The time runs from the last
        progress of a backlog of ours the broker is still taking, and from when the receive side is
        ours (another thread receiving gives it up at its next wake-up, within its timeout).
        """
        if not self._recv_lock.acquire(timeout=max(0.0, timeout_s) + DEFAULT_SILENCE_TIMEOUT_S):
            return False  # a receiver that waits without end holds it (it is woken on shutdown)
        try:
            nonce = os.urandom(8)
            probe = encode_probe(self._id, nonce, time.time(), echo=self._receive_own)
            deadline = time.monotonic() + timeout_s
            next_probe = time.monotonic()
            queued = len(self._tx)
            while True:
                now = time.monotonic()
                if len(self._tx) < queued:
                    # the broker is taking what we queued (a flood's backlog): time runs from its last progress
                    deadline = max(deadline, now + timeout_s)
                queued = len(self._tx)
                if now >= deadline:
                    return False
                if now >= next_probe:
                    # a new probe only when the last one has left (behind a backlog it is still queued)
                    if not self._tx:
                        self._ensure_connected()
                        with self._send_lock:
                            self._flush_batch()  # the frames sent so far go before the probe
                            if self._sock is not None and not self._broken:
                                self._transmit([probe])
                    next_probe = now + _HELLO_PERIOD_S
                while self._queued():
                    frame, msg = self._take(self._rx.popleft())
                    if msg is not None:
                        self._keep(msg)
                    elif frame is not None and frame.kind == KIND_PROBE:
                        if frame.sender_id == self._id and frame.nonce == nonce:
                            return True
                self._wait(min(deadline, next_probe) - time.monotonic())
        finally:
            self._recv_lock.release()

    def _decode(self, raw: bytes) -> DecodedFrame | None:
        try:
            return decode_frame(raw, receive_time_s=time.time(), channel=self.log_channel, own_id=self._id)
        except ValueError as exc:
            self._bad(exc)
            return None

    def _bad(self, exc: ValueError) -> None:
        self._bad_frames += 1
        if self._bad_log.due():  # rate-limited: a flood must not flood the log
            log.warning("%s: dropped malformed transport frame (%s); %d so far", self.channel, exc, self._bad_frames)

    def _own_echo(self, raw: bytes) -> bool:
        """True if *raw* (a frame that claims our id) is one we sent and have not seen back yet:
        its sequence number is after the last echo and before the next one we send, its tag is
        that number's (module docstring). Earlier numbers are lost echoes, never asked for again.
        Without receive_own_messages the broker sends none back: a frame with our id is never ours
        (a replay of one we sent, with its true tag, included)."""
        if not self._receive_own:
            return False
        seq, tag = echo_of(raw)
        if self._echoed_seq < seq < self._next_seq and tag == echo_tag(self._echo_key, seq):
            self._echoed_seq = seq
            return True
        return False

    def _not_sent(self) -> None:
        self.frames_with_own_id_not_sent += 1
        if self._forged_log.due():  # rate-limited: a flood must not flood the log
            log.warning("%s: received a frame with this bus's sender id that it did not send (delivered as "
                        "received); %d so far", self.channel, self.frames_with_own_id_not_sent)

    def _take(self, raw: bytes) -> tuple[DecodedFrame | None, Message | None]:
        """One message off the socket: (the decoded frame or None, the CAN message this bus's
        user gets or None). Our own echoes come back only with receive_own_messages (``is_rx=False``);
        a frame with our id that we did not send is delivered, ``is_rx=True``."""
        claims_own = is_frame_from(raw, self._id)
        own = claims_own and self._own_echo(raw)
        frame = self._heard(raw)
        if frame is None or frame.kind != KIND_FRAME or frame.message is None:
            return frame, None
        if claims_own and not own:
            self._not_sent()
        frame.message.is_rx = not own
        return frame, self._message_of(frame)

    def _note_heard(self, stamp_s: float | None) -> None:
        """The broker spoke: it was alive when it stamped the message (*stamp_s*, its time.time()).

        A message read from a backlog is old: its age (our time.time() minus the broker's stamp,
        the same clock on loopback) is taken off, so a bus that reads seldom does not take a
        stale heartbeat for a live broker. The silence itself is kept on the monotonic clock.
        """
        age_ns = 0 if stamp_s is None else max(0, round((time.time() - stamp_s) * 1e9))
        self._last_heard_ns = max(self._last_heard_ns, time.monotonic_ns() - age_ns)
        if self._broker_lost and time.monotonic_ns() - self._last_heard_ns <= self._silence_ns:
            self._broker_lost = False
            log.info("%s: broker heard again: bus ACTIVE", self.channel)

    def _heard(self, raw: bytes) -> DecodedFrame | None:
        """Decode *raw* (None if malformed), then :meth:`_note_heard` with its stamp."""
        frame = self._decode(raw)
        self._note_heard(None if frame is None else frame.sent_time_s)
        return frame

    def _message_of(self, frame: DecodedFrame) -> Message:
        """The CAN message this bus's user gets from *frame* (a CAN-message frame it wants)."""
        assert frame.message is not None
        self.last_sent_time_s = frame.sent_time_s
        if self._bus_timestamps:
            frame.message.timestamp = frame.sent_time_s
        return frame.message

    def _check_silence(self) -> bool:
        """True (and one warning when it starts) if the broker has been silent too long."""
        silent_ns = time.monotonic_ns() - self._last_heard_ns
        if silent_ns > self._silence_ns and not self._broker_lost:
            self._broker_lost = True
            hint = ("it closes this bus's connections without a word: it may serve its --max-connections already"
                    if self._closed_unheard else "is `rideblend bus` running?")
            log.warning("%s: no heartbeat from the broker for %.1f s: bus ERROR (%s)", self.channel, silent_ns * 1e-9, hint)
        return self._broker_lost

    def _pump(self) -> None:
        """Take whatever the broker has sent without waiting (frames kept for recv)."""
        while self._queued():
            msg = self._take(self._rx.popleft())[1]
            if msg is not None:
                self._keep(msg)

    def _keep(self, msg: Message) -> None:
        """(Under _recv_lock.) Keep *msg* for recv, unless pending_max are kept already (then dropped, counted)."""
        if len(self._pending) < self.pending_max:
            self._pending.append(msg)
            return
        self.frames_dropped_unread += 1
        if self._unread_log.due():  # rate-limited: a flood must not flood the log
            log.warning("%s: %d received frames kept unread: newer ones dropped (%d so far)", self.channel,
                        self.pending_max, self.frames_dropped_unread)

    # -- python-can API

    def send(self, msg: Message, timeout: Any = None) -> None:  # (Any: unused, whatever python-can's callers pass)
        """Send *msg* to every bus on the broker (never blocks: what the socket does not take at once
        is queued, up to HWM_MSGS frames; without a connection the frame is dropped and counted)."""
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel}: bus is shut down")
        if self._sock is None or self._broken:
            self._try_repair()
        with self._send_lock:  # numbers in the order the frames go out (their echoes come back so)
            seq = self._next_seq
            # the tag is checked only on our echoes, which come back only with receive_own_messages
            raw = encode_frame(msg, self._id, time.time(), seq,
                               echo_tag(self._echo_key, seq) if self._receive_own else NO_TAG)
            self._next_seq = seq + 1
            if self._batch_depth:
                self._batch.append(raw)
                return
            self._transmit([raw])

    def _flush_batch(self) -> None:
        """Send the batched frames (under _send_lock); the batch itself stays open."""
        parts = self._batch
        if parts:
            self._batch = []
            self._transmit(parts)

    def batch(self) -> _Batch:
        """Frames sent inside the block (from any thread) leave together, as one message to the broker,
        when the outermost block ends: every peer then wakes once for them instead of once per frame.

        Each frame is still its own CAN frame on the bus (own sequence number and echo tag, its own
        broker stamp; the broker forwards them in order, in one write to each peer). A send inside the block
        raises what it would raise outside (a frame no CAN bus carries); the transmit itself may
        raise :class:`can.CanOperationError` when the block ends. A probe (flush, shutdown) sends the
        frames batched so far first, so it still comes back only after them.
        """
        return _Batch(self)

    def _batch_enter(self) -> None:
        with self._send_lock:
            self._batch_depth += 1

    def _batch_exit(self) -> None:
        with self._send_lock:
            self._batch_depth -= 1
            if not self._batch_depth and not self._is_shutdown:
                self._flush_batch()

    def recv(self, timeout: Any = None) -> Message | None:
        """python-can's :meth:`can.BusABC.recv` (the same filters, timeout and "Received" debug line on the
        ``can.bus`` logger), here so that it runs compiled with the rest of this bus: it is every frame's path.
        *timeout*: seconds as any real number (a numpy float, a Fraction), or None to wait without end."""
        start = time.monotonic()
        timeout = None if timeout is None else float(timeout)
        time_left = timeout
        while True:
            msg = self._recv_internal(time_left)[0]  # (never filtered already: python-can's filters below)
            if msg is not None and (self._filters is None or self._matches_filters(msg)):
                if _CAN_BUS_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                    _CAN_BUS_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg
            if timeout is None:
                continue
            time_left = timeout - (time.monotonic() - start)
            if time_left <= 0:
                return None

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        with self._recv_lock:
            if self._pending:
                return self._pending.popleft(), False
            deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
            # wait no longer than the silence timeout at a time, so a silent broker is noticed
            # even by a receiver that waits forever
            silence_s = self._silence_ns * 1e-9
            while True:
                if self._is_shutdown:  # shut down from another thread while this one waited
                    raise CanOperationError(f"{self.channel}: bus is shut down")
                if self._sock is None or self._broken:
                    self._ensure_connected()  # a bus that only polls (recv(0)) connects again too
                if self._queued():
                    msg = self._take(self._rx.popleft())[1]
                    if msg is not None:
                        return msg, False
                    continue
                self._check_silence()
                if deadline is None:
                    wait_s = silence_s
                else:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return None, False
                    wait_s = min(silence_s, left)
                if not self._wait(wait_s) and deadline is not None and time.monotonic() >= deadline:
                    if self._queued():  # came in at the very end
                        continue
                    self._check_silence()
                    return None, False

    def flush_tx_buffer(self, timeout: Any = DEFAULT_FLUSH_TIMEOUT_S) -> None:
        """Wait until every frame sent so far has passed the broker (*timeout* [s] without progress:
        while a backlog of ours is still being taken by the broker, the wait goes on)."""
        timeout = float(timeout)
        if not self._round_trip(timeout):
            log.warning("%s: flush: broker did not answer within %.3f s", self.channel, timeout)

    def shutdown(self) -> None:
        """Stop periodic tasks, let sent frames clear the broker, close the sockets."""
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            # what was sent reaches the broker before the socket closes (bounded: a dead or stopped
            # broker must not hang the exit; one still taking our backlog is waited for)
            self._round_trip(DEFAULT_FLUSH_TIMEOUT_S)
        except OSError:
            pass
        finally:
            self._close_sockets()

    def _close_sockets(self) -> None:
        lock = getattr(self, "_send_lock", None)
        if lock is None:
            return
        with lock:  # a periodic task's send sees the socket or None, never a closed one half-way
            sock = self._sock
            if sock is not None:
                sock.close()
                self._set_sock(None)

    @property
    def timestamps(self) -> str:
        """``"bus"`` (a frame is stamped when it was on the bus: the broker's stamp) or ``"receive"`` (when
        this bus took it off its socket), as opened."""
        return "bus" if self._bus_timestamps else "receive"

    def _get_state(self) -> BusState:
        """ACTIVE while the broker is heard; ERROR after shutdown or while the broker has been
        silent longer than ``silence_timeout`` (it died, was stopped, or cannot be reached)."""
        if self._is_shutdown:
            return BusState.ERROR
        if self._recv_lock.acquire(blocking=False):  # a receiving thread keeps the time itself
            try:
                self._ensure_connected()
                self._pump()
            finally:
                self._recv_lock.release()
        return BusState.ERROR if self._check_silence() else BusState.ACTIVE

    def _set_state(self, new_state: BusState) -> None:
        if new_state != BusState.ACTIVE:
            raise NotImplementedError(f"{self.channel}: a virtual bus is always ACTIVE (asked {new_state.name})")

    @staticmethod
    def _detect_available_configs() -> Sequence[can.typechecking.AutoDetectedConfig]:
        """The default channel, if a broker listens there (a 50 ms TCP probe, nothing sent)."""
        try:
            with socket.create_connection((DEFAULT_HOST, DEFAULT_PORT), timeout=0.05):
                pass
        except OSError:
            return []
        return [{"interface": "rideblend", "channel": DEFAULT_CHANNEL}]


class _Batch:
    """The block of :meth:`RideblendBus.batch` (a class, not a generator: it is every cycle's path)."""

    def __init__(self, bus: RideblendBus) -> None:
        self._bus = bus

    def __enter__(self) -> RideblendBus:
        self._bus._batch_enter()
        return self._bus

    def __exit__(self, *exc: object) -> None:  # (None: an exception in the block goes on)
        self._bus._batch_exit()


# python-can's ``state`` property, with its setter: made here, after the class, because the compiled build
# keeps RideblendBus a regular Python class (its base is one), where mypyc compiles no property setter
setattr(RideblendBus, "state", property(RideblendBus._get_state, RideblendBus._set_state, doc=(
    "ACTIVE while the broker is heard; ERROR after shutdown or while the broker has been silent longer than "
    "``silence_timeout`` (it died, was stopped, or cannot be reached). Setting it to anything but ACTIVE raises "
    "NotImplementedError.")))  # (a literal: compiled, the getter has no __doc__)

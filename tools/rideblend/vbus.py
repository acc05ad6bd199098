"""The embedded virtual CAN bus: separate processes share one CAN bus over loopback.

There is no SocketCAN in this kernel, so the team's HIL runs on a ZeroMQ broker instead:

* the **broker** (``rideblend bus`` or :func:`start_broker`) is a ZeroMQ XSUB/XPUB proxy
  (``zmq.proxy_steerable``, the forwarding loop runs in C) bound to 127.0.0.1 only;
* every **bus** (:class:`RideblendBus`, an ordinary python-can interface) publishes on the
  broker's XSUB port and subscribes on its XPUB port, so every frame any bus sends reaches
  every bus, in order per sender, like on a real CAN wire.

Channel string: ``"HOST:PORT"`` (e.g. ``"127.0.0.1:29536"``), or ``"HOST"`` for the default
port. ``PORT`` is the broker's publish side (buses send there, XSUB); ``PORT + 1`` is its
subscribe side (buses receive there, XPUB). Defaults: :data:`DEFAULT_HOST`,
:data:`DEFAULT_PORT`. Any of these work::

    can.Bus(interface="rideblend", channel="127.0.0.1:29536")
    CAN_INTERFACE=rideblend CAN_CHANNEL=127.0.0.1:29536 python -m can.logger -f x.log
    python -m can.logger -i rideblend -c 127.0.0.1:29536 -f x.log

The transport framing (struct, inside this module only) is *not* a CAN payload: CAN
payloads are still built from the DBC by signal name elsewhere.
"""
from __future__ import annotations

import collections
import ipaddress
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can
import zmq
from can import BusABC, BusState, CanInitializationError, CanOperationError, Message
from can.bus import CanProtocol

log = logging.getLogger(__name__)

#: Broker host when a channel string names none.
DEFAULT_HOST = "127.0.0.1"
#: Broker publish port (XSUB); the subscribe port (XPUB) is this + 1.
DEFAULT_PORT = 29536
#: Default channel string.
DEFAULT_CHANNEL = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: How long a new bus waits for its hello to come back through the broker [s].
DEFAULT_CONNECT_TIMEOUT_S = 2.0
#: How long shutdown() waits for the frames already sent to clear the broker [s].
DEFAULT_FLUSH_TIMEOUT_S = 0.5
#: Queue depth on every socket [messages]. 1500 frames/s x 60 s = 90 000 frames must fit
#: without a drop (ZeroMQ PUB/XPUB silently drop beyond the high-water mark); 2**20
#: leaves a factor of ten and costs memory only while a reader really is behind.
HWM_MSGS = 1 << 20
#: Hello repeat period while connecting [s].
_HELLO_PERIOD_S = 0.02

# Transport header (little-endian): magic, kind, sender id (8 bytes), flags, dlc,
# arbitration id, sender's time.time(); the CAN data bytes follow.
_HEADER = struct.Struct("<BB8sBBId")
_MAGIC = 0xB1  # version 1 of this framing
#: where the sender id sits in a transport frame (after magic and kind)
_SENDER = slice(2, 10)
_KIND_FRAME = 0
_KIND_PROBE = 1  # hello / flush marker: data = 8-byte nonce, seen only by its sender
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = (1 << i for i in range(6))
_MAX_ID_EXT = 0x1FFFFFFF
_MAX_ID_STD = 0x7FF


class NonLoopbackHostError(ValueError):
    """A broker or bus was asked to use a host that is not loopback, without allow_remote."""


class BrokerBindError(OSError):
    """The broker could not bind its two ports (in use, or bad host)."""


def _check_port(port: int, *, allow_zero: bool = False) -> int:
    lo = 0 if allow_zero else 1
    if not isinstance(port, int) or not lo <= port <= 65534:
        raise ValueError(f"port: must be an integer in {lo}..65534 (port+1 is the subscribe side), got {port!r}")
    return port


def _normalise_host(host: str, allow_remote: bool) -> str:
    """Return an IP literal for *host*; refuse non-loopback unless *allow_remote*."""
    if host in ("localhost", ""):
        return DEFAULT_HOST
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        if not allow_remote:
            raise NonLoopbackHostError(
                f"host: {host!r} is not a loopback IP address (use 127.0.0.1, or allow_remote / --allow-remote)"
            ) from None
        return host
    if not addr.is_loopback and not allow_remote:
        raise NonLoopbackHostError(
            f"host: refusing non-loopback {host!r} (bound 127.0.0.0/8 or ::1 only; "
            "pass --allow-remote / allow_remote=True to expose the bus)"
        )
    return host


def parse_channel(channel: str | None, *, allow_remote: bool = False) -> tuple[str, int]:
    """Split a channel string ``"HOST:PORT"`` / ``"HOST"`` / None into (host, publish port)."""
    if channel is None or channel == "":
        return DEFAULT_HOST, DEFAULT_PORT
    if not isinstance(channel, str):
        raise ValueError(f"channel: expected 'HOST:PORT' such as {DEFAULT_CHANNEL!r}, got {channel!r}")
    text = channel.strip()
    if text.startswith("tcp://"):
        text = text[len("tcp://"):]
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = text, str(DEFAULT_PORT)
    host = host.strip("[]")  # [::1]:29536
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"channel: bad port in {channel!r} (expected 'HOST:PORT' such as {DEFAULT_CHANNEL!r})") from None
    return _normalise_host(host, allow_remote), _check_port(port)


def _endpoint(host: str, port: int) -> str:
    return f"tcp://[{host}]:{port}" if ":" in host else f"tcp://{host}:{port}"


def _channel_string(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


# --------------------------------------------------------------------------- framing


def encode_frame(msg: Message, sender_id: bytes, sent_time_s: float) -> bytes:
    """Serialise *msg* for the transport; raises ValueError for a frame no CAN bus could carry."""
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
    return _HEADER.pack(_MAGIC, _KIND_FRAME, sender_id, flags, dlc, msg.arbitration_id, sent_time_s) + data


@dataclass(frozen=True)
class DecodedFrame:
    """One transport frame: the CAN message, who sent it and when (sender's time.time() [s])."""

    kind: int
    sender_id: bytes
    sent_time_s: float
    message: Message | None
    nonce: bytes = b""


def decode_frame(raw: bytes, *, receive_time_s: float, channel: str, own_id: bytes) -> DecodedFrame:
    """Parse one transport frame; raises ValueError on a malformed one."""
    if len(raw) < _HEADER.size:
        raise ValueError(f"transport frame too short ({len(raw)} bytes)")
    magic, kind, sender, flags, dlc, arb_id, sent = _HEADER.unpack_from(raw)
    if magic != _MAGIC:
        raise ValueError(f"transport frame: bad magic 0x{magic:02X}")
    payload = raw[_HEADER.size:]
    if kind == _KIND_PROBE:
        return DecodedFrame(kind, sender, sent, None, payload)
    if kind != _KIND_FRAME:
        raise ValueError(f"transport frame: unknown kind {kind}")
    msg = Message(
        timestamp=receive_time_s,
        arbitration_id=arb_id,
        is_extended_id=bool(flags & _F_EXT),
        is_remote_frame=bool(flags & _F_RTR),
        is_error_frame=bool(flags & _F_ERR),
        is_fd=bool(flags & _F_FD),
        bitrate_switch=bool(flags & _F_BRS),
        error_state_indicator=bool(flags & _F_ESI),
        dlc=dlc,
        data=payload,
        channel=channel,
        is_rx=sender != own_id,
        check=False,
    )
    return DecodedFrame(kind, sender, sent, msg)


# --------------------------------------------------------------------------- the bus


class RideblendBus(BusABC):
    """python-can interface on the loopback broker (``interface="rideblend"``).

    :param channel: ``"HOST:PORT"`` of a running broker (default :data:`DEFAULT_CHANNEL`).
    :param can_filters: python-can filters, applied in software by BusABC.
    :param receive_own_messages: also receive the frames this bus sent (``is_rx=False``).
    :param connect_timeout: seconds to wait for the broker to answer the hello.
    :param allow_remote: allow a non-loopback broker host.
    :param fd: declare the bus CAN FD (frames up to 64 bytes pass either way).
    :raises CanInitializationError: no broker answered within *connect_timeout*.

    :param timestamps: ``"bus"`` (default): a received frame's timestamp is the time it was put on
        the bus (the sender's ``time.time()``), so every receiver — a logger above all — sees the
        same time for it, as hardware receive timestamps on a real bus would; a busy or low-priority
        logger then cannot distort the latencies measured from its log. ``"receive"``: the
        receiver's ``time.time()`` when the frame was taken off the socket.

    The sender's ``time.time()`` at send is also kept in :attr:`last_sent_time_s` for the latest
    received frame (one-way latency).
    ``send`` is thread-safe (periodic tasks may send concurrently); receive from one thread.
    """

    def __init__(
        self,
        channel: str | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT_S,
        allow_remote: bool = False,
        fd: bool = False,
        timestamps: str = "bus",
        **kwargs: Any,
    ) -> None:
        if timestamps not in ("bus", "receive"):
            raise CanInitializationError(f"timestamps: expected 'bus' or 'receive', got {timestamps!r}")
        self._bus_timestamps = timestamps == "bus"
        host, port = parse_channel(channel, allow_remote=allow_remote)
        self.channel = _channel_string(host, port)
        self.channel_info = f"rideblend bus {self.channel} (pub {_endpoint(host, port)}, sub {_endpoint(host, port + 1)})"
        self._receive_own = bool(receive_own_messages)
        self._id = os.urandom(8)
        self._pending: collections.deque[Message] = collections.deque()
        self._send_lock = threading.Lock()
        self._recv_lock = threading.RLock()
        self._bad_frames = 0
        self._last_bad_log_s = -1e9
        self.last_sent_time_s: float | None = None
        if fd:
            self._can_protocol = CanProtocol.CAN_FD
        self._ctx = zmq.Context(io_threads=1)
        try:
            self._pub = self._ctx.socket(zmq.PUB)
            self._sub = self._ctx.socket(zmq.SUB)
            for sock in (self._pub, self._sub):
                sock.setsockopt(zmq.LINGER, 0)
                sock.setsockopt(zmq.SNDHWM, HWM_MSGS)
                sock.setsockopt(zmq.RCVHWM, HWM_MSGS)
                # IMMEDIATE: queue only on a completed connection; libzmq sets TCP_NODELAY itself.
                sock.setsockopt(zmq.IMMEDIATE, 1)
            self._sub.setsockopt(zmq.SUBSCRIBE, b"")
            self._sub.connect(_endpoint(host, port + 1))
            self._pub.connect(_endpoint(host, port))
            self._poller = zmq.Poller()
            self._poller.register(self._sub, zmq.POLLIN)
            if not self._round_trip(connect_timeout):
                raise CanInitializationError(
                    f"no rideblend bus at {self.channel} — start one with `rideblend bus"
                    + (f" --port {port}" if port != DEFAULT_PORT else "")
                    + "`"
                )
        except BaseException:
            self._close_sockets()
            raise
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- probes: hello on connect, flush marker before shutdown

    def _round_trip(self, timeout_s: float) -> bool:
        """Send probes until one comes back through the broker; True if one did in time.

        A probe back on our own SUB proves both directions are attached at the broker, so
        nothing sent before it is still queued here and nothing sent after it is lost.
        Frames from other senders seen meanwhile are kept for recv().
        """
        nonce = os.urandom(8)
        probe = _HEADER.pack(_MAGIC, _KIND_PROBE, self._id, 0, 0, 0, time.time()) + nonce
        deadline = time.monotonic() + timeout_s
        next_probe = time.monotonic()
        with self._recv_lock:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    return False
                if now >= next_probe:
                    with self._send_lock:
                        self._pub.send(probe, zmq.NOBLOCK)
                    next_probe = now + _HELLO_PERIOD_S
                wait_ms = max(0, int(1000 * (min(deadline, next_probe) - now)) + 1)
                if not self._sub.poll(wait_ms, zmq.POLLIN):
                    continue
                while True:
                    try:
                        raw = self._sub.recv(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    frame = self._decode(raw)
                    if frame is None:
                        continue
                    if frame.kind == _KIND_PROBE:
                        if frame.sender_id == self._id and frame.nonce == nonce:
                            return True
                    elif frame.message is not None and self._wanted(frame):
                        if self._bus_timestamps:
                            frame.message.timestamp = frame.sent_time_s
                        self._pending.append(frame.message)

    def _decode(self, raw: bytes) -> DecodedFrame | None:
        try:
            return decode_frame(raw, receive_time_s=time.time(), channel=self.channel, own_id=self._id)
        except ValueError as exc:
            self._bad_frames += 1
            now = time.monotonic()
            if now - self._last_bad_log_s > 1.0:  # rate-limited: a flood must not flood the log
                self._last_bad_log_s = now
                log.warning("%s: dropped malformed transport frame (%s); %d so far", self.channel, exc, self._bad_frames)
            return None

    def _wanted(self, frame: DecodedFrame) -> bool:
        return self._receive_own or frame.sender_id != self._id

    # -- python-can API

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Publish *msg* to every bus on the broker (never blocks: queues up to HWM_MSGS)."""
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel}: bus is shut down")
        raw = encode_frame(msg, self._id, time.time())
        with self._send_lock:
            try:
                self._pub.send(raw, zmq.NOBLOCK)
            except zmq.Again:
                raise CanOperationError(f"{self.channel}: transmit queue full ({HWM_MSGS} frames)") from None
            except zmq.ZMQError as exc:
                raise CanOperationError(f"{self.channel}: send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        with self._recv_lock:
            if self._pending:
                return self._pending.popleft(), False
            deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
            while True:
                try:
                    raw = self._sub.recv(zmq.NOBLOCK)
                except zmq.Again:
                    if deadline is None:
                        wait_ms = -1
                    else:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            return None, False
                        wait_ms = int(left * 1000) + 1  # round up: never return before the timeout
                    try:
                        events = dict(self._poller.poll(wait_ms))
                    except zmq.ZMQError as exc:
                        raise CanOperationError(f"{self.channel}: receive failed: {exc}") from exc
                    if self._sub not in events and deadline is not None and time.monotonic() >= deadline:
                        return None, False
                    continue
                if not self._receive_own and raw[_SENDER] == self._id and raw[1] == _KIND_FRAME:
                    continue  # our own frame back from the broker: drop it before building a Message
                frame = self._decode(raw)
                if frame is None or frame.kind != _KIND_FRAME or not self._wanted(frame):
                    continue
                self.last_sent_time_s = frame.sent_time_s
                if self._bus_timestamps:
                    frame.message.timestamp = frame.sent_time_s
                return frame.message, False

    def flush_tx_buffer(self, timeout: float = DEFAULT_FLUSH_TIMEOUT_S) -> None:
        """Wait until every frame sent so far has passed the broker (bounded by *timeout* [s])."""
        if not self._round_trip(timeout):
            log.warning("%s: flush: broker did not answer within %.3f s", self.channel, timeout)

    def shutdown(self) -> None:
        """Stop periodic tasks, let sent frames clear the broker, close the sockets."""
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            # LINGER is 0 (a dead broker must not hang the exit), so drain explicitly first.
            self._round_trip(DEFAULT_FLUSH_TIMEOUT_S)
        except zmq.ZMQError:
            pass
        finally:
            self._close_sockets()

    def _close_sockets(self) -> None:
        for name in ("_pub", "_sub"):
            sock = getattr(self, name, None)
            if sock is not None:
                sock.close(linger=0)
        self._ctx.term()

    @property
    def state(self) -> BusState:
        """ACTIVE while open (the broker answered the hello), ERROR after shutdown."""
        return BusState.ERROR if self._is_shutdown else BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state != BusState.ACTIVE:
            raise NotImplementedError(f"{self.channel}: a virtual bus is always ACTIVE (asked {new_state.name})")

    @staticmethod
    def _detect_available_configs() -> Sequence[can.typechecking.AutoDetectedConfig]:
        """The default channel, if a broker listens there (a 50 ms TCP probe, nothing sent)."""
        try:
            with socket.create_connection((DEFAULT_HOST, DEFAULT_PORT + 1), timeout=0.05):
                pass
        except OSError:
            return []
        return [{"interface": "rideblend", "channel": DEFAULT_CHANNEL}]


# --------------------------------------------------------------------------- the broker


class Broker:
    """The XSUB/XPUB proxy in a background thread (forwarding runs in C, without the GIL).

    ``port=0`` picks a free adjacent pair (publish N, subscribe N+1). Use :meth:`start` /
    :meth:`close`, or ``with Broker(...) as b:``. :attr:`channel` is the channel string.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False) -> None:
        self.host = _normalise_host(host, allow_remote)
        self.port = _check_port(port, allow_zero=True)
        self._ctx: zmq.Context | None = None
        self._thread: threading.Thread | None = None
        self._control_ep = f"inproc://rideblend-broker-{os.urandom(6).hex()}"
        self._error: BaseException | None = None

    @property
    def channel(self) -> str:
        return _channel_string(self.host, self.port)

    @property
    def pub_endpoint(self) -> str:
        """Where buses publish (the broker's XSUB)."""
        return _endpoint(self.host, self.port)

    @property
    def sub_endpoint(self) -> str:
        """Where buses subscribe (the broker's XPUB)."""
        return _endpoint(self.host, self.port + 1)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Broker:
        if self._thread is not None:
            raise RuntimeError("broker already started")
        self._ctx = zmq.Context(io_threads=1)
        ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(ready,), name=f"rideblend-broker-{self.port}", daemon=True)
        self._thread.start()
        ready.wait()
        if self._error is not None:
            self._thread.join()
            self._ctx.term()
            raise self._error
        log.info("rideblend bus broker on %s", self.channel)
        return self

    def _bind_pair(self, xsub: zmq.Socket, xpub: zmq.Socket) -> None:
        if self.port != 0:
            xsub.bind(self.pub_endpoint)
            try:
                xpub.bind(self.sub_endpoint)
            except zmq.ZMQError:
                xsub.unbind(self.pub_endpoint)
                raise
            return
        wildcard = _endpoint(self.host, 0)[: -len("0")] + "*"
        last: zmq.ZMQError = zmq.ZMQError(zmq.EADDRINUSE)
        for _ in range(50):  # a random free port whose neighbour is free too
            xsub.bind(wildcard)
            bound = xsub.getsockopt_string(zmq.LAST_ENDPOINT)
            port = int(bound.rsplit(":", 1)[1])
            try:
                if port >= 65535:
                    raise zmq.ZMQError(zmq.EADDRINUSE)
                xpub.bind(_endpoint(self.host, port + 1))
            except zmq.ZMQError as exc:
                last = exc
                xsub.unbind(bound)
                continue
            self.port = port
            return
        raise last

    def _serve(self, ready: threading.Event) -> None:
        assert self._ctx is not None
        xsub = self._ctx.socket(zmq.XSUB)
        xpub = self._ctx.socket(zmq.XPUB)
        control = self._ctx.socket(zmq.PAIR)
        try:
            for sock in (xsub, xpub, control):
                sock.setsockopt(zmq.LINGER, 0)
            for sock in (xsub, xpub):
                sock.setsockopt(zmq.SNDHWM, HWM_MSGS)
                sock.setsockopt(zmq.RCVHWM, HWM_MSGS)
            self._bind_pair(xsub, xpub)
            control.bind(self._control_ep)
        except zmq.ZMQError as exc:
            port_text = f"{self.port}/{self.port + 1}" if self.port else "a free port pair"
            self._error = BrokerBindError(exc.errno, f"cannot bind rideblend bus on {self.host} {port_text}: {exc.strerror}")
        except BaseException as exc:  # surfaced to start()'s caller
            self._error = exc
        if self._error is not None:
            for sock in (xsub, xpub, control):
                sock.close(linger=0)
            ready.set()
            return
        ready.set()
        try:
            zmq.proxy_steerable(xsub, xpub, None, control)
        except zmq.ZMQError as exc:
            if exc.errno != zmq.ETERM:
                log.error("rideblend bus broker on %s stopped: %s", self.channel, exc)
        finally:
            for sock in (xsub, xpub, control):
                sock.close(linger=0)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the proxy and release both ports."""
        if self._thread is None or self._ctx is None:
            return
        if self._thread.is_alive():
            ctl = self._ctx.socket(zmq.PAIR)
            ctl.setsockopt(zmq.LINGER, 0)
            ctl.connect(self._control_ep)
            ctl.send(b"TERMINATE")
            self._thread.join(timeout_s)
            ctl.close(linger=0)
        self._ctx.term()
        self._thread = None
        self._ctx = None

    def __enter__(self) -> Broker:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_broker(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False) -> Broker:
    """Start a broker in a background thread; returns the started :class:`Broker` (``.channel``,
    ``.port``, ``.close()``, usable as a context manager). ``port=0``: any free pair.
    """
    return Broker(host, port, allow_remote=allow_remote).start()

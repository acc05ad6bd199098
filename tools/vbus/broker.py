"""The broker: the TCP hub that every bus on a channel talks through.

Each bus holds one TCP connection to the broker's port and sends its frames on it as stream
records (:mod:`rideblend_vbus.framing`). A forwarding loop (:meth:`Broker._forward`) in a
background thread of the process that owns the :class:`Broker` reads every connection and sends
every record it reads to every connection, the sender's own included (its echo), and in addition

* **echoes** a bus's own CAN frames back to it only if its probes ask for that (a bus that
  receives its own messages, python-can's ``receive_own_messages``): the others would only wake
  to drop them. Probes always come back to their sender;
* **stamps** every CAN frame with its own ``time.time()`` as it forwards it (never earlier than
  the frame before: the stamps are non-decreasing). The broker is the wire: frames pass it one at
  a time, so, as on a real bus that serialises frames, every log is in time order whatever the
  senders' clocks or the order their frames arrived in;
* sends a **heartbeat** every :data:`HEARTBEAT_PERIOD_S`, so a bus notices a dead or stopped
  broker (:attr:`rideblend_vbus.RideblendBus.state`);
* **drops stale frames after its own stall**: once the broker itself was stopped or not scheduled
  for longer than ``max_frame_age_s`` (default :data:`MAX_FRAME_AGE_S`), a CAN frame whose sender
  time (the header's time field as the sender wrote it, before the broker restamps it) is more than
  that behind the broker's ``time.time()`` at the end of the stall is not forwarded but counted
  (:attr:`Broker.frames_dropped_stale`): frames held while the broker was stopped (SIGSTOP) would
  otherwise leave it restamped as fresh. A broker that is merely busy (a flood) forwards everything,
  late but whole, so a logger loses nothing; one that is behind *and* stalls cannot tell its backlog
  from frames held through a stop, and drops (and counts) what the stall made older than the bound.
  The sender's clock and the broker's are the same on loopback; with ``allow_remote`` they are two
  machines' clocks, which must agree to well within the bound (NTP: milliseconds);
* **queues** for a reader that is behind up to :data:`rideblend_vbus.channel.QUEUE_BYTES` per
  connection (2**20 classic frames, a minute of HIL traffic nine times over); what a reader further
  behind than that would get is dropped and counted (:attr:`Broker.frames_dropped_queue_full`),
  never blocking the other buses;
* closes a connection whose stream lost its framing (a record length no bus sends), counted in
  :attr:`Broker.connections_closed_malformed`;
* serves at most :data:`MAX_CONNECTIONS` connections at once (which caps its queues' memory); at
  the limit a new one replaces the oldest that has sent nothing for a second since it was accepted
  (:attr:`Broker.connections_closed_silent`), else it is closed on accept
  (:attr:`Broker.connections_refused`). A peer that speaks the protocol can still hold slots.

Why plain sockets and not a message library: on this 2-core machine a hop through ZeroMQ's I/O threads
(the previous transport) cost ~4x a plain socket's (round trip through the broker 440 us against
~150 us), and a lockstep HIL step is that round trip (README, The bus).

The port binds loopback only unless ``allow_remote``. On a loopback host the broker also listens
on the channel's abstract Unix socket (:func:`rideblend_vbus.channel.local_address`), where the
buses on this machine connect; both kinds of connection are one bus to it. ``rideblend bus`` runs one in the
foreground; :func:`start_broker` starts one in a thread of the calling process.
"""
from __future__ import annotations

import errno
import logging
import os
import selectors
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from mypy_extensions import mypyc_attr

from .channel import DEFAULT_HOST, DEFAULT_PORT, QUEUE_BYTES, channel_string, check_port, local_address, normalise_host
from .framing import (READ_BYTES, RecordReader, drain_backlog, encode_heartbeat, is_kind_frame, pack_records, probe_echo,
                      restamp, time_of)
from .ratelimit import LogGate

__all__ = ["HEARTBEAT_PERIOD_S", "MAX_CONNECTIONS", "MAX_FRAME_AGE_S", "Broker", "BrokerBindError", "start_broker"]

log = logging.getLogger(__name__)

#: The broker's heartbeat period [s]; a bus that hears nothing for its ``silence_timeout``
#: (default 1 s, five periods) reports the broker lost.
HEARTBEAT_PERIOD_S = 0.2
#: How long the broker stops accepting after an accept failed for want of resources (descriptors,
#: memory): the listener stays readable, and accepting again at once would be a busy loop.
_ACCEPT_PAUSE_S = 0.5
#: Oldest sender time [s] a frame may have when the broker forwards it: 100 ms, the longest
#: receive timeout any node on the bus has (the controller's and the inverters' request, IMU and
#: status timeouts are 10..100 ms): a frame older than that is one every receiver would already
#: have given up waiting for, so forwarding it can only make a dead or stalled sender look alive.
#: Well above the one-way latency under load (a few ms; HIL p99 below 10 ms beside two CPU-bound
#: processes), so a live sender never loses a frame to it.
MAX_FRAME_AGE_S = 0.1
#: Connections the broker serves at once (:class:`Broker` ``max_connections``): a HIL run holds five
#: (a campaign's HIL points have a broker each). Each may queue QUEUE_BYTES for a slow reader, so
#: this caps the broker's queues at 128 x 52 MB. At the limit, a new connection takes the place of
#: the oldest one that has sent nothing for _SILENT_GRACE_S since it was accepted (no bus is silent:
#: it sends its hello at once), else it is closed at once; both are counted.
MAX_CONNECTIONS = 128
#: How long a connection may have sent nothing before a new one may take its place at the limit [s].
_SILENT_GRACE_S = 1.0
#: Connections accepted per listener and turn of the loop: a connect flood must not starve the
#: forwarding (the listener is level-triggered: the rest are accepted on the next turns).
_ACCEPTS_PER_TURN = 16
_EVENT_READ = selectors.EVENT_READ
_EVENT_RW = selectors.EVENT_READ | selectors.EVENT_WRITE


@mypyc_attr(native_class=False)  # compiled methods on a regular Python class (its base is one)
class BrokerBindError(OSError):
    """The broker could not bind its port (in use, or bad host)."""


class _Conn:
    """One bus's connection: its socket, its reader and what waits to be written to it."""

    __slots__ = ("sock", "reader", "out", "echo", "accepted_ns", "heard")

    def __init__(self, sock: socket.socket, accepted_ns: int) -> None:
        self.sock = sock
        self.accepted_ns = accepted_ns
        self.heard = False  # it has sent a record (every bus sends its hello probe at once)
        self.echo = True  # send its own CAN frames back to it (its probes say otherwise)
        self.reader = RecordReader()
        # bytes not yet written, oldest first (one buffer: linear to drain); registered for
        # EVENT_WRITE exactly while it is not empty
        self.out = bytearray()


@mypyc_attr(native_class=False)  # compiled methods on a regular Python class: tests wrap a method to inject a fault
class Broker:
    """The TCP hub in a background thread: forwards, stamps frames, sends heartbeats.

    ``port=0`` picks a free port. Use :meth:`start` / :meth:`close`, or ``with Broker(...) as b:``.
    :attr:`channel` is the channel string. ``max_frame_age_s``: frames older than this by their
    sender time are dropped after a stall of the broker (module docstring; > 0, finite; None:
    never). ``max_connections``: connections served at once (:data:`MAX_CONNECTIONS`; one more
    replaces the oldest silent one, :attr:`connections_closed_silent`, or is closed on accept,
    :attr:`connections_refused`). ``clock_s``: the broker's ``time.time()``, ``monotonic_ns``: its monotonic
    clock [ns] (both for tests: a stall is a jump of both).
    """

    # Any: host, the age bound and the limit are validated below (a ValueError naming each, where compiled
    # code would raise a TypeError)
    def __init__(self, host: Any = DEFAULT_HOST, port: Any = DEFAULT_PORT, *, allow_remote: Any = False,
                 max_frame_age_s: Any = MAX_FRAME_AGE_S, max_connections: Any = MAX_CONNECTIONS,
                 clock_s: Callable[[], float] = time.time, monotonic_ns: Callable[[], int] = time.monotonic_ns) -> None:
        # (float(): a numpy float compares to a numpy bool, which compiled code does not take for a bool)
        if max_frame_age_s is not None and not (isinstance(max_frame_age_s, (int, float))
                                                and 0 < float(max_frame_age_s) < float("inf")):
            raise ValueError(f"max_frame_age_s: must be a finite number of seconds > 0 (or None), got {max_frame_age_s!r}")
        if isinstance(max_connections, bool) or not isinstance(max_connections, int) or max_connections < 1:
            raise ValueError(f"max_connections: must be an integer >= 1, got {max_connections!r}")
        self.max_connections = max_connections
        self.host = normalise_host(host, allow_remote, opt_in="allow_remote=True binds it, exposing the bus to other machines")
        self.port = check_port(port, allow_zero=True)
        self.max_frame_age_s = max_frame_age_s
        self._clock_s = clock_s
        self._monotonic_ns = monotonic_ns
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._local: socket.socket | None = None  # the abstract Unix socket, where there is one
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._error: BaseException | None = None
        self._id = os.urandom(8)
        #: frames forwarded so far (CAN frames only, not probes)
        self.frames_forwarded = 0
        #: CAN frames not forwarded because their sender time was older than max_frame_age_s
        self.frames_dropped_stale = 0
        #: frames not queued for a reader already QUEUE_BYTES behind (counted once per reader)
        self.frames_dropped_queue_full = 0
        #: connections closed because their stream lost its framing
        self.connections_closed_malformed = 0
        #: connections closed on accept because max_connections were already served
        self.connections_refused = 0
        #: connections closed at the limit to make room, having sent nothing since accepted
        self.connections_closed_silent = 0
        self._refuse_log = LogGate()
        self._stale_log = LogGate()
        self._full_log = LogGate()
        self._accept_log = LogGate()

    @property
    def channel(self) -> str:
        return channel_string(self.host, self.port)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Broker:
        if self._thread is not None:
            raise RuntimeError("broker already started")
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        try:
            # SO_REUSEADDR (create_server's default on POSIX): a port just released rebinds at once,
            # while a second broker on a port in use still fails (no SO_REUSEPORT)
            self._listener = socket.create_server((self.host, self.port), family=family, backlog=64)
        except OSError as exc:
            port_text = str(self.port) if self.port else "a free port"
            raise BrokerBindError(exc.errno or errno.EADDRINUSE,
                                  f"cannot bind rideblend bus on {self.host} {port_text}: {exc.strerror or exc}") from None
        self._listener.setblocking(False)
        self.port = self._listener.getsockname()[1]
        self._local = None
        name = local_address(self.host, self.port)
        if name is not None:
            local = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                local.bind(name)
                local.listen(64)
                local.setblocking(False)
                self._local = local
            except OSError as exc:
                # buses on this machine try this name first: held by another process, it would take
                # them (no permissions guard an abstract name), so refuse to start rather than serve TCP only
                local.close()
                self._listener.close()
                self._listener = None
                raise BrokerBindError(exc.errno or errno.EADDRINUSE,
                                      f"cannot bind rideblend bus on {self.host} {self.port}: its local socket "
                                      f"{name[1:]!r} is held by another process ({exc.strerror or exc})") from None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._thread = threading.Thread(target=self._serve, name=f"rideblend-broker-{self.port}", daemon=True)
        self._thread.start()
        log.info("rideblend bus broker on %s", self.channel)
        return self

    def _serve(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        conns: dict[int, _Conn] = {}
        sel = selectors.DefaultSelector()
        try:
            sel.register(self._listener, _EVENT_READ)
            if self._local is not None:
                sel.register(self._local, _EVENT_READ)
            sel.register(self._wake_r, _EVENT_READ)
            self._forward(sel, conns)
        except BaseException as exc:  # a bug: the thread ends, and the bus CLI reports the dead broker
            self._error = exc
            log.error("rideblend bus broker on %s stopped: %r", self.channel, exc)
        finally:
            for conn in conns.values():
                conn.sock.close()
            sel.close()
            self._listener.close()
            if self._local is not None:
                self._local.close()
            self._wake_r.close()

    def _forward(self, sel: selectors.BaseSelector, conns: dict[int, _Conn]) -> None:
        """Forward until woken by :meth:`close`: records from every connection to every connection
        (CAN frames stamped), a heartbeat every HEARTBEAT_PERIOD_S (absolute deadlines on the
        monotonic clock)."""
        listeners = tuple(sock for sock in (self._listener, self._local) if sock is not None)
        wake = self._wake_r
        period_ns = round(HEARTBEAT_PERIOD_S * 1e9)
        next_beat_ns = self._monotonic_ns()
        last_stamp = 0.0
        clock_s = self._clock_s
        bound = self.max_frame_age_s
        max_age = 0.0 if bound is None else float(bound)  # (used only with a bound: bound_ns not None)
        bound_ns = None if bound is None else int(max_age * 1e9)
        # Frames are judged by age only after the broker itself stalled (stopped, or not scheduled) for
        # longer than the bound: what it then holds is a backlog from before the stall, which it must not
        # stamp as fresh. A broker that is merely busy (a flood) forwards everything, late but whole, so
        # a logger loses nothing.
        stale_before_s = float("-inf")
        t_prev = self._monotonic_ns()
        paused_until_ns = 0  # accepting paused until then (out of descriptors)
        while True:
            now_ns = self._monotonic_ns()
            if bound_ns is not None and now_ns - t_prev > bound_ns:
                stale_before_s = clock_s() - max_age  # stopped outside the wait (between two turns)
            if now_ns >= next_beat_ns:
                self._broadcast(sel, conns, pack_records([encode_heartbeat(self._id, max(clock_s(), last_stamp))]), 0)
                # a deadline already past (the process was stopped) is skipped, not caught up
                next_beat_ns += period_ns * max(1, (now_ns - next_beat_ns) // period_ns + 1)
            if paused_until_ns and now_ns >= paused_until_ns:
                paused_until_ns = 0
                for listener in listeners:
                    sel.register(listener, _EVENT_READ)
            wait_s = max(0, next_beat_ns - now_ns) * 1e-9
            events = sel.select(wait_s)
            t_woke = self._monotonic_ns()
            # a wait longer than the bound may have been a stop (an idle wait can be 200 ms): marking it
            # drops only frames already older than the bound by their sender time, which no sender
            # can have handed to a broker that was really waiting for them
            if bound_ns is not None and t_woke - now_ns > bound_ns:
                stale_before_s = clock_s() - max_age
            t_prev = t_woke
            for key, mask in events:
                sock = key.fileobj
                if sock is wake:
                    return
                if sock in listeners:
                    if not self._accept(sel, conns, sock) and not paused_until_ns:  # type: ignore[arg-type]
                        paused_until_ns = self._monotonic_ns() + round(_ACCEPT_PAUSE_S * 1e9)
                        for listener in listeners:
                            sel.unregister(listener)
                    continue
                conn = conns.get(sock.fileno())  # type: ignore[union-attr]
                if conn is None:
                    continue
                if mask & selectors.EVENT_WRITE and not self._write(sel, conns, conn):
                    continue
                if not mask & _EVENT_READ:
                    continue
                try:
                    # at most READ_BYTES per turn: one flooding sender cannot starve the others or the
                    # heartbeat (the selector is level-triggered: the rest is read on the next turn)
                    data = conn.sock.recv(READ_BYTES)
                except BlockingIOError:
                    continue
                except OSError:  # the peer is gone
                    data = b""
                if not data:
                    self._drop(sel, conns, conn)
                    continue
                conn.heard = True
                try:
                    records = conn.reader.feed(data)
                except ValueError as exc:
                    self.connections_closed_malformed += 1
                    log.warning("rideblend bus broker on %s: closed a connection whose stream lost its framing (%s)",
                                self.channel, exc)
                    self._drop(sel, conns, conn)
                    continue
                out = []
                probes = []  # what goes back to a sender that wants no echo of its frames
                for raw in records:
                    echo = probe_echo(raw)
                    if echo is not None:
                        conn.echo = echo
                        probes.append(raw)
                    elif is_kind_frame(raw):
                        now_s = clock_s()
                        if bound_ns is not None:
                            t = self._monotonic_ns()
                            if t - t_prev > bound_ns:
                                stale_before_s = now_s - max_age  # stopped between two frames
                            t_prev = t
                            if time_of(raw) < stale_before_s:
                                self._stale(now_s - time_of(raw))
                                continue
                        last_stamp = max(now_s, last_stamp)
                        raw = restamp(raw, last_stamp)
                        self.frames_forwarded += 1
                    out.append(raw)
                if out:
                    # what one read brought (a bus's batch among it) leaves as one write to each
                    # connection, so each peer wakes once for it
                    if conn.echo:
                        self._broadcast(sel, conns, pack_records(out), len(out))
                    else:
                        self._broadcast(sel, conns, pack_records(out), len(out), skip=conn)
                        if probes:
                            self._broadcast(sel, conns, pack_records(probes), 0, only=conn)
            # the turn's end: a stop before the next turn is seen there; one inside this turn after its
            # last check (in a write, say) is seen here, not overwritten by the new time
            t_end = self._monotonic_ns()
            if bound_ns is not None and t_end - t_prev > bound_ns:
                stale_before_s = clock_s() - max_age
            t_prev = t_end

    def _accept(self, sel: selectors.BaseSelector, conns: dict[int, _Conn], listener: socket.socket) -> bool:
        """Accept what is waiting (up to _ACCEPTS_PER_TURN); False if an accept failed for want of
        resources (pause accepting)."""
        for _ in range(_ACCEPTS_PER_TURN):
            try:
                sock, _ = listener.accept()
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:  # out of descriptors: refuse for a while, keep serving the others
                if self._accept_log.due():  # rate-limited
                    log.warning("rideblend bus broker on %s: accept failed (%s): not accepting for %.1f s",
                                self.channel, exc, _ACCEPT_PAUSE_S)
                return False
            if len(conns) >= self.max_connections and not self._evict_silent(sel, conns):
                self.connections_refused += 1  # (counted first: whoever sees the close sees the count)
                sock.close()
                if self._refuse_log.due():  # rate-limited: a connect loop must not flood the log
                    log.warning("rideblend bus broker on %s: refused a connection: %d served already (%d refused so far)",
                                self.channel, self.max_connections, self.connections_refused)
                continue
            sock.setblocking(False)
            if sock.family != socket.AF_UNIX:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(sock, self._monotonic_ns())
            conns[sock.fileno()] = conn
            sel.register(sock, _EVENT_READ)
        return True

    def _evict_silent(self, sel: selectors.BaseSelector, conns: dict[int, _Conn]) -> bool:
        """At the limit: close the oldest connection that has sent nothing for _SILENT_GRACE_S since it was
        accepted (True), to make room; False if there is none."""
        oldest_ns = self._monotonic_ns() - round(_SILENT_GRACE_S * 1e9)
        silent = [c for c in conns.values() if not c.heard and c.accepted_ns <= oldest_ns]
        if not silent:
            return False
        self.connections_closed_silent += 1  # (counted first: whoever sees the close sees the count)
        self._drop(sel, conns, min(silent, key=lambda c: c.accepted_ns))
        return True

    def _drop(self, sel: selectors.BaseSelector, conns: dict[int, _Conn], conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd in conns:
            del conns[fd]
            sel.unregister(conn.sock)
        conn.sock.close()

    def _broadcast(self, sel: selectors.BaseSelector, conns: dict[int, _Conn], data: bytes, n_frames: int,
                   skip: _Conn | None = None, only: _Conn | None = None) -> None:
        """*data* (stream records, *n_frames* CAN frames among them) to every connection but *skip*
        (to *only* alone, if given): written now where the connection takes it, queued (up to
        QUEUE_BYTES) where it does not."""
        for conn in (only,) if only is not None else list(conns.values()):
            if conn is skip:
                continue
            if conn.out:
                if len(conn.out) + len(data) > QUEUE_BYTES:
                    self._full(n_frames)
                    continue
                conn.out += data
                continue
            try:
                sent = conn.sock.send(data)
            except BlockingIOError:
                sent = 0
            except OSError:  # the peer is gone
                self._drop(sel, conns, conn)
                continue
            if sent < len(data):
                conn.out += data[sent:]
                sel.modify(conn.sock, _EVENT_RW)

    def _write(self, sel: selectors.BaseSelector, conns: dict[int, _Conn], conn: _Conn) -> bool:
        """Write what is queued for *conn*; False if the connection is gone."""
        try:
            drain_backlog(conn.sock, conn.out)
        except OSError:
            self._drop(sel, conns, conn)
            return False
        if not conn.out:
            sel.modify(conn.sock, _EVENT_READ)
        return True

    def _full(self, n_frames: int) -> None:
        self.frames_dropped_queue_full += n_frames
        if n_frames and self._full_log.due():  # rate-limited: a backlog must not flood the log
            log.warning("rideblend bus broker on %s: a reader is %d bytes behind: frames dropped for it (%d so far)",
                        self.channel, QUEUE_BYTES, self.frames_dropped_queue_full)

    def _stale(self, age_s: float) -> None:
        self.frames_dropped_stale += 1
        if self._stale_log.due():  # rate-limited: a backlog must not flood the log
            log.warning("rideblend bus broker on %s: dropped a frame %.0f ms old by its sender's time (bound %.0f ms; "
                        "%d so far)", self.channel, age_s * 1e3, (self.max_frame_age_s or 0.0) * 1e3, self.frames_dropped_stale)

    def close(self, timeout_s: float | None = 2.0) -> None:
        """Stop the forwarding loop, close every connection and release the port (*timeout_s*: how long to
        wait for the loop's thread; None: as long as it takes)."""
        if self._thread is None:
            return
        assert self._wake_w is not None
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._thread.join(timeout_s)
        self._wake_w.close()
        self._thread = None
        self._wake_w = None

    def __enter__(self) -> Broker:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_broker(host: Any = DEFAULT_HOST, port: Any = DEFAULT_PORT, *, allow_remote: Any = False,
                 max_frame_age_s: Any = MAX_FRAME_AGE_S, max_connections: Any = MAX_CONNECTIONS) -> Broker:
    # (Any: validated by Broker, a ValueError naming each)
    """Start a broker in a background thread; returns the started :class:`Broker` (``.channel``,
    ``.port``, ``.close()``, usable as a context manager). ``port=0``: any free port.
    """
    return Broker(host, port, allow_remote=allow_remote, max_frame_age_s=max_frame_age_s,
                  max_connections=max_connections).start()

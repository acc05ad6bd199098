"""The broker: the ZeroMQ XSUB/XPUB proxy that every bus on a channel talks through.

Buses publish to the broker's XSUB port (``PORT``) and subscribe at its XPUB port (``PORT + 1``);
``zmq.proxy_steerable`` forwards every frame to every subscriber, in C and without the GIL, in a
background thread of the process that owns the :class:`Broker`. Both ports bind loopback only
unless ``allow_remote``. ``rideblend bus`` runs one in the foreground; :func:`start_broker` starts
one in a thread of the calling process.
"""
from __future__ import annotations

import logging
import os
import threading

import zmq

from .channel import DEFAULT_HOST, DEFAULT_PORT, HWM_MSGS, channel_string, check_port, endpoint, normalise_host

__all__ = ["Broker", "BrokerBindError", "start_broker"]

log = logging.getLogger(__name__)


class BrokerBindError(OSError):
    """The broker could not bind its two ports (in use, or bad host)."""


class Broker:
    """The XSUB/XPUB proxy in a background thread (forwarding runs in C, without the GIL).

    ``port=0`` picks a free adjacent pair (publish N, subscribe N+1). Use :meth:`start` /
    :meth:`close`, or ``with Broker(...) as b:``. :attr:`channel` is the channel string.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False) -> None:
        self.host = normalise_host(host, allow_remote)
        self.port = check_port(port, allow_zero=True)
        self._ctx: zmq.Context | None = None
        self._thread: threading.Thread | None = None
        self._control_ep = f"inproc://rideblend-broker-{os.urandom(6).hex()}"
        self._error: BaseException | None = None

    @property
    def channel(self) -> str:
        return channel_string(self.host, self.port)

    @property
    def pub_endpoint(self) -> str:
        """Where buses publish (the broker's XSUB)."""
        return endpoint(self.host, self.port)

    @property
    def sub_endpoint(self) -> str:
        """Where buses subscribe (the broker's XPUB)."""
        return endpoint(self.host, self.port + 1)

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
        wildcard = endpoint(self.host, 0)[: -len("0")] + "*"
        last: zmq.ZMQError = zmq.ZMQError(zmq.EADDRINUSE)
        for _ in range(50):  # a random free port whose neighbour is free too
            xsub.bind(wildcard)
            bound = xsub.getsockopt_string(zmq.LAST_ENDPOINT)
            port = int(bound.rsplit(":", 1)[1])
            try:
                if port >= 65535:
                    raise zmq.ZMQError(zmq.EADDRINUSE)
                xpub.bind(endpoint(self.host, port + 1))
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

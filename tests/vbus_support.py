"""Shared helpers of the virtual-bus tests (no tests here): the broker in a subprocess, a raw peer.

:class:`BrokerProcess` runs ``python -m rideblend.bus`` (the ``rideblend bus`` command) as a child
process, for tests that want the broker apart from the test process; :func:`start_broker_process`
is the subprocess form of :func:`rideblend_vbus.start_broker`, with the same host check.
:class:`RawPeer` is a node on the broker below python-can: it sends any transport frame (an
intruder's, a sender with a wrong clock) and reads every one, as the wire carries them.
"""
from __future__ import annotations

import os
import queue
import select
import socket
import subprocess
import sys
import threading

from rideblend_vbus import DEFAULT_HOST, DEFAULT_PORT, BrokerBindError
from rideblend_vbus.channel import normalise_host
from rideblend_vbus.framing import RecordReader, pack_records


class BrokerProcess:
    """``rideblend bus`` in a subprocess (for HIL runs that want the broker apart)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False,
                 start_timeout_s: float = 10.0, extra_args: tuple[str, ...] = ()) -> None:
        cmd = [sys.executable, "-m", "rideblend.bus", "--host", host, "--port", str(port), *extra_args]
        if allow_remote:
            cmd.append("--allow-remote")
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(ln) for ln in self._proc.stdout], daemon=True).start()  # type: ignore[union-attr]
        try:
            first = lines.get(timeout=start_timeout_s)
        except queue.Empty:
            self.close()
            raise BrokerBindError(f"rideblend bus subprocess printed nothing in {start_timeout_s} s") from None
        if "channel " not in first:
            self.close()
            err = self._proc.stderr.read().strip() if self._proc.stderr else ""  # type: ignore[union-attr]
            raise BrokerBindError(f"rideblend bus subprocess failed: {err or first.strip()}")
        self.channel = first.split("channel ", 1)[1].split()[0]
        self.host, port_text = self.channel.rsplit(":", 1)
        self.port = int(port_text)

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self, timeout_s: float = 5.0) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdout, self._proc.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> BrokerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_broker_process(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                         allow_remote: bool = False) -> BrokerProcess:
    """Start a broker in a subprocess; returns a handle with ``.channel``, ``.port``, ``.close()``,
    usable as a context manager. ``port=0``: any free pair.
    """
    normalise_host(host, allow_remote)  # fail here with the same error as the thread form
    return BrokerProcess(host, port, allow_remote=allow_remote)


class RawPeer:
    """A raw TCP connection to a broker: :meth:`send` any transport frames, :meth:`recv` every one."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=5.0)
        self._reader = RecordReader()
        self._rx: list[bytes] = []

    def send(self, *raws: bytes) -> None:
        self.sock.sendall(pack_records(list(raws)))

    def send_bytes(self, data: bytes) -> None:
        """Bytes as they are, records or not (a peer whose stream lost its framing)."""
        self.sock.sendall(data)

    def recv(self, timeout_s: float) -> bytes | None:
        """The next transport frame the broker forwards, or None after *timeout_s*."""
        if not self._rx and select.select([self.sock], [], [], timeout_s)[0]:
            data = self.sock.recv(1 << 16)
            if data:
                self._rx.extend(self._reader.feed(data))
        return self._rx.pop(0) if self._rx else None

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RawPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

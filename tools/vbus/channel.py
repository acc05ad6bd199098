"""Where a rideblend bus lives: channel strings, the loopback rule and the queue depths.

A channel string is ``"HOST:PORT"`` (``"127.0.0.1:29536"``, ``"[::1]:29536"``, an optional
``tcp://`` prefix), or ``"HOST"`` for :data:`DEFAULT_PORT`. ``PORT`` is the broker's TCP port:
each bus holds one connection to it, and sends and receives on it. A broker on a loopback host
also listens on a Linux abstract Unix socket named after its channel (:func:`local_address`), and a
bus on the same machine connects there instead: the same records without the TCP stack (a round
trip through the broker ~35 % shorter here).

Hosts must be loopback (127.0.0.0/8, ``::1``, ``localhost``) unless the caller passes
``allow_remote``; anything else raises :class:`NonLoopbackHostError`. :data:`HWM_MSGS` is the
queue depth both ends (bus and broker) keep per connection, in frames (:data:`QUEUE_BYTES`).
"""
from __future__ import annotations

import ipaddress
import socket
import sys

__all__ = [
    "DEFAULT_CHANNEL", "DEFAULT_HOST", "DEFAULT_PORT", "HWM_MSGS", "QUEUE_BYTES", "NonLoopbackHostError",
    "channel_string", "check_port", "local_address", "normalise_host", "parse_channel",
]

#: Broker host when a channel string names none.
DEFAULT_HOST = "127.0.0.1"
#: The broker's TCP port.
DEFAULT_PORT = 29536
#: Default channel string.
DEFAULT_CHANNEL = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: Queue depth per connection [frames]. A minute of the full HIL traffic (1880 frames/s, see
#: `rideblend busload`: 113 000 frames) must fit without a drop (beyond it the broker drops what a
#: reader that far behind would get, and counts it); 2**20 leaves a factor of nine and costs memory
#: only while a reader really is behind.
HWM_MSGS = 1 << 20
#: :data:`HWM_MSGS` in bytes of stream records: a classic frame's record is 50 bytes (2 of length,
#: 40 of header, 8 of data), so 2**20 of them.
QUEUE_BYTES = HWM_MSGS * 50


class NonLoopbackHostError(ValueError):
    """A broker or bus was asked to use a host that is not loopback, without allow_remote."""


def check_port(port: int, *, allow_zero: bool = False) -> int:
    """Return *port* if it is a valid TCP port (0, "any free one", only with ``allow_zero``)."""
    lo = 0 if allow_zero else 1
    if not isinstance(port, int) or isinstance(port, bool) or not lo <= port <= 65535:
        raise ValueError(f"port: must be an integer in {lo}..65535, got {port!r}")
    return port


#: How a bus (a client) opts in to a broker on another machine: its keyword, and how python-can's
#: command lines (rideblend's and can.logger's) pass it.
CLIENT_OPT_IN = "allow_remote=True reaches a bus on another machine: --bus-kwargs allow_remote=True on a command line"


def normalise_host(host: str, allow_remote: bool, *, opt_in: str = CLIENT_OPT_IN) -> str:
    """Return an IP literal for *host*; refuse non-loopback unless *allow_remote*. *opt_in* says, in
    the error, how the caller's user allows it (``rideblend bus``: its --allow-remote flag)."""
    if host in ("localhost", ""):
        return DEFAULT_HOST
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        if not allow_remote:
            raise NonLoopbackHostError(f"host: {host!r} is not a loopback IP address (use 127.0.0.1; {opt_in})") from None
        return host
    if not addr.is_loopback and not allow_remote:
        raise NonLoopbackHostError(f"host: refusing non-loopback {host!r} (bound 127.0.0.0/8 or ::1 only; {opt_in})")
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
    return normalise_host(host, allow_remote), check_port(port)


def channel_string(host: str, port: int) -> str:
    """The channel string for *host* and publish *port* (IPv6 hosts in brackets)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def local_address(host: str, port: int) -> str | None:
    """The abstract Unix socket of the broker on loopback *host* and *port* (a name no file
    holds, gone with its process), or None where there is none (a host that is not a loopback IP
    literal, or not Linux)."""
    if not sys.platform.startswith("linux") or not hasattr(socket, "AF_UNIX"):
        return None
    try:
        if not ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        return None
    return "\0rideblend-bus/" + channel_string(host, port)

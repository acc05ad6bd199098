"""Which CAN bus a node opens: python-can's own configuration, or the flags, and nothing else.

Every process of the system (controller, plant, recorder, live dump, HIL) opens its bus here, so
they all resolve ``-i/--interface`` and ``-c/--channel`` the way python-can's tools do: flags win,
else python-can's configuration (``can.rc``, ``CAN_INTERFACE``/``CAN_CHANNEL``, a config file such
as ``~/can.conf``). Nothing here knows which bus it is: the embedded loopback bus is the python-can
interface ``rideblend``, a vcan or a real adapter is another interface name.

Bus options go to ``can.Bus`` as python-can's own tools pass them (``-b/--bitrate``, ``--fd``,
``--data-bitrate``, ``--bus-kwargs``): a real adapter needs them. On the embedded bus
(:data:`EMBEDDED_INTERFACE`) bit rates mean nothing (it has no bit timing): they are dropped with
one warning; a keyword it does not take is an error naming the ones it does.

**Channel names in logs.** One rule (:func:`log_channel_name`) for every tool that writes a log: the
channel a log line names is a CAN interface name (``can0``-style), as candump and ``log2asc -I``
expect: the name the bus gives its frames (``vcan0`` on SocketCAN, ``can0`` on the embedded bus,
whose ``log_channel`` keyword sets it), an integer channel ``n`` as ``can<n>``, anything else (a
``HOST:PORT``) as :data:`DEFAULT_LOG_CHANNEL`.
"""
from __future__ import annotations

import contextlib
import inspect
import logging
import re
from importlib import metadata
from typing import Any

import can

__all__ = ["DEFAULT_LOG_CHANNEL", "EMBEDDED_INTERFACE", "NO_INTERFACE_HINT", "configured_bus", "configured_interface",
           "log_channel_name", "open_bus", "send_batch"]

log = logging.getLogger(__name__)

#: The python-can interface name of the embedded bus (its ``can.interface`` entry point).
EMBEDDED_INTERFACE = "rideblend"
#: The interface name a log line carries when the bus's own channel is not one (e.g. HOST:PORT).
DEFAULT_LOG_CHANNEL = "can0"
#: Bus options that mean nothing on the embedded bus (no bit timing): dropped with a warning.
EMBEDDED_MEANINGLESS = ("bitrate", "data_bitrate", "timing")
#: Keywords python-can's own tools pass to every bus (``can.logger`` gives ``single_handle``).
_PYTHON_CAN_GENERIC = ("can_filters", "receive_own_messages", "single_handle")
#: A CAN interface name as Linux allows it (IFNAMSIZ 16: at most 15 characters), no spaces or colons.
_IFNAME = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,14}")


def log_channel_name(channel: Any, override: str | None = None) -> str:
    """The interface name a log line carries for a frame whose ``msg.channel`` is *channel*
    (module docstring: the one rule); *override* (``--log-channel``) wins, and must be such a name."""
    if override is not None:
        if not _IFNAME.fullmatch(override):
            raise ValueError(f"--log-channel: must be a CAN interface name such as {DEFAULT_LOG_CHANNEL!r} (a letter, "
                             f"then up to 14 letters, digits, '_', '.', '-'), got {override!r}")
        return override
    if isinstance(channel, int) and not isinstance(channel, bool) and channel >= 0:
        return f"can{channel}"
    if isinstance(channel, str) and _IFNAME.fullmatch(channel):
        return channel
    return DEFAULT_LOG_CHANNEL

#: What to do when no bus is configured (every "no interface" error ends with it).
NO_INTERFACE_HINT = ("pass -i/--interface and -c/--channel, or set CAN_INTERFACE/CAN_CHANNEL or a python-can "
                     "config file (e.g. rideblend bus, then -i rideblend -c 127.0.0.1:29536)")


def configured_interface() -> str | None:
    """The interface named by python-can's own sources (can.rc, env, config files), or None."""
    for source in (can.rc, can.util.load_environment_config(), can.util.load_file_config()):
        name = source.get("interface") or source.get("bustype")
        if name:
            return str(name)
    return None


def configured_bus() -> tuple[str | None, str | None]:
    """(interface, channel) that python-can's own configuration names, or (None, None) for none.

    A configuration naming an interface python-can does not know is an error (ValueError), not
    "no bus": the user meant a bus, and silently using another one instead would hide that.
    """
    name = configured_interface()
    if name is None:
        return None, None
    try:
        cfg = can.util.load_config()
    except can.CanInterfaceNotImplementedError as exc:
        raise ValueError(f"CAN interface {name!r} from python-can's configuration: {exc}") from exc
    return cfg.get("interface"), cfg.get("channel")


def _embedded_keywords() -> set[str]:
    """The keywords the embedded bus's class takes by name (read from its entry point, so this
    contract package imports nothing of the bus)."""
    (ep,) = metadata.entry_points(group="can.interface", name=EMBEDDED_INTERFACE)
    cls = ep.load()
    declared = getattr(cls, "init_keywords", None)  # as data where the constructor is compiled
    if declared is not None:
        return set(declared)
    params = inspect.signature(cls.__init__).parameters
    return {n for n, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self", "channel"}


def bus_kwargs_for(interface: str | None, kwargs: dict[str, Any]) -> dict[str, Any]:
    """*kwargs* as the bus of *interface* gets them: on the embedded bus the meaningless bit rates
    dropped (one warning) and an unknown keyword a ValueError naming the known ones; elsewhere as given."""
    if interface != EMBEDDED_INTERFACE:
        return dict(kwargs)
    dropped = {k: kwargs[k] for k in EMBEDDED_MEANINGLESS if kwargs.get(k) is not None}
    if dropped:
        log.warning("ignored on the embedded bus (interface %s has no bit timing): %s", EMBEDDED_INTERFACE,
                    ", ".join(f"{k}={v}" for k, v in dropped.items()))
    out = {k: v for k, v in kwargs.items() if k not in EMBEDDED_MEANINGLESS}
    known = _embedded_keywords() | set(_PYTHON_CAN_GENERIC)
    unknown = sorted(set(out) - known)
    if unknown:
        raise ValueError(f"--bus-kwargs {unknown[0]}={out[unknown[0]]!r}: not an option of the embedded bus "
                         f"(interface {EMBEDDED_INTERFACE} takes {', '.join(sorted(known))})")
    return out


def open_bus(interface: str | None, channel: str | None, **kwargs: Any) -> can.BusABC:
    """A python-can bus from flags, falling back to python-can's own configuration (env, config file).

    *kwargs* go to ``can.Bus`` (:func:`bus_kwargs_for`: the embedded bus drops bit rates and refuses
    keywords it does not take). Raises ValueError with one line naming what to do when neither gives
    an interface, or when the interface (given or configured) is unknown to python-can.
    """
    cfg = {k: v for k, v in (("interface", interface), ("channel", channel)) if v}
    if interface:
        kwargs = bus_kwargs_for(interface, kwargs)
        try:
            return can.Bus(**cfg, **kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise ValueError(f"--interface {interface!r}: {exc}") from exc
    try:
        resolved = can.util.load_config(config=dict(cfg))  # what can.Bus would resolve, without opening anything
    except can.CanInterfaceNotImplementedError as exc:
        configured = configured_interface()
        if configured is None:
            raise ValueError(f"no CAN interface configured: {NO_INTERFACE_HINT}") from None
        raise ValueError(f"CAN interface {configured!r} from python-can's configuration: {exc}") from exc
    return can.Bus(**cfg, **bus_kwargs_for(resolved.get("interface"), kwargs))


def send_batch(bus: can.BusABC) -> contextlib.AbstractContextManager:
    """A block whose frames the bus may transmit together: the bus's own ``batch()`` if it has one
    (the embedded bus ``rideblend``: one message to its broker, so each peer wakes once for the
    frames of a cycle), else nothing (every other python-can bus sends each frame at once)."""
    batch = getattr(bus, "batch", None)
    return batch() if callable(batch) else contextlib.nullcontext()

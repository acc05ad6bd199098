"""The embedded virtual CAN bus: separate processes share one CAN bus over loopback.

There is no SocketCAN in this kernel, so the team's HIL runs on a broker instead:

* the **broker** (``rideblend bus`` or :func:`start_broker`, :mod:`rideblend_vbus.broker`) is a
  TCP hub bound to 127.0.0.1 by default and to loopback only unless ``allow_remote``; it forwards
  every frame to every bus, stamps every frame with its own clock as it forwards it (the broker is
  the wire: every log is in time order), drops frames older than :data:`MAX_FRAME_AGE_S` by their
  sender's clock after a stall of its own, and sends a heartbeat, so buses notice a dead broker;
* every **bus** (:class:`RideblendBus`, :mod:`rideblend_vbus.interface`, an ordinary python-can
  interface) holds one TCP connection to the broker, so every frame any bus sends reaches every
  bus, in the broker's one order, like on a real CAN wire; its ``state`` is ERROR while the broker
  is silent (:data:`DEFAULT_SILENCE_TIMEOUT_S`), and a lost connection is made again.

Channel string (:mod:`rideblend_vbus.channel`): ``"HOST:PORT"`` (e.g. ``"127.0.0.1:29536"``), or
``"HOST"`` for the default port; ``PORT`` is the broker's TCP port. Defaults: :data:`DEFAULT_HOST`,
:data:`DEFAULT_PORT`. Any of these work::

    can.Bus(interface="rideblend", channel="127.0.0.1:29536")
    CAN_INTERFACE=rideblend CAN_CHANNEL=127.0.0.1:29536 python -m can.logger -f x.log
    python -m can.logger -i rideblend -c 127.0.0.1:29536 -f x.log

python-can finds the interface through the ``can.interface`` entry point
``rideblend = "rideblend_vbus.interface:RideblendBus"``. The transport framing
(:mod:`rideblend_vbus.framing`, the only place that knows its layout) is *not* a CAN payload: CAN
payloads are still built from the DBC by signal name elsewhere. This package is a python-can plugin
and imports nothing of the rest of rideblend but ``rideblend_native``, which decides at import whether
its framing runs compiled (setup.py).
"""
from __future__ import annotations

import rideblend_native

# before any submodule: the compiled group runs only if it is true to its sources (else as Python)
rideblend_native.guard(__name__, __path__)

from .broker import HEARTBEAT_PERIOD_S, MAX_FRAME_AGE_S, Broker, BrokerBindError, start_broker
from .channel import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, HWM_MSGS, NonLoopbackHostError, parse_channel
from .framing import DecodedFrame, decode_frame, encode_frame
from .interface import DEFAULT_CONNECT_TIMEOUT_S, DEFAULT_FLUSH_TIMEOUT_S, DEFAULT_SILENCE_TIMEOUT_S, RideblendBus

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_CONNECT_TIMEOUT_S",
    "DEFAULT_FLUSH_TIMEOUT_S",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "DEFAULT_SILENCE_TIMEOUT_S",
    "HEARTBEAT_PERIOD_S",
    "HWM_MSGS",
    "MAX_FRAME_AGE_S",
    "Broker",
    "BrokerBindError",
    "DecodedFrame",
    "NonLoopbackHostError",
    "RideblendBus",
    "decode_frame",
    "encode_frame",
    "parse_channel",
    "start_broker",
]

"""The transmit allow-list: the controller sends only the frames the DBC gives its node, RBC.

Derived from the DBC's senders (as panda derives its TX checks from opendbc), never typed by hand:
a frame added to the DBC for another node can never leave the controller by mistake.
"""
from __future__ import annotations

from rideblend_dbc.codec import default_codec

#: The controller's DBC node.
CONTROLLER_NODE = "RBC"

#: The only CAN IDs the controller may transmit: every frame the DBC gives RBC as its sender.
ALLOWED_TX_IDS: frozenset[int] = default_codec().sent_by(CONTROLLER_NODE)


def tx_allowed(frame_id: int) -> bool:
    """True if the controller may transmit ``frame_id`` (an 11-bit ID of an RBC-sent frame)."""
    return frame_id in ALLOWED_TX_IDS

"""AUTOSAR E2E Profile 2 style protection: CRC-8H2F and the 4-bit alive counter.

Pure functions, no cantools at call time: the codec (:mod:`rideblend_dbc.codec`) computes
and checks the CRC with them, and the receivers of both sides -- the controller's receive checks
(:mod:`firmware_py.safety.rx`) and the plant's inverters -- classify alive counters with
:func:`check_counter`, the one counter rule of the bus. Frame layout (the team's frame contract): byte 0 is the CRC, the
low nibble of byte 1 is the alive counter. The CRC covers payload bytes 1..DLC-1
followed by one Data ID byte, ``DataIDList[counter] = (base + counter) & 0xFF`` where
``base`` is the message's ``E2EDataIDBase`` DBC attribute.
"""
from __future__ import annotations

import enum

__all__ = [
    "COUNTER_MODULO",
    "MAX_COUNTER_JUMP",
    "CRC8H2F_CHECK",
    "E2EStatus",
    "check_counter",
    "check_frame",
    "compute_crc",
    "counter_delta",
    "crc8h2f",
    "data_id",
]

#: Alive counter range: 0..15, wraps 15 -> 0.
COUNTER_MODULO = 16
#: Largest counter step a receiver can tell from an old frame: a step of 15 is one frame back.
MAX_COUNTER_JUMP = COUNTER_MODULO - 2
#: Published check value of CRC-8H2F for b"123456789" (AUTOSAR SWS CRC Library).
CRC8H2F_CHECK = 0xDF

_POLY = 0x2F
_INIT = 0xFF
_XOR_OUT = 0xFF


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


# Built once at import: pure computation, 256 entries, no I/O.
_TABLE = _make_table()


def crc8h2f(data: bytes | bytearray | memoryview) -> int:
    """CRC-8H2F (poly 0x2F, init 0xFF, xor-out 0xFF, no reflection) of ``data``.

    Equals ``crccheck.crc.Crc8Autosar`` and gives 0xDF for ``b"123456789"``.
    """
    crc = _INIT
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ _XOR_OUT


def data_id(base: int, counter: int) -> int:
    """Profile 2 Data ID for ``counter``: ``(base + counter) & 0xFF`` (one byte)."""
    return (base + (counter & 0x0F)) & 0xFF


def compute_crc(payload: bytes | bytearray | memoryview, base: int) -> int:
    """Profile 2 CRC of a whole frame ``payload`` (byte 0 is ignored: it holds the CRC).

    Covers bytes 1..len-1 then the Data ID of the counter found in byte 1's low nibble.
    ``payload`` must be at least 2 bytes long (else ``ValueError``).
    """
    if len(payload) < 2:
        raise ValueError(f"E2E payload: length must be >= 2 bytes, got {len(payload)}")
    crc = _INIT
    table = _TABLE
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    crc = table[crc ^ data_id(base, payload[1] & 0x0F)]
    return crc ^ _XOR_OUT


def counter_delta(prev: int, new: int) -> int:
    """Counter steps from ``prev`` to ``new``, modulo 16 (0 = repeated, 1 = next, 15 -> 0 is 1)."""
    return (new - prev) % COUNTER_MODULO


class E2EStatus(enum.Enum):
    """Result of checking one received frame (AUTOSAR E2E_P02CheckStatusType, simplified)."""

    #: CRC good, counter advanced by exactly 1.
    OK = "ok"
    #: CRC good, counter advanced by 2..max_delta: some frames were lost, data still usable.
    OK_SOME_LOST = "ok_some_lost"
    #: CRC good, first frame seen (no previous counter to compare with).
    INITIAL = "initial"
    #: CRC good, counter equals the previous one: a repeated (stale) frame.
    REPEATED = "repeated"
    #: CRC good, counter jumped by more than max_delta.
    WRONG_SEQUENCE = "wrong_sequence"
    #: CRC mismatch (corruption, wrong Data ID, or a frame from a different message).
    BAD_CRC = "bad_crc"
    #: No frame was received in this check period (reported by the caller's receive logic).
    NO_NEW_DATA = "no_new_data"

    @property
    def usable(self) -> bool:
        """True when the frame's data may be used (OK, OK_SOME_LOST or INITIAL)."""
        return self in (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL)


def check_counter(prev: int | None, new: int, max_delta: int = 1) -> E2EStatus:
    """Classify the counter step ``prev`` -> ``new`` of a frame whose CRC is already good.

    ``prev`` is None for the first frame. ``max_delta`` (1..15) is the largest step still
    accepted: 1 accepts only consecutive frames, 2 tolerates one lost frame.
    """
    if prev is None:
        return E2EStatus.INITIAL
    delta = counter_delta(prev, new)
    if delta == 0:
        return E2EStatus.REPEATED
    if delta == 1:
        return E2EStatus.OK
    if delta <= max_delta:
        return E2EStatus.OK_SOME_LOST
    return E2EStatus.WRONG_SEQUENCE


def check_frame(
    payload: bytes | bytearray | memoryview, base: int, prev_counter: int | None, max_delta: int = 1
) -> tuple[E2EStatus, int | None]:
    """Check CRC then counter of one received frame.

    Returns ``(status, counter)``; ``counter`` is None when the frame is too short to hold
    one. A bad CRC takes precedence; the caller keeps ``prev_counter`` unchanged then,
    and should only advance it to ``counter`` for statuses other than BAD_CRC.
    Never raises on garbage input.
    """
    if len(payload) < 2:
        return E2EStatus.BAD_CRC, None
    counter = payload[1] & 0x0F
    if compute_crc(payload, base) != payload[0]:
        return E2EStatus.BAD_CRC, counter
    return check_counter(prev_counter, counter, max_delta), counter

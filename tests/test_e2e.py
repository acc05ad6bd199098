"""E2E Profile 2: CRC-8H2F against published values and independent implementations, counter logic."""
from __future__ import annotations

import crccheck
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from rideblend_dbc import e2e
from rideblend_dbc.e2e import E2EStatus


def test_crc8h2f_published_check_value():
    # AUTOSAR SWS CRC Library, CRC-8H2F: check value 0xDF for "123456789"
    assert e2e.crc8h2f(b"123456789") == 0xDF == e2e.CRC8H2F_CHECK


@pytest.mark.parametrize(
    "data, expected",
    [  # AUTOSAR SWS CRC Library table 7.2.1.2 (CRC-8H2F examples)
        (bytes([0x00, 0x00, 0x00, 0x00]), 0x12),
        (bytes([0xF2, 0x01, 0x83]), 0xC2),
        (bytes([0x0F, 0xAA, 0x00, 0x55]), 0xC6),
        (bytes([0x00, 0xFF, 0x55, 0x11]), 0x77),
        (bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]), 0x11),
        (bytes([0x92, 0x6B, 0x55]), 0x33),
        (bytes([0xFF, 0xFF, 0xFF, 0xFF]), 0x6C),
    ],
)
def test_crc8h2f_autosar_examples(data, expected):
    assert e2e.crc8h2f(data) == expected


@given(st.binary(max_size=64))
def test_crc8h2f_equals_crccheck(data):
    assert e2e.crc8h2f(data) == crccheck.crc.Crc8Autosar().calc(data)


@given(st.binary(min_size=2, max_size=8), st.integers(0, 255))
def test_compute_crc_equals_cantools_profile2(payload, base):
    counter = payload[1] & 0x0F
    ref = compute_profile2_crc(payload, e2e.data_id(base, counter))
    assert e2e.compute_crc(payload, base) == ref


def test_compute_crc_ignores_byte0_and_uses_counter_data_id():
    payload = bytes([0x00, 0x03, 0x10, 0x20])
    assert e2e.compute_crc(payload, 0x10) == e2e.compute_crc(b"\xAB" + payload[1:], 0x10)
    assert e2e.compute_crc(payload, 0x10) == e2e.crc8h2f(payload[1:] + bytes([0x13]))
    # a different base (another message's Data IDs) changes the CRC
    assert e2e.compute_crc(payload, 0x10) != e2e.compute_crc(payload, 0x20)


def test_compute_crc_rejects_short_payload():
    with pytest.raises(ValueError, match="length"):
        e2e.compute_crc(b"\x00", 0)


def test_data_id_wraps_in_one_byte():
    assert e2e.data_id(0x10, 0) == 0x10
    assert e2e.data_id(0x10, 15) == 0x1F
    assert e2e.data_id(0xF8, 10) == 0x02


def test_counter_delta_mod16():
    assert e2e.counter_delta(3, 4) == 1
    assert e2e.counter_delta(15, 0) == 1
    assert e2e.counter_delta(5, 5) == 0
    assert e2e.counter_delta(14, 1) == 3


def test_check_counter_cases():
    assert e2e.check_counter(None, 7) is E2EStatus.INITIAL
    assert e2e.check_counter(15, 0) is E2EStatus.OK  # wrap 15 -> 0
    assert e2e.check_counter(4, 4) is E2EStatus.REPEATED
    assert e2e.check_counter(4, 6) is E2EStatus.WRONG_SEQUENCE
    assert e2e.check_counter(4, 6, max_delta=2) is E2EStatus.OK_SOME_LOST
    assert e2e.check_counter(15, 2, max_delta=2) is E2EStatus.WRONG_SEQUENCE
    assert not E2EStatus.REPEATED.usable and E2EStatus.OK_SOME_LOST.usable


def _frame(counter: int, base: int = 0x20) -> bytes:
    body = bytearray([0, counter & 0x0F, 0x12, 0x34, 0x56, 0x78])
    body[0] = e2e.compute_crc(body, base)
    return bytes(body)


def test_check_frame_sequence_and_corruption():
    status, ctr = e2e.check_frame(_frame(15), 0x20, 14)
    assert (status, ctr) == (E2EStatus.OK, 15)
    assert e2e.check_frame(_frame(0), 0x20, 15)[0] is E2EStatus.OK
    assert e2e.check_frame(_frame(0), 0x20, 0)[0] is E2EStatus.REPEATED
    assert e2e.check_frame(_frame(3), 0x20, 0)[0] is E2EStatus.WRONG_SEQUENCE
    bad = bytearray(_frame(1))
    bad[3] ^= 0x01
    assert e2e.check_frame(bytes(bad), 0x20, 0)[0] is E2EStatus.BAD_CRC
    assert e2e.check_frame(_frame(1, base=0x30), 0x20, 0)[0] is E2EStatus.BAD_CRC
    assert e2e.check_frame(b"\x00", 0x20, 0) == (E2EStatus.BAD_CRC, None)


@given(st.binary(min_size=2, max_size=8), st.integers(0, 255), st.integers(1, 8 * 8 - 1))
def test_any_single_bit_flip_is_detected(payload, base, bit):
    # CRC-8H2F has Hamming distance >= 2 for these lengths: every 1-bit error is caught
    frame = bytearray(payload)
    frame[0] = e2e.compute_crc(frame, base)
    bit %= 8 * len(frame)
    frame[bit // 8] ^= 1 << (bit % 8)
    assert e2e.check_frame(bytes(frame), base, None)[0] is E2EStatus.BAD_CRC

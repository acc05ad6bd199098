"""The codec's own little-endian packer gives exactly cantools' bytes, values and errors (the speed-up of issue 10).

``rideblend_dbc.codec`` packs and unpacks a message whose signals are all little-endian integers
itself (one integer, shifts and masks, from a per-message plan) instead of calling cantools per
frame. These tests hold it against cantools, the reference, on every message of the DBC: the plan's
fields against cantools' definitions, whole ``encode``/``decode`` calls against a codec that uses
cantools throughout (in-range values, SNA, random payloads over whole fields, so sign bits and top
bits are exercised), and every kind of bad value raising the same error. Exact equality: bytes are
bytes, raw values are ints, errors are their messages.
"""
from __future__ import annotations

import math
import random

import pytest

from rideblend_dbc import codec as codec_mod
from rideblend_dbc.codec import Codec

N_CASES = 300  # per message; ~13 messages -> a fraction of a second


@pytest.fixture(scope="module")
def codecs() -> tuple[Codec, Codec]:
    fast = Codec()
    ref = Codec()
    ref._plan = dict.fromkeys(ref._plan)  # None everywhere: cantools packs and unpacks every frame
    return fast, ref


def _messages(c: Codec):
    return [c.spec(name) for name in c.frame_ids]


def test_every_message_of_the_dbc_takes_the_fast_path(codecs) -> None:
    fast, _ = codecs
    assert all(fast._plan[s.name] is not None for s in _messages(fast))


def test_plan_fields_are_cantools_fields(codecs) -> None:
    """Each application signal's (start, mask, length, signed) in the plan is cantools' definition."""
    fast, _ = codecs
    for spec in _messages(fast):
        by_name = {sig.name: sig for sig in spec.message.signals}
        for _sig, name, start, mask, length, signed, *_ in fast._plan[spec.name]:
            c = by_name[name]
            assert (start, mask, length, signed) == (c.start, (1 << c.length) - 1, c.length, c.is_signed), name


def _physical(sig, rng: random.Random):
    """A value an application may pass: in range, at the ends, SNA (nan) when the signal has one."""
    pick = rng.random()
    if sig.sna_raw is not None and pick < 0.1:
        return math.nan
    if pick < 0.2:
        return sig.minimum
    if pick < 0.3:
        return sig.maximum
    if sig.integral:
        return rng.randint(int(sig.minimum), int(sig.maximum))
    return rng.uniform(sig.minimum, sig.maximum)


def test_encode_and_decode_equal_the_cantools_codec(codecs) -> None:
    fast, ref = codecs
    rng = random.Random(12)
    for spec in _messages(fast):
        for i in range(N_CASES):
            values = {sig.name: _physical(sig, rng) for sig in spec.signals}
            counter = i % 16 if spec.e2e_base is not None else None
            data = fast.encode(spec.name, values, counter=counter)
            assert data == ref.encode(spec.name, values, counter=counter), (spec.name, values)
            got, want = fast.decode(spec.frame_id, data), ref.decode(spec.frame_id, data)
            assert (got.counter, got.e2e_ok, got.fault, got.sna) == (want.counter, want.e2e_ok, want.fault, want.sna)
            # nan == nan is False: compare the values' reprs (exact floats, and nan where SNA)
            assert {k: repr(v) for k, v in got.signals.items()} == {k: repr(v) for k, v in want.signals.items()}
        # garbage payloads too: range faults and bad CRCs are reported alike
        for _ in range(N_CASES):
            data = bytes(rng.getrandbits(8) for _ in range(spec.dlc))
            got, want = fast.decode(spec.frame_id, data), ref.decode(spec.frame_id, data)
            assert (got.fault, got.error, got.counter, got.e2e_ok, got.sna) == \
                (want.fault, want.error, want.counter, want.e2e_ok, want.sna)
            assert {k: repr(v) for k, v in got.signals.items()} == {k: repr(v) for k, v in want.signals.items()}


def _bad_values(sig):
    """Values encode must refuse or convert as the generic path does: out of range by a step and far,
    infinities, NaN, labels (known or not), bool, an IntEnum-like int subclass, None, a string number."""
    step = sig.scale
    out = [sig.maximum + step, sig.minimum - step, sig.maximum + 1e6 * step, math.inf, -math.inf, math.nan,
           True, False, None, "3", "SNA", "nope", sig.maximum + 0.49 * step, sig.minimum - 0.49 * step]
    out += list(sig.labels)
    return out


def test_bad_values_give_the_generic_paths_error(codecs) -> None:
    fast, ref = codecs
    for spec in _messages(fast):
        for sig in spec.signals:
            base = {s.name: (s.minimum if not s.labels else next(iter(s.labels))) for s in spec.signals}
            for bad in _bad_values(sig):
                values = {**base, sig.name: bad}
                got = want = None
                try:
                    got = fast.encode(spec.name, values, counter=3 if spec.e2e_base is not None else None)
                except Exception as exc:  # noqa: BLE001 -- the exception itself is compared
                    got = (type(exc), str(exc))
                try:
                    want = ref.encode(spec.name, values, counter=3 if spec.e2e_base is not None else None)
                except Exception as exc:  # noqa: BLE001
                    want = (type(exc), str(exc))
                assert got == want, (spec.name, sig.name, bad)
        # the signal set: missing, extra, and the codec's own fields
        names = [s.name for s in spec.signals]
        for values in ({n: 0 for n in names[1:]}, {**{n: 0 for n in names[1:]}, "Nope": 0}):
            errs = []
            for c in (fast, ref):
                with pytest.raises(Exception) as info:
                    c.encode(spec.name, values)
                errs.append((info.type, str(info.value)))
            assert errs[0] == errs[1], spec.name


_ODD_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 256 M1: 2 A
 SG_ M1_S8 : 0|8@1- (1,0) [-128|127] "" B
 SG_ M1_U7 : 8|7@1+ (1,0) [0|127] "" B

BO_ 257 M2: 2 A
 SG_ M2_U8 : 0|8@1+ (0.5,-10) [-10|117.5] "" B

VAL_ 256 M1_S8 255 "SNA" 200 "HIGH" ;
VAL_ 256 M1_U7 300 "WAY" ;
"""


def test_a_dbc_whose_labels_do_not_fit_their_field_keeps_cantools_errors(tmp_path) -> None:
    """Review: a VAL_ label or SNA raw value outside its field was masked into it by the plan (NaN on a
    signed 8-bit signal with 255 "SNA" encoded as -1); cantools refuses it. Such a message has no plan."""
    path = tmp_path / "odd.dbc"
    path.write_text(_ODD_DBC)
    fast, ref = Codec(path), Codec(path)
    ref._plan = dict.fromkeys(ref._plan)
    assert fast._plan["M1"] is None and fast._plan["M2"] is not None
    for values in ({"M1_S8": math.nan, "M1_U7": 1}, {"M1_S8": "HIGH", "M1_U7": 1}, {"M1_S8": 1, "M1_U7": "WAY"},
                   {"M1_S8": -3, "M1_U7": 5}):
        out = []
        for c in (fast, ref):
            try:
                out.append(c.encode("M1", values))
            except Exception as exc:  # noqa: BLE001 -- compared
                out.append((type(exc), str(exc)))
        assert out[0] == out[1], values
    assert fast.encode("M2", {"M2_U8": 7.25}) == ref.encode("M2", {"M2_U8": 7.25})


def test_a_number_whose_float_fails_gets_the_generic_paths_error(codecs) -> None:
    """Review: an int subclass whose __float__ raises gave a bare ValueError on the plan's path."""
    fast, ref = codecs

    class BadInt(int):
        def __float__(self):
            raise ValueError("no float")

    values = {"RB_IMU_Status": BadInt(1), "RB_IMU_ZbDdot": 0.0, "RB_IMU_PitchRate": 0.0}
    errs = []
    for c in (fast, ref):
        with pytest.raises(Exception) as info:
            c.encode("RB_IMU", values, counter=1)
        errs.append((info.type, str(info.value)))
    assert errs[0] == errs[1] and errs[0][0].__name__ == "SignalRangeError"

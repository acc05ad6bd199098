"""The DBC against the frame contract, and the codec built on it (round trips, strict encode, safe decode)."""
from __future__ import annotations

import math
import subprocess
import sys

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

import rideblend_dbc
from rideblend_dbc import codec as codec_mod
from rideblend_dbc import e2e
from rideblend_dbc.codec import Codec, DecodeFault, Msg, SignalRangeError, SignalSetError, UnknownMessageError

# The frame contract (dbc_contract.md), written out independently of the DBC on purpose.
CONTRACT = {
    # name: (id, dlc, cycle_ms, sender, receivers, e2e)
    "RB_IMU": (0x0A0, 6, 2, "IMU", {"RBC"}, True),
    "RB_TorqueReq_F": (0x0B0, 6, 2, "RBC", {"INV_FL", "INV_FR"}, True),
    "RB_TorqueReq_R": (0x0B1, 6, 2, "RBC", {"INV_RL", "INV_RR"}, True),
    "ESC_VehSpeed": (0x0C0, 4, 10, "ESC", {"RBC"}, True),
    "INV_FL_Status": (0x1A0, 8, 20, "INV_FL", {"RBC", "TESTER"}, True),
    "INV_FR_Status": (0x1A1, 8, 20, "INV_FR", {"RBC", "TESTER"}, True),
    "INV_RL_Status": (0x1A2, 8, 20, "INV_RL", {"RBC", "TESTER"}, True),
    "INV_RR_Status": (0x1A3, 8, 20, "INV_RR", {"RBC", "TESTER"}, True),
    "RB_Status": (0x200, 8, 20, "RBC", {"INV_FL", "INV_FR", "INV_RL", "INV_RR", "TESTER"}, True),
    "RB_DiagTiming": (0x210, 8, 100, "RBC", {"TESTER"}, False),
    "RB_DiagRejects": (0x211, 8, 100, "RBC", {"TESTER"}, False),
    "RB_DiagRejects2": (0x212, 8, 100, "RBC", {"TESTER"}, False),
    "RB_DiagRejects3": (0x213, 8, 100, "RBC", {"TESTER"}, False),
}

# A representative value per signal (physical units), away from zero so that a wrong
# start bit, sign or scale shows up.
VALUES = {
    "RB_IMU": {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": -3.456, "RB_IMU_PitchRate": 0.1234},
    "RB_TorqueReq_F": {"RB_TorqueReq_F_Enable": 1, "RB_TorqueReq_F_Left": -1234.5, "RB_TorqueReq_F_Right": 1499.9},
    "RB_TorqueReq_R": {"RB_TorqueReq_R_Enable": 1, "RB_TorqueReq_R_Left": 1234.5, "RB_TorqueReq_R_Right": -2999.9},
    "ESC_VehSpeed": {"ESC_VehSpeed_Speed": 27.78},
    "RB_Status": {"RB_Status_State": 2, "RB_Status_GainMode": 2, "RB_Status_RoadClass": 3, "RB_Status_Law": 3,
                  "RB_Status_KHat": 4.35, "RB_Status_Kp": 150.0, "RB_Status_Faults": 0x0501},
    "RB_DiagTiming": {"RB_DiagTiming_StepTime": 812, "RB_DiagTiming_StepTimeMax": 1500,
                      "RB_DiagTiming_LatenessMax": 65535, "RB_DiagTiming_Overruns": 7},
    "RB_DiagRejects": {"RB_DiagRejects_Crc": 1, "RB_DiagRejects_Counter": 2,
                       "RB_DiagRejects_Timeout": 3, "RB_DiagRejects_Range": 40000},
    "RB_DiagRejects2": {"RB_DiagRejects2_Dlc": 5, "RB_DiagRejects2_Frozen": 6,
                        "RB_DiagRejects2_UnknownId": 7, "RB_DiagRejects2_Sna": 8},
    "RB_DiagRejects3": {"RB_DiagRejects3_Stale": 9, "RB_DiagRejects3_Foreign": 10,
                        "RB_DiagRejects3_FrameKind": 11, "RB_DiagRejects3_Mismatch": 65535},
}
for _i, _inv in enumerate(("INV_FL", "INV_FR", "INV_RL", "INV_RR")):
    VALUES[f"{_inv}_Status"] = {f"{_inv}_Status_State": 3, f"{_inv}_Status_TqActual": -650.0 - _i,
                                f"{_inv}_Status_TqAvail": 1500.0, f"{_inv}_Status_Temp": 85 + _i,
                                f"{_inv}_Status_Faults": 0b01000 | _i}


# shared by the hypothesis tests (function-scoped fixtures and @given do not mix); decode is stateless
_SHARED = Codec()


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(rideblend_dbc.DBC_PATH), strict=True)


@pytest.fixture()
def codec():
    return Codec()


def test_dbc_matches_contract(db):
    assert {m.name for m in db.messages} == set(CONTRACT) == {m.value for m in Msg}
    for name, (fid, dlc, cycle, sender, receivers, has_e2e) in CONTRACT.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.length, m.cycle_time, m.senders) == (fid, dlc, cycle, [sender]), name
        assert not m.is_extended_frame
        assert m.comment, name
        assert set(m.receivers) == receivers, name
        assert ("E2EDataIDBase" in m.dbc.attributes) == has_e2e, name
        for sig in m.signals:
            assert sig.byte_order == "little_endian", sig.name
            assert set(sig.receivers) == receivers, sig.name
            assert sig.comment, sig.name
            assert sig.minimum is not None and sig.maximum is not None, sig.name
        if has_e2e:
            crc, ctr = m.get_signal_by_name(f"{name}_CRC"), m.get_signal_by_name(f"{name}_Counter")
            assert (crc.start, crc.length, ctr.start, ctr.length) == (0, 8, 8, 4)


def test_dbc_bus_attributes(db):
    assert db.dbc.attributes["BusType"].value == "CAN"
    assert db.dbc.attributes["Baudrate"].value == 500000
    assert {n.name for n in db.nodes} == {"RBC", "IMU", "ESC", "INV_FL", "INV_FR", "INV_RL", "INV_RR", "TESTER"}


def test_e2e_data_id_sets_are_disjoint(db):
    # distinct bases 16 apart: a frame carried under another E2E ID fails its CRC for every counter
    seen: set[int] = set()
    for m in db.messages:
        if "E2EDataIDBase" in m.dbc.attributes:
            ids = {e2e.data_id(m.dbc.attributes["E2EDataIDBase"].value, c) for c in range(16)}
            assert not ids & seen, m.name
            seen |= ids


def test_signal_layout_details(db):
    imu = db.get_message_by_name("RB_IMU")
    zb = imu.get_signal_by_name("RB_IMU_ZbDdot")
    assert (zb.start, zb.length, zb.is_signed, zb.scale, zb.unit) == (16, 16, True, 0.002, "m/s^2")
    assert zb.choices[-32768] == "SNA"
    tq = db.get_message_by_name("RB_TorqueReq_F").get_signal_by_name("RB_TorqueReq_F_Left")
    # +-3000 Nm covers the L1500 peak of 1500 Nm with margin
    assert (tq.minimum, tq.maximum, tq.scale, tq.unit) == (-3000, 3000, 0.1, "Nm")
    speed = db.get_message_by_name("ESC_VehSpeed").get_signal_by_name("ESC_VehSpeed_Speed")
    assert (speed.minimum, speed.maximum, speed.choices[65535]) == (0, 100, "SNA")
    st_ = db.get_message_by_name("RB_Status")
    assert st_.get_signal_by_name("RB_Status_RoadClass").choices[15] == "unknown"
    assert (st_.get_signal_by_name("RB_Status_Kp").start, st_.get_signal_by_name("RB_Status_Faults").start) == (32, 48)


def test_cantools_dump_is_clean():
    proc = subprocess.run([sys.executable, "-m", "cantools", "dump", str(rideblend_dbc.DBC_PATH)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    for name in CONTRACT:
        assert f"Name:           {name}" in proc.stdout


@pytest.mark.parametrize("name", sorted(CONTRACT))
def test_round_trip_every_frame(codec, db, name):
    values = VALUES[name]
    assert set(values) == set(codec.signal_names(name))
    data = codec.encode(name, values)
    assert len(data) == CONTRACT[name][1]
    dec = codec.decode(CONTRACT[name][0], data)
    assert dec.ok and dec.error is None and dec.name == name
    assert set(dec.signals) == set(values)
    for sig, v in values.items():
        # one quantisation step of the signal: the encoder rounds to the nearest raw count
        step = db.get_message_by_name(name).get_signal_by_name(sig).scale
        assert dec.signals[sig] == pytest.approx(v, abs=step / 2 + 1e-12), sig
    # cantools (independent decoder) agrees on the physical values
    ref = db.decode_message(CONTRACT[name][0], data, decode_choices=False)
    for sig, v in dec.signals.items():
        assert ref[sig] == pytest.approx(v, rel=1e-12), sig
    if CONTRACT[name][5]:
        assert dec.e2e_ok is True and dec.counter == 0
        assert data[0] == e2e.compute_crc(data, codec.e2e_base[name])
    else:
        assert dec.e2e_ok is None and dec.counter is None


def test_encode_matches_cantools_bytes(codec, db):
    # the codec packs through cantools: identical bytes to a plain cantools encode with the same CRC/counter
    data = codec.encode("RB_TorqueReq_F", VALUES["RB_TorqueReq_F"], counter=5)
    ref = db.get_message_by_name("RB_TorqueReq_F").encode(
        {**VALUES["RB_TorqueReq_F"], "RB_TorqueReq_F_CRC": data[0], "RB_TorqueReq_F_Counter": 5})
    assert data == ref


def test_counter_advances_and_wraps(codec):
    counters = [codec.decode(0x0A0, codec.encode("RB_IMU", VALUES["RB_IMU"])).counter for _ in range(18)]
    assert counters == list(range(16)) + [0, 1]
    # an explicit counter is used as is and leaves the sequence alone
    assert codec.decode(0x0A0, codec.encode("RB_IMU", VALUES["RB_IMU"], counter=9)).counter == 9
    assert codec.next_counter("RB_IMU") == 2
    # counters are per message
    assert codec.next_counter("RB_TorqueReq_F") == 0


def test_encode_out_of_range_names_signal(codec):
    bad = {**VALUES["RB_TorqueReq_F"], "RB_TorqueReq_F_Left": 3000.2}
    with pytest.raises(SignalRangeError) as info:
        codec.encode("RB_TorqueReq_F", bad)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.message, err.signal, err.value, err.minimum, err.maximum) == (
        "RB_TorqueReq_F", "RB_TorqueReq_F_Left", 3000.2, -3000, 3000)
    assert "RB_TorqueReq_F_Left" in str(err) and "3000.2" in str(err) and "[-3000, 3000]" in str(err)
    for value in (-1.0, math.inf, "fast", None):
        with pytest.raises(SignalRangeError, match="ESC_VehSpeed_Speed"):
            codec.encode("ESC_VehSpeed", {"ESC_VehSpeed_Speed": value})
    with pytest.raises(SignalRangeError, match="RB_IMU_Status"):
        codec.encode("RB_IMU", {**VALUES["RB_IMU"], "RB_IMU_Status": 3})  # not a defined state
    with pytest.raises(SignalRangeError, match="RB_Status_Faults"):
        codec.encode("RB_Status", {**VALUES["RB_Status"], "RB_Status_Faults": math.nan})  # no SNA


def test_encode_limits_are_inclusive(codec):
    for v in (-3000.0, 3000.0, 3000.04):  # 3000.04 rounds to the limit count
        dec = codec.decode(0x0B0, codec.encode("RB_TorqueReq_F", {**VALUES["RB_TorqueReq_F"], "RB_TorqueReq_F_Left": v}))
        assert dec.ok and abs(dec.signals["RB_TorqueReq_F_Left"]) == pytest.approx(3000.0, abs=1e-9)
    dec = codec.decode(0x0A0, codec.encode("RB_IMU", {**VALUES["RB_IMU"], "RB_IMU_ZbDdot": -65.534}))
    assert dec.ok and dec.signals["RB_IMU_ZbDdot"] == pytest.approx(-65.534, abs=1e-9)


def test_encode_signal_set_errors(codec):
    with pytest.raises(SignalSetError, match="RB_IMU_PitchRate is missing"):
        codec.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.0})
    with pytest.raises(SignalSetError, match="RB_IMU_Bogus is not in the message"):
        codec.encode("RB_IMU", {**VALUES["RB_IMU"], "RB_IMU_Bogus": 1})
    with pytest.raises(SignalSetError, match="RB_IMU_Counter is filled by the codec"):
        codec.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.0, "RB_IMU_Counter": 1})
    with pytest.raises(UnknownMessageError, match="RB_Nope"):
        codec.encode("RB_Nope", {})
    with pytest.raises(SignalRangeError, match="RB_IMU_Counter"):
        codec.encode("RB_IMU", VALUES["RB_IMU"], counter=16)


def test_enum_labels_and_sna(codec):
    data = codec.encode("RB_Status", {**VALUES["RB_Status"], "RB_Status_State": "DEGRADED",
                                      "RB_Status_RoadClass": "unknown", "RB_Status_Kp": math.nan})
    dec = codec.decode(0x200, data)
    assert dec.ok
    assert dec.signals["RB_Status_State"] == 3 and dec.signals["RB_Status_RoadClass"] == 15
    assert math.isnan(dec.signals["RB_Status_Kp"]) and dec.sna == ("RB_Status_Kp",)
    assert int.from_bytes(data[4:6], "little") == 0xFFFF  # raw SNA on the wire
    imu = codec.decode(0x0A0, codec.encode("RB_IMU", {**VALUES["RB_IMU"], "RB_IMU_ZbDdot": math.nan}))
    assert imu.ok and math.isnan(imu.signals["RB_IMU_ZbDdot"]) and imu.sna == ("RB_IMU_ZbDdot",)


def test_decode_reports_faults(codec):
    good = codec.encode("RB_TorqueReq_F", VALUES["RB_TorqueReq_F"])
    unknown = codec.decode(0x7FF, good)
    assert (unknown.fault, unknown.name, unknown.signals) == (DecodeFault.UNKNOWN_ID, None, {})
    assert "0x7FF" in unknown.error
    short = codec.decode(0x0B0, good[:5])
    assert short.fault is DecodeFault.DLC and not short.ok and "DLC 5, expected 6" in short.error
    assert codec.decode(0x0B0, good + b"\x00").fault is DecodeFault.DLC
    corrupted = bytearray(good)
    corrupted[2] ^= 0x40
    bad = codec.decode(0x0B0, bytes(corrupted))
    assert bad.fault is DecodeFault.CRC and bad.e2e_ok is False and not bad.ok
    # raw 30001 (3000.1 Nm) is outside the DBC range: CRC is fine, value is not
    raw = bytearray(good)
    raw[2:4] = (30001).to_bytes(2, "little", signed=True)
    raw[0] = e2e.compute_crc(raw, codec.e2e_base["RB_TorqueReq_F"])
    rng = codec.decode(0x0B0, bytes(raw))
    assert rng.e2e_ok and rng.fault is DecodeFault.RANGE and "RB_TorqueReq_F_Left" in rng.error
    # a frame sent under another E2E message's ID fails the CRC (disjoint Data IDs)
    assert codec.decode(0x0B1, good).fault is DecodeFault.CRC


@given(st.sampled_from(sorted(CONTRACT)), st.binary(max_size=12))
def test_decode_garbage_never_raises(name, data):
    dec = _SHARED.decode(CONTRACT[name][0], data)
    assert dec.name == name
    if len(data) != CONTRACT[name][1]:
        assert dec.fault is DecodeFault.DLC and dec.signals == {}
    elif dec.fault is None:
        assert set(dec.signals) == set(VALUES[name])


@given(st.integers(-1, 0x800), st.binary(max_size=12))
def test_decode_any_id_never_raises(frame_id, data):
    dec = _SHARED.decode(frame_id, data)
    assert (dec.fault is DecodeFault.UNKNOWN_ID) == (frame_id not in _SHARED.names)


@given(st.floats(-3000, 3000), st.floats(-3000, 3000))
def test_torque_round_trip_property(left, right):
    data = _SHARED.encode("RB_TorqueReq_R", {"RB_TorqueReq_R_Enable": 1, "RB_TorqueReq_R_Left": left,
                                              "RB_TorqueReq_R_Right": right})
    dec = _SHARED.decode(0x0B1, data)
    assert dec.ok
    # half a 0.1 Nm step of rounding error, plus float slack
    assert dec.signals["RB_TorqueReq_R_Left"] == pytest.approx(left, abs=0.05 + 1e-9)
    assert dec.signals["RB_TorqueReq_R_Right"] == pytest.approx(right, abs=0.05 + 1e-9)



def test_module_constants_come_from_dbc():
    assert codec_mod.FRAME_IDS["RB_IMU"] == 0x0A0
    assert codec_mod.FRAME_NAMES[0x200] == "RB_Status"
    assert codec_mod.CYCLE_MS["RB_TorqueReq_F"] == 2 and codec_mod.DLC["ESC_VehSpeed"] == 4
    assert _SHARED.bitrate_bps == 500000
    with pytest.raises(AttributeError):
        codec_mod.NOT_A_CONSTANT  # noqa: B018


def test_codec_rejects_inconsistent_e2e_dbc(tmp_path):
    text = rideblend_dbc.DBC_PATH.read_text()
    # drop the E2E attribute of RB_IMU: CRC/counter signals without a Data ID base
    broken = text.replace('BA_ "E2EDataIDBase" BO_ 160 16;', "")
    assert broken != text
    path = tmp_path / "broken.dbc"
    path.write_text(broken)
    with pytest.raises(codec_mod.DbcError, match="RB_IMU"):
        Codec(path)


@st.composite
def _message_values(draw):
    name = draw(st.sampled_from(sorted(CONTRACT)))
    values = {}
    for sig in _SHARED.spec(name).signals:
        if sig.sna_raw is not None and draw(st.booleans()) and draw(st.booleans()):
            values[sig.name] = math.nan
        else:
            values[sig.name] = draw(st.floats(sig.minimum, sig.maximum))
    return name, values


@given(_message_values(), st.integers(0, 15))
def test_any_in_range_frame_round_trips(case, counter):
    # safety invariant: whatever in-range values are sent, the receiver gets them back
    # (within half a raw step), with a valid CRC, and never a range fault
    name, values = case
    has_e2e = CONTRACT[name][5]
    data = _SHARED.encode(name, values, counter=counter if has_e2e else None)
    dec = _SHARED.decode(CONTRACT[name][0], data)
    assert dec.ok, dec.error
    assert dec.counter == (counter if has_e2e else None)
    for sig in _SHARED.spec(name).signals:
        sent, got = values[sig.name], dec.signals[sig.name]
        if math.isnan(sent):
            assert math.isnan(got) and sig.name in dec.sna
        else:
            assert got == pytest.approx(sent, abs=sig.scale / 2 + 1e-9), sig.name


def test_decoded_frames_copy_and_pickle():
    """A decoded frame is a value a user may copy or send to another process (a Dask worker): its written-out
    ``__init__`` (the dataclass's generated one runs as Python even compiled) must not stop that (review: a
    compiled Decoded with required arguments failed copy.copy and pickle.loads)."""
    import copy
    import pickle

    from rideblend_dbc.codec import default_codec
    c = default_codec()
    d = c.decode(c.spec("RB_IMU").frame_id, c.encode("RB_IMU", {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": 0.5,
                                                         "RB_IMU_PitchRate": 0.0}, counter=3))
    assert d.ok
    for twin in (copy.copy(d), copy.deepcopy(d), pickle.loads(pickle.dumps(d))):
        assert twin == d and twin is not d

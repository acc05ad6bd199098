"""The one place where rideblend CAN frames are built and parsed, by signal name, from the DBC.

Used by the firmware shell, the plant process and the tools (as opendbc keeps its packer beside its
DBCs). Frames are laid out by cantools' signal definitions (no hand-written byte layouts): a message
whose signals are all little-endian integers (every one of ours) is packed from their start bits,
lengths and signs as one little-endian integer (a few microseconds less per frame than cantools'
packer, and the same bytes: tests/test_perf_codec.py), any other by cantools itself. This module
adds what the DBC alone does not do:

* E2E frames (those with an ``E2EDataIDBase`` attribute, and ``<Msg>_CRC`` /
  ``<Msg>_Counter`` signals) get their alive counter and Profile 2 CRC filled in here, and only here.
* SNA: an encoded ``float('nan')`` becomes the signal's raw SNA value, and a received raw
  SNA decodes to ``nan`` (the firmware treats both alike).
* :meth:`Codec.encode` is strict (every signal, in range) and raises :class:`SignalRangeError`
  / :class:`SignalSetError` (both ``ValueError``); :meth:`Codec.decode` never raises on
  garbage: unknown ID, wrong DLC, bad CRC and out-of-range values are reported in the
  returned :class:`Decoded` so that the caller can count them.

Frame IDs, names, cycle times and the bit rate are derived from the DBC: ``Codec.frame_ids``,
``Codec.bitrate_bps`` etc., or the module attributes :data:`FRAME_IDS`, :data:`FRAME_NAMES`,
:data:`CYCLE_MS`, :data:`DLC` (loaded lazily from the default DBC on first access; importing this
module reads no file). So are the signal ranges a sender clamps to (:meth:`Codec.clip`) and the
frames a node may send (:meth:`Codec.sent_by`, the controller's transmit allow-list).
"""
from __future__ import annotations

import enum
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import cantools
from mypy_extensions import mypyc_attr

from rideblend_dbc import e2e

__all__ = [
    "Codec",
    "CodecError",
    "DbcError",
    "Decoded",
    "DecodeFault",
    "Msg",
    "SignalRangeError",
    "SignalSetError",
    "UnknownMessageError",
    "default_codec",
]

#: DBC message attribute holding the Profile 2 Data ID base of an E2E frame.
E2E_BASE_ATTRIBUTE = "E2EDataIDBase"


class Msg(enum.StrEnum):
    """Message names of the frame contract (IDs, DLCs and cycle times come from the DBC).

    tests/test_dbc.py checks that the DBC defines exactly these messages.
    """

    RB_IMU = "RB_IMU"
    RB_TORQUEREQ_F = "RB_TorqueReq_F"
    RB_TORQUEREQ_R = "RB_TorqueReq_R"
    ESC_VEHSPEED = "ESC_VehSpeed"
    INV_FL_STATUS = "INV_FL_Status"
    INV_FR_STATUS = "INV_FR_Status"
    INV_RL_STATUS = "INV_RL_Status"
    INV_RR_STATUS = "INV_RR_Status"
    RB_STATUS = "RB_Status"
    RB_DIAGTIMING = "RB_DiagTiming"
    RB_DIAGREJECTS = "RB_DiagRejects"
    RB_DIAGREJECTS2 = "RB_DiagRejects2"
    RB_DIAGREJECTS3 = "RB_DiagRejects3"


class CodecError(ValueError):
    """Base of every error raised by :class:`Codec` (a ValueError: bad input or bad DBC)."""


class DbcError(CodecError):
    """The DBC does not follow the frame contract (raised at load, names message and reason)."""


class UnknownMessageError(CodecError):
    """Encode of a message name or frame ID that is not in the DBC."""


class SignalSetError(CodecError):
    """Encode with missing, extra or codec-owned (CRC/counter) signals."""

    def __init__(self, message: str, signal: str, problem: str) -> None:
        self.message = message
        self.signal = signal
        super().__init__(f"{message}: signal {signal} {problem}")


class SignalRangeError(CodecError):
    """Encode of a value outside the signal's DBC range (or not encodable at all)."""

    def __init__(self, message: str, signal: str, value: Any, minimum: float, maximum: float,
                 unit: str = "") -> None:
        self.message = message
        self.signal = signal
        self.value = value
        self.minimum = minimum
        self.maximum = maximum
        unit_txt = f" {unit}" if unit else ""
        super().__init__(
            f"{message}: signal {signal} value {value!r} outside [{minimum:g}, {maximum:g}]{unit_txt}"
        )


class DecodeFault(enum.Enum):
    """Why a received frame is not (fully) usable; the caller counts these."""

    UNKNOWN_ID = "unknown_id"
    DLC = "dlc"
    CRC = "crc"
    RANGE = "range"


@mypyc_attr(serializable=True)  # copy and pickle as a dataclass does (its __init__ has required arguments)
@dataclass(frozen=True, slots=True, init=False)
class Decoded:
    """One received frame, decoded. Built by :meth:`Codec.decode`, never by callers.

    ``signals`` maps signal name -> physical value in the DBC unit (float; int for
    unscaled integer signals such as enums and bit fields; ``nan`` for raw SNA). The
    E2E CRC and counter signals are not in ``signals``: see ``counter`` and ``e2e_ok``.
    ``e2e_ok`` is None for frames without E2E. ``fault``/``error`` are None when the
    frame decoded cleanly; on a bad CRC or range fault ``signals`` are still filled (for
    display), but a controller must not use them. Counter sequence (repeated/skipped) is
    the receiver's business: :func:`rideblend_dbc.e2e.check_counter`.
    """

    frame_id: Any  # (as given to decode: an unknown ID may be anything a caller passed)
    name: str | None
    signals: Mapping[str, float | int]
    counter: int | None
    e2e_ok: bool | None
    fault: DecodeFault | None
    error: str | None
    #: names of signals that carried their SNA raw value (decoded as nan)
    sna: tuple[str, ...]

    # written out: the one dataclasses generates runs as Python even in the compiled build (every frame's path)
    def __init__(self, frame_id: Any, name: str | None, signals: Mapping[str, float | int], counter: int | None = None,
                 e2e_ok: bool | None = None, fault: DecodeFault | None = None, error: str | None = None,
                 sna: tuple[str, ...] = ()) -> None:
        _set = object.__setattr__  # (frozen)
        _set(self, "frame_id", frame_id)
        _set(self, "name", name)
        _set(self, "signals", signals)
        _set(self, "counter", counter)
        _set(self, "e2e_ok", e2e_ok)
        _set(self, "fault", fault)
        _set(self, "error", error)
        _set(self, "sna", sna)

    @property
    def ok(self) -> bool:
        """True when the frame may be used: known, right DLC, good CRC, all values in range."""
        return self.fault is None


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """What the codec needs of one DBC signal (physical = raw * scale + offset)."""

    name: str
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    #: DBC range in raw counts (checks compare raw ints: no float round-off at the ends)
    raw_min: int
    raw_max: int
    #: raw value meaning "signal not available", or None
    sna_raw: int | None
    #: True when raw == physical (scale 1, offset 0): values stay int
    integral: bool
    #: raw value -> label (enumerations and SNA), as in the DBC VAL_ table
    choices: Mapping[int, str] = field(default_factory=dict)
    #: label -> raw value, so enums may be encoded by label
    labels: Mapping[str, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One DBC message as the codec uses it."""

    name: str
    frame_id: int
    dlc: int
    cycle_ms: int | None
    #: Profile 2 Data ID base, None for frames without E2E
    e2e_base: int | None
    #: application signals (without CRC/counter), in DBC order
    signals: tuple[SignalSpec, ...]
    crc_signal: str | None
    counter_signal: str | None
    comment: str | None
    #: DBC nodes that transmit this message (``BO_ ... SENDER``)
    senders: tuple[str, ...]
    message: Any  # cantools Message (kept for its compiled bit packer)


def _sna_raw(sig: Any) -> int | None:
    choices = sig.choices or {}
    for raw, label in choices.items():
        if str(label) == "SNA":
            return int(raw)
    return None


def _type_bounds(sig: Any) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


class Codec:
    """Builds and parses every rideblend frame from the DBC (loaded with ``strict=True``).

    Holds the per-message transmit alive counters (so create one codec per sending
    process or node). Not thread-safe for encode; decode is stateless.

    :param dbc_path: DBC file, default ``rideblend_dbc.DBC_PATH``.
    :raises DbcError: if the DBC breaks the frame contract (E2E layout, SNA, ranges).
    """

    def __init__(self, dbc_path: str | Path | None = None) -> None:
        if dbc_path is None:
            import rideblend_dbc

            dbc_path = rideblend_dbc.DBC_PATH
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.dbc_path), strict=True)
        specs = [self._spec(m) for m in self.db.messages]
        self._by_name: dict[str, MessageSpec] = {s.name: s for s in specs}
        self._by_id: dict[int, MessageSpec] = {s.frame_id: s for s in specs}
        self._tx_counter: dict[str, int] = {s.name: 0 for s in specs if s.e2e_base is not None}
        # per message whose signals are all Intel (little-endian) integers: its application signals with
        # their field and conversion, one tuple each (the per-frame pack and unpack, which read no
        # attribute); None where cantools packs it
        self._plan: dict[str, tuple[tuple, ...] | None] = {s.name: _plan(s, _intel_layout(s.message)) for s in specs}
        self._signals: dict[str, SignalSpec] = {sig.name: sig for s in specs for sig in s.signals}
        #: message name -> frame ID
        self.frame_ids: Mapping[str, int] = MappingProxyType({s.name: s.frame_id for s in specs})
        #: frame ID -> message name
        self.names: Mapping[int, str] = MappingProxyType({s.frame_id: s.name for s in specs})
        #: message name -> cycle time in ms (None if the DBC gives none)
        self.cycle_ms: Mapping[str, int | None] = MappingProxyType({s.name: s.cycle_ms for s in specs})
        #: message name -> data length in bytes
        self.dlc: Mapping[str, int] = MappingProxyType({s.name: s.dlc for s in specs})
        #: message name -> E2E Data ID base (E2E frames only)
        self.e2e_base: Mapping[str, int] = MappingProxyType(
            {s.name: s.e2e_base for s in specs if s.e2e_base is not None})
        bus = self.db.dbc.attributes if self.db.dbc is not None else {}
        #: bit rate from the DBC ``Baudrate`` attribute, bit/s
        self.bitrate_bps: int | None = int(bus["Baudrate"].value) if "Baudrate" in bus else None

    # ----------------------------------------------------------------- load
    def _spec(self, msg: Any) -> MessageSpec:
        name = msg.name
        crc_name, ctr_name = f"{name}_CRC", f"{name}_Counter"
        names = {s.name for s in msg.signals}
        attrs = msg.dbc.attributes if msg.dbc is not None else {}
        has_base = E2E_BASE_ATTRIBUTE in attrs
        e2e_base: int | None = None
        # The attribute marks an E2E frame; name patterns alone would not do
        # (RB_DiagRejects_Counter is a reject count, not an alive counter).
        if has_base or crc_name in names:
            if not (crc_name in names and ctr_name in names and has_base):
                raise DbcError(f"{name}: E2E frames need {crc_name}, {ctr_name} and the "
                               f"{E2E_BASE_ATTRIBUTE} attribute (found only some)")
            crc, ctr = msg.get_signal_by_name(crc_name), msg.get_signal_by_name(ctr_name)
            if (crc.start, crc.length, ctr.start, ctr.length) != (0, 8, 8, 4) or \
                    crc.byte_order != "little_endian" or ctr.byte_order != "little_endian":
                raise DbcError(f"{name}: E2E layout must be CRC at byte 0 and counter at byte 1 bits 0-3")
            e2e_base = int(attrs[E2E_BASE_ATTRIBUTE].value)
            if not 0 <= e2e_base <= 255:
                raise DbcError(f"{name}: {E2E_BASE_ATTRIBUTE} must be in [0, 255], got {e2e_base}")
        sigs = []
        for sig in msg.signals:
            if e2e_base is not None and sig.name in (crc_name, ctr_name):
                continue
            if sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
                raise DbcError(f"{name}: signal {sig.name}: float and multiplexed signals are not supported")
            lo, hi = _type_bounds(sig)
            scale, offset = float(sig.scale), float(sig.offset)
            minimum = float(sig.minimum) if sig.minimum is not None else lo * scale + offset
            maximum = float(sig.maximum) if sig.maximum is not None else hi * scale + offset
            raw_lo, raw_hi = sorted((round((minimum - offset) / scale), round((maximum - offset) / scale)))
            if raw_lo < lo or raw_hi > hi:
                raise DbcError(f"{name}: signal {sig.name}: range [{minimum:g}, {maximum:g}] does not fit "
                               f"its {sig.length}-bit raw type")
            sna = _sna_raw(sig)
            choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
            sigs.append(SignalSpec(
                name=sig.name, scale=scale, offset=offset, minimum=minimum, maximum=maximum,
                unit=sig.unit or "", raw_min=raw_lo, raw_max=raw_hi, sna_raw=sna,
                integral=(scale == 1.0 and offset == 0.0),
                choices=MappingProxyType(choices),
                labels=MappingProxyType({v: k for k, v in choices.items() if v != "SNA"}),
            ))
        return MessageSpec(
            name=name, frame_id=msg.frame_id, dlc=msg.length, cycle_ms=msg.cycle_time,
            e2e_base=e2e_base, signals=tuple(sigs),
            crc_signal=crc_name if e2e_base is not None else None,
            counter_signal=ctr_name if e2e_base is not None else None,
            comment=msg.comment, senders=tuple(msg.senders), message=msg,
        )

    # ------------------------------------------------------------ lookups
    def spec(self, name_or_id: Any) -> MessageSpec:
        """The :class:`MessageSpec` of a message name or frame ID (``UnknownMessageError`` if none)."""
        spec = self._by_id.get(name_or_id) if isinstance(name_or_id, int) else self._by_name.get(name_or_id)
        if spec is None:
            shown = f"0x{name_or_id:03X}" if isinstance(name_or_id, int) else repr(name_or_id)
            raise UnknownMessageError(f"message {shown} is not in {self.dbc_path.name}")
        return spec

    def signal_names(self, name: str) -> tuple[str, ...]:
        """Application signal names of a message (what :meth:`encode` wants), DBC order."""
        return tuple(s.name for s in self.spec(name).signals)

    def signal(self, name: Any) -> SignalSpec:
        """The :class:`SignalSpec` of an application signal (``UnknownMessageError`` if none)."""
        sig = self._signals.get(name)
        if sig is None:
            raise UnknownMessageError(f"signal {name!r} is not in {self.dbc_path.name}")
        return sig

    def clip(self, signal: str, value: Any) -> Any:
        """``value`` limited to the DBC range of ``signal``, so a sender never hand-types a range.

        NaN passes unchanged (it encodes as the signal's SNA value, or is refused where there is none).
        """
        sig = self.signal(signal)
        if value < sig.minimum:
            return sig.minimum
        if value > sig.maximum:
            return sig.maximum
        return value

    def sent_by(self, node: str) -> frozenset[int]:
        """Frame IDs the DBC lets ``node`` transmit (its ``BO_`` sender entries): a transmit allow-list."""
        return frozenset(s.frame_id for s in self._by_name.values() if node in s.senders)

    def next_counter(self, name: str) -> int:
        """Alive counter the next :meth:`encode` of ``name`` (with ``counter=None``) will use."""
        return self._tx_counter[self.spec(name).name]

    # ------------------------------------------------------------- encode
    def encode(self, name: Any, signals: Mapping[str, Any], counter: Any = None) -> bytes:
        """Build the payload of message ``name`` (or frame ID) from physical ``signals``.

        Every application signal must be given, in its DBC unit; enums may be given by
        label (``"ACTIVE"``), and ``nan`` encodes the signal's SNA raw value. For E2E
        frames the counter and CRC are filled here: ``counter=None`` uses and advances this
        codec's alive counter for the message; an explicit ``counter`` (0..15, e.g. to
        inject a repeated frame) is used as is and leaves the internal counter alone.

        :raises UnknownMessageError: unknown message.
        :raises SignalSetError: missing or extra signals, or CRC/counter given.
        :raises SignalRangeError: value outside the DBC range, or nan without SNA.
        """
        spec = self.spec(name)
        mname = spec.name
        if len(signals) != len(spec.signals):
            self._signal_set_error(spec, signals)
        plan = self._plan[mname]
        if plan is not None:
            return self._encode_intel(spec, plan, signals, counter)
        raw: dict[str, int] = {}
        for sig in spec.signals:
            try:
                value = signals[sig.name]
            except KeyError:
                self._signal_set_error(spec, signals)
            raw[sig.name] = self._to_raw(mname, sig, value)
        if spec.e2e_base is None:
            if counter is not None:
                raise SignalSetError(mname, "<counter>", "given, but the message has no E2E counter")
            return spec.message.encode(raw, scaling=False, strict=False)
        ctr = self._take_counter(spec, counter)
        raw[spec.crc_signal] = 0  # type: ignore[index]
        raw[spec.counter_signal] = ctr  # type: ignore[index]
        payload = bytearray(spec.message.encode(raw, scaling=False, strict=False))
        payload[0] = e2e.compute_crc(payload, spec.e2e_base)
        return bytes(payload)

    def _take_counter(self, spec: MessageSpec, counter: Any) -> int:
        """The alive counter of an E2E frame being encoded: ``counter`` as given (0..15, checked), or this
        codec's next one for the message (advanced)."""
        if counter is None:
            ctr = self._tx_counter[spec.name]
            self._tx_counter[spec.name] = (ctr + 1) & 0x0F
            return ctr
        if not (isinstance(counter, int) and 0 <= counter <= 15):
            raise SignalRangeError(spec.name, spec.counter_signal or "", counter, 0, 15)
        return counter

    def _encode_intel(self, spec: MessageSpec, plan: tuple[tuple, ...], signals: Mapping[str, Any],
                      counter: Any) -> bytes:
        """:meth:`encode` of an all-Intel message (its signals checked in number): the payload as one
        little-endian integer, a plain finite number converted inline, anything else by :meth:`_to_raw`
        (labels, NaN, infinities, range errors), so the bytes and the errors are the generic path's."""
        mname = spec.name
        v = 0
        for sig, name, start, mask, _length, _signed, _sna, integral, scale, offset, lo, hi in plan:
            try:
                value = signals[name]
            except KeyError:
                self._signal_set_error(spec, signals)
            if isinstance(value, (float, int)):  # (bool and IntEnum values too: float() of them is exact)
                try:
                    x = float(value)
                except (TypeError, ValueError):  # a subclass whose __float__ fails: the generic path's error
                    x = math.nan
                if x - x == 0.0:  # finite (NaN and the infinities are the generic path's)
                    raw = round(x) if integral else round((x - offset) / scale)
                    if not lo <= raw <= hi:
                        raw = self._to_raw(mname, sig, value)  # raises the range error
                else:
                    raw = self._to_raw(mname, sig, value)
            else:
                raw = self._to_raw(mname, sig, value)
            v |= (raw & mask) << start
        base = spec.e2e_base
        if base is None:
            if counter is not None:
                raise SignalSetError(mname, "<counter>", "given, but the message has no E2E counter")
            return v.to_bytes(spec.dlc, "little")
        ctr = self._take_counter(spec, counter)
        payload = (v | ctr << 8).to_bytes(spec.dlc, "little")  # the counter in byte 1's low nibble, CRC 0
        return bytes((e2e.compute_crc(payload, base),)) + payload[1:]

    @staticmethod
    def _to_raw(mname: str, sig: SignalSpec, value: Any) -> int:
        if isinstance(value, str):
            raw = sig.labels.get(value)
            if raw is None:
                raise SignalRangeError(mname, sig.name, value, sig.minimum, sig.maximum, sig.unit)
            return raw
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise SignalRangeError(mname, sig.name, value, sig.minimum, sig.maximum, sig.unit) from None
        if v != v:  # nan: "not available"
            if sig.sna_raw is None:
                raise SignalRangeError(mname, sig.name, value, sig.minimum, sig.maximum, sig.unit)
            return sig.sna_raw
        if math.isinf(v):
            raise SignalRangeError(mname, sig.name, value, sig.minimum, sig.maximum, sig.unit)
        raw = round(v) if sig.integral else round((v - sig.offset) / sig.scale)
        # Checked after quantisation: a value within half a step of a limit is the limit.
        if not sig.raw_min <= raw <= sig.raw_max:
            raise SignalRangeError(mname, sig.name, value, sig.minimum, sig.maximum, sig.unit)
        return raw

    def _signal_set_error(self, spec: MessageSpec, signals: Mapping[str, Any]) -> None:
        wanted = [s.name for s in spec.signals]
        for key in signals:
            if key in (spec.crc_signal, spec.counter_signal):
                raise SignalSetError(spec.name, key, "is filled by the codec: pass counter= instead")
            if key not in wanted:
                raise SignalSetError(spec.name, str(key), "is not in the message")
        missing = [n for n in wanted if n not in signals]
        raise SignalSetError(spec.name, missing[0] if missing else "?", "is missing")

    # ------------------------------------------------------------- decode
    def decode(self, frame_id: Any, data: Any) -> Decoded:
        """Parse one received frame. Never raises: problems are reported in the result.

        Checks, in order: known ID, DLC equal to the DBC's, Profile 2 CRC (E2E frames),
        every non-SNA value inside its DBC range. Raw SNA values decode to ``nan`` and are
        listed in ``Decoded.sna`` (not a fault by themselves).
        """
        spec = self._by_id.get(frame_id)
        if spec is None:
            return Decoded(frame_id, None, {}, fault=DecodeFault.UNKNOWN_ID,
                           error=f"unknown frame ID {_fmt_id(frame_id)}")
        try:
            data = bytes(data)
        except TypeError:
            return Decoded(frame_id, spec.name, {}, fault=DecodeFault.DLC, error="payload is not bytes")
        if len(data) != spec.dlc:
            return Decoded(frame_id, spec.name, {}, fault=DecodeFault.DLC,
                           error=f"{spec.name}: DLC {len(data)}, expected {spec.dlc}")
        plan = self._plan[spec.name]
        if plan is not None:
            return _decode_intel(spec, plan, data)
        try:
            unpacked = spec.message.decode(data, decode_choices=False, scaling=False)
        except Exception as exc:  # cantools should not fail on right-length data; never raise anyway
            return Decoded(frame_id, spec.name, {}, fault=DecodeFault.DLC, error=f"{spec.name}: {exc}")
        counter, e2e_ok, fault, error = _e2e_verdict(spec, data)
        values: dict[str, float | int] = {}
        sna: list[str] = []
        for sig in spec.signals:
            r = unpacked[sig.name]
            if r == sig.sna_raw:
                values[sig.name] = math.nan
                sna.append(sig.name)
                continue
            v = r if sig.integral else r * sig.scale + sig.offset
            values[sig.name] = v
            if fault is None and not sig.raw_min <= r <= sig.raw_max:
                fault = DecodeFault.RANGE
                error = (f"{spec.name}: signal {sig.name} value {v:g} outside "
                         f"[{sig.minimum:g}, {sig.maximum:g}]")
        return Decoded(frame_id, spec.name, values, counter, e2e_ok, fault, error, tuple(sna))


def _intel_layout(msg: Any) -> tuple[tuple[str, int, int, int, bool], ...] | None:
    """(name, start bit, mask, length, signed) of every signal of a cantools message, if all are
    little-endian integer signals (then a frame is one little-endian integer whose bit ``start`` is
    the signal's least significant bit, as cantools packs it); None otherwise."""
    layout = []
    for sig in msg.signals:
        if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
            return None
        layout.append((sig.name, int(sig.start), (1 << sig.length) - 1, int(sig.length), bool(sig.is_signed)))
    return tuple(layout)


def _plan(spec: MessageSpec, layout: tuple[tuple[str, int, int, int, bool], ...] | None) -> tuple[tuple, ...] | None:
    """Every application signal of an all-Intel message as (spec, name, start bit, mask, length, signed,
    SNA raw, integral, scale, offset, raw min, raw max); None for a message cantools packs."""
    if layout is None:
        return None
    field = {name: (start, mask, length, signed) for name, start, mask, length, signed in layout}
    for sig in spec.signals:
        _start, mask, length, signed = field[sig.name]
        lo, hi = (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, mask)
        if any(not lo <= raw <= hi for raw in (*sig.labels.values(), *(() if sig.sna_raw is None else (sig.sna_raw,)))):
            return None  # a label or SNA value its field cannot hold: cantools' own error for it (review)
    return tuple((sig, sig.name, *field[sig.name], sig.sna_raw, sig.integral, sig.scale, sig.offset, sig.raw_min,
                  sig.raw_max) for sig in spec.signals)


def _e2e_verdict(spec: MessageSpec, data: bytes) -> tuple[int | None, bool | None, DecodeFault | None, str | None]:
    """(counter, CRC good, fault, error) of a payload of the message's length: all None for a frame
    without E2E; a bad CRC is the fault a decode reports first."""
    if spec.e2e_base is None:
        return None, None, None, None
    if e2e.compute_crc(data, spec.e2e_base) == data[0]:
        return data[1] & 0x0F, True, None, None
    return data[1] & 0x0F, False, DecodeFault.CRC, f"{spec.name}: bad CRC 0x{data[0]:02X}"


def _decode_intel(spec: MessageSpec, plan: tuple[tuple, ...], data: bytes) -> Decoded:
    """:meth:`Codec.decode` of an all-Intel message whose length is checked: the same checks in the same
    order (CRC, then each value's range), one little-endian integer unpacked field by field."""
    counter, e2e_ok, fault, error = _e2e_verdict(spec, data)
    v = int.from_bytes(data, "little")
    values: dict[str, float | int] = {}
    sna: list[str] | tuple = ()
    for sig, name, start, mask, length, signed, sna_raw, integral, scale, offset, lo, hi in plan:
        r = (v >> start) & mask
        if signed and r >> (length - 1):
            r -= mask + 1
        if r == sna_raw:
            values[name] = math.nan
            sna = [*sna, name]
            continue
        x = r if integral else r * scale + offset
        values[name] = x
        if fault is None and not lo <= r <= hi:
            fault = DecodeFault.RANGE
            error = f"{spec.name}: signal {name} value {x:g} outside [{sig.minimum:g}, {sig.maximum:g}]"
    return Decoded(spec.frame_id, spec.name, values, counter, e2e_ok, fault, error, tuple(sna))


def _fmt_id(frame_id: Any) -> str:
    try:
        return f"0x{int(frame_id):03X}"
    except (TypeError, ValueError):
        return repr(frame_id)


@functools.cache
def default_codec() -> Codec:
    """Shared read-only view of the default DBC (for lookups; transmitters make their own Codec)."""
    return Codec()


_LAZY = {"FRAME_IDS": "frame_ids", "FRAME_NAMES": "names", "CYCLE_MS": "cycle_ms", "DLC": "dlc"}


def __getattr__(name: str) -> Any:
    # Module constants derived from the default DBC, loaded on first use (not at import).
    if name in _LAZY:
        return getattr(default_codec(), _LAZY[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

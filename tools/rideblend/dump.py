"""`rideblend dump`: decode a candump log (or a live bus) with the rideblend DBC, one line per frame.

Each line: time, frame name, signals with units (enums by label, SNA as ``SNA``), and the
E2E status tracked per frame ID: ``ok``, ``first`` (no previous counter), ``bad CRC``,
``repeated`` or ``skipped N`` (N frames missing). Unknown IDs, wrong DLCs, error and
remote frames are shown raw. ``--json`` prints one JSON object per line instead.

Logs are read with python-can's ``can.LogReader`` (candump ``-L`` ``.log``, and the other
formats python-can knows by suffix: ``.asc``, ``.blf``, ``.csv``, ``.trc`` ...).
"""
from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

import can

from rideblend_dbc import e2e
from rideblend_dbc.codec import Codec, DecodeFault
from rideblend_dbc.e2e import E2EStatus

log = logging.getLogger(__name__)

#: How long one live receive call blocks, s (bounds the reaction to --duration, no spinning).
LIVE_RECV_TIMEOUT_S = 0.2


class E2ETracker:
    """Per-frame-ID alive-counter tracking for display (the firmware keeps its own)."""

    def __init__(self) -> None:
        self._prev: dict[int, int] = {}

    def update(self, frame_id: int, counter: int, crc_ok: bool) -> str:
        """E2E label of this frame, and remember its counter when the CRC is good."""
        if not crc_ok:
            return "bad CRC"
        prev = self._prev.get(frame_id)
        self._prev[frame_id] = counter
        status = e2e.check_counter(prev, counter, max_delta=1)
        if status is E2EStatus.INITIAL:
            return "first"
        if status is E2EStatus.OK:
            return "ok"
        if status is E2EStatus.REPEATED:
            return "repeated"
        return f"skipped {e2e.counter_delta(prev, counter) - 1}"  # type: ignore[arg-type]


def _short(msg_name: str, sig_name: str) -> str:
    prefix = msg_name + "_"
    return sig_name[len(prefix):] if sig_name.startswith(prefix) else sig_name


def _id_text(msg: can.Message) -> str:
    return f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"


def decode_record(msg: can.Message, codec: Codec, tracker: E2ETracker) -> dict[str, Any]:
    """One frame as a JSON-able dict: t, channel, id, name, dlc, data, signals, units, e2e, error."""
    data = bytes(msg.data)
    rec: dict[str, Any] = {
        "t": msg.timestamp, "channel": msg.channel, "id": msg.arbitration_id,
        "extended": bool(msg.is_extended_id), "name": None, "dlc": msg.dlc, "data": data.hex().upper(),
        "signals": {}, "units": {}, "e2e": None, "counter": None, "error": None,
    }
    if msg.is_error_frame:
        rec["error"] = "error frame"
        return rec
    if msg.is_remote_frame:
        rec["error"] = "remote frame"
        return rec
    if msg.is_extended_id:
        # the rideblend bus has 11-bit IDs only; never alias a 29-bit ID onto one
        rec["error"] = f"unknown frame ID {_id_text(msg)} (29-bit)"
        return rec
    dec = codec.decode(msg.arbitration_id, data)
    rec["name"] = dec.name
    if dec.fault in (DecodeFault.UNKNOWN_ID, DecodeFault.DLC):
        rec["error"] = dec.error
        return rec
    spec = codec.spec(dec.name)  # type: ignore[arg-type]
    for sig in spec.signals:
        value = dec.signals[sig.name]
        if isinstance(value, float) and math.isnan(value):
            rec["signals"][sig.name] = "SNA"
        elif sig.labels and int(value) == value and int(value) in sig.choices:
            rec["signals"][sig.name] = sig.choices[int(value)]
        else:
            rec["signals"][sig.name] = value
        rec["units"][sig.name] = sig.unit
    if dec.counter is not None:
        rec["counter"] = dec.counter
        rec["e2e"] = tracker.update(msg.arbitration_id, dec.counter, bool(dec.e2e_ok))
    if dec.fault is DecodeFault.RANGE:
        rec["error"] = dec.error
    return rec


def format_line(rec: dict[str, Any]) -> str:
    """Human-readable one-line rendering of :func:`decode_record`'s dict."""
    head = f"{rec['t']:.6f}  {rec['id']:03X}" if not rec["extended"] else f"{rec['t']:.6f}  {rec['id']:08X}"
    if rec["name"] is None or not rec["signals"]:
        name = rec["name"] or "?"
        return f"{head}  {name:<16} [{rec['dlc']}] {rec['data']}  ({rec['error']})"
    parts = []
    for sig, value in rec["signals"].items():
        unit = rec["units"].get(sig, "")
        short = _short(rec["name"], sig)
        if isinstance(value, float):
            text = f"{value:g}"
        elif isinstance(value, int) and short == "Faults":  # bit fields read best in hex
            text = f"0x{value:02X}"
        else:
            text = str(value)
        if unit and not isinstance(value, str):
            text += f" {unit}"
        parts.append(f"{short}={text}")
    line = f"{head}  {rec['name']:<16} " + "  ".join(parts)
    if rec["e2e"] is not None:
        line += f"  [ctr {rec['counter']:2d} {rec['e2e']}]"
    if rec["error"]:
        line += f"  ({rec['error']})"
    return line


def dump_messages(messages: Iterable[can.Message], codec: Codec, out: TextIO, as_json: bool = False,
                  flush: bool = False) -> int:
    """Decode and print every message; returns how many were printed."""
    tracker = E2ETracker()
    count = 0
    for msg in messages:
        rec = decode_record(msg, codec, tracker)
        out.write((json.dumps(rec, allow_nan=False) if as_json else format_line(rec)) + "\n")
        if flush:
            out.flush()
        count += 1
    return count


def live_messages(bus: can.BusABC, duration_s: float | None = None, max_frames: int | None = None,
                  clock: Callable[[], float] = time.monotonic) -> Iterator[can.Message]:
    """Frames from ``bus`` until ``max_frames`` or the absolute deadline ``duration_s`` from now."""
    deadline = None if duration_s is None else clock() + duration_s
    received = 0
    while max_frames is None or received < max_frames:
        timeout = LIVE_RECV_TIMEOUT_S
        if deadline is not None:
            remaining = deadline - clock()
            if remaining <= 0:
                return
            timeout = min(timeout, remaining)
        msg = bus.recv(timeout=timeout)  # blocks: no spinning
        if msg is not None:
            received += 1
            yield msg


def run(args: argparse.Namespace) -> int:
    codec = Codec(args.dbc) if args.dbc else Codec()
    if args.live:
        if args.log:
            raise ValueError("give either LOG or --live, not both")
        from rideblend_dbc.busconfig import open_bus

        kwargs = {k: v for k, v in (("interface", args.interface), ("channel", args.channel)) if v}
        try:
            bus = open_bus(args.interface, args.channel)
        except ValueError:
            raise  # already one clear line (e.g. no interface configured)
        except Exception as exc:  # python-can raises many types: one clear line for the user
            raise ValueError(f"--live: cannot open CAN bus {kwargs or '(python-can config)'}: {exc}") from exc
        try:
            dump_messages(live_messages(bus, args.duration, args.max_frames), codec, sys.stdout,
                          args.json, flush=True)
        except KeyboardInterrupt:
            pass  # Ctrl-C is the normal way to end a live dump
        finally:
            bus.shutdown()
        return 0
    if not args.log:
        raise ValueError("give a LOG file, or --live")
    path = Path(args.log)
    if not path.is_file():
        raise ValueError(f"LOG: no such file: {path}")
    reader = can.LogReader(path)
    try:
        messages: Iterable[can.Message] = reader
        if args.max_frames is not None:
            messages = itertools.islice(reader, args.max_frames)
        n = dump_messages(messages, codec, sys.stdout, args.json)
    finally:
        reader.stop()
    log.info("decoded %d frames from %s", n, path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dump", help="decode a candump log or a live bus with the rideblend DBC")
    p.add_argument("log", nargs="?", metavar="LOG", help="candump -L log (.log) or another python-can log format")
    p.add_argument("--live", action="store_true", help="read a python-can bus until Ctrl-C instead of a log")
    p.add_argument("--interface", "-i", help="python-can interface for --live (default: python-can config)")
    p.add_argument("--channel", "-c", help="python-can channel for --live (default: python-can config)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="--live: stop after S seconds")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of text")
    p.add_argument("--dbc", metavar="FILE", help="DBC file (default: the rideblend DBC)")
    p.set_defaults(func=run)

"""`rideblend record LOG`: record every frame on the configured bus to a candump ``-L`` log.

The log reads with ``rideblend dump LOG``, ``cantools decode dbc/rideblend.dbc < LOG`` and
python-can's ``can.LogReader``. SIGTERM and Ctrl-C stop it cleanly: frames already received are
written and the file is flushed and closed, so a stopped recorder never leaves a truncated log.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path

import can

from rideblend.options import add_bus_args
from rideblend_dbc.busconfig import open_bus

log = logging.getLogger(__name__)

#: Flush the log at least this often, so a reader (or a crash) sees at most this much missing.
FLUSH_INTERVAL_S = 0.2


class _StopFlag:
    def __init__(self) -> None:
        self.stop = False

    def __call__(self, signum, frame) -> None:  # signal handler
        self.stop = True


def record(bus: can.BusABC, path: Path, duration_s: float | None, stop: _StopFlag, channel_name: str = "can0") -> int:
    """Write every received frame to ``path`` until ``stop`` or ``duration_s``; returns the frame count."""
    n = 0
    t_end = None if duration_s is None else time.monotonic() + duration_s
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", buffering=1 << 16) as fh:
        last_flush = time.monotonic()
        while not stop.stop and (t_end is None or time.monotonic() < t_end):
            msg = bus.recv(0.05)
            now = time.monotonic()
            if msg is not None:
                fh.write(format_candump_line(msg, channel_name))
                n += 1
                # drain whatever else is queued without waiting
                while (msg := bus.recv(0)) is not None:
                    fh.write(format_candump_line(msg, channel_name))
                    n += 1
            if now - last_flush >= FLUSH_INTERVAL_S:
                fh.flush()
                last_flush = now
        # stop requested: take what is still queued, then close (flushes)
        while (msg := bus.recv(0)) is not None:
            fh.write(format_candump_line(msg, channel_name))
            n += 1
    return n


def format_candump_line(msg: can.Message, channel: str) -> str:
    """One candump ``-L`` line: ``(1700000000.123456) can0 0A0#0102...`` (classic CAN, 11/29-bit)."""
    if msg.is_error_frame:
        ident = f"{can.CAN_ERR_FLAG | can.CAN_ERR_BUSERROR:08X}"
    elif msg.is_extended_id:
        ident = f"{msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:03X}"
    data = "R" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return f"({msg.timestamp:.6f}) {channel} {ident}#{data}\n"


def _run(args: argparse.Namespace) -> int:
    bus = open_bus(args.interface, args.channel, receive_own_messages=False)
    stop = _StopFlag()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        if args.ready_file:
            Path(args.ready_file).write_text("ready\n")
        n = record(bus, Path(args.log), args.duration, stop, args.log_channel)
    finally:
        bus.shutdown()
    print(f"rideblend record: {n} frames -> {args.log}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record the bus to a candump -L log (complete after SIGTERM)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", metavar="LOG", help="output file (candump -L format)")
    add_bus_args(p)
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--log-channel", default="can0", help="channel name written in each log line (default can0)")
    p.add_argument("--ready-file", help=argparse.SUPPRESS)
    p.set_defaults(func=_run)

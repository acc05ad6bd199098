"""`rideblend record -f LOG` (or `rideblend record LOG`): record every frame on the bus to a log.

As ``python -m can.logger -f LOG``: the format follows LOG's suffix through python-can's own
writers (``can.Logger``): ``.log`` candump ``-L`` (read by ``rideblend dump LOG``, ``cantools decode
dbc/rideblend.dbc < LOG`` and ``can.LogReader``), ``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.mf4``
(only where the ``asammdf`` package is installed: ``pip install 'python-can[mf4]'``; without it
``.mf4`` is one clear error before the bus opens) and their ``.gz`` forms. Each line names the CAN
interface as the bus names its frames (:func:`rideblend_dbc.busconfig.log_channel_name`: ``can0`` on
the embedded bus, ``vcan0`` on SocketCAN), or ``--log-channel NAME``. Every frame kind (data, error, remote, CAN FD, 29-bit) is written; a frame the
chosen writer cannot represent is counted as ``unwritable``, never fatal (python-can's ``.csv``
has no CAN FD columns: it keeps an FD frame's bytes, not its FD and BRS flags; ``.log``,
``.asc`` and ``.blf`` keep both). SIGTERM and Ctrl-C stop it cleanly: the frames already
received are written and the file is flushed and closed, so a stopped
recorder never leaves a truncated log.

On exit the recorder prints one JSON summary line on stdout (:func:`record` returns it): frames
written, per kind, ``out_of_order`` (a frame stamped earlier than the one before it: a log that is
not time-ordered says so), ``unwritable``, and on SocketCAN the receive buffer it got and the
kernel's drop counter (``SO_RXQ_OVFL``): frames the kernel dropped because the recorder was slow.

``--batch-ms MS`` reads the bus every MS ms (absolute deadlines, :class:`rideblend_dbc.timing.Pacer`)
and writes what arrived since, instead of waking for every frame: a recorder on another core then
costs the processes it records no wake-up (``rideblend hil`` records so, beside its loop's core).
The log is the same where the interface stamps a frame when it is on the bus (the embedded bus's
broker stamp, its default; SocketCAN's kernel stamp), whenever it is read. An interface that stamps
a frame when it is read would stamp it up to MS late: the embedded bus with ``timestamps=receive``
is refused, and so is a bus with receive filters (python-can's ``recv(0)`` ends at the first frame
its filters drop, however many are still queued).
"""
from __future__ import annotations

import argparse
import json
import logging
import select
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from rideblend.options import OptionError, add_bus_args, add_range_arg, bus_options, check_option, file_error_text
from rideblend_dbc.busconfig import log_channel_name, open_bus
from rideblend_dbc.timing import Pacer
from rideblend_vbus import RideblendBus

log = logging.getLogger(__name__)

#: Flush the log at least this often, so a reader (or a crash) sees at most this much missing.
FLUSH_INTERVAL_S = 0.2
#: How long one receive call blocks [s]: bounds the reaction to a stop request (no spinning).
RECV_TIMEOUT_S = 0.05
#: ``--batch-ms`` range besides 0: at least 1 ms (a shorter period would wake the recorder all the time: a
#: spin by another name), at most the flush interval (a reader of the log still sees at most that much missing).
BATCH_MS_MIN = 1.0
BATCH_MS_MAX = FLUSH_INTERVAL_S * 1e3
#: How long the last drain after a stop waits for one more frame on a bus with receive filters: python-can's
#: ``recv(0)`` returns None at the first frame its filters drop, with frames still queued behind it.
FILTERED_DRAIN_S = 0.02
#: Receive buffer asked of the kernel on SocketCAN [bytes]: ~1 s of the full HIL traffic at the
#: kernel's per-frame accounting (a skb of ~1 KiB per CAN frame) on a 2800 frames/s bus, with a
#: factor of ~3: the recorder runs niced and may be off the CPU for a while.
SOCKETCAN_RCVBUF_BYTES = 8 << 20

# Linux socket options (not all exposed by the socket module).
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_TIMESPEC = struct.Struct("@ll")
_U32 = struct.Struct("@I")


class _StopFlag:
    def __init__(self) -> None:
        self.stop = False

    def __call__(self, signum, frame) -> None:  # signal handler
        self.stop = True


def parse_ancillary(ancillary: list[tuple[int, int, bytes]]) -> tuple[float | None, int | None]:
    """(kernel receive time [s], kernel drop counter) from one SocketCAN ``recvmsg`` ancillary list.

    The drop counter (``SO_RXQ_OVFL``) is the socket's running total of frames the kernel dropped
    because its receive queue was full; either value is None when its message is absent.
    """
    stamp = drops = None
    for level, kind, data in ancillary:
        if level != socket.SOL_SOCKET:
            continue
        if kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            stamp = sec + nsec * 1e-9
        elif kind == _SO_RXQ_OVFL and len(data) >= _U32.size:
            drops = _U32.unpack_from(data)[0]
    return stamp, drops


class SocketcanDropReader:
    """Receives from a python-can SocketCAN bus's socket itself, to read the kernel's drop counter.

    python-can's own receive path accepts only the timestamp as ancillary data, so with
    ``SO_RXQ_OVFL`` on, the frames are read here (same frame parsing: python-can's
    ``dissect_can_frame``). Also asks for :data:`SOCKETCAN_RCVBUF_BYTES` of receive buffer.
    """

    def __init__(self, bus: can.BusABC, rcvbuf_bytes: int = SOCKETCAN_RCVBUF_BYTES) -> None:
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import dissect_can_frame

        self._dissect = dissect_can_frame
        self._c = constants
        self._bus = bus
        self.sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):  # FORCE needs CAP_NET_ADMIN; else capped by rmem_max
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf_bytes)
                break
            except OSError:
                continue
        self.rcvbuf_bytes = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        self.kernel_drops = 0
        self._anc_size = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)
        self._channel = getattr(bus, "channel", None)

    def recv(self, timeout: float) -> can.Message | None:
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not ready:
            return None
        cf, anc, flags, _addr = self.sock.recvmsg(self._c.CANFD_MTU, self._anc_size)
        stamp, drops = parse_ancillary(anc)
        if drops is not None:
            self.kernel_drops = drops
        can_id, dlc, fd_flags, data = self._dissect(cf)
        ext = bool(can_id & self._c.CAN_EFF_FLAG)
        msg = can.Message(
            timestamp=stamp if stamp is not None else time.time(),
            channel=self._channel,
            arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
            is_extended_id=ext,
            is_remote_frame=bool(can_id & self._c.CAN_RTR_FLAG),
            is_error_frame=bool(can_id & self._c.CAN_ERR_FLAG),
            is_fd=len(cf) == self._c.CANFD_MTU,
            bitrate_switch=bool(fd_flags & self._c.CANFD_BRS),
            error_state_indicator=bool(fd_flags & self._c.CANFD_ESI),
            is_rx=not bool(flags & socket.MSG_DONTROUTE),
            dlc=dlc,
            data=data,
            check=False,
        )
        return msg if self._bus._matches_filters(msg) else None  # type: ignore[attr-defined]


#: Frame kinds python-can's writer for a suffix drops with only a log warning (its ``.trc`` writer
#: writes no error, remote or CAN FD frame): counted as ``unwritable`` here, never counted as written.
DROPPED_BY_WRITER: dict[str, tuple[str, ...]] = {".trc": ("is_error_frame", "is_remote_frame", "is_fd")}


def _dropped_kinds(path: Path) -> tuple[str, ...]:
    return DROPPED_BY_WRITER.get(_format_suffix(path), ())


def new_summary() -> dict[str, Any]:
    """The recorder's counters, all zero (the keys of its JSON summary)."""
    return {"frames": 0, "error": 0, "remote": 0, "fd": 0, "extended": 0, "out_of_order": 0, "unwritable": 0,
            "kernel_drops": None, "rcvbuf_bytes": None}


def count_frame(summary: dict[str, Any], msg: can.Message, last_t: float | None) -> None:
    """Count *msg* by kind in *summary*; an earlier timestamp than *last_t* counts as out of order."""
    summary["error"] += bool(msg.is_error_frame)
    summary["remote"] += bool(msg.is_remote_frame)
    summary["fd"] += bool(msg.is_fd)
    summary["extended"] += bool(msg.is_extended_id)
    if last_t is not None and msg.timestamp < last_t:
        summary["out_of_order"] += 1


def _format_suffix(path: Path) -> str:
    """The suffix that picks the writer (``.asc`` of ``x.asc.gz``), lower case, or ''."""
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return suffixes[-1] if suffixes else ""


def check_log_path(path: Path, flag: str = "-f") -> None:
    """OptionError (naming *flag* and the file) unless python-can can write a log at *path*: a known
    suffix, ``.mf4`` only with asammdf installed, not a directory. Checked before the bus opens."""
    where = f"{flag} {path}".strip()
    suffix = _format_suffix(path)
    known = sorted(set(can.io.logger.MESSAGE_WRITERS) - {".txt"})
    if suffix not in known:
        raise OptionError(f"{where}: unknown log format {suffix or '(no suffix)'!r}; the suffix picks it, as "
                          f"can.logger does: one of {', '.join(known)} (each also as .gz)")
    if suffix == ".mf4":
        try:
            import asammdf  # noqa: F401  (python-can's MF4 writer needs it)
        except ImportError:
            raise OptionError(f"{where}: .mf4 needs the asammdf package, not installed here "
                              "(pip install 'python-can[mf4]'), or record .blf/.asc and convert") from None
    if path.is_dir():
        raise OptionError(f"{where}: is a directory, expected a log file name")


def open_writer(path: Path, flag: str = "-f") -> Any:
    """python-can's writer for *path*'s suffix; a file that cannot be created is one OptionError line."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return can.Logger(path)
    except (OSError, NotImplementedError, ValueError) as exc:
        raise OptionError(file_error_text(flag, path, exc)) from None


def batch_ms_allowed(batch_ms: float) -> bool:
    """True for a ``--batch-ms`` period the recorder takes: 0 (wake for every frame) or
    [BATCH_MS_MIN, BATCH_MS_MAX] (False for NaN)."""
    return batch_ms == 0.0 or BATCH_MS_MIN <= batch_ms <= BATCH_MS_MAX


def _has_filters(bus: can.BusABC) -> bool:
    """True if *bus* has receive filters (python-can's ``recv(0)`` then ends at the first frame they drop)."""
    return bool(getattr(bus, "filters", None))


def batch_refusal(bus: can.BusABC) -> str | None:
    """Why *bus* cannot be recorded in batches (module docstring, ``--batch-ms``), or None."""
    if _has_filters(bus):
        return ("a bus with receive filters cannot be read in batches (python-can's recv(0) ends at the first "
                "frame they drop, with frames still queued): record it unfiltered")
    if isinstance(bus, RideblendBus) and bus.timestamps == "receive":
        return ("a bus that stamps frames when they are read (timestamps=receive) would stamp them up to a "
                "batch late: open it with timestamps=bus")
    return None


def record(bus: can.BusABC, path: Path, duration_s: float | None, stop: _StopFlag, channel_name: str | None = None,
           recv: Callable[[float], can.Message | None] | None = None, batch_s: float = 0.0,
           clock_ns: Callable[[], int] = time.monotonic_ns, sleep_s: Callable[[float], None] = time.sleep) -> dict[str, Any]:
    """Write every received frame to *path* with python-can's writer for its suffix until *stop* or
    *duration_s*; returns the summary (:func:`new_summary`'s keys). *recv* replaces ``bus.recv``.
    Each frame's channel is written as :func:`log_channel_name` of its own (*channel_name* wins).
    ``batch_s`` > 0: sleep to a deadline every ``batch_s`` and write what is queued then (module
    docstring, ``--batch-ms``) instead of blocking in ``recv`` (*clock_ns*, *sleep_s*: its pacing)."""
    if batch_s > 0:
        if not batch_ms_allowed(batch_s * 1e3):
            raise ValueError(f"batch_s: must be 0 or in [{BATCH_MS_MIN * 1e-3:g}, {BATCH_MS_MAX * 1e-3:g}] s, "
                             f"got {batch_s!r}")
        refusal = batch_refusal(bus)
        if refusal is not None:
            raise ValueError(f"batch_s: {refusal}, or record with batch_s=0")
    recv = recv or bus.recv
    drain_s = FILTERED_DRAIN_S if _has_filters(bus) else 0.0
    summary = new_summary()
    t_end = None if duration_s is None else time.monotonic() + duration_s
    writer = open_writer(path)
    dropped_kinds = _dropped_kinds(path)
    last_t: float | None = None
    last_warn = -1e9

    def write(msg: can.Message) -> None:
        nonlocal last_t, last_warn
        msg.channel = log_channel_name(msg.channel, channel_name)  # a CAN interface name, never a HOST:PORT
        try:
            for kind in dropped_kinds:
                if getattr(msg, kind):
                    raise ValueError(f"{path.suffix} logs have no {kind[3:].replace('_', ' ')}s")
            writer.on_message_received(msg)
        except Exception as exc:  # a frame this format cannot hold: counted, never fatal
            summary["unwritable"] += 1
            now = time.monotonic()
            if now - last_warn > 1.0:
                last_warn = now
                log.warning("%s: cannot write %s: %s (%d so far)", path, msg, exc, summary["unwritable"])
            return
        summary["frames"] += 1
        count_frame(summary, msg, last_t)
        last_t = msg.timestamp if last_t is None else max(last_t, msg.timestamp)

    try:
        last_flush = time.monotonic()
        pacer = Pacer(round(batch_s * 1e9), clock_ns=clock_ns, sleep_s=sleep_s) if batch_s > 0 else None
        while not stop.stop and (t_end is None or time.monotonic() < t_end):
            if pacer is not None:
                pacer.advance(pacer.wait())  # asleep, not in recv: the frames that come meanwhile wake no one
                msg = recv(0)
            else:
                msg = recv(RECV_TIMEOUT_S)
            if msg is not None:
                write(msg)
                while (msg := recv(0)) is not None:  # drain whatever else is queued without waiting
                    write(msg)
            now = time.monotonic()
            if now - last_flush >= FLUSH_INTERVAL_S:
                _flush(writer)
                last_flush = now
        # stop requested: take what is still queued, then close (flushes). On the embedded bus a
        # round trip through the broker first: every frame it forwarded before is then queued here
        if isinstance(bus, RideblendBus):
            bus.flush_tx_buffer()
        while (msg := recv(drain_s)) is not None:
            write(msg)
    finally:
        writer.stop()
    return summary


def _flush(writer: Any) -> None:
    fh = getattr(writer, "file", None)
    if fh is not None and not fh.closed:
        fh.flush()


def log_path_of(args: argparse.Namespace) -> tuple[Path, str]:
    """(the log file, the flag that named it) from ``-f FILE`` or the positional LOG (one of them)."""
    if args.log_file and args.log and args.log_file != args.log:
        raise OptionError(f"-f {args.log_file}: a second log file {args.log} given as LOG: give one")
    if args.log_file:
        return Path(args.log_file), "-f"
    if args.log:
        return Path(args.log), ""
    raise OptionError("-f/--file-name: required (the log to write; its suffix picks the format, .log = candump -L)")


def _run(args: argparse.Namespace) -> int:
    path, flag = log_path_of(args)
    check_log_path(path, flag)
    if args.duration is not None:
        check_option("duration_s", args.duration)
    if not batch_ms_allowed(args.batch_ms):
        raise OptionError(f"--batch-ms: must be 0 (wake for every frame) or in [{BATCH_MS_MIN:g}, {BATCH_MS_MAX:g}] ms "
                          f"(a shorter period is a spin; at most the log's flush interval), got {args.batch_ms!r}")
    log_channel_name(None, args.log_channel)  # a bad --log-channel is an error before the bus opens
    bus = open_bus(args.interface, args.channel, **{**bus_options(args), "receive_own_messages": False})
    refusal = batch_refusal(bus) if args.batch_ms else None
    if refusal is not None:
        bus.shutdown()
        raise OptionError(f"--batch-ms {args.batch_ms:g}: {refusal}, or record with --batch-ms 0")
    stop = _StopFlag()
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    drop_reader = None
    try:
        if getattr(bus, "socket", None) is not None and type(bus).__name__ == "SocketcanBus":
            try:
                drop_reader = SocketcanDropReader(bus)
            except OSError as exc:  # kernel without SO_RXQ_OVFL: record anyway, say drops are unknown
                log.warning("SocketCAN drop counter unavailable (%s): kernel drops not reported", exc)
        if args.ready_file:
            Path(args.ready_file).write_text("ready\n")
        summary = record(bus, path, args.duration, stop, args.log_channel,
                         recv=drop_reader.recv if drop_reader else None, batch_s=args.batch_ms * 1e-3)
    finally:
        bus.shutdown()
    if drop_reader is not None:
        summary["kernel_drops"] = drop_reader.kernel_drops
        summary["rcvbuf_bytes"] = drop_reader.rcvbuf_bytes
    print(json.dumps({"record": summary, "log": str(path)}), flush=True)
    extra = ", ".join(f"{k} {summary[k]}" for k in ("error", "remote", "fd", "extended", "out_of_order", "unwritable",
                                                     "kernel_drops") if summary[k])
    print(f"rideblend record: {summary['frames']} frames{f' ({extra})' if extra else ''} -> {path}", file=sys.stderr)
    if summary["kernel_drops"]:
        log.warning("the kernel dropped %d frames: %s is incomplete", summary["kernel_drops"], path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record the bus to a log (candump -L .log, .asc, .blf, .csv ...; complete after SIGTERM)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", nargs="?", metavar="LOG", help="the log file, as -f (kept for scripts)")
    p.add_argument("-f", "--file-name", "--file_name", dest="log_file", metavar="FILE",
                   help="the log file; its suffix picks the format as can.logger does (.log = candump -L, .asc, .blf, "
                        ".csv, .trc, .mf4 with asammdf, each also .gz)")
    add_bus_args(p)
    add_range_arg(p, "duration_s", "stop after this many seconds", default_text="until Ctrl-C/SIGTERM")
    p.add_argument("--log-channel", metavar="NAME", help="CAN interface name written in each log line (default: the "
                                                           "bus's own, can0 on the embedded bus)")
    p.add_argument("--batch-ms", type=float, default=0.0, metavar="MS",
                   help="read the bus every MS ms and write what arrived since, instead of waking for every frame "
                        f"(a recorder that costs the processes it records no wake-up): 0 or [{BATCH_MS_MIN:g}, "
                        f"{BATCH_MS_MAX:g}] (default 0: wake for every frame, as candump)")
    p.add_argument("--ready-file", help=argparse.SUPPRESS)
    p.set_defaults(func=_run)

"""`rideblend bus`: run the loopback virtual CAN bus broker in the foreground.

Buses join with ``can.Bus(interface="rideblend", channel="HOST:PORT")``; see
:mod:`rideblend_vbus` for the channel format. Stops cleanly on Ctrl-C or SIGTERM.
"""
from __future__ import annotations

import argparse
import logging
import math
import select
import signal
import socket

import rideblend_vbus as vbus
from rideblend_vbus.channel import normalise_host

log = logging.getLogger(__name__)

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def wait_stop_signal(alive, wake: socket.socket, poll_s: float = 1.0) -> int | None:
    """Block until a stop signal (SIGINT/SIGTERM) arrives and return its number, or None as soon
    as ``alive()`` is false (checked every *poll_s*; a signal wakes it at once).

    *wake* is the reading end of the socket pair given to :func:`signal.set_wakeup_fd`: Python's
    C-level handler writes the number of each signal there, so the number read is the signal that
    really came (``sigtimedwait``, used before, could hand back an uninitialised siginfo after
    SIGSTOP/SIGCONT); ``select`` retries by itself when a signal interrupts it. Numbers of other
    signals are ignored.
    """
    while True:
        readable, _, _ = select.select([wake], [], [], poll_s)
        if readable:
            try:
                data = wake.recv(64)
            except BlockingIOError:
                data = b""
            for signo in data:
                if signo in _STOP_SIGNALS:
                    return signo
        elif not alive():
            return None


def _ignore(signo: int, frame: object) -> None:
    """The Python-level handler: nothing to do here, the wakeup fd carries the signal."""


def run(args: argparse.Namespace) -> int:
    max_age_ms = args.max_frame_age_ms
    if not (math.isfinite(max_age_ms) and max_age_ms >= 0):
        raise ValueError(f"--max-frame-age-ms: must be >= 0 (0: never drop), got {max_age_ms!r}")
    if args.max_connections < 1:  # (argparse made it an int) checked here: the message names this flag
        raise ValueError(f"--max-connections: must be an integer >= 1, got {args.max_connections!r}")
    # Block the stop signals while the broker thread starts (threads inherit the mask), so they
    # are only ever delivered to this thread, never inside the proxy's poll.
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    wake_r, wake_w = socket.socketpair()
    old_handlers = {}
    old_fd = None
    try:
        for sock in (wake_r, wake_w):
            sock.setblocking(False)
        # refused here with this command's own flag in the message (the library names its keyword)
        normalise_host(args.host, args.allow_remote, opt_in="--allow-remote binds it, exposing the bus to other machines")
        broker = vbus.Broker(args.host, args.port, allow_remote=args.allow_remote,
                             max_frame_age_s=max_age_ms * 1e-3 if max_age_ms > 0 else None,
                             max_connections=args.max_connections).start()
        try:
            old_fd = signal.set_wakeup_fd(wake_w.fileno(), warn_on_full_buffer=False)
            for s in _STOP_SIGNALS:
                old_handlers[s] = signal.signal(s, _ignore)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)  # pending ones arrive now
            print(
                f"rideblend bus: channel {broker.channel} (TCP, one connection per bus); Ctrl-C stops",
                flush=True,
            )
            signo = wait_stop_signal(lambda: broker.alive, wake_r)
            if signo is None:
                raise RuntimeError(f"rideblend bus broker on {broker.channel} stopped unexpectedly")
            log.info("rideblend bus: %s received, stopping", signal.Signals(signo).name)
        finally:
            broker.close()
            if broker.frames_dropped_stale:
                log.warning("rideblend bus: %d stale frames dropped", broker.frames_dropped_stale)
            if broker.frames_dropped_queue_full:
                log.warning("rideblend bus: %d frames dropped for readers that fell %d bytes behind",
                            broker.frames_dropped_queue_full, vbus.channel.QUEUE_BYTES)
            if broker.connections_closed_malformed:
                log.warning("rideblend bus: %d connections closed whose stream lost its framing",
                            broker.connections_closed_malformed)
            if broker.connections_refused:
                log.warning("rideblend bus: %d connections refused beyond --max-connections %d",
                            broker.connections_refused, broker.max_connections)
            if broker.connections_closed_silent:
                log.warning("rideblend bus: %d silent connections closed at --max-connections %d to make room",
                            broker.connections_closed_silent, broker.max_connections)
        print("rideblend bus: stopped", flush=True)
        return 0
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)
        if old_fd is not None:
            signal.set_wakeup_fd(old_fd)
        wake_r.close()
        wake_w.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bus",
        help="run the loopback virtual CAN bus broker (python-can interface 'rideblend')",
        description=(
            "Run the virtual CAN bus broker until Ctrl-C/SIGTERM. Each bus connects to its TCP PORT; "
            "their channel string is HOST:PORT."
        ),
    )
    p.add_argument("--host", default=vbus.DEFAULT_HOST, help=f"loopback address to bind (default {vbus.DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=vbus.DEFAULT_PORT,
                   help=f"TCP port; 0 picks a free one (default {vbus.DEFAULT_PORT})")
    p.add_argument("--allow-remote", action="store_true", help="allow binding a non-loopback address (exposes the bus)")
    p.add_argument("--max-frame-age-ms", type=float, default=vbus.MAX_FRAME_AGE_S * 1e3,
                   help=("drop frames older than this by their sender's clock (default %(default)g; 0: never). "
                         "With --allow-remote the machines' clocks must agree to well within it"))
    p.add_argument("--max-connections", type=int, default=vbus.broker.MAX_CONNECTIONS,
                   help=("connections served at once (default %(default)d): at the limit a new one replaces the "
                         "oldest that has sent nothing for 1 s, else it is closed; both counted. Each may queue 2^20 "
                         "frames for a slow reader, so this caps the broker's queues"))
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    """``python -m rideblend.bus``: the same command without loading the other subcommands."""
    import sys

    from rideblend.cli import Parser  # no prefix abbreviation, as every rideblend parser

    parser = Parser(prog="rideblend")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bus", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        return args.func(args)
    except Exception as exc:  # one line, as in rideblend.cli
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

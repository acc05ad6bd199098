"""`rideblend bus`: run the loopback virtual CAN bus broker in the foreground.

Buses join with ``can.Bus(interface="rideblend", channel="HOST:PORT")``; see
:mod:`rideblend_vbus` for the channel format. Stops cleanly on Ctrl-C or SIGTERM.
"""
from __future__ import annotations

import argparse
import logging
import signal

import rideblend_vbus as vbus

log = logging.getLogger(__name__)

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def wait_stop_signal(alive, poll_s: float = 1.0, wait=signal.sigtimedwait) -> int | None:
    """Block until a stop signal (SIGINT/SIGTERM, blocked by the caller) arrives and return its number,
    or None as soon as ``alive()`` is false (checked every *poll_s*; a signal wakes it at once).

    ``sigtimedwait`` may return a siginfo that names no signal we asked for: after SIGSTOP/SIGCONT
    Python retries the interrupted call and, when the timeout has meanwhile run out, hands back an
    uninitialised siginfo (a random si_signo). Only a signal of the set counts; anything else is
    a timeout. *wait* is ``signal.sigtimedwait`` (a parameter for tests).
    """
    while True:
        info = wait(_STOP_SIGNALS, poll_s)
        if info is not None and info.si_signo in _STOP_SIGNALS:
            return info.si_signo
        if not alive():
            return None


def run(args: argparse.Namespace) -> int:
    # Block the stop signals before the broker thread starts (threads inherit the mask),
    # so they are taken synchronously by sigtimedwait below, never inside the proxy.
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        broker = vbus.Broker(args.host, args.port, allow_remote=args.allow_remote).start()
        try:
            print(
                f"rideblend bus: channel {broker.channel} "
                f"(buses publish to {broker.pub_endpoint}, subscribe at {broker.sub_endpoint}); Ctrl-C stops",
                flush=True,
            )
            signo = wait_stop_signal(lambda: broker.alive)
            if signo is None:
                raise RuntimeError(f"rideblend bus broker on {broker.channel} stopped unexpectedly")
            log.info("rideblend bus: %s received, stopping", signal.Signals(signo).name)
        finally:
            broker.close()
        print("rideblend bus: stopped", flush=True)
        return 0
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bus",
        help="run the loopback virtual CAN bus broker (python-can interface 'rideblend')",
        description=(
            "Run the virtual CAN bus broker until Ctrl-C/SIGTERM. Buses publish to PORT and "
            "subscribe at PORT+1; their channel string is HOST:PORT."
        ),
    )
    p.add_argument("--host", default=vbus.DEFAULT_HOST, help=f"loopback address to bind (default {vbus.DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=vbus.DEFAULT_PORT,
                   help=f"publish port; PORT+1 is the subscribe port; 0 picks a free pair (default {vbus.DEFAULT_PORT})")
    p.add_argument("--allow-remote", action="store_true", help="allow binding a non-loopback address (exposes the bus)")
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    """``python -m rideblend.bus``: the same command without loading the other subcommands."""
    import sys

    parser = argparse.ArgumentParser(prog="rideblend")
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

"""The one `rideblend` command: one subcommand per tool module.

Each module named in :data:`COMMANDS` exposes ``register(subparsers)``, which adds its
parser and sets ``func`` (``args -> int`` exit code). Errors print one line
(``error: ...``) unless ``--debug`` is given.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

#: Subcommand modules inside the ``rideblend`` package, in help order.
COMMANDS = (
    "analyze",
    "bench",
    "bus",
    "busload",
    "dump",
    "controller",
    "calibrate",
    "record",
    "hil",
    "plant",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rideblend",
        description="Ride blending for in-wheel motors: paper model, firmware, plant and HIL.",
    )
    parser.add_argument("--debug", action="store_true", help="full tracebacks and debug logging")
    parser.add_argument("-v", "--verbose", action="store_true", help="info-level logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"rideblend.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`rideblend dump LOG | head`): stop quietly, as cat and candump do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # one line for users; --debug for developers
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

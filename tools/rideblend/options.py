"""What every subcommand's options share: the option error, the bus flags, range checks.

An option that is out of range raises :class:`OptionError` (a ValueError) whose message starts
with the flag (``--speed: must be within (0, 100] m/s, got -1``); ``rideblend.cli`` prints it as one
``error: ...`` line.
"""
from __future__ import annotations

import argparse
import math


class OptionError(ValueError):
    """A command-line option is invalid; the message names the flag, the bound and the value."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """-i/--interface, -c/--channel: flags win, else python-can's configuration (CAN_INTERFACE,
    CAN_CHANNEL, config file); see :mod:`rideblend_dbc.busconfig`."""
    p.add_argument("-i", "--interface", help="python-can interface (default: python-can's configuration)")
    p.add_argument("-c", "--channel", help="python-can channel (default: python-can's configuration)")


def check_range(flag: str, value: float, lo: float | None = None, hi: float | None = None, *,
                lo_open: bool = False, unit: str = "") -> float:
    """``value`` if it is a finite number within [lo, hi] ((lo, hi] with ``lo_open``), else OptionError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        u = f" {unit}" if unit else ""
        if lo is not None and hi is not None:
            bound = f"within {'(' if lo_open else '['}{lo:g}, {hi:g}]{u}"
        elif lo is not None:
            bound = f"{'>' if lo_open else '>='} {lo:g}{u}"
        elif hi is not None:
            bound = f"<= {hi:g}{u}"
        else:
            bound = "a finite number"
        raise OptionError(f"{flag}: must be {bound}, got {value!r}")
    return value

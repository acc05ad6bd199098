"""What every subcommand's options share: the option error, the bus flags, range checks.

An option that is out of range raises :class:`OptionError` (a ValueError) whose message starts
with the flag (``--speed: must be a finite number in (0, 100] m/s, got -1.0``); ``rideblend.cli`` prints it as one
``error: ...`` line.
"""
from __future__ import annotations

import argparse

from rideblend_dbc.config import ConfigError, check, number


class OptionError(ValueError):
    """A command-line option is invalid; the message names the flag, the bound and the value."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """-i/--interface, -c/--channel: flags win, else python-can's configuration (CAN_INTERFACE,
    CAN_CHANNEL, config file); see :mod:`rideblend_dbc.busconfig`."""
    p.add_argument("-i", "--interface", help="python-can interface (default: python-can's configuration)")
    p.add_argument("-c", "--channel", help="python-can channel (default: python-can's configuration)")


def check_range(flag: str, value: float, lo: float | None = None, hi: float | None = None, *,
                lo_open: bool = False, unit: str = "") -> float:
    """``value`` (as float) if it is a finite number within [lo, hi] ((lo, hi] with ``lo_open``), else
    OptionError -- the same bound rule and wording as the data files' (:mod:`rideblend_dbc.config`)."""
    try:
        return check(number(lo, hi, lo_open=lo_open), flag, value)
    except ConfigError as exc:
        raise OptionError(f"{flag}: must be {exc.bound}{' ' + unit if unit else ''}, got {value!r}") from None

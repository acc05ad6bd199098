"""Shared by tests that must see no python-can configuration at all (no tests here)."""
from __future__ import annotations

import os
from pathlib import Path

import can
import pytest


def clear_can_config(monkeypatch: pytest.MonkeyPatch, home: Path, cwd: Path) -> None:
    """No env, no ``can.rc``, no config file under HOME or the working directory: ``home`` and ``cwd``
    are fresh directories the caller owns (skips where ``/etc/can.conf`` always configures a bus)."""
    if os.path.exists("/etc/can.conf"):
        pytest.skip("/etc/can.conf exists on this machine: python-can always finds a configuration")
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    home.mkdir(exist_ok=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home / ".config"))
    monkeypatch.setattr(can, "rc", {})
    cwd.mkdir(exist_ok=True)
    monkeypatch.chdir(cwd)

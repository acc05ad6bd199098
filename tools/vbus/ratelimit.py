"""One gate for the bus's rate-limited log lines: a flood of one kind of event logs once a second.

Each counted event (a dropped frame, a refused connection, ...) keeps its own count; its log line
says the count so far, so what the gate holds back is never lost, only not repeated.
"""
from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["LogGate"]


class LogGate:
    """``due()`` is True at most once per ``period_s`` on ``clock_s`` (the monotonic clock), the
    first time at once."""

    __slots__ = ("period_s", "_clock_s", "_last_s")

    def __init__(self, period_s: float = 1.0, clock_s: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self._clock_s = clock_s
        self._last_s = -1e9

    def due(self) -> bool:
        now = self._clock_s()
        if now - self._last_s > self.period_s:
            self._last_s = now
            return True
        return False

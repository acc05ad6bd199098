"""Torque plausibility: does each inverter apply the torque the controller asked of it?

The controller keeps the front per-motor torque it requested, with the monotonic time of each request,
in a preallocated ring (:class:`TorqueHistory`). An inverter's TqActual, sampled when its status frame
was sent, must lie within the range of what was requested of that motor over the ``window_ns`` before
(a first-order motor lag's output is a weighted mean of its past inputs, so it lies within their range,
up to a residual exp(-window/tau) of older ones), widened by ``tol_nm``. Rear motors were asked the
negated front torque. Anything else -- a wrong sign, a torque nobody here requested (a second sender on
our IDs), an inverter that does not follow -- is a mismatch.
"""
from __future__ import annotations

import math

#: Ring size: four times the requests of a 100 ms window at the fastest control period (1 ms), so a
#: burst of cycles inside one window cannot push the requests that explain a torque out of the ring.
HISTORY_SLOTS = 512


class TorqueHistory:
    """The front per-motor torque requests of the last cycles, with their times (allocation-free)."""

    __slots__ = ("t_ns", "torque_nm", "head", "count", "records", "_last_query", "_last_range")

    def __init__(self) -> None:
        self.t_ns = [0] * HISTORY_SLOTS
        self.torque_nm = [0.0] * HISTORY_SLOTS
        self.head = 0
        self.count = 0
        #: requests recorded so far (the ring's contents change with it and only with it)
        self.records = 0
        # the last range_nm question (t_from, t_to, records) and its answer: the four inverters' status
        # frames of one cycle ask the same question
        self._last_query: tuple | None = None
        self._last_range = (0.0, 0.0)

    def record(self, now_ns: int, front_nm: float) -> None:
        """The request sent in the cycle at ``now_ns``."""
        h = self.head
        self.t_ns[h] = now_ns
        self.torque_nm[h] = front_nm
        self.head = (h + 1) % HISTORY_SLOTS
        self.records += 1
        if self.count < HISTORY_SLOTS:
            self.count += 1

    def amend_last(self, front_nm: float) -> None:
        """The last request recorded was not sent: *front_nm* was (the shell withheld it)."""
        if self.count:
            self.torque_nm[(self.head - 1) % HISTORY_SLOTS] = front_nm
            self.records += 1  # (the ring changed: the cached answer is void)

    def range_nm(self, t_from_ns: int, t_to_ns: int) -> tuple[float, float]:
        """(min, max) front request in force during [t_from, t_to]: every request made in it and the one
        in force when it began (0 before the first request). The answer depends on nothing else, so the
        same question with no request recorded since gets the last answer without a walk of the ring."""
        query = (t_from_ns, t_to_ns, self.records)
        if query == self._last_query:
            return self._last_range
        self._last_query = query
        self._last_range = r = self._range_nm(t_from_ns, t_to_ns)
        return r

    def _range_nm(self, t_from_ns: int, t_to_ns: int) -> tuple[float, float]:
        lo = hi = 0.0
        found = False  # a request in the window yet
        t_ns, tq = self.t_ns, self.torque_nm
        i = self.head
        for _ in range(self.count):
            i = i - 1 if i else HISTORY_SLOTS - 1
            t = t_ns[i]
            if t > t_to_ns:
                continue
            x = tq[i]
            if not found:
                lo = hi = x
                found = True
            elif x < lo:
                lo = x
            elif x > hi:
                hi = x
            if t <= t_from_ns:  # the request in force at the window's start: older ones are over
                break
        else:
            if self.count < HISTORY_SLOTS:
                # the history begins inside the window: before the first request the torque was 0
                if not found:
                    lo = hi = 0.0
                elif 0.0 < lo:
                    lo = 0.0
                elif 0.0 > hi:
                    hi = 0.0
            else:
                # more requests inside the window than the ring holds (a burst): unknown, so no verdict
                return -math.inf, math.inf
        return lo, hi


def torque_plausible(actual_nm: float, lo_nm: float, hi_nm: float, tol_nm: float) -> bool:
    """True if ``actual_nm`` lies within [lo - tol, hi + tol] (False for NaN)."""
    return lo_nm - tol_nm <= actual_nm <= hi_nm + tol_nm

"""Time on the bus: fixed-step loops on absolute deadlines, and the statistics of when things happened.

Every node of the bus runs on the cycle times of the contract (``GenMsgCycleTime``): the controller
timer, the plant's real-time loop and the bus benchmark all pace with one :class:`Pacer`, so they
share one rule for a late wake-up: deadlines are absolute (``t0 + n * period`` on the monotonic
clock, never "now + period", so nothing drifts), the loop sleeps until its deadline (it never spins:
two cores only, and a spin under SCHED_FIFO stalls the machine), and a deadline already in the past
is *skipped and counted*, never replayed in a catch-up burst.

Latency and step-time figures use one percentile rule everywhere, the nearest rank (the smallest
sample with at least q % of the samples at or below it, as HdrHistogram and most latency tools
report): :func:`percentiles` for samples, :class:`Histogram` for a preallocated fixed-bin count
that a real-time loop can update without allocating.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence

__all__ = ["CONTROL_PERIOD_MS_MAX", "CONTROL_PERIOD_MS_MIN", "Histogram", "Pacer", "nearest_rank", "percentiles"]

#: Periods (ms) the control-rate frames (RB_IMU, RB_TorqueReq_F/R: 2 ms in the DBC) may run at, for the
#: controller and the plant alike: 1..10 ms (at 1 ms the cyclic frames load the 500 kbit/s bus to 78.5 %,
#: ``rideblend busload --period-ms 1``). The one definition of the range.
CONTROL_PERIOD_MS_MIN = 1.0
CONTROL_PERIOD_MS_MAX = 10.0

#: Percentiles every report gives, besides the maximum.
DEFAULT_QUANTILES = (50.0, 99.0)


class Pacer:
    """Absolute deadlines ``start + n * period_ns`` on an injectable monotonic clock.

    The first deadline is one period after ``start_ns`` (default: the clock now). Use::

        now = pacer.wait()                 # sleep until the deadline (no spinning)
        late = pacer.lateness_ns(now)      # how late the wake-up was, >= 0
        ... work for this deadline ...
        skipped = pacer.advance(now)       # next deadline; past ones are skipped and counted

    :attr:`skipped` counts every deadline skipped so far.
    """

    __slots__ = ("period_ns", "deadline_ns", "skipped", "_clock", "_sleep")

    def __init__(self, period_ns: int, *, start_ns: int | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep_s: Callable[[float], None] = time.sleep) -> None:
        if not (isinstance(period_ns, int) and period_ns > 0):
            raise ValueError(f"period_ns: must be a positive integer, got {period_ns!r}")
        self.period_ns = period_ns
        self._clock = clock_ns
        self._sleep = sleep_s
        self.deadline_ns = (clock_ns() if start_ns is None else start_ns) + period_ns
        self.skipped = 0

    def wait(self) -> int:
        """Sleep until the current deadline if it is still ahead; returns the clock after (ns)."""
        now = self._clock()
        if now < self.deadline_ns:
            self._sleep((self.deadline_ns - now) * 1e-9)
            now = self._clock()
        return now

    def lateness_ns(self, now_ns: int) -> int:
        """How far ``now_ns`` is behind the current deadline (0 when early or on time)."""
        late = now_ns - self.deadline_ns
        return late if late > 0 else 0

    def skip_missed(self, now_ns: int) -> int:
        """If ``now_ns`` is past the current deadline, move to the first deadline after it; returns
        how many deadlines were skipped (0 when the current one is still ahead or exactly now)."""
        d = self.deadline_ns
        if now_ns <= d:
            return 0
        n = (now_ns - d) // self.period_ns + 1
        self.deadline_ns = d + n * self.period_ns
        self.skipped += n
        return n

    def advance(self, now_ns: int | None = None) -> int:
        """Move to the next deadline; with ``now_ns``, skip those already past it (see
        :meth:`skip_missed`). Returns how many were skipped."""
        self.deadline_ns += self.period_ns
        return 0 if now_ns is None else self.skip_missed(now_ns)

    def rearm(self, deadline_ns: int) -> None:
        """Put the next deadline at ``deadline_ns`` (a watchdog re-armed by an event)."""
        self.deadline_ns = deadline_ns


def nearest_rank(n: int, q: float) -> int:
    """1-based rank of the q-th percentile (0 < q <= 100) among n samples: ceil(q/100 * n), >= 1."""
    return max(1, min(n, math.ceil(q / 100.0 * n - 1e-9)))


def _key(q: float) -> str:
    return f"p{q:g}".replace(".", "_")


def percentiles(values: Iterable[float], quantiles: Sequence[float] = DEFAULT_QUANTILES) -> dict:
    """``{"p50": .., "p99": .., "max": ..}`` of the samples by nearest rank; None for no samples.

    NaN samples are ignored (a value that was never measured is not a latency).
    """
    v = sorted(x for x in values if x == x)
    out: dict = {_key(q): None for q in quantiles}
    out["max"] = None
    if v:
        for q in quantiles:
            out[_key(q)] = v[nearest_rank(len(v), q) - 1]
        out["max"] = v[-1]
    return out


class Histogram:
    """Counts of samples in ``bins`` fixed bins of width ``bin_width`` from 0 (the last bin also
    collects everything above); preallocated, so :meth:`add` allocates nothing.

    :meth:`percentiles` uses the nearest rank like :func:`percentiles` and reports the centre of the
    bin that holds the ranked sample; the maximum is kept exactly.
    """

    __slots__ = ("bin_width", "counts", "total", "max", "_last")

    def __init__(self, bins: int, bin_width: float = 1.0) -> None:
        if not (isinstance(bins, int) and bins > 0) or not bin_width > 0:
            raise ValueError(f"Histogram: bins must be a positive integer and bin_width > 0, got {bins!r}, {bin_width!r}")
        self.bin_width = bin_width
        self.counts = [0] * bins
        self._last = bins - 1
        self.total = 0
        self.max: float | None = None

    def add(self, value: float) -> None:
        """Count one sample (negative values go to the first bin)."""
        b = int(value / self.bin_width) if value > 0 else 0
        self.counts[b if b < self._last else self._last] += 1
        self.total += 1
        if self.max is None or value > self.max:
            self.max = value

    def percentiles(self, quantiles: Sequence[float] = DEFAULT_QUANTILES) -> dict:
        """``{"p50": .., "p99": .., "max": ..}`` (bin centres; the exact maximum); None when empty."""
        out: dict = {_key(q): None for q in quantiles}
        out["max"] = self.max
        if self.total:
            for q in quantiles:
                need = nearest_rank(self.total, q)
                acc = 0
                for i, c in enumerate(self.counts):
                    acc += c
                    if acc >= need:
                        out[_key(q)] = (i + 0.5) * self.bin_width
                        break
        return out

"""Discrete-time building blocks of the loop: cascaded biquads, and a slew limit that is a rate in time.

Pure and allocation-free per sample; the laws (:mod:`firmware_py.laws`), the road estimator's band-pass
(:mod:`firmware_py.estimator`) and the gain schedule (:mod:`firmware_py.gain`) share them.
"""
from __future__ import annotations


class Biquads:
    """Cascaded second-order sections [b0, b1, b2, a1, a2] (a0 = 1), direct form II transposed
    (the form and the state layout of ``scipy.signal.sosfilt``), two state values per section."""

    __slots__ = ("sos", "zs")

    def __init__(self, sos) -> None:
        self.sos = tuple(tuple(float(c) for c in s) for s in sos)
        self.zs = [0.0] * (2 * len(self.sos))

    def reset(self) -> None:
        zs = self.zs
        for i in range(len(zs)):
            zs[i] = 0.0

    def step(self, x: float) -> float:
        """The filter's output for the next input sample ``x``."""
        zs = self.zs
        j = 0
        for b0, b1, b2, a1, a2 in self.sos:
            y = b0 * x + zs[j]
            zs[j] = b1 * x - a1 * y + zs[j + 1]
            zs[j + 1] = b2 * x - a2 * y
            x = y
            j += 2
        return x


def slew_toward(value: float, target: float, rate_per_s: float, dt_s: float, period_s: float) -> float:
    """``value`` moved toward ``target`` by at most ``rate_per_s * min(dt_s, period_s)``: a rate in time,
    so a burst of cycles slews no faster, and a stall allows one period's step (none for dt <= 0)."""
    span = dt_s if dt_s < period_s else period_s
    step = rate_per_s * span if span > 0.0 else 0.0
    if target > value + step:
        return value + step
    if target < value - step:
        return value - step
    return target


__all__ = ["Biquads", "slew_toward"]

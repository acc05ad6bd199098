"""Table look-up: piecewise-linear interpolation of calibration tables (breakpoints, values).

Pure Python over tuples, allocation-free and clamped at the table edges, so a schedule or a
reference table is data in the calibration, never an ``if`` chain in the code.
"""
from __future__ import annotations

from bisect import bisect_left


def interp1(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear interpolation of (xs, ys) at x, clamped outside [xs[0], xs[-1]]."""
    if x <= xs[0]:
        return ys[0]
    n = len(xs)
    if x >= xs[n - 1]:
        return ys[n - 1]
    i = bisect_left(xs, x, 1)  # the first breakpoint >= x after xs[0] (1 for NaN, as a scan), in C: no loop
    x0 = xs[i - 1]
    t = (x - x0) / (xs[i] - x0)
    return ys[i - 1] + t * (ys[i] - ys[i - 1])


def _locate(x: float, xs: tuple[float, ...]) -> tuple[int, float, bool]:
    """(index i, fraction t, clamped) with x = xs[i] + t (xs[i+1] - xs[i]), t in [0, 1]."""
    n = len(xs)
    if x <= xs[0]:
        return 0, 0.0, x < xs[0]
    if x >= xs[n - 1]:
        return n - 2, 1.0, x > xs[n - 1]
    i = bisect_left(xs, x, 1)  # as interp1
    x0 = xs[i - 1]
    return i - 1, (x - x0) / (xs[i] - x0), False


def bilinear(x: float, y: float, xs: tuple[float, ...], ys: tuple[float, ...],
             table: tuple[tuple[float, ...], ...]) -> tuple[float, bool]:
    """Bilinear interpolation of ``table[i][j]`` over (xs[i], ys[j]), clamped at the edges.
    Returns (value, clamped)."""
    i, tx, cx = _locate(x, xs)
    j, ty, cy = _locate(y, ys)
    r0 = table[i]
    r1 = table[i + 1]
    a = r0[j] + ty * (r0[j + 1] - r0[j])
    b = r1[j] + ty * (r1[j + 1] - r1[j])
    return a + tx * (b - a), cx or cy

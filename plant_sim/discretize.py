"""The one exact discretisation of the half-car over a road: road linear within a step, inputs held.

Both users -- the plant simulator's body (:mod:`plant_sim.model`) and the paper model's time
response (:func:`plant_sim.vehicle.simulate_road`) -- describe the car as::

    x' = A x + B_road z + B_slope z' + B_held u

with the road heights ``z`` piecewise linear between samples (so their rate ``z'`` is the constant
slope of the step) and any other input ``u`` (axle forces, sensor noise) held over the step. Adding
``z`` to the state (``z' = slope``) makes the slope and ``u`` plain held inputs, and a zero-order
hold of that augmented system is exact: ``scipy.signal.cont2discrete(..., method="zoh")``, one
matrix exponential.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

__all__ = ["RoadHold", "road_hold"]


@dataclass(frozen=True)
class RoadHold:
    """``x[k+1] = Phi x[k] + G_road z[k] + G_slope s[k] + G_held u[k]`` over one step of ``dt_s``,
    with ``s[k] = (z[k+1] - z[k]) / dt_s`` the road slope and ``u[k]`` the held inputs of step k."""

    Phi: np.ndarray
    G_road: np.ndarray
    G_slope: np.ndarray
    G_held: np.ndarray
    dt_s: float


def road_hold(A: np.ndarray, B_road: np.ndarray, B_slope: np.ndarray, B_held: np.ndarray | None,
              dt_s: float) -> RoadHold:
    """Exact discretisation for a road linear within each step and held other inputs (see module doc)."""
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    B_road = np.asarray(B_road, dtype=float).reshape(n, -1)
    nz = B_road.shape[1]
    B_slope = np.asarray(B_slope, dtype=float).reshape(n, nz)
    B_held = np.zeros((n, 0)) if B_held is None else np.asarray(B_held, dtype=float).reshape(n, -1)
    nu = B_held.shape[1]
    # augmented state [x, z]: z' = slope; inputs [slope, u]
    a = np.zeros((n + nz, n + nz))
    a[:n, :n] = A
    a[:n, n:] = B_road
    b = np.zeros((n + nz, nz + nu))
    b[:n, :nz] = B_slope
    b[:n, nz:] = B_held
    b[n:, :nz] = np.eye(nz)
    ad, bd, _, _, _ = signal.cont2discrete((a, b, np.zeros((1, n + nz)), np.zeros((1, nz + nu))), dt_s, method="zoh")
    return RoadHold(ad[:n, :n], ad[:n, n:], bd[:n, :nz], bd[:n, nz:], float(dt_s))

"""The motor's limits as forces at the axle: what the gain selection and the reports hold forces to.

Two motors per axle over the wheel radius, from the motor's ratings in the bus contract
(:mod:`rideblend_dbc.hardware`): for the Elaphe L1500 (650 / 1500 N m) and R_w = 0.364 m,
3571 N continuous and 8242 N peak per axle.
"""
from __future__ import annotations

from plant_sim.vehicle import VehicleParams
from rideblend_dbc.hardware import motor

#: Motors per axle (left and right in-wheel motor).
MOTORS_PER_AXLE = 2


def axle_force_limits_n(p: VehicleParams) -> tuple[float, float]:
    """(continuous, peak) front-axle force limits in N: two motors over the wheel radius."""
    m = motor()
    return (MOTORS_PER_AXLE * m.continuous_torque_nm / p.wheel_radius_m,
            MOTORS_PER_AXLE * m.peak_torque_nm / p.wheel_radius_m)

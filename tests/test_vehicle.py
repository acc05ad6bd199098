"""Half-car model against the seed paper's printed transfer functions and physics checks."""
import math

import numpy as np
import pytest

from plant_sim.vehicle import (
    ParameterError,
    VehicleParams,
    accel_response,
    load_vehicle_params,
    plant_state_space,
    road_response,
    state_space,
    velocity_transfer_functions,
)

P = load_vehicle_params()

# Eqs. (23)-(26): numerators (s^3, s^2, s) of z_b_dot / {z_f, z_r, z_f_dot, z_r_dot}; the printed
# constant terms (~1e-11) are numerical zeros of the authors' computation.
PAPER_NUMERATORS = [
    (50.51, 597.3, 5921.0),
    (48.27, 410.7, 7094.0),
    (2.924, 34.59, 342.8),
    (4.87, 41.44, 715.7),
]
PAPER_DENOMINATOR = (1.0, 17.81, 308.2, 2067.0, 1.301e4)


@pytest.mark.parametrize("i", range(4))
def test_open_loop_transfer_functions_match_eqs_23_to_26(i):
    num, den = velocity_transfer_functions(P)[i]
    # 0.1 %: the paper prints 4 significant digits (rounding <= 0.05 %), so 0.1 % is the tightest
    # tolerance that still admits its rounding.
    np.testing.assert_allclose(den, PAPER_DENOMINATOR, rtol=1e-3)
    np.testing.assert_allclose(num[0][1:4], PAPER_NUMERATORS[i], rtol=1e-3)
    # the constant term vanishes: a constant road offset produces no steady body velocity
    assert abs(num[0][4]) < 1e-6


def test_open_loop_is_stable_and_static_gain_follows_the_road():
    ss = state_space(P)
    assert np.all(np.linalg.eigvals(ss.A).real < 0)
    # a slow road (0.001 Hz) lifts the body by the same amount: z_b_dot/road -> s, z_b_ddot/road -> s^2
    f = np.array([1e-3])
    h = road_response(P, f, 30.0, output="velocity")
    assert abs(h[0] / (2j * math.pi * f[0]) - 1.0) < 1e-3


def test_closed_loop_sign_reduces_heave_acceleration():
    # Physics: F_xf = -Kp z_b_ddot acts on the body as F_xf*E, so the heave row is the open-loop
    # one scaled by m/M with M = m + Kp*E (M = m - Kp*E would raise the acceleration with Kp).
    kp = 300.0
    m = P.sprung_mass_kg
    scale = m / (m + kp * P.heave_gain)
    np.testing.assert_allclose(state_space(P, kp).A[1], state_space(P, 0.0).A[1] * scale, rtol=1e-12)
    # the body resonance peak (1-3 Hz) falls with Kp
    f = np.geomspace(0.5, 20, 400)
    peaks = [np.abs(accel_response(P, f, 30.0, k)).max() for k in (0.0, 150.0, 300.0)]
    assert peaks[0] > peaks[1] > peaks[2]


def test_closed_loop_equals_open_plant_with_ideal_feedback():
    # The closed-loop matrices (Eq. A4) must equal the plant with a force input closed by
    # F_xf = -Kp * z_b_ddot algebraically: an independent check of M and N.
    kp = 250.0
    pl = plant_state_space(P)
    d_f = pl.D[0, 4]
    # z_b_ddot = Cx x + Du u + d_f F, F = -kp z_b_ddot  =>  z_b_ddot = (Cx x + Du u)/(1 + kp d_f)
    scale = 1.0 / (1.0 + kp * d_f)
    a_expect = pl.A - kp * scale * np.outer(pl.B[:, 4], pl.C[0])
    b_expect = pl.B[:, :4] - kp * scale * np.outer(pl.B[:, 4], pl.D[0, :4])
    cl = state_space(P, kp)
    np.testing.assert_allclose(cl.A, a_expect, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cl.B, b_expect, rtol=1e-12, atol=1e-9)


def test_pade_matches_exact_delay_below_60_hz():
    # Fig. 5: the Padé(20) response equals the exact one up to ~60 Hz, then departs.
    f = np.geomspace(0.1, 50.0, 400)
    exact = accel_response(P, f, 30.0)
    pade = road_response(P, f, 30.0, delay="pade", pade_order=20)
    np.testing.assert_allclose(np.abs(pade), np.abs(exact), rtol=1e-3)
    f_hi = np.geomspace(200.0, 1000.0, 200)
    far = np.abs(road_response(P, f_hi, 30.0, delay="pade")) / np.abs(accel_response(P, f_hi, 30.0))
    assert np.max(np.abs(far - 1)) > 0.2


@pytest.mark.parametrize(
    "name,value",
    [("sprung_mass_kg", -1.0), ("pitch_inertia_kgm2", float("nan")), ("wheelbase_m", 0.0),
     ("spring_front_n_per_m", float("inf")), ("damper_rear_ns_per_m", "soft"), ("wheel_radius_m", 0.0)],
)
def test_bad_parameters_are_rejected_naming_them(name, value):
    with pytest.raises(ParameterError, match=name):
        load_vehicle_params(**{name: value})


def test_wheelbase_must_match_cg_distances():
    with pytest.raises(ParameterError, match="wheelbase_m"):
        load_vehicle_params(wheelbase_m=3.2)


def test_unknown_parameter_and_missing_file(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("[paper]\nsprung_mass = 2000\n")
    with pytest.raises(ParameterError, match="sprung_mass"):
        load_vehicle_params(bad)
    with pytest.raises(ParameterError, match="not found"):
        load_vehicle_params(tmp_path / "missing.toml")


def test_speed_and_gain_validation():
    with pytest.raises(ParameterError, match="speed_mps"):
        accel_response(P, np.array([1.0]), 0.0)
    with pytest.raises(ParameterError, match="kp"):
        state_space(P, -1.0)
    assert isinstance(P, VehicleParams)


def test_pitch_moment_conventions_both_reproduce_table_3():
    # The paper's pitch sign reproduces Table 3 within 0.001 pp; the sign of our free-body
    # derivation within 0.03 pp (see plant_sim/vehicle.py). Both must stay inside the 0.1 pp.
    from rideblend_analysis import study

    grids = study.Grids.default()
    paper = {300: 7.5756, 500: 12.000}
    for convention, tol in (("paper", 0.002), ("physical", 0.05)):
        def aw(kp):
            f = grids.aw_f_hz
            from plant_sim import iso2631, iso8608
            h = road_response(P, f, 30.0, kp) if convention == "paper" else _physical_response(f, kp)
            return iso2631.aw_from_psd(f, np.abs(h) ** 2 * iso8608.road_psd_temporal(f, 3, 30.0))
        a0 = aw(0.0)
        for kp, dec in paper.items():
            assert 100 * (1 - aw(kp) / a0) == pytest.approx(dec, abs=tol), (convention, kp)
    with pytest.raises(ParameterError, match="pitch_moment"):
        state_space(P, 100.0, pitch_moment="sideways")


def _physical_response(f, kp):
    from plant_sim.vehicle import input_responses

    ss = state_space(P, kp, "velocity", pitch_moment="physical")
    s = 2j * np.pi * f
    g = input_responses(ss, s)[:, 0, :]
    e = np.exp(-P.wheelbase_m / 30.0 * s)
    return s * (g[:, 0] + e * g[:, 1] + s * g[:, 2] + e * s * g[:, 3])


def test_time_response_equals_the_plain_state_recursion():
    """simulate_road (modal lfilter) against x[k+1] = Phi x + G_road z + G_slope s stepped one sample at
    a time from rest: the same exact discretisation, computed a second way. rtol 1e-9: both are exact,
    only rounding differs (measured 2e-13)."""
    from plant_sim.vehicle import discretize_road_model, simulate_road

    dt = 1.0 / 22400.0
    rng = np.random.default_rng(3)
    z = np.cumsum(rng.standard_normal((4000, 2)) * 1e-4, axis=0)
    zdot = np.vstack([np.diff(z, axis=0) / dt, np.zeros((1, 2))])
    for kp in (0.0, 300.0):
        m = discretize_road_model(state_space(P, kp, "accel"), dt)
        y = simulate_road(m, z, zdot)[:, 0]
        x = np.zeros(4)
        g = np.hstack([m.G_road, m.G_slope])
        ref = np.empty(len(z))
        for k in range(len(z)):
            ref[k] = m.C[0] @ x + m.D_road[0] @ z[k] + m.D_rate[0] @ zdot[k]
            s = (z[k + 1] - z[k]) / dt if k + 1 < len(z) else np.zeros(2)
            x = m.Phi @ x + g @ np.concatenate([z[k], s])
        np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_one_discretisation_is_scipys_zero_order_hold_of_the_road_augmented_system():
    """road_hold equals scipy.signal.cont2discrete('zoh') of x' = A x + B u with the road as held states
    turned into the slope as input -- written out here, independently, for a random system."""
    from scipy.linalg import expm

    from plant_sim.discretize import road_hold

    rng = np.random.default_rng(7)
    a, bz, bs, bu = (rng.standard_normal(s) for s in ((3, 3), (3, 2), (3, 2), (3, 1)))
    h = 0.01
    rh = road_hold(a, bz, bs, bu, h)
    # z(t) = z0 + s t: integrate x' = A x + Bz z0 + (Bz t + Bs) s + Bu u exactly with one block exponential
    big = np.zeros((3 + 2 + 2 + 1, 3 + 2 + 2 + 1))
    big[:3, :3], big[:3, 3:5], big[:3, 5:7], big[:3, 7:] = a, bz, bs, bu
    big[3:5, 5:7] = np.eye(2)
    e = expm(big * h)
    np.testing.assert_allclose(rh.Phi, e[:3, :3], rtol=1e-12)
    np.testing.assert_allclose(np.hstack([rh.G_road, rh.G_slope, rh.G_held]), e[:3, 3:], rtol=1e-12, atol=1e-15)

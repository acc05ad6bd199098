"""Road estimator: filter, window, interpolation, and accuracy on plant-generated roads."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from firmware_py.estimator import ROAD_CLASS_UNKNOWN, RoadEstimator
from firmware_py.lookup import bilinear, interp1
from test_firmware_support import cal_with, default_cal

CAL = default_cal()
DESIGN = CAL.estimator.design_for(CAL.control.period_ms)


def test_biquads_match_scipy_sosfilt():
    rng = np.random.default_rng(3)
    x = rng.normal(size=3000)
    sos = np.array([[b0, b1, b2, 1.0, a1, a2] for b0, b1, b2, a1, a2 in DESIGN.sos])
    want = signal.sosfilt(sos, x)
    est = RoadEstimator(CAL)
    got = []
    for v in x:
        est.push(float(v))
        got.append(math.sqrt(est.ring[(est.idx - 1) % est.n]))
    # the ring holds y^2; compare |y| (same DF2T recursion as scipy: float64 rounding only)
    np.testing.assert_allclose(got, np.abs(want), rtol=1e-9, atol=1e-12)


def test_window_mean_square_is_exact_after_many_laps():
    est = RoadEstimator(cal_with(estimator=dict(window_s=0.1)))  # 50-sample window
    rng = random.Random(5)
    ys = []
    for i in range(50 * 40 + 17):
        # rough then very smooth: the running sum must not keep the rough road's rounding error
        x = rng.gauss(0.0, 100.0) if i < 1000 else rng.gauss(0.0, 1e-4)
        est.push(x)
        ys.append(est.ring[(est.idx - 1) % est.n])
    exact = math.fsum(ys[-est.n:])
    assert est.sum_sq == pytest.approx(exact, rel=1e-9)


def test_interp1_and_bilinear():
    xs, ys = (0.0, 1.0, 3.0), (10.0, 20.0, 0.0)
    assert interp1(-1.0, xs, ys) == 10.0 and interp1(5.0, xs, ys) == 0.0
    assert interp1(0.5, xs, ys) == 15.0 and interp1(2.0, xs, ys) == 10.0
    table = ((1.0, 2.0), (3.0, 4.0))
    assert bilinear(0.5, 0.5, (0.0, 1.0), (0.0, 1.0), table) == (2.5, False)
    assert bilinear(-1.0, 2.0, (0.0, 1.0), (0.0, 1.0), table) == (2.0, True)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 60.0), st.floats(0.0, 700.0))
def test_bilinear_on_the_real_table_stays_between_corners(v, kp):
    val, _ = bilinear(v, kp, CAL.estimator.speed_bp_mps, CAL.estimator.kp_bp, DESIGN.rms_ref)
    flat = [x for row in DESIGN.rms_ref for x in row]
    assert min(flat) <= val <= max(flat)


def test_k_hat_scales_exactly_with_amplitude():
    """Doubling the signal raises k_hat by exactly 1 (log2 of the RMS ratio)."""
    rng = random.Random(1)
    xs = [rng.gauss(0.0, 0.3) for _ in range(2000)]
    a, b = RoadEstimator(CAL), RoadEstimator(CAL)
    for x in xs:
        a.push(x)
        b.push(2.0 * x)
    a.estimate(30.0, 0.0)
    b.estimate(30.0, 0.0)
    assert b.k_hat - a.k_hat == pytest.approx(1.0, abs=1e-9)


def test_not_valid_until_min_fill_and_clamped():
    cal = cal_with(estimator=dict(k_hat_max=5.0))
    est = RoadEstimator(cal)
    for _ in range(est.min_count - 1):
        est.push(0.0)
    est.estimate(30.0, 0.0)
    assert not est.valid and est.road_class == ROAD_CLASS_UNKNOWN
    est.push(0.0)
    est.estimate(30.0, 0.0)
    assert est.valid and est.k_hat == CAL.estimator.k_hat_min  # a perfectly smooth signal
    for i in range(est.n):
        est.push(30.0 * math.sin(2 * math.pi * 8.0 * i * 0.002))  # in band: k ~ 8.6 > 5
    est.estimate(30.0, 0.0)
    assert est.k_hat == 5.0 and est.road_class == 2  # C: D needs 5 + hysteresis


def test_committed_table_matches_the_plant_model():
    """`rideblend calibrate` output for 2 ms reproduces the committed table (regenerate it
    when the plant model or the band changes)."""
    pytest.importorskip("plant_sim.vehicle")
    from rideblend_analysis import estimator_table

    sos = estimator_table.design_bandpass(CAL.estimator.band_lo_hz, CAL.estimator.band_hi_hz, 2.0)
    np.testing.assert_allclose(sos[:, [0, 1, 2, 4, 5]], np.array(DESIGN.sos), rtol=1e-12, atol=1e-15)
    table = estimator_table.rms_ref_table(sos, 2.0, CAL.estimator.speed_bp_mps, CAL.estimator.kp_bp)
    # same code path and inputs: only float reordering can differ
    np.testing.assert_allclose(table, np.array(DESIGN.rms_ref), rtol=1e-9)


# --- accuracy on plant-generated roads -------------------------------------------------------

CASES = [(k, v) for k in (2.0, 3.0, 4.5, 6.0, 7.0) for v in (15.0, 27.0, 40.0)]


@pytest.mark.parametrize("kp", [0.0, 150.0])
@pytest.mark.parametrize("k, speed", CASES)
def test_k_hat_accuracy_on_plant_roads(k, speed, kp):
    """|k_hat - k| <= 0.5 in >= 95 % of the windows after 5 s of settling (Eq. 44 roads,
    15-40 m/s, k 2-7), open loop and under the ideal Eq. (28) closed loop at Kp = 150."""
    pytest.importorskip("plant_sim.vehicle")
    from plant_sim import vehicle
    from rideblend_analysis import study

    p = vehicle.load_vehicle_params()
    # bandwidth 62.5 Hz -> the study's dt = 1/(8 bw) = 2 ms, the control period
    tr = study.time_response(p, k, kp, speed, seed=int(10 * k + speed), duration_s=25.0, bandwidth_hz=62.5)
    assert tr.dt_s == pytest.approx(0.002, rel=1e-12)
    est = RoadEstimator(CAL)
    ks = []
    for i, x in enumerate(tr.zb_ddot_mps2):
        est.push(round(float(x) / 0.002) * 0.002)  # RB_IMU_ZbDdot quantisation
        est.estimate(speed, kp)
        if i * 0.002 >= 5.0 and i % 25 == 0:  # every 50 ms after the 5-s settling time
            ks.append(est.k_hat)
    err = np.abs(np.array(ks) - k)
    assert np.mean(err <= 0.5) >= 0.95, f"only {np.mean(err <= 0.5):.1%} within 0.5 (p95 {np.quantile(err, 0.95):.2f})"
    # and no systematic bias beyond what a 2-s window's scatter explains
    assert abs(np.mean(np.array(ks) - k)) < 0.15


def test_table_lookup_equals_a_linear_scan_everywhere():
    """interp1 and bilinear find their interval by bisection: the same interval, so the same bits, as the
    linear scan they replace, at every breakpoint, between them, outside the table, and for NaN."""
    import math
    import random

    from firmware_py import lookup

    def scan(x, xs):
        i = 1
        while xs[i] < x:
            i += 1
        return i

    rng = random.Random(3)
    for n in (2, 3, 7, 20):
        xs = tuple(sorted(rng.sample(range(-50, 50), n)))
        xs = tuple(float(v) for v in xs)
        ys = tuple(rng.uniform(-5, 5) for _ in xs)
        probes = [*xs, *(rng.uniform(xs[0] - 3, xs[-1] + 3) for _ in range(300)), math.nan, -math.inf, math.inf]
        for x in probes:
            want_i = 0 if not xs[0] < x < xs[-1] and x == x else scan(x, xs)
            got = lookup.interp1(x, xs, ys)
            if x <= xs[0]:
                assert got == ys[0]
            elif x >= xs[-1]:
                assert got == ys[-1]
            else:  # inside (or NaN): the scan's interval
                x0 = xs[want_i - 1]
                want = ys[want_i - 1] + (x - x0) / (xs[want_i] - x0) * (ys[want_i] - ys[want_i - 1])
                assert repr(got) == repr(want), (x, xs)
                i, t, clamped = lookup._locate(x, xs)
                assert i == want_i - 1 and not clamped and repr(t) == repr((x - x0) / (xs[want_i] - x0))

"""The torque slew limit as a quasi-linear element (:mod:`rideblend_analysis.rate_limit`): Booton's equivalent
gain and its remnant against direct simulation of the limiter, y[n] = y[n-1] + sat(u[n] - y[n-1]).

The closed-loop check (the P law at the limit, against software in the loop) is in tests/test_law_prediction.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from rideblend_analysis import rate_limit as rl

#: AR(1) pole of the open-loop command u[n] = a u[n-1] + w[n] (a low-passed command, as a law's request).
AR_POLE = 0.6
N_SAMPLES = 200_000


def _limited(u: np.ndarray, step: float) -> tuple[np.ndarray, int]:
    y = np.empty_like(u)
    prev, hits = 0.0, 0
    for i, x in enumerate(u.tolist()):
        e = x - prev
        if e > step:
            e, hits = step, hits + 1
        elif e < -step:
            e, hits = -step, hits + 1
        prev += e
        y[i] = prev
    return y, hits


def _ar_fit(step: float) -> rl.RateLimitFit:
    """The model's fit for the AR(1) command: sigma_e(N) from e / u on a fine grid of the sampled spectrum."""
    f = np.linspace(0.0, 0.5, 20001)  # cycles per sample
    zinv = np.exp(-2j * np.pi * f)
    su = 2.0 / np.abs(1.0 - AR_POLE * zinv) ** 2  # one-sided PSD of u, unit white input, unit sample rate

    def error_rms(n: float) -> float:
        return math.sqrt(float(np.trapezoid(np.abs(rl.error_response(n, zinv)) ** 2 * su, f)))
    return rl.equivalent_gain(step, error_rms)


@pytest.mark.parametrize("step", [0.8, 1.5, 3.0])
def test_the_share_of_steps_at_the_limit_is_predicted(step):
    """Measured (seed 3, 2e5 samples): model/simulation 0.97, 0.96, 0.99 at 47 %, 18 %, 0.7 % of steps at the
    limit. The 3-4 % low bias at the larger shares is the remnant's feedback into e, which the fit leaves out (the
    module doc: counting it gives 1.00-1.01 here, but over-predicts the closed loop's share); tolerance 8 %
    relative: that bias twice, and a share of 0.7 % has a sampling sd of ~3 % relative here."""
    u = signal.lfilter([1.0], [1.0, -AR_POLE], np.random.default_rng(3).standard_normal(N_SAMPLES))
    _, hits = _limited(u, step)
    fit = _ar_fit(step)
    assert 0.0 < fit.gain < 1.0
    assert fit.limited_frac == pytest.approx(hits / N_SAMPLES, rel=0.08)
    # P(|e| > dF) = 1 - erf(.) = 1 - N at the fixed point, to its tolerance (GAIN_XTOL times a slope below 10)
    assert fit.limited_frac == pytest.approx(1.0 - fit.gain, abs=10 * rl.GAIN_XTOL)


def test_the_gain_falls_as_the_limit_tightens():
    gains = [_ar_fit(s).gain for s in (0.2, 0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(gains, gains[1:]))


def test_the_remnant_is_what_the_gain_leaves_of_a_saturated_gaussian():
    """Booton's N = E[e sat(e)] / sigma^2 and var(sat(e) - N e) against 1e6 Gaussian samples (sd of the
    estimates ~0.2 %: 1 % tolerance)."""
    e = np.random.default_rng(5).standard_normal(1_000_000) * 2.0
    for step in (0.5, 2.0, 5.0):
        sat = np.clip(e, -step, step)
        n = math.erf(step / (math.sqrt(2.0) * 2.0))
        assert np.mean(e * sat) / 4.0 == pytest.approx(n, rel=0.01)
        assert rl.remnant_rms(step, 2.0, n) == pytest.approx(float(np.std(sat - n * e)), rel=0.01)
    assert rl.remnant_rms(1.0, 0.0, 1.0) == 0.0


def test_a_limit_that_never_binds_is_the_identity_and_a_limit_that_dominates_is_an_error():
    fit = rl.equivalent_gain(1e3, lambda n: 1.0)  # 1000 sigma: erf rounds to 1
    assert fit.gain == 1.0 and fit.limited_frac == 0.0 and fit.remnant_rms_n == 0.0
    z = np.exp(-2j * np.pi * np.linspace(0.0, 0.5, 11))
    assert np.array_equal(rl.limiter_response(1.0, z), np.ones_like(z))
    assert rl.equivalent_gain(math.inf, lambda n: 1.0) is rl.NO_LIMIT
    with pytest.raises(ArithmeticError, match="equivalent gain below"):
        rl.equivalent_gain(1e-9, lambda n: 1.0 / n)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="step_n"):
            rl.equivalent_gain(bad, lambda n: 1.0)


def test_the_axle_step_is_the_smaller_rate_over_the_wheel_radius():
    # two motors per axle: 2 x 2e5 N m/s x 2 ms / 0.364 m
    assert rl.axle_step_n(2e5, 3e5, 0.002, 0.364) == pytest.approx(2 * 2e5 * 0.002 / 0.364, rel=1e-12)
    assert rl.axle_step_n(4e5, 2e5, 0.002, 0.364) == rl.axle_step_n(2e5, 2e5, 0.002, 0.364)


def test_a_loop_whose_error_is_not_finite_is_an_error_not_a_limit_that_never_binds():
    """NaN compares false with everything: a NaN sigma_e must not read as "the bound never binds"."""
    for bad in (math.nan, math.inf):
        with pytest.raises(ArithmeticError, match="not a finite number"):
            rl.equivalent_gain(1.0, lambda n, bad=bad: bad)


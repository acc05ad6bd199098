"""The torque slew limit as a quasi-linear element of the loop: Booton's equivalent gain for a random input.

The firmware moves the torque request by at most ``rate x T`` per period (``limits.max_torque_rate_nm_per_s``,
per motor) and the inverter slews its target at ``inverter.rate_limit_nm_per_s``; in front-axle force the
step bound is ``dF = 2 min(rates) T / R_w`` (two motors per axle). Sample for sample::

    y[n] = y[n-1] + sat_dF(e[n]),   e[n] = u[n] - y[n-1]

(u the law's command, y what is requested). A linear model of the loop (:mod:`rideblend_analysis.law_model`)
passes u unchanged, and is optimistic wherever the bound binds: designs at the motor's force budget meet it
on 1-60 % of cycles. Statistical linearisation (Booton 1954; Gelb & Vander Velde, *Multiple-input describing
functions*, 1968, ch. 2): for a zero-mean Gaussian e of RMS sigma_e, the gain that minimises the mean
square error of sat(e) ~ N e is ``N = erf(dF / (sqrt 2 sigma_e))``. With sat replaced by N::

    y = N / (1 - (1 - N) z^-1) u,     e = (1 - z^-1) / (1 - (1 - N) z^-1) u

a first-order lag whose pole moves out as the limit binds harder. sigma_e depends on N through the closed
loop, so N is a fixed point N = erf(dF / (sqrt 2 sigma_e(N))), found by Brent's method on [GAIN_MIN, 1]. Nothing
makes it unique in general (sigma_e(N) is not monotone: for the rigid plant's P law at Kp 1700 it is 1967 N at
N = 0.05, 2010 N at 0.4, 1908 N at 1); a 50-point scan of the rigid and unsprung plants' P law at Kp 800, 1700
and 3000 found one sign change each, and Brent's method returns one root of the bracket. The fraction of
periods at the bound, P(|e| > dF) = 1 - N for the Gaussian e, is the model's check against the HIL's count of
rate-limited cycles (``closed_loop.frac_rate_limited``).

The remnant d = sat(e) - N e is uncorrelated with e (that is what makes N the best gain) and carries the rest
of sat(e)'s power: var d = E[sat(e)^2] - N^2 sigma_e^2, with, for r = dF / sigma_e,
E[sat(e)^2] = sigma_e^2 (erf(r / sqrt 2) - sqrt(2 / pi) r exp(-r^2 / 2)) + dF^2 erfc(r / sqrt 2). It enters the
request as y[n] = y[n-1] + N e[n] + d[n], modelled as white noise of that variance (one-sided PSD 2 var(d) T
up to the Nyquist frequency): it is what a purely linear gain leaves out, and it takes comfort.

A modelling choice: sigma_e is fitted on the command's error through the linearised limiter only; the remnant
also feeds back into e (through -z^-1 d / (1 - (1 - N) z^-1) and the loop), which the fit leaves out. On an
open-loop AR(1) command that omission makes the predicted share at the bound 3-4 % (relative) low; in the closed
loop of the rigid P law at Kp 1700 counting it moves the predicted share from 26.6 % to 28.1 %, against 26.1 %
measured in software in the loop, so it is left out. Checked against software in the loop in
tests/test_law_prediction.py (the P law at Kp 1700 on the rigid plant, ~26 % of cycles at the limit: a_w
decrease within 0.6 pp with the model, 1.6 pp optimistic without it) and against 28 HIL runs in
docs/design_report.md (up to 60 % of cycles at the limit, all within 0.9 pp).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import optimize, special

from rideblend_analysis.limits import MOTORS_PER_AXLE

#: N below this is a request that barely moves: the model no longer describes the loop (reported, not solved).
GAIN_MIN = 1e-3
#: Absolute tolerance of the fixed point N (brentq's ``xtol``; the a_w decrease moves < 1e-4 pp per 1e-6 of N).
GAIN_XTOL = 1e-9


class RateLimitFitError(ArithmeticError):
    """The describing function has no answer for this loop: the slew limit dominates it, or its error is not
    finite."""


@dataclass(frozen=True)
class RateLimitFit:
    """The slew limit's equivalent gain in one closed loop.

    ``step_n``: the bound dF (front-axle force per period); ``gain``: N (1 when the bound never binds);
    ``error_rms_n``: sigma_e at N; ``limited_frac``: P(|e| > dF), the predicted fraction of periods at the bound;
    ``remnant_rms_n``: the RMS of the remnant d per period (:func:`remnant_rms`).
    """

    step_n: float
    gain: float
    error_rms_n: float
    limited_frac: float
    remnant_rms_n: float = 0.0

    def as_dict(self) -> dict:
        return {"step_n": self.step_n, "gain": self.gain, "error_rms_n": self.error_rms_n,
                "limited_frac": self.limited_frac, "remnant_rms_n": self.remnant_rms_n}


#: The limit that never binds.
NO_LIMIT = RateLimitFit(math.inf, 1.0, 0.0, 0.0, 0.0)


def remnant_rms(step_n: float, error_rms_n: float, gain: float) -> float:
    """sqrt(E[sat(e)^2] - N^2 sigma_e^2) for a Gaussian e of RMS ``error_rms_n`` (module doc); 0 for sigma_e = 0."""
    if not error_rms_n > 0.0:
        return 0.0
    r = step_n / error_rms_n
    inside = error_rms_n ** 2 * (float(special.erf(r / math.sqrt(2.0)))
                                 - math.sqrt(2.0 / math.pi) * r * math.exp(-0.5 * r * r))
    sat2 = inside + step_n ** 2 * float(special.erfc(r / math.sqrt(2.0)))
    return math.sqrt(max(sat2 - (gain * error_rms_n) ** 2, 0.0))


def remnant_psd(remnant_rms_n: float, period_s: float) -> float:
    """One-sided PSD (N^2/Hz) of the remnant as white noise sampled at the period: 2 var(d) T."""
    return 2.0 * remnant_rms_n ** 2 * period_s


def axle_step_n(max_torque_rate_nm_per_s: float, inverter_rate_nm_per_s: float, period_s: float,
                wheel_radius_m: float) -> float:
    """dF: the largest front-axle force step per period the firmware's and the inverter's slew limits allow
    (in series: the smaller rate binds)."""
    rate = min(float(max_torque_rate_nm_per_s), float(inverter_rate_nm_per_s))
    return MOTORS_PER_AXLE * rate * period_s / wheel_radius_m


def step_of(cal, pcfg) -> float:
    """dF for a :class:`firmware_py.calibration.Calibration` running on a plant ``pcfg``."""
    return axle_step_n(cal.limits.max_torque_rate_nm_per_s, pcfg.inverter.rate_limit_nm_per_s,
                       cal.control.period_s, cal.control.wheel_radius_m)


def axle_rate_n_per_s(cal, pcfg) -> float:
    """The front-axle force rate (N/s) the firmware's and the inverter's slew limits allow together: dF / T."""
    return step_of(cal, pcfg) / cal.control.period_s


def limiter_response(gain: float, zinv: np.ndarray) -> np.ndarray:
    """y / u of the linearised limiter at z^-1 = ``zinv``: N / (1 - (1 - N) z^-1) (exactly 1 for N = 1)."""
    if gain == 1.0:
        return np.ones_like(zinv)
    return gain / (1.0 - (1.0 - gain) * zinv)


def error_response(gain: float, zinv: np.ndarray) -> np.ndarray:
    """e / u: (1 - z^-1) / (1 - (1 - N) z^-1) (the command's step per period for N = 1)."""
    return (1.0 - zinv) / (1.0 - (1.0 - gain) * zinv)


def equivalent_gain(step_n: float, error_rms_n: Callable[[float], float]) -> RateLimitFit:
    """The fixed point N = erf(step_n / (sqrt 2 sigma_e(N))), ``error_rms_n(N)`` the closed loop's sigma_e.

    Raises :class:`RateLimitFitError` (an ArithmeticError) when N would fall below ``GAIN_MIN`` (a request that can hardly move:
    the loop is the limit's, not the law's) or when sigma_e is not finite (a loop that is unstable or NaN)."""
    if not step_n > 0.0:
        raise ValueError(f"step_n must be > 0 N, got {step_n!r}")
    if math.isinf(step_n):
        return NO_LIMIT

    def residual(n: float) -> float:
        se = error_rms_n(n)
        if not math.isfinite(se):  # NaN would read as "never binds" below
            raise RateLimitFitError(f"rate limit: the error RMS at N = {n:.4g} is {se!r}, not a finite number")
        return (float(special.erf(step_n / (math.sqrt(2.0) * se))) if se > 0.0 else 1.0) - n

    if residual(1.0) >= 0.0:  # erf(.) rounds to 1: the bound never binds within double precision
        n = 1.0
    elif residual(GAIN_MIN) <= 0.0:
        raise RateLimitFitError(f"rate limit: equivalent gain below {GAIN_MIN} (step {step_n:.4g} N per period, "
                              f"error RMS {error_rms_n(GAIN_MIN):.4g} N): the slew limit dominates the loop")
    else:
        n = optimize.brentq(residual, GAIN_MIN, 1.0, xtol=GAIN_XTOL)
    se = error_rms_n(n)
    frac = float(special.erfc(step_n / (math.sqrt(2.0) * se))) if se > 0.0 else 0.0
    return RateLimitFit(float(step_n), float(n), float(se), frac, remnant_rms(step_n, se, n) if n < 1.0 else 0.0)


__all__ = ["GAIN_MIN", "NO_LIMIT", "RateLimitFit", "RateLimitFitError", "axle_rate_n_per_s", "axle_step_n", "equivalent_gain", "error_response",
           "limiter_response", "remnant_psd", "remnant_rms", "step_of"]

"""Half-car model of the seed paper (§2.1-2.2, Appendix A), re-derived from the free-body diagrams.

Conventions (the paper's, reconstructed where the text extraction lost signs):

* States ``x = [z_b, z_b_dot, theta, theta_dot]``; ``theta`` positive nose-down, so the body
  points above the axles move ``z_sf = z_b - b*theta`` (front) and ``z_sr = z_b + c*theta`` (rear).
* Road inputs ``u = [z_f, z_r, z_f_dot, z_r_dot]`` (rigid wheels follow the road).
* Longitudinal wheel forces ``F_xf``, ``F_xr`` are positive forward (drive). The suspension links
  pivot at A (``d_f`` ahead of the front wheel, ``e_f`` above ground) and B (``d_r`` behind the rear
  wheel, ``e_r`` above ground), so a link carries the wheel force along the line contact patch ->
  pivot: ``A_z = +F_xf*e_f/d_f`` and ``B_z = -F_xr*e_r/d_r``.
* With ``F_xr = -F_xf`` the body receives a pure vertical force ``F_xf*E`` with
  ``E = e_f/d_f + e_r/d_r``; the pivot forces also pitch it, by ``X = b*e_f/d_f - c*e_r/d_r``
  per newton (the cg height ``h`` cancels: the longitudinal forces are equal and opposite).
* The control law ``F_xf = -K_p * z_b_ddot`` (Eq. 28) then gives the closed loop of Eqs. (29)-(31):
  ``M = m + K_p*E``. The tables pin this sign: ``M = m - K_p E`` would *raise* the acceleration
  with ``K_p``.
* **The pitch sign.** Our free-body derivation (either pivot geometry that gives the heave sign
  above: pivots inside or outside the wheelbase) gives a nose-down moment ``-X*F_xf``, i.e.
  ``N = +K_p X/M``. The paper's tables come out with the opposite sign: ``N = -K_p X/M``
  reproduces the a_w decreases of Tables 3 and 5 within 0.001 pp (Table 4, where the paper is
  inconsistent with its own k = 3 and k = 5, within 0.033 pp), the derived sign all within 0.04 pp.
  Both are available, named: ``pitch_moment="paper"`` (the default, to reproduce the paper) and
  ``"physical"``. The difference is small because X (0.126 m) is small against the wheelbase.

The printed open-loop transfer functions, Eqs. (23)-(26), check the open-loop matrices (see tests).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import linalg, signal

from plant_sim.discretize import road_hold
from rideblend_dbc.config import ConfigError, fail, from_table, load_toml, number, recheck

DEFAULT_PARAMS_PATH = Path(__file__).with_name("vehicle.toml")
GRAVITY_MPS2 = 9.80665
#: The vehicle file's tables, read in this order (later keys win).
PARAM_SECTIONS = ("paper", "unsprung")


class ParameterError(ConfigError):
    """A vehicle parameter is missing, not a number, or out of its physical range."""


def _positive(default: float | None = None):
    meta = number(0.0, None, lo_open=True)
    return field(metadata=meta) if default is None else field(default=default, metadata=meta)


@dataclass(frozen=True)
class VehicleParams:
    """Half-car parameters (paper Table 1 plus the unsprung-mass variant). Per-axle values, all > 0."""

    sprung_mass_kg: float = _positive()
    pitch_inertia_kgm2: float = _positive()
    pivot_front_dx_m: float = _positive()
    pivot_rear_dx_m: float = _positive()
    wheelbase_m: float = _positive()
    cg_to_front_m: float = _positive()
    cg_to_rear_m: float = _positive()
    pivot_front_height_m: float = _positive()
    pivot_rear_height_m: float = _positive()
    cg_height_m: float = _positive()
    spring_front_n_per_m: float = _positive()
    spring_rear_n_per_m: float = _positive()
    damper_front_ns_per_m: float = _positive()
    damper_rear_ns_per_m: float = _positive()
    wheel_radius_m: float = _positive()
    unsprung_front_kg: float = _positive(110.0)
    unsprung_rear_kg: float = _positive(110.0)
    tyre_front_n_per_m: float = _positive(500000.0)
    tyre_rear_n_per_m: float = _positive(500000.0)

    @property
    def total_mass_kg(self) -> float:
        """Sprung plus unsprung mass, kg: what a net longitudinal force accelerates."""
        return self.sprung_mass_kg + self.unsprung_front_kg + self.unsprung_rear_kg

    @property
    def heave_gain(self) -> float:
        """E = e_f/d_f + e_r/d_r: body vertical force per newton of front-axle force (with F_xr = -F_xf)."""
        return self.pivot_front_height_m / self.pivot_front_dx_m + self.pivot_rear_height_m / self.pivot_rear_dx_m

    @property
    def pitch_arm_m(self) -> float:
        """X = b e_f/d_f - c e_r/d_r, m: the pitch arm of the pivot forces (sign: see the module doc)."""
        return (
            self.cg_to_front_m * self.pivot_front_height_m / self.pivot_front_dx_m
            - self.cg_to_rear_m * self.pivot_rear_height_m / self.pivot_rear_dx_m
        )



def _check_geometry(p: VehicleParams, file: str | Path | None) -> VehicleParams:
    """The checks across parameters (each parameter's own bound is checked while reading it)."""
    span = p.cg_to_front_m + p.cg_to_rear_m
    if abs(span - p.wheelbase_m) > 1e-3:
        fail(ParameterError, "vehicle.wheelbase_m", p.wheelbase_m,
             f"cg_to_front_m + cg_to_rear_m = {span:.4f} m within 1 mm", file)
    if p.cg_height_m <= max(p.pivot_front_height_m, p.pivot_rear_height_m) * 0.5:
        fail(ParameterError, "vehicle.cg_height_m", p.cg_height_m, "above half the pivot heights (plausible)", file)
    return p


def load_vehicle_params(path: str | Path | None = None, **overrides: float) -> VehicleParams:
    """Load the [paper] and [unsprung] tables of a vehicle TOML file; keyword overrides win."""
    path = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    data = load_toml(path, ParameterError)
    merged: dict = {}
    for section in PARAM_SECTIONS:
        merged.update(data.get(section, {}))
    merged.update(overrides)
    p = from_table(VehicleParams, merged, section="vehicle", file=path, error=ParameterError)
    return _check_geometry(p, path)


@dataclass(frozen=True)
class StateSpace:
    """Continuous LTI system x' = A x + B u, y = C x + D u."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


def _suspension_forces(p: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows giving the suspension's heave force and nose-down moment on the body.

    Returns (Fh_x, Fh_u, Ms_x, Ms_u) with F_heave = Fh_x x + Fh_u u and M_pitch = Ms_x x + Ms_u u.
    """
    b, c = p.cg_to_front_m, p.cg_to_rear_m
    kf, kr = p.spring_front_n_per_m, p.spring_rear_n_per_m
    cf, cr = p.damper_front_ns_per_m, p.damper_rear_ns_per_m
    # F_f = kf (z_f - z_b + b th) + cf (z_f' - z_b' + b th');  F_r = kr (z_r - z_b - c th) + cr (...)
    ff_x = np.array([-kf, -cf, b * kf, b * cf])
    ff_u = np.array([kf, 0.0, cf, 0.0])
    fr_x = np.array([-kr, -cr, -c * kr, -c * cr])
    fr_u = np.array([0.0, kr, 0.0, cr])
    # An upward force ahead of the cg pitches nose-up (negative theta): moment = -b F_f + c F_r.
    return ff_x + fr_x, ff_u + fr_u, -b * ff_x + c * fr_x, -b * ff_u + c * fr_u


#: Signs of the pivot forces' pitch moment (see the module doc): the paper's, or the free-body diagram's.
PITCH_MOMENTS = ("paper", "physical")


def pitch_sign(pitch_moment: str) -> float:
    """+1 for the paper's pitch-moment sign, -1 for the derived ("physical") one; anything else is an error."""
    if pitch_moment == "paper":
        return 1.0
    if pitch_moment == "physical":
        return -1.0
    raise ParameterError("pitch_moment", pitch_moment, f"one of {', '.join(PITCH_MOMENTS)}")


def pitch_moment_per_n(p: VehicleParams, pitch_moment: str = "paper") -> float:
    """Nose-down moment on the body per newton of front-axle force (F_xr = -F_xf), m (see module doc)."""
    return pitch_sign(pitch_moment) * p.pitch_arm_m


def state_space(p: VehicleParams, kp: float = 0.0, output: Literal["velocity", "accel"] = "velocity",
                pitch_moment: str = "paper") -> StateSpace:
    """Half-car under F_xf = -kp * z_b_ddot, F_xr = -F_xf (kp = 0: open loop, Eq. A2; else Eq. A4).

    ``output="velocity"`` gives y = z_b_dot (the paper's C = [0 1 0 0]); ``"accel"`` gives y = z_b_ddot.
    kp in N/(m/s^2) = kg.
    """
    if not math.isfinite(kp) or kp < 0:
        raise ParameterError("kp", kp, "finite and >= 0")
    fh_x, fh_u, ms_x, ms_u = _suspension_forces(p)
    mass_eff = p.sprung_mass_kg + kp * p.heave_gain  # M of Eq. (29)
    # N of Eq. (31): control moment per newton of suspension heave force (z_b_ddot = F_heave/M)
    n = -kp * pitch_moment_per_n(p, pitch_moment) / mass_eff
    A = np.zeros((4, 4))
    B = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1] = fh_x / mass_eff
    B[1] = fh_u / mass_eff
    A[3] = (ms_x + n * fh_x) / p.pitch_inertia_kgm2
    B[3] = (ms_u + n * fh_u) / p.pitch_inertia_kgm2
    if output == "velocity":
        C = np.array([[0.0, 1.0, 0.0, 0.0]])
        D = np.zeros((1, 4))
    elif output == "accel":
        C = A[1:2].copy()
        D = B[1:2].copy()
    else:
        raise ParameterError("output", output, "'velocity' or 'accel'")
    return StateSpace(A, B, C, D)


def plant_state_space(p: VehicleParams, pitch_moment: str = "paper") -> StateSpace:
    """Open-loop rigid-wheel half-car with the front-axle force as a fifth input.

    u = [z_f, z_r, z_f_dot, z_r_dot, F_xf] (F_xr = -F_xf is implied); y = [z_b_ddot, theta_ddot].
    """
    ss = state_space(p, 0.0, pitch_moment=pitch_moment)
    A, B = ss.A, np.zeros((4, 5))
    B[:, :4] = ss.B
    B[1, 4] = p.heave_gain / p.sprung_mass_kg
    B[3, 4] = pitch_moment_per_n(p, pitch_moment) / p.pitch_inertia_kgm2
    C = A[[1, 3]].copy()
    D = B[[1, 3]].copy()
    return StateSpace(A, B, C, D)


def velocity_transfer_functions(p: VehicleParams, kp: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four road-input -> z_b_dot transfer functions (num, den) of Eqs. (19)-(22)/(35)-(38)."""
    ss = state_space(p, kp)
    return [signal.ss2tf(ss.A, ss.B, ss.C, ss.D, input=i) for i in range(4)]


def pade_delay(tau_s: float, order: int, s: np.ndarray) -> np.ndarray:
    """Padé approximant of exp(-tau s) of the given order, evaluated at complex s."""
    if order < 1:
        raise ParameterError("pade_order", order, ">= 1")
    k = np.arange(order + 1)
    lg = math.lgamma
    coeff = np.array([math.exp(lg(2 * order - i + 1) + lg(order + 1) - lg(2 * order + 1) - lg(i + 1) - lg(order - i + 1)) for i in k])
    x = tau_s * s
    num = np.polynomial.polynomial.polyval(x, coeff * (-1.0) ** k)
    den = np.polynomial.polynomial.polyval(x, coeff)
    return num / den


def input_responses(ss: StateSpace, s: np.ndarray) -> np.ndarray:
    """C (sI - A)^-1 B + D for every s; shape (len(s), n_outputs, n_inputs)."""
    # Diagonalise once: cost is O(n_freq * n^2) instead of a 4x4 solve per line.
    w, v = linalg.eig(ss.A)
    vinv_b = linalg.solve(v, ss.B)
    cv = ss.C @ v
    resp = np.einsum("oi,fi,ij->foj", cv, 1.0 / (s[:, None] - w[None, :]), vinv_b)
    return resp + ss.D[None]


def road_response(
    p: VehicleParams,
    f_hz: np.ndarray,
    speed_mps: float,
    kp: float = 0.0,
    output: Literal["velocity", "accel"] = "accel",
    delay: Literal["exact", "pade"] = "exact",
    pade_order: int = 20,
) -> np.ndarray:
    """Complex frequency response from the front road elevation to z_b_dot or z_b_ddot (Eqs. 15-18, 33-34).

    The rear wheel sees the front road delayed by tau = (b + c)/v; the derivative inputs add a factor s.
    """
    if not math.isfinite(speed_mps) or speed_mps <= 0:
        raise ParameterError("speed_mps", speed_mps, "finite and > 0")
    f_hz = np.asarray(f_hz, dtype=float)
    s = 2j * np.pi * f_hz
    g = input_responses(state_space(p, kp, "velocity"), s)[:, 0, :]
    tau = p.wheelbase_m / speed_mps
    if delay == "exact":
        e = np.exp(-tau * s)
    elif delay == "pade":
        e = pade_delay(tau, pade_order, s)
    else:
        raise ParameterError("delay", delay, "'exact' or 'pade'")
    hv = g[:, 0] + e * g[:, 1] + s * g[:, 2] + e * s * g[:, 3]
    return hv * s if output == "accel" else hv


def accel_response(p: VehicleParams, f_hz: np.ndarray, speed_mps: float, kp: float = 0.0, delay: Literal["exact", "pade"] = "exact") -> np.ndarray:
    """Road elevation -> z_b_ddot frequency response (m/s^2 per m), vectorised over f_hz."""
    return road_response(p, f_hz, speed_mps, kp, "accel", delay)


# --------------------------------------------------------------------------------------------
# Time domain: the exact discretisation for a piecewise-linear road (plant_sim.discretize).


@dataclass(frozen=True)
class DiscreteRoadModel:
    """x[k+1] = Phi x[k] + G_road z[k] + G_slope (z[k+1] - z[k]) / dt for a road z piecewise linear
    between samples (:func:`plant_sim.discretize.road_hold`); y = C x + D_road z + D_rate z_dot.

    The output z_b_ddot needs z_dot at the samples (the dampers' feed-through): it comes from the
    road itself, not from the piecewise-linear interpolation.
    """

    Phi: np.ndarray
    G_road: np.ndarray
    G_slope: np.ndarray
    C: np.ndarray
    D_road: np.ndarray
    D_rate: np.ndarray
    dt_s: float


def discretize_road_model(ss: StateSpace, dt_s: float) -> DiscreteRoadModel:
    """Exact discretisation of a 4-input road model (u = [z_f, z_r, z_f', z_r'])."""
    rh = road_hold(ss.A, ss.B[:, :2], ss.B[:, 2:4], None, dt_s)
    return DiscreteRoadModel(rh.Phi, rh.G_road, rh.G_slope, ss.C, ss.D[:, :2], ss.D[:, 2:4], dt_s)


def simulate_road(model: DiscreteRoadModel, z: np.ndarray, zdot: np.ndarray) -> np.ndarray:
    """Simulate from rest on the road. z, zdot: (n_samples, 2) front/rear road and rate. Returns y (n, n_out).

    The recursion runs in modal coordinates (``Phi = V diag(lambda) V^-1``): one first-order
    ``scipy.signal.lfilter`` per mode, so a 30 s run at several kHz costs milliseconds and keeps
    the precision a polynomial transfer function of poles this close to 1 would lose.
    """
    slope = np.zeros_like(z)
    slope[:-1] = np.diff(z, axis=0) / model.dt_s  # the last slope only moves the state after the last sample
    drive = np.hstack([z, slope])  # (n, 4): inputs of step k
    lam, v = linalg.eig(model.Phi)
    w = linalg.solve(v, np.hstack([model.G_road, model.G_slope]))
    # a conjugate pair's second mode is the first's conjugate: keep one, count its real part twice
    keep = [i for i, mu in enumerate(lam) if mu.imag >= 0.0]
    weight = np.array([1.0 if lam[i].imag == 0.0 else 2.0 for i in keep])
    cv = (model.C @ v[:, keep]) * weight  # (n_out, kept modes)
    y = z @ model.D_road.T + zdot @ model.D_rate.T
    for j, i in enumerate(keep):
        # q[k] = mu q[k-1] + r[k-1], q[0] = 0: the state starts at rest
        q = signal.lfilter([0.0, 1.0], [1.0, -lam[i]], drive @ w[i])
        y += np.outer(q.real, cv[:, j].real) - np.outer(q.imag, cv[:, j].imag)
    return y


def with_overrides(p: VehicleParams, **changes: float) -> VehicleParams:
    """A copy of p with some parameters changed (validated)."""
    q = replace(p, **changes)
    recheck(q, section="vehicle", error=ParameterError)
    return _check_geometry(q, None)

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
  reproduces every a_w decrease of Tables 3-5 within 0.001 pp, the derived sign within 0.03 pp.
  Both are available, named: ``pitch_moment="paper"`` (the default, to reproduce the paper) and
  ``"physical"``. The difference is small because X (0.126 m) is small against the wheelbase.

The printed open-loop transfer functions, Eqs. (23)-(26), check the open-loop matrices (see tests).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import linalg, signal

DEFAULT_PARAMS_PATH = Path(__file__).with_name("vehicle.toml")
GRAVITY_MPS2 = 9.80665


class ParameterError(ValueError):
    """A vehicle parameter is missing, not a number, or out of its physical range."""


@dataclass(frozen=True)
class VehicleParams:
    """Half-car parameters (paper Table 1 plus the unsprung-mass variant). Per-axle values."""

    sprung_mass_kg: float
    pitch_inertia_kgm2: float
    pivot_front_dx_m: float
    pivot_rear_dx_m: float
    wheelbase_m: float
    cg_to_front_m: float
    cg_to_rear_m: float
    pivot_front_height_m: float
    pivot_rear_height_m: float
    cg_height_m: float
    spring_front_n_per_m: float
    spring_rear_n_per_m: float
    damper_front_ns_per_m: float
    damper_rear_ns_per_m: float
    wheel_radius_m: float
    unsprung_front_kg: float = 110.0
    unsprung_rear_kg: float = 110.0
    tyre_front_n_per_m: float = 500000.0
    tyre_rear_n_per_m: float = 500000.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"vehicle parameter {f.name}: expected a number, got {value!r}")
            if not math.isfinite(value) or value <= 0.0:
                raise ParameterError(f"vehicle parameter {f.name}: must be finite and > 0, got {value!r}")
        span = self.cg_to_front_m + self.cg_to_rear_m
        if abs(span - self.wheelbase_m) > 1e-3:
            raise ParameterError(
                f"vehicle parameter wheelbase_m: must equal cg_to_front_m + cg_to_rear_m = {span:.4f} m "
                f"within 1 mm, got {self.wheelbase_m!r}"
            )
        if self.cg_height_m <= max(self.pivot_front_height_m, self.pivot_rear_height_m) * 0.5:
            raise ParameterError(f"vehicle parameter cg_height_m: implausibly low, got {self.cg_height_m!r}")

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

    @property
    def delay_s_per_mps(self) -> float:
        """Front-to-rear road delay times speed: tau = (b + c)/v."""
        return self.cg_to_front_m + self.cg_to_rear_m


def load_vehicle_params(path: str | Path | None = None, **overrides: float) -> VehicleParams:
    """Load the [paper] and [unsprung] tables of a vehicle TOML file; keyword overrides win."""
    path = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"vehicle parameter file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"vehicle parameter file {path}: {exc}") from None
    merged: dict = {}
    for section in ("paper", "unsprung"):
        merged.update(data.get(section, {}))
    merged.update(overrides)
    known = {f.name for f in fields(VehicleParams)}
    unknown = sorted(set(merged) - known)
    if unknown:
        raise ParameterError(f"vehicle parameter {unknown[0]}: unknown (file {path})")
    try:
        return VehicleParams(**merged)
    except TypeError as exc:
        raise ParameterError(f"vehicle parameter file {path}: {exc}") from None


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


PITCH_MOMENTS = ("paper", "physical")


def pitch_moment_per_n(p: VehicleParams, pitch_moment: str = "paper") -> float:
    """Nose-down moment on the body per newton of front-axle force (F_xr = -F_xf), m (see module doc)."""
    if pitch_moment == "paper":
        return p.pitch_arm_m
    if pitch_moment == "physical":
        return -p.pitch_arm_m
    raise ParameterError(f"pitch_moment: expected one of {', '.join(PITCH_MOMENTS)}, got {pitch_moment!r}")


def state_space(p: VehicleParams, kp: float = 0.0, output: Literal["velocity", "accel"] = "velocity",
                pitch_moment: str = "paper") -> StateSpace:
    """Half-car under F_xf = -kp * z_b_ddot, F_xr = -F_xf (kp = 0: open loop, Eq. A2; else Eq. A4).

    ``output="velocity"`` gives y = z_b_dot (the paper's C = [0 1 0 0]); ``"accel"`` gives y = z_b_ddot.
    kp in N/(m/s^2) = kg.
    """
    if not math.isfinite(kp) or kp < 0:
        raise ParameterError(f"kp: must be finite and >= 0, got {kp!r}")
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
        raise ParameterError(f"output: expected 'velocity' or 'accel', got {output!r}")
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
        raise ParameterError(f"pade_order: must be >= 1, got {order!r}")
    k = np.arange(order + 1)
    lg = math.lgamma
    coeff = np.array([math.exp(lg(2 * order - i + 1) + lg(order + 1) - lg(2 * order + 1) - lg(i + 1) - lg(order - i + 1)) for i in k])
    x = tau_s * s
    num = np.polynomial.polynomial.polyval(x, coeff * (-1.0) ** k)
    den = np.polynomial.polynomial.polyval(x, coeff)
    return num / den


def _input_responses(ss: StateSpace, s: np.ndarray) -> np.ndarray:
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
        raise ParameterError(f"speed_mps: must be finite and > 0, got {speed_mps!r}")
    f_hz = np.asarray(f_hz, dtype=float)
    s = 2j * np.pi * f_hz
    g = _input_responses(state_space(p, kp, "velocity"), s)[:, 0, :]
    tau = p.delay_s_per_mps / speed_mps
    if delay == "exact":
        e = np.exp(-tau * s)
    elif delay == "pade":
        e = pade_delay(tau, pade_order, s)
    else:
        raise ParameterError(f"delay: expected 'exact' or 'pade', got {delay!r}")
    hv = g[:, 0] + e * g[:, 1] + s * g[:, 2] + e * s * g[:, 3]
    return hv * s if output == "accel" else hv


def accel_response(p: VehicleParams, f_hz: np.ndarray, speed_mps: float, kp: float = 0.0, delay: Literal["exact", "pade"] = "exact") -> np.ndarray:
    """Road elevation -> z_b_ddot frequency response (m/s^2 per m), vectorised over f_hz."""
    return road_response(p, f_hz, speed_mps, kp, "accel", delay)


# --------------------------------------------------------------------------------------------
# Time domain: exact discretization for piecewise-linear road inputs.


@dataclass(frozen=True)
class DiscreteRoadModel:
    """x[k+1] = Ad x[k] + B0 z[k] + B1 z[k+1] for a road z piecewise linear between samples.

    The derivative inputs are removed by the state change xi = x - Bd z (Bd: the columns of B that
    multiply z_dot), which turns x' = A x + Bz z + Bd z' into xi' = A xi + (A Bd + Bz) z, then a
    first-order-hold discretization is exact for a piecewise-linear z. Output z_b_ddot at the samples
    needs z_dot there (the dampers' feed-through): it comes from the road itself.
    """

    Ad: np.ndarray
    B0: np.ndarray
    B1: np.ndarray
    Bd: np.ndarray
    Cx: np.ndarray
    Dz: np.ndarray
    Dzdot: np.ndarray
    dt_s: float


def discretize_road_model(ss: StateSpace, dt_s: float) -> DiscreteRoadModel:
    """First-order-hold discretization of a 4-input road model (u = [z_f, z_r, z_f', z_r'])."""
    A = ss.A
    n = A.shape[0]
    bz, bd = ss.B[:, :2], ss.B[:, 2:4]
    bxi = A @ bd + bz
    m = bxi.shape[1]
    # Block exponential [[A, B, 0], [0, 0, I/dt], [0, 0, 0]] gives Phi, Gamma1, Gamma2 (FOH).
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = A * dt_s
    big[:n, n : n + m] = bxi * dt_s
    big[n : n + m, n + m :] = np.eye(m)
    e = linalg.expm(big)
    phi = e[:n, :n]
    g1 = e[:n, n : n + m]
    g2 = e[:n, n + m :]
    b0 = g1 - g2
    b1 = g2
    return DiscreteRoadModel(phi, b0, b1, bd, ss.C, ss.D[:, :2], ss.D[:, 2:4], dt_s)


def simulate_road(model: DiscreteRoadModel, z: np.ndarray, zdot: np.ndarray) -> np.ndarray:
    """Simulate from rest on the road. z, zdot: (n_samples, 2) front/rear road and rate. Returns y (n, n_out).

    The FOH recursion is turned into one discrete state space with direct feed-through
    (x~ = xi - B1 z) and run through ``scipy.signal.lfilter`` per input, so a 30 s run at
    several kHz costs milliseconds.
    """
    ad, b0, b1 = model.Ad, model.B0, model.B1
    bt = ad @ b1 + b0
    # y = Cx (x~ + B1 z + Bd z) + Dz z + Dzdot zdot
    dz_total = model.Cx @ (b1 + model.Bd) + model.Dz
    n_out = model.Cx.shape[0]
    y = z @ dz_total.T + zdot @ model.Dzdot.T
    # Initial state: x = 0 -> xi = -Bd z0 -> x~ = -(Bd + B1) z0. Superpose its free response.
    x0 = -(model.Bd + b1) @ z[0]
    n = z.shape[0]
    for j in range(2):
        for o in range(n_out):
            num, den = signal.ss2tf(ad, bt[:, j : j + 1], model.Cx[o : o + 1], np.zeros((1, 1)))
            y[:, o] += signal.lfilter(num[0], den, z[:, j])
    # Free response C Ad^k x0 of the initial state, as the impulse response of (Ad, Ad x0, C, C x0).
    impulse = np.zeros(n)
    impulse[0] = 1.0
    for o in range(n_out):
        c = model.Cx[o : o + 1]
        num, den = signal.ss2tf(ad, (ad @ x0)[:, None], c, (c @ x0)[:, None])
        y[:, o] += signal.lfilter(num[0], den, impulse)
    return y


def with_overrides(p: VehicleParams, **changes: float) -> VehicleParams:
    """A copy of p with some parameters changed (validated)."""
    return replace(p, **changes)

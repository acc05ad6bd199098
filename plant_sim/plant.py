"""Pure plant models for `rideblend plant`: half-car body, four Elaphe L1500 inverters, IMU chain.

No I/O, no clock, no logging in the step: time is the step count (``now_ns`` is passed in) and
every stochastic input comes from a seeded generator. :mod:`plant_sim.process` is the shell.

Body (``model = "rigid" | "unsprung"``)
    The half-car of :mod:`plant_sim.vehicle` with the two axle forces as separate inputs,
    F_xf = (T_FL + T_FR)/R_w and F_xr = (T_RL + T_RR)/R_w (forward positive). With vehicle.py's
    geometry (link line from contact patch to pivot, A_z = +F_xf e_f/d_f, B_z = -F_xr e_r/d_r):

    * heave force on the body  A_z + B_z = F_xf e_f/d_f - F_xr e_r/d_r;
    * pitch moment: a force along the link line acts as if applied at the contact patch
      (x = +b or -c from the cg, h below it), so about the cg
      M = F_xf (h + b e_f/d_f) + F_xr (h + c e_r/d_r) with the sign the paper uses
      (``pitch_moment = "paper"``: with F_xr = -F_xf this is exactly +X F_xf in theta_ddot,
      vehicle.plant_state_space, which reproduces Tables 3-9 to 4 digits) or its negative
      (``"physical"``: the cross product r x F of that geometry in the nose-down theta; the paper's
      sign gives 7.5756 % a_w decrease at k = 3, Kp = 300, the physical one 7.60 %).
      h cancels only when F_xr = -F_xf; a net force F_xf + F_xr pitches the body by h.
    * ``unsprung``: wheel + IWM mass per axle on a linear tyre spring (no lift-off: the linear
      model keeps going, loss of contact is reported when static + dynamic tyre load < 0);
      the pivot reaction -A_z / -B_z acts on the unsprung mass.

    The net longitudinal force only changes the reported speed (``speed_delta_mps``); the road
    is traversed at the constant speed.

Discretization
    One period = ``substeps`` exact substeps (expm of the block matrix), road first-order hold
    (z linear, z_dot constant within a substep), axle forces and sensor noise zero-order hold per
    substep. The system is linear, so the state splits into a road+noise-driven part, computed
    vectorised in chunks (scipy.signal.lfilter per mode), and a force-driven part stepped per
    period in modal coordinates with Python complex scalars (a few microseconds). Within a period
    each motor's torque follows its first-order lag towards a held target, so the substep force
    is affine in (target, torque at period start): four inputs per period.

Sensors
    IMU z_b_ddot and pitch rate: true value + white noise per substep -> analog Butterworth
    anti-alias filter (states of the same exact discretization) -> sampled at the period end.
    See :func:`sensor_chain`.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from scipy import linalg, signal

from rideblend_dbc import e2e
from rideblend_dbc.codec import DecodeFault, Decoded
from plant_sim import iso8608
from plant_sim.vehicle import GRAVITY_MPS2, VehicleParams, load_vehicle_params, state_space

DEFAULT_CONFIG_PATH = Path(__file__).with_name("plant.toml")

MODELS = ("rigid", "unsprung")
PITCH_MOMENTS = ("paper", "physical")

# Inverter states (DBC INV_xx_Status_State) and fault bits (INV_xx_Status_Faults).
OFF, READY, RUNNING, DERATED, FAULT = 0, 1, 2, 3, 4
STATE_NAMES = ("OFF", "READY", "RUNNING", "DERATED", "FAULT")
FAULT_TIMEOUT = 1 << 0
FAULT_E2E = 1 << 1
FAULT_OVERTEMP = 1 << 2
FAULT_DERATING = 1 << 3
FAULT_RANGE = 1 << 4

#: Inverter order everywhere (arrays, records): FL, FR, RL, RR.
WHEELS = ("FL", "FR", "RL", "RR")
#: Reasons a torque request is rejected, in summary order.
REJECT_REASONS = ("crc", "counter", "range", "sna", "dlc")


class PlantConfigError(ValueError):
    """A plant parameter is missing, of the wrong type or out of bounds (names parameter, bound, value)."""

    def __init__(self, parameter: str, bound: str, value: Any) -> None:
        super().__init__(f"plant parameter {parameter}: must be {bound}, got {value!r}")
        self.parameter, self.bound, self.value = parameter, bound, value


def _num(section: str, name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    key = f"{section}.{name}"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PlantConfigError(key, "a finite number", value)
    ok = (lo < value if lo_open else lo <= value) and value <= hi
    if not ok:
        raise PlantConfigError(key, f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]", value)
    return float(value)


def _int(section: str, name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise PlantConfigError(f"{section}.{name}", f"an integer in [{lo}, {hi}]", value)
    return int(value)


def _choice(section: str, name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise PlantConfigError(f"{section}.{name}", f"one of {', '.join(choices)}", value)
    return str(value)


@dataclass(frozen=True)
class SimConfig:
    """Discretization and run parameters."""

    period_ms: float = 2.0
    substeps: int = 4
    model: str = "rigid"
    pitch_moment: str = "physical"
    speed_mps: float = 30.0
    chunk_periods: int = 2500
    vehicle_mass_kg: float = 2275.2
    road_band_hz: float = 200.0

    def __post_init__(self) -> None:
        s = "sim"
        _num(s, "road_band_hz", self.road_band_hz, 1.0, 1e5)
        _num(s, "period_ms", self.period_ms, 0.1, 20.0)
        _int(s, "substeps", self.substeps, 1, 64)
        _choice(s, "model", self.model, MODELS)
        _choice(s, "pitch_moment", self.pitch_moment, PITCH_MOMENTS)
        _num(s, "speed_mps", self.speed_mps, 0.0, 100.0, lo_open=True)
        _int(s, "chunk_periods", self.chunk_periods, 10, 1_000_000)
        _num(s, "vehicle_mass_kg", self.vehicle_mass_kg, 0.0, 1e5, lo_open=True)

    @property
    def period_s(self) -> float:
        return self.period_ms * 1e-3

    @property
    def period_ns(self) -> int:
        return int(round(self.period_ms * 1e6))

    @property
    def substep_s(self) -> float:
        return self.period_s / self.substeps


@dataclass(frozen=True)
class InverterConfig:
    """One L1500 inverter (all four share it). Torques per motor."""

    request_timeout_ms: float = 10.0
    ramp_down_nm_per_s: float = 50000.0
    rate_limit_nm_per_s: float = 200000.0
    torque_tau_ms: float = 2.0
    peak_torque_nm: float = 1500.0
    continuous_torque_nm: float = 650.0
    max_counter_delta: int = 3
    status_period_ms: float = 20.0
    ambient_degc: float = 40.0
    derate_start_degc: float = 120.0
    derate_full_degc: float = 150.0
    overtemp_fault_degc: float = 170.0
    peak_duration_s: float = 30.0

    def __post_init__(self) -> None:
        s = "inverter"
        _num(s, "request_timeout_ms", self.request_timeout_ms, 0.0, 10000.0, lo_open=True)
        _num(s, "ramp_down_nm_per_s", self.ramp_down_nm_per_s, 0.0, 1e7, lo_open=True)
        _num(s, "rate_limit_nm_per_s", self.rate_limit_nm_per_s, 0.0, 1e8, lo_open=True)
        _num(s, "torque_tau_ms", self.torque_tau_ms, 0.0, 1000.0)
        _num(s, "peak_torque_nm", self.peak_torque_nm, 0.0, 3000.0, lo_open=True)
        _num(s, "continuous_torque_nm", self.continuous_torque_nm, 0.0, self.peak_torque_nm, lo_open=True)
        _int(s, "max_counter_delta", self.max_counter_delta, 1, 15)
        _num(s, "status_period_ms", self.status_period_ms, 1.0, 1000.0)
        _num(s, "ambient_degc", self.ambient_degc, -40.0, 80.0)
        _num(s, "derate_start_degc", self.derate_start_degc, self.ambient_degc, 200.0, lo_open=True)
        _num(s, "derate_full_degc", self.derate_full_degc, self.derate_start_degc, 210.0, lo_open=True)
        _num(s, "overtemp_fault_degc", self.overtemp_fault_degc, self.derate_full_degc, 214.0, lo_open=True)
        _num(s, "peak_duration_s", self.peak_duration_s, 0.0, 3600.0, lo_open=True)

    @property
    def rise_at_continuous_k(self) -> float:
        """Steady winding temperature rise at the continuous torque, K (lands on derate_full)."""
        return self.derate_full_degc - self.ambient_degc

    @property
    def thermal_tau_s(self) -> float:
        """Winding time constant chosen so peak torque from ambient reaches derate_start in peak_duration_s."""
        rise_peak = self.rise_at_continuous_k * (self.peak_torque_nm / self.continuous_torque_nm) ** 2
        frac = (self.derate_start_degc - self.ambient_degc) / rise_peak
        if frac >= 1.0:  # peak torque would never reach derate_start: no finite tau fits
            raise PlantConfigError("inverter.peak_duration_s", "reachable: peak torque must heat past derate_start_degc", self.peak_duration_s)
        return -self.peak_duration_s / math.log1p(-frac)

    def torque_avail_nm(self, temp_degc: float) -> float:
        """Thermal torque limit (TqAvail) at a winding temperature, N m."""
        if temp_degc <= self.derate_start_degc:
            return self.peak_torque_nm
        if temp_degc >= self.derate_full_degc:
            return self.continuous_torque_nm
        frac = (temp_degc - self.derate_start_degc) / (self.derate_full_degc - self.derate_start_degc)
        return self.peak_torque_nm + frac * (self.continuous_torque_nm - self.peak_torque_nm)


@dataclass(frozen=True)
class SensorConfig:
    """Body IMU and speed source."""

    imu_noise_mps2: float = 0.02
    pitch_rate_noise_radps: float = 0.001
    aa_cutoff_hz: float = 100.0
    aa_order: int = 2
    speed_period_ms: float = 10.0

    def __post_init__(self) -> None:
        s = "sensor"
        _num(s, "imu_noise_mps2", self.imu_noise_mps2, 0.0, 10.0)
        _num(s, "pitch_rate_noise_radps", self.pitch_rate_noise_radps, 0.0, 1.0)
        _num(s, "aa_cutoff_hz", self.aa_cutoff_hz, 1.0, 5000.0)
        _int(s, "aa_order", self.aa_order, 2, 2)
        _num(s, "speed_period_ms", self.speed_period_ms, 1.0, 1000.0)


@dataclass(frozen=True)
class PlantConfig:
    sim: SimConfig
    inverter: InverterConfig
    sensor: SensorConfig
    vehicle: VehicleParams

    def __post_init__(self) -> None:
        nyq = 0.5 / self.sim.substep_s
        if self.sensor.aa_cutoff_hz >= nyq / 2:
            raise PlantConfigError("sensor.aa_cutoff_hz", f"< substep Nyquist/2 = {nyq / 2:g} Hz", self.sensor.aa_cutoff_hz)


_SECTIONS = {"sim": SimConfig, "inverter": InverterConfig, "sensor": SensorConfig}


def load_plant_config(path: str | Path | None = None, vehicle: VehicleParams | None = None, **overrides: Any) -> PlantConfig:
    """Load and validate plant.toml (default: the packaged one).

    ``overrides`` are ``section__name=value`` (e.g. ``sim__model="unsprung"``) and win over the file.
    :raises PlantConfigError: unknown/missing section or parameter, bad type or value.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PlantConfigError("config", "an existing file", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise PlantConfigError("config", f"valid TOML ({exc})", str(path)) from None
    for key in data:
        if key not in _SECTIONS:
            raise PlantConfigError(key, f"a known section ({', '.join(_SECTIONS)})", data[key])
    for key, value in overrides.items():
        sec, _, name = key.partition("__")
        if sec not in _SECTIONS or not name:
            raise PlantConfigError(key, "section__name of a known section", value)
        data.setdefault(sec, {})[name] = value
    built = {}
    for sec, cls in _SECTIONS.items():
        table = data.get(sec, {})
        known = {f.name for f in fields(cls)}
        for name in table:
            if name not in known:
                raise PlantConfigError(f"{sec}.{name}", "a known parameter", table[name])
        built[sec] = cls(**table)
    return PlantConfig(vehicle=vehicle or load_vehicle_params(), **built)


def aa_filter_analog(cfg: PlantConfig) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Anti-alias Butterworth as analog (b, a), highest power first, s in rad/s."""
    wc = 2.0 * math.pi * cfg.sensor.aa_cutoff_hz
    return (wc * wc,), (1.0, math.sqrt(2.0) * wc, wc * wc)


def sensor_chain(cfg: PlantConfig) -> dict:
    """The measurement/actuation chain, for frequency-domain predictions of the same loop.

    aa_b/aa_a: IMU anti-alias filter (analog, rad/s, highest power first); noise stds are per
    substep sample (white, zero-order hold), so the one-sided noise PSD is 2*std^2*substep_s up to
    the substep Nyquist; motor_tau_s: inverter torque lag; the IMU is sampled at the period end
    and the torque the controller computes from it is held for the next period.
    """
    b, a = aa_filter_analog(cfg)
    h = cfg.sim.substep_s
    return {
        "aa_b": list(b), "aa_a": list(a), "aa_cutoff_hz": cfg.sensor.aa_cutoff_hz, "aa_order": cfg.sensor.aa_order,
        "imu_noise_mps2": cfg.sensor.imu_noise_mps2, "pitch_rate_noise_radps": cfg.sensor.pitch_rate_noise_radps,
        "imu_noise_psd_one_sided": 2.0 * cfg.sensor.imu_noise_mps2 ** 2 * h,
        "motor_tau_s": cfg.inverter.torque_tau_ms * 1e-3, "substeps": cfg.sim.substeps,
        "period_s": cfg.sim.period_s, "substep_s": h,
        "quantization": {"zb_ddot_mps2": 0.002, "pitch_rate_radps": 0.0001},
    }


# --------------------------------------------------------------------------------------------
# Continuous body + sensor model


@dataclass(frozen=True)
class ContinuousModel:
    """X' = A X + Bz z + Bs s + BF F + Bw w (z road FOH, s = z_dot, F axle forces, w noise).

    Rows of interest: ``acc`` (z_b_ddot = acc_x X + acc_z z + acc_s s + acc_F F), indices of
    pitch rate and the two IMU filter outputs; tyre rows for the unsprung model.
    """

    A: np.ndarray
    Bz: np.ndarray
    Bs: np.ndarray
    BF: np.ndarray
    Bw: np.ndarray
    acc_x: np.ndarray
    acc_z: np.ndarray
    acc_s: np.ndarray
    acc_F: np.ndarray
    n_body: int
    i_pitch_rate: int
    i_imu_z: int
    i_imu_p: int
    tyre_x: np.ndarray | None  # (2, n): dynamic tyre load = tyre_x X + tyre_z z
    tyre_z: np.ndarray | None


def force_coefficients(p: VehicleParams, pitch_moment: str = "paper") -> tuple[tuple[float, float], tuple[float, float]]:
    """((heave per F_xf, per F_xr) [N/N], (pitch moment in theta_ddot per F_xf, per F_xr) [N m/N])."""
    b, c, h = p.cg_to_front_m, p.cg_to_rear_m, p.cg_height_m
    tf = p.pivot_front_height_m / p.pivot_front_dx_m
    tr = p.pivot_rear_height_m / p.pivot_rear_dx_m
    sign = 1.0 if pitch_moment == "paper" else -1.0
    return (tf, -tr), (sign * (h + b * tf), sign * (h + c * tr))


def continuous_model(cfg: PlantConfig) -> ContinuousModel:
    p = cfg.vehicle
    (hf, hr), (mf, mr) = force_coefficients(p, cfg.sim.pitch_moment)
    m, iz = p.sprung_mass_kg, p.pitch_inertia_kgm2
    if cfg.sim.model == "rigid":
        ss = state_space(p, 0.0)
        nb = 4
        Ab, Bzb, Bsb = ss.A, ss.B[:, :2], ss.B[:, 2:4]
        BFb = np.zeros((nb, 2))
        BFb[1] = [hf / m, hr / m]
        BFb[3] = [mf / iz, mr / iz]
        tyre_x = tyre_z = None
    else:
        nb = 8
        b, c = p.cg_to_front_m, p.cg_to_rear_m
        kf, kr = p.spring_front_n_per_m, p.spring_rear_n_per_m
        cf, cr = p.damper_front_ns_per_m, p.damper_rear_ns_per_m
        muf, mur = p.unsprung_front_kg, p.unsprung_rear_kg
        ktf, ktr = p.tyre_front_n_per_m, p.tyre_rear_n_per_m
        # x = [z_b, z_b', theta, theta', z_uf, z_uf', z_ur, z_ur']; suspension forces on the body:
        # F_sf = kf (z_uf - z_b + b th) + cf (z_uf' - z_b' + b th'), F_sr = kr (z_ur - z_b - c th) + ...
        fsf = np.array([-kf, -cf, b * kf, b * cf, kf, cf, 0.0, 0.0])
        fsr = np.array([-kr, -cr, -c * kr, -c * cr, 0.0, 0.0, kr, cr])
        Ab = np.zeros((nb, nb))
        Ab[0, 1] = Ab[2, 3] = Ab[4, 5] = Ab[6, 7] = 1.0
        Ab[1] = (fsf + fsr) / m
        Ab[3] = (-b * fsf + c * fsr) / iz
        Ab[5] = -fsf / muf
        Ab[5, 4] -= ktf / muf
        Ab[7] = -fsr / mur
        Ab[7, 6] -= ktr / mur
        Bzb = np.zeros((nb, 2))
        Bzb[5, 0] = ktf / muf
        Bzb[7, 1] = ktr / mur
        Bsb = np.zeros((nb, 2))
        BFb = np.zeros((nb, 2))
        BFb[1] = [hf / m, hr / m]
        BFb[3] = [mf / iz, mr / iz]
        # the link pushes the body up by A_z and the wheel carrier down by the same
        BFb[5, 0] = -hf / muf
        BFb[7, 1] = -hr / mur
        tyre_x = np.zeros((2, nb + 4))
        tyre_x[0, 4] = -ktf
        tyre_x[1, 6] = -ktr
        tyre_z = np.array([[ktf, 0.0], [0.0, ktr]])
    n = nb + 4
    wc = 2.0 * math.pi * cfg.sensor.aa_cutoff_hz
    A = np.zeros((n, n))
    Bz, Bs, BF, Bw = (np.zeros((n, 2)) for _ in range(4))
    A[:nb, :nb] = Ab
    Bz[:nb], Bs[:nb], BF[:nb] = Bzb, Bsb, BFb
    acc_x = np.zeros(n)
    acc_x[:nb] = Ab[1]
    acc_z, acc_s, acc_F = Bzb[1].copy(), Bsb[1].copy(), BFb[1].copy()
    iz_, ip_ = nb, nb + 2
    # Butterworth 2nd order in controllable form: f1' = f2, f2' = wc^2 (u - f1) - sqrt2 wc f2
    for i0, u_x, u_z, u_s, u_F, w_col in ((iz_, acc_x, acc_z, acc_s, acc_F, 0), (ip_, None, None, None, None, 1)):
        A[i0, i0 + 1] = 1.0
        A[i0 + 1, i0] = -wc * wc
        A[i0 + 1, i0 + 1] = -math.sqrt(2.0) * wc
        if u_x is not None:
            A[i0 + 1] += wc * wc * u_x
            Bz[i0 + 1] = wc * wc * u_z
            Bs[i0 + 1] = wc * wc * u_s
            BF[i0 + 1] = wc * wc * u_F
        else:
            A[i0 + 1, 3] += wc * wc  # pitch rate theta' is state 3
        Bw[i0 + 1, w_col] = wc * wc
    return ContinuousModel(A, Bz, Bs, BF, Bw, acc_x, acc_z, acc_s, acc_F, nb, 3, iz_, ip_, tyre_x, tyre_z)


@dataclass(frozen=True)
class DiscreteModel:
    """Exact substep model X+ = Phi X + Gz z + Gs s + GF F + Gw w, and its modal form."""

    Phi: np.ndarray
    Gz: np.ndarray
    Gs: np.ndarray
    GF: np.ndarray
    Gw: np.ndarray
    mu: np.ndarray        # substep eigenvalues of the kept modes (one per conjugate pair)
    V: np.ndarray         # (n, m) eigenvectors of the kept modes
    weight: np.ndarray    # 2 for a conjugate-pair representative, 1 for a real mode
    W: np.ndarray         # (m, n) rows of V^-1 of the kept modes


def discretize(cm: ContinuousModel, h_s: float) -> DiscreteModel:
    n = cm.A.shape[0]
    big = np.zeros((n + 8, n + 8))
    big[:n, :n] = cm.A
    big[:n, n : n + 2] = cm.Bz
    big[:n, n + 2 : n + 4] = cm.Bs
    big[:n, n + 4 : n + 6] = cm.BF
    big[:n, n + 6 : n + 8] = cm.Bw
    big[n : n + 2, n + 2 : n + 4] = np.eye(2)  # z' = s within the substep (first-order hold)
    e = linalg.expm(big * h_s)
    phi = e[:n, :n]
    mu_all, v_all = linalg.eig(phi)
    w_all = linalg.inv(v_all)
    scale = np.abs(mu_all)
    keep, weight = [], []
    for i, mu in enumerate(mu_all):
        if mu.imag > 1e-12 * scale[i]:
            keep.append(i)
            weight.append(2.0)
        elif abs(mu.imag) <= 1e-12 * scale[i]:
            keep.append(i)
            weight.append(1.0)
    if sum(weight) != n:
        raise ValueError("plant model: eigenvalues are not in conjugate pairs (defective system)")
    return DiscreteModel(phi, e[:n, n : n + 2], e[:n, n + 2 : n + 4], e[:n, n + 4 : n + 6], e[:n, n + 6 : n + 8],
                         mu_all[keep], v_all[:, keep], np.array(weight), w_all[keep])


def lag_weights(tau_s: float, h_s: float, substeps: int) -> np.ndarray:
    """a_j: mean of exp(-t/tau) over substep j of a period (torque = target + (start - target) a_j)."""
    if tau_s <= 0.0:
        return np.zeros(substeps)
    j = np.arange(substeps)
    return tau_s / h_s * (np.exp(-j * h_s / tau_s) - np.exp(-(j + 1) * h_s / tau_s))


# --------------------------------------------------------------------------------------------
# Roads


def road_dx_m(cfg: PlantConfig, speed_mps: float) -> float:
    """Road grid: one sample per substep of travel (the road is first-order held per substep)."""
    return speed_mps * cfg.sim.substep_s


def road_band_hz(cfg: PlantConfig) -> float:
    """Temporal road band: ``[sim] road_band_hz`` (tyre enveloping), at most the substep Nyquist / 2.

    Half the substep Nyquist (1/(4 h)) keeps the first-order-hold road smooth on its grid (the
    iso8608 sampling trap). Below the *period* Nyquist (default 200 Hz < 250 Hz) the true body
    acceleration sampled once per period does not alias, so the plant's ground truth measures
    a_w like the frequency domain does. Physically, a tyre envelops road wavelengths shorter than
    its contact patch (~0.15 m: 200 Hz at 30 m/s).
    """
    return min(cfg.sim.road_band_hz, 0.25 / cfg.sim.substep_s)


def make_road(cfg: PlantConfig, k: float, speed_mps: float, seed: int | None, seconds: float | None = None,
              default_seconds: float = 300.0) -> iso8608.RoadProfile:
    """Eq. (44) road long enough for ``seconds`` of driving plus the wheelbase (periodic beyond)."""
    dx = road_dx_m(cfg, speed_mps)
    run_s = seconds if seconds is not None else default_seconds
    n = int(math.ceil((speed_mps * run_s + cfg.vehicle.wheelbase_m) / dx)) + 8
    return iso8608.generate_road(k, n * dx, dx, seed, n_max_cpm=road_band_hz(cfg) / speed_mps)


def _cmat(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """complex (m, k) @ real (k, N) through two real products (numpy's mixed-type matmul is ~50x slower)."""
    return (c.real @ x) + 1j * (c.imag @ x)


def _re(c: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Re(c @ q) for complex c (..., m) and q (m, N) with real products."""
    return c.real @ np.ascontiguousarray(q.real) - c.imag @ np.ascontiguousarray(q.imag)


class RoadDriver:
    """Road + noise driven response at period boundaries, computed in chunks (vectorised).

    Boundary b is time b*period. Per chunk: modal states q_road (m, n) and the road-only parts of
    the outputs as Python lists (fast scalar indexing in the step).
    """

    def __init__(self, cfg: PlantConfig, cm: ContinuousModel, dm: DiscreteModel, road: iso8608.RoadProfile,
                 speed_mps: float, seed: int | None, x0_m: float | None = None) -> None:
        self.cfg, self.cm, self.dm, self.road = cfg, cm, dm, road
        self.v = float(speed_mps)
        self.h = cfg.sim.substep_s
        self.S = cfg.sim.substeps
        self.L = cfg.vehicle.wheelbase_m
        if x0_m is None:
            # periodic roads wrap the rear wheel; measured ones start with the rear wheel on them
            x0_m = float(road.x_m[0]) + (0.0 if road.periodic else self.L)
        self.x0 = x0_m
        self.rng = np.random.default_rng([0 if seed is None else int(seed), 0x5E45])
        self.sigma = np.array([cfg.sensor.imu_noise_mps2, cfg.sensor.pitch_rate_noise_radps])
        self.bz = dm.W @ dm.Gz
        self.bs = dm.W @ dm.Gs
        self.bw = dm.W @ dm.Gw
        V = dm.V * dm.weight[None, :]  # X = Re(V' q)
        self.c_imu_z = V[cm.i_imu_z]
        self.c_imu_p = V[cm.i_imu_p]
        self.c_acc = cm.acc_x @ V
        self.c_pr = V[cm.i_pitch_rate]
        self.c_tyre = None if cm.tyre_x is None else cm.tyre_x @ V
        # Start at the static equilibrium on the initial road heights (no start-up transient).
        z0 = self.road_z(np.array([0.0]))[:, 0]
        x_eq = -linalg.solve(cm.A, cm.Bz @ z0)
        self.q = dm.W @ x_eq  # modal road state at the next chunk's first boundary
        self.next_b = 0       # first boundary of the next chunk

    def road_z(self, t_s: np.ndarray) -> np.ndarray:
        x = self.x0 + self.v * t_s
        return np.vstack([iso8608.road_at(self.road, x), iso8608.road_at(self.road, x - self.L)])

    def chunk(self, n_periods: int) -> dict:
        """Boundaries next_b .. next_b + n_periods (inclusive of both ends)."""
        S, h = self.S, self.h
        b0 = self.next_b
        j = np.arange(b0 * S, (b0 + n_periods) * S + 1)
        z = self.road_z(j * h)
        s = np.diff(z, axis=1) / h
        w = self.rng.standard_normal((2, n_periods * S)) * self.sigma[:, None]
        r = _cmat(self.bz, z[:, :-1]) + _cmat(self.bs, s) + _cmat(self.bw, w)
        m = len(self.dm.mu)
        qs = np.empty((m, n_periods + 1), dtype=complex)
        qs[:, 0] = self.q
        for i in range(m):
            mu = self.dm.mu[i]
            y, _ = signal.lfilter([1.0], [1.0, -mu], r[i], zi=[mu * self.q[i]])
            qs[i, 1:] = y[S - 1 :: S]
        self.q = qs[:, -1].copy()
        self.next_b = b0 + n_periods
        zb = z[:, ::S]  # heights at the boundaries
        # slope of the substep before each boundary (left limit); boundary b0 uses the one after
        s_before = np.concatenate([s[:, :1], s[:, S - 1 :: S]], axis=1)
        qr, qi = np.ascontiguousarray(qs.real), np.ascontiguousarray(qs.imag)

        def re(c: np.ndarray) -> np.ndarray:  # Re(c @ qs) with real BLAS products
            return c.real @ qr - c.imag @ qi

        out = {
            "b0": b0,
            "imu_z": re(self.c_imu_z).tolist(),
            "imu_p": re(self.c_imu_p).tolist(),
            "acc": re(self.c_acc) + self.cm.acc_z @ zb + self.cm.acc_s @ s_before,
            "pitch_rate": re(self.c_pr),
            "road_front_m": zb[0],
            "road_rear_m": zb[1],
        }
        if self.c_tyre is not None:
            out["tyre"] = re(self.c_tyre) + self.cm.tyre_z @ zb
        return out


# --------------------------------------------------------------------------------------------
# Body: road part (precomputed) + force part (stepped)


class Body:
    """The linear body + IMU filter. :meth:`step` advances one period with the four force inputs.

    Inputs per period (N, per axle): target force and force at period start of the front and
    rear axle; the substep force is ``target + (start - target) * a_j`` (motor lag).
    After a step, ``imu_zb_ddot_mps2``/``imu_pitch_rate_radps`` hold the filtered (unquantized)
    IMU sample at the new boundary.
    """

    def __init__(self, cfg: PlantConfig, road: iso8608.RoadProfile, speed_mps: float | None = None,
                 seed: int | None = 0, x0_m: float | None = None, keep_road: bool = False) -> None:
        self.cfg = cfg
        self.speed_mps = float(speed_mps if speed_mps is not None else cfg.sim.speed_mps)
        if not (math.isfinite(self.speed_mps) and 0.0 < self.speed_mps <= 100.0):
            raise PlantConfigError("speed_mps", "in (0, 100] m/s", self.speed_mps)
        self.cm = continuous_model(cfg)
        self.dm = discretize(self.cm, cfg.sim.substep_s)
        S = cfg.sim.substeps
        a = lag_weights(cfg.inverter.torque_tau_ms * 1e-3, cfg.sim.substep_s, S)
        self.a_last = float(a[-1])
        mu = self.dm.mu
        bF = self.dm.W @ self.dm.GF  # (m, 2)
        powers = np.array([mu ** (S - 1 - j) for j in range(S)])  # (S, m)
        g_tgt = np.einsum("jm,j,mk->mk", powers, 1.0 - a, bF)
        g_start = np.einsum("jm,j,mk->mk", powers, a, bF)
        self.lam = mu ** S
        self.g = np.stack([g_tgt[:, 0], g_start[:, 0], g_tgt[:, 1], g_start[:, 1]], axis=1)  # (m, 4)
        self.driver = RoadDriver(cfg, self.cm, self.dm, road, self.speed_mps, seed, x0_m)
        # Python scalars for the step
        self._modes = [tuple(complex(x) for x in (self.lam[i], *self.g[i])) for i in range(len(mu))]
        self._cz = [complex(x) for x in self.driver.c_imu_z]
        self._cp = [complex(x) for x in self.driver.c_imu_p]
        self._q = [0j] * len(mu)
        self.n = 0
        self.keep_road = keep_road
        self.road_chunks: list[dict] = []
        self._load_chunk()
        self.imu_zb_ddot_mps2 = self._road_z[0]
        self.imu_pitch_rate_radps = self._road_p[0]

    def _load_chunk(self) -> None:
        first = self.driver.next_b == 0
        ch = self.driver.chunk(self.cfg.sim.chunk_periods)
        if not first:
            # the previous chunk's last boundary is this chunk's first: drop the duplicate
            for key in ("imu_z", "imu_p"):
                ch[key] = ch[key][1:]
            for key in ("acc", "pitch_rate", "road_front_m", "road_rear_m", "tyre"):
                if key in ch:
                    ch[key] = ch[key][..., 1:]
            ch["b0"] += 1
        self._chunk_b0 = ch["b0"]
        self._road_z = ch["imu_z"]
        self._road_p = ch["imu_p"]
        self._chunk_len = len(self._road_z)
        if self.keep_road:
            self.road_chunks.append(ch)

    def step(self, tgt_f_n: float, start_f_n: float, tgt_r_n: float, start_r_n: float) -> None:
        """Advance one period with the axle forces (N); updates the IMU sample at the new boundary."""
        q = self._q
        i = 0
        cz = cp = 0j
        czs, cps = self._cz, self._cp
        for lam, g0, g1, g2, g3 in self._modes:
            qi = lam * q[i] + g0 * tgt_f_n + g1 * start_f_n + g2 * tgt_r_n + g3 * start_r_n
            q[i] = qi
            cz += czs[i] * qi
            cp += cps[i] * qi
            i += 1
        self.n = n = self.n + 1
        k = n - self._chunk_b0
        if k >= self._chunk_len:
            self._load_chunk()
            k = n - self._chunk_b0
        self.imu_zb_ddot_mps2 = self._road_z[k] + cz.real
        self.imu_pitch_rate_radps = self._road_p[k] + cp.real

    def zb_ddot_true_mps2(self, f_last_f_n: float, f_last_r_n: float) -> float:
        """True body acceleration at the current boundary (slow path: tests, not the loop).

        ``f_last_*``: the axle forces of the last substep (the left limit at the boundary).
        """
        if not self.keep_road:
            raise ValueError("zb_ddot_true_mps2 needs Body(keep_road=True)")
        ch = self.road_chunks[-1]
        k = self.n - ch["b0"]
        c_acc = self.driver.c_acc
        force = sum((c_acc[i] * self._q[i]).real for i in range(len(self._q)))
        return float(ch["acc"][k] + force + self.cm.acc_F[0] * f_last_f_n + self.cm.acc_F[1] * f_last_r_n)

    def force_response(self, u: np.ndarray) -> np.ndarray:
        """Modal force-driven states at boundaries 0..N for recorded period inputs u (N, 4)."""
        m = len(self.lam)
        r = _cmat(self.g, np.ascontiguousarray(u.T))  # (m, N)
        q = np.zeros((m, u.shape[0] + 1), dtype=complex)
        for i in range(m):
            q[i, 1:] = signal.lfilter([1.0], [1.0, -self.lam[i]], r[i])
        return q


# --------------------------------------------------------------------------------------------
# Inverter


class Inverter:
    """One Elaphe L1500 inverter (pure; time is passed in as ``now_ns``).

    Requests: :meth:`receive` (a decoded CAN frame: CRC/DLC/range via the codec, alive counter via
    :func:`rideblend_dbc.e2e.check_counter`, SNA) or :meth:`accept` (an already checked request, SIL).
    :meth:`step` then runs one period: thermal model -> TqAvail, state machine, target (rate
    limit, then the thermal limit; ramp to zero on timeout/over-temperature, zero when disabled),
    first-order lag. ``start_nm``/``target_nm`` describe the period for the body model,
    ``torque_nm`` is the actual torque at its end.
    """

    __slots__ = ("cfg", "name", "sig_enable", "sig_torque", "_dt_s", "_timeout_ns", "_ramp", "_rate", "_e_dt",
                 "_k_th", "_rise_per_nm2", "_window_ns", "prev_counter", "req_enable", "req_torque_nm",
                 "last_accept_ns", "last_e2e_err_ns", "last_range_ns", "rejected", "accepted", "state",
                 "faults", "temp_degc", "tq_avail_nm", "target_nm", "start_nm", "torque_nm", "_overtemp")

    def __init__(self, cfg: InverterConfig, period_s: float, name: str = "FL") -> None:
        if name not in WHEELS:
            raise PlantConfigError("inverter name", f"one of {', '.join(WHEELS)}", name)
        self.cfg = cfg
        self.name = name
        axle = "F" if name[0] == "F" else "R"
        side = "Left" if name[1] == "L" else "Right"
        self.sig_enable = f"RB_TorqueReq_{axle}_Enable"
        self.sig_torque = f"RB_TorqueReq_{axle}_{side}"
        self._dt_s = period_s
        self._timeout_ns = int(round(cfg.request_timeout_ms * 1e6))
        self._window_ns = int(round(cfg.status_period_ms * 1e6))
        self._ramp = cfg.ramp_down_nm_per_s * period_s
        self._rate = cfg.rate_limit_nm_per_s * period_s
        tau = cfg.torque_tau_ms * 1e-3
        self._e_dt = math.exp(-period_s / tau) if tau > 0 else 0.0
        self._k_th = -math.expm1(-period_s / cfg.thermal_tau_s)
        self._rise_per_nm2 = cfg.rise_at_continuous_k / cfg.continuous_torque_nm ** 2
        self.prev_counter: int | None = None
        self.req_enable = False
        self.req_torque_nm = 0.0
        self.last_accept_ns: int | None = None
        self.last_e2e_err_ns: int | None = None
        self.last_range_ns: int | None = None
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.state = OFF
        self.faults = 0
        self.temp_degc = cfg.ambient_degc
        self.tq_avail_nm = cfg.peak_torque_nm
        self.target_nm = 0.0
        self.start_nm = 0.0
        self.torque_nm = 0.0
        self._overtemp = False

    def _reject(self, reason: str, now_ns: int) -> bool:
        self.rejected[reason] += 1
        if reason in ("crc", "counter"):
            self.last_e2e_err_ns = now_ns
        elif reason == "range":
            self.last_range_ns = now_ns
        return False

    def receive(self, d: Decoded, now_ns: int) -> bool:
        """Check one decoded RB_TorqueReq_x frame; True if accepted. Rejections are counted."""
        if d.fault is not None:
            reason = {DecodeFault.CRC: "crc", DecodeFault.RANGE: "range"}.get(d.fault, "dlc")
            return self._reject(reason, now_ns)
        status = e2e.check_counter(self.prev_counter, d.counter, self.cfg.max_counter_delta)
        if status is not e2e.E2EStatus.REPEATED:
            self.prev_counter = d.counter  # resynchronise after a wrong sequence
        if not status.usable:
            return self._reject("counter", now_ns)
        tq = d.signals.get(self.sig_torque, math.nan)
        en = d.signals.get(self.sig_enable, math.nan)
        if tq != tq or en != en:
            return self._reject("sna", now_ns)
        self.accept(bool(en), float(tq), now_ns)
        return True

    def accept(self, enable: bool, torque_nm: float, now_ns: int) -> None:
        """Take a checked request (the SIL path)."""
        self.req_enable = enable
        self.req_torque_nm = torque_nm
        self.last_accept_ns = now_ns
        self.accepted += 1
        if not -self.cfg.peak_torque_nm <= torque_nm <= self.cfg.peak_torque_nm:
            self.last_range_ns = now_ns

    def step(self, now_ns: int) -> None:
        """One period starting at ``now_ns``: updates state, faults, TqAvail, target and torque."""
        cfg = self.cfg
        t0 = self.torque_nm
        self.start_nm = t0
        # winding temperature: first order towards the torque's steady-state rise (~ torque^2)
        temp = self.temp_degc
        temp += (cfg.ambient_degc + self._rise_per_nm2 * t0 * t0 - temp) * self._k_th
        self.temp_degc = temp
        if temp <= cfg.derate_start_degc:
            avail = cfg.peak_torque_nm
        elif temp >= cfg.derate_full_degc:
            avail = cfg.continuous_torque_nm
        else:
            avail = cfg.peak_torque_nm + (temp - cfg.derate_start_degc) * (
                (cfg.continuous_torque_nm - cfg.peak_torque_nm) / (cfg.derate_full_degc - cfg.derate_start_degc))
        self.tq_avail_nm = avail
        if temp > cfg.overtemp_fault_degc:
            self._overtemp = True
        elif self._overtemp and temp < cfg.derate_full_degc:
            self._overtemp = False
        faults = 0
        prev = self.target_nm
        last = self.last_accept_ns
        timed_out = last is not None and now_ns - last > self._timeout_ns
        if self._overtemp or timed_out:
            state = FAULT
            faults |= (FAULT_OVERTEMP if self._overtemp else 0) | (FAULT_TIMEOUT if timed_out else 0)
            r = self._ramp
            tgt = prev - r if prev > r else (prev + r if prev < -r else 0.0)
        elif last is None:
            state, tgt = OFF, 0.0
        elif not self.req_enable:
            state, tgt = READY, 0.0
        else:
            req = self.req_torque_nm
            r = self._rate
            tgt = prev + r if req > prev + r else (prev - r if req < prev - r else req)
            if tgt > avail:
                tgt = avail
            elif tgt < -avail:
                tgt = -avail
            state = DERATED if avail < cfg.peak_torque_nm else RUNNING
        if avail < cfg.peak_torque_nm:
            faults |= FAULT_DERATING
        w = self._window_ns
        if self.last_e2e_err_ns is not None and now_ns - self.last_e2e_err_ns < w:
            faults |= FAULT_E2E
        if self.last_range_ns is not None and now_ns - self.last_range_ns < w:
            faults |= FAULT_RANGE
        self.state = state
        self.faults = faults
        self.target_nm = tgt
        self.torque_nm = tgt + (t0 - tgt) * self._e_dt

    def status_signals(self) -> dict[str, float | int]:
        """INV_xx_Status application signals (clipped to the DBC ranges)."""
        p = f"INV_{self.name}_Status"
        return {
            f"{p}_State": self.state,
            f"{p}_TqActual": min(3000.0, max(-3000.0, self.torque_nm)),
            f"{p}_TqAvail": min(3000.0, max(0.0, self.tq_avail_nm)),
            f"{p}_Temp": min(214.0, max(-40.0, self.temp_degc)),
            f"{p}_Faults": self.faults,
        }


# --------------------------------------------------------------------------------------------
# Plant: body + four inverters + IMU


class Plant:
    """Half-car + four inverters + IMU. :meth:`step` advances one period (pure, no I/O).

    Before a step, feed requests to ``inverters[i]`` (``receive``/``accept``) with ``now_ns``;
    after it, ``imu_zb_ddot_mps2``, ``imu_pitch_rate_radps`` are the IMU sample at ``t_s`` and
    ``speed_mps`` the ESC speed. ``record=True`` keeps per-step data for :meth:`ground_truth`.
    """

    def __init__(self, cfg: PlantConfig, road: iso8608.RoadProfile, *, speed_mps: float | None = None,
                 seed: int | None = 0, record: bool = False, x0_m: float | None = None) -> None:
        self.cfg = cfg
        self.body = Body(cfg, road, speed_mps, seed, x0_m, keep_road=record)
        self.inverters = tuple(Inverter(cfg.inverter, cfg.sim.period_s, w) for w in WHEELS)
        self.period_ns = cfg.sim.period_ns
        self._inv_rw = 1.0 / cfg.vehicle.wheel_radius_m
        self._dv_per_n = cfg.sim.period_s / cfg.sim.vehicle_mass_kg
        self.speed_delta_mps = 0.0
        self.record = record
        self._rec: list[tuple] = []
        self.imu_zb_ddot_mps2 = self.body.imu_zb_ddot_mps2
        self.imu_pitch_rate_radps = self.body.imu_pitch_rate_radps

    @property
    def n(self) -> int:
        """Steps done; the current boundary is t = n * period."""
        return self.body.n

    @property
    def now_ns(self) -> int:
        return self.body.n * self.period_ns

    @property
    def t_s(self) -> float:
        return self.body.n * self.period_ns * 1e-9

    @property
    def speed_mps(self) -> float:
        return self.body.speed_mps + self.speed_delta_mps

    def step(self) -> None:
        now = self.body.n * self.period_ns
        fl, fr, rl, rr = self.inverters
        fl.step(now)
        fr.step(now)
        rl.step(now)
        rr.step(now)
        k = self._inv_rw
        tf = (fl.target_nm + fr.target_nm) * k
        sf = (fl.start_nm + fr.start_nm) * k
        tr = (rl.target_nm + rr.target_nm) * k
        sr = (rl.start_nm + rr.start_nm) * k
        body = self.body
        body.step(tf, sf, tr, sr)
        # mean net force over the period ~ mean of the end points (reported speed change only)
        self.speed_delta_mps += (fl.torque_nm + fr.torque_nm + rl.torque_nm + rr.torque_nm) * k * self._dv_per_n
        self.imu_zb_ddot_mps2 = body.imu_zb_ddot_mps2
        self.imu_pitch_rate_radps = body.imu_pitch_rate_radps
        if self.record:
            self._rec.append((tf, sf, tr, sr, self.imu_zb_ddot_mps2, self.imu_pitch_rate_radps, self.speed_delta_mps,
                              *(i.torque_nm for i in self.inverters),
                              *((i.req_torque_nm if i.last_accept_ns is not None else math.nan) for i in self.inverters),
                              *(float(i.req_enable) for i in self.inverters),
                              *(i.state for i in self.inverters), *(i.temp_degc for i in self.inverters),
                              *(i.tq_avail_nm for i in self.inverters), *(i.faults for i in self.inverters)))

    def rejected(self) -> dict[str, int]:
        """Rejected torque requests per reason, summed over the four inverters."""
        return {r: sum(i.rejected[r] for i in self.inverters) for r in REJECT_REASONS}

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Per-step ground truth at the boundaries 1..n (needs record=True)."""
        if not self.record:
            raise ValueError("ground_truth needs Plant(record=True)")
        n = len(self._rec)
        cols = 7 + 4 * 7
        rec = np.array(self._rec, dtype=float).reshape(n, cols)
        u = rec[:, :4]
        body = self.body
        q = body.force_response(u)[:, 1:]
        drv = body.driver
        road = {key: np.concatenate([np.asarray(ch[key]) for ch in body.road_chunks], axis=-1)[..., 1 : n + 1]
                for key in ("acc", "pitch_rate", "road_front_m", "road_rear_m", *(("tyre",) if drv.c_tyre is not None else ()))}
        a = body.a_last
        f_last = np.stack([u[:, 0] + (u[:, 1] - u[:, 0]) * a, u[:, 2] + (u[:, 3] - u[:, 2]) * a], axis=1)
        acc = road["acc"] + _re(drv.c_acc, q) + f_last @ body.cm.acc_F
        tq = rec[:, 7:11]
        out = {
            "t_s": np.arange(1, n + 1) * self.cfg.sim.period_s,
            "zb_ddot_mps2": acc,
            "pitch_rate_radps": road["pitch_rate"] + _re(drv.c_pr, q),
            "imu_zb_ddot_mps2": rec[:, 4],
            "imu_pitch_rate_radps": rec[:, 5],
            "road_front_m": road["road_front_m"],
            "road_rear_m": road["road_rear_m"],
            "torque_actual_nm": tq,
            "torque_req_nm": rec[:, 11:15],
            "enable_req": rec[:, 15:19],
            "force_front_n": (tq[:, 0] + tq[:, 1]) * self._inv_rw,
            "force_rear_n": (tq[:, 2] + tq[:, 3]) * self._inv_rw,
            "inverter_state": rec[:, 19:23].astype(np.int8),
            "temp_degc": rec[:, 23:27],
            "tq_avail_nm": rec[:, 27:31],
            "inverter_faults": rec[:, 31:35].astype(np.uint8),
            "speed_delta_mps": rec[:, 6],
        }
        if drv.c_tyre is not None:
            dyn = (road["tyre"] + _re(drv.c_tyre, q)).T
            out["tyre_load_dyn_n"] = dyn
            static = static_tyre_load_n(self.cfg.vehicle)
            out["tyre_load_n"] = dyn + np.array(static)[None, :]
            out["contact_lost"] = out["tyre_load_n"] < 0.0
        return out


def static_tyre_load_n(p: VehicleParams) -> tuple[float, float]:
    """Static (front, rear) axle tyre loads: sprung weight split by the cg position + unsprung weight."""
    m = p.sprung_mass_kg * GRAVITY_MPS2
    L = p.cg_to_front_m + p.cg_to_rear_m
    return (m * p.cg_to_rear_m / L + p.unsprung_front_kg * GRAVITY_MPS2,
            m * p.cg_to_front_m / L + p.unsprung_rear_kg * GRAVITY_MPS2)


# --------------------------------------------------------------------------------------------
# Bench


def plant_step_bench(quick: bool) -> dict:
    """Per-step cost of the plant (4 inverter requests + step) in a SIL-like loop, microseconds."""
    import time

    cfg = load_plant_config()
    steps = 5000 if quick else 30000
    road = make_road(cfg, 3.0, cfg.sim.speed_mps, 1, seconds=steps * cfg.sim.period_s)
    plant = Plant(cfg, road, seed=1)
    invs = plant.inverters
    kp_half_rw = 300.0 * cfg.vehicle.wheel_radius_m / 2.0
    times = np.empty(steps)
    clock = time.perf_counter_ns
    for n in range(steps):
        t0 = clock()
        now = plant.now_ns
        tq = -kp_half_rw * plant.imu_zb_ddot_mps2
        invs[0].accept(True, tq, now)
        invs[1].accept(True, tq, now)
        invs[2].accept(True, -tq, now)
        invs[3].accept(True, -tq, now)
        plant.step()
        times[n] = clock() - t0
    us = times / 1000.0
    return {"plant_step_us": {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                              "mean": float(us.mean()), "steps": steps}}

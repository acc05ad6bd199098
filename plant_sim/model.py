"""The plant's linear model: the half-car body (rigid or unsprung wheels) with its IMU filter,
continuous and per substep.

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
      sign gives 7.5756 % a_w decrease at k = 3, Kp = 300, the physical one 7.60 %). The sign is
      :func:`plant_sim.vehicle.pitch_sign`, the same choice as the paper model's.
      h cancels only when F_xr = -F_xf; a net force F_xf + F_xr pitches the body by h.
    * ``unsprung``: wheel + IWM mass per axle on a linear tyre spring (no lift-off: the linear
      model keeps going, loss of contact is reported when static + dynamic tyre load < 0);
      the pivot reaction -A_z / -B_z acts on the unsprung mass.

Sensors
    IMU z_b_ddot and pitch rate: true value + white noise per substep -> analog Butterworth
    anti-alias filter (states of the same model) -> sampled at the period end. See
    :func:`sensor_chain`.

Discretisation
    One period = ``substeps`` exact substeps (:func:`plant_sim.discretize.road_hold`: road linear
    within a substep, axle forces and sensor noise held), kept in modal form for the body
    (:mod:`plant_sim.body`). Within a period each motor's torque follows its first-order lag towards
    a held target (:func:`lag_weights`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import linalg

from plant_sim.config import PlantConfig
from plant_sim.discretize import road_hold
from plant_sim.vehicle import VehicleParams, pitch_sign, state_space
from rideblend_dbc.codec import default_codec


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
    codec = default_codec()
    return {
        "aa_b": list(b), "aa_a": list(a), "aa_cutoff_hz": cfg.sensor.aa_cutoff_hz, "aa_order": cfg.sensor.aa_order,
        "imu_noise_mps2": cfg.sensor.imu_noise_mps2, "pitch_rate_noise_radps": cfg.sensor.pitch_rate_noise_radps,
        "imu_noise_psd_one_sided": 2.0 * cfg.sensor.imu_noise_mps2 ** 2 * h,
        "motor_tau_s": cfg.inverter.torque_tau_ms * 1e-3, "substeps": cfg.sim.substeps,
        "period_s": cfg.sim.period_s, "substep_s": h,
        # the IMU frame's resolution (DBC scale of its signals)
        "quantization": {"zb_ddot_mps2": codec.signal("RB_IMU_ZbDdot").scale,
                         "pitch_rate_radps": codec.signal("RB_IMU_PitchRate").scale},
    }


@dataclass(frozen=True)
class ContinuousModel:
    """X' = A X + Bz z + Bs s + BF F + Bw w (z road heights, s = z_dot, F axle forces, w noise).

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
    sign = pitch_sign(pitch_moment)  # an unknown name is an error, never silently "physical"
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
    """The exact substep model (:func:`plant_sim.discretize.road_hold`: road linear within a substep,
    axle forces and noise held) and its modal form (one mode per conjugate pair)."""
    n = cm.A.shape[0]
    rh = road_hold(cm.A, cm.Bz, cm.Bs, np.hstack([cm.BF, cm.Bw]), h_s)
    phi = rh.Phi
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
    return DiscreteModel(phi, rh.G_road, rh.G_slope, rh.G_held[:, :2], rh.G_held[:, 2:],
                         mu_all[keep], v_all[:, keep], np.array(weight), w_all[keep])


def lag_weights(tau_s: float, h_s: float, substeps: int) -> np.ndarray:
    """a_j: mean of exp(-t/tau) over substep j of a period (torque = target + (start - target) a_j)."""
    if tau_s <= 0.0:
        return np.zeros(substeps)
    j = np.arange(substeps)
    return tau_s / h_s * (np.exp(-j * h_s / tau_s) - np.exp(-(j + 1) * h_s / tau_s))

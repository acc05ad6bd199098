"""The LQ full-information limits of ride blending: the most a_w a causal linear law can take off
at a given RMS front-axle force, with and without wheelbase preview, through the real chain.

Model (one control period T, discrete time, exact over the period)
    * Body: :func:`plant_sim.model.continuous_model` (rigid or unsprung wheels), its IMU filter
      states dropped (full information: the controller knows every state, so the IMU is irrelevant).
      F_xr = -F_xf.
    * Actuation, the real chain: the command u_k (front-axle force, N) is computed at kT from the
      state at kT and held over the period (zero-order hold, exact); ``delay_s`` is the loop's
      pure-delay equivalent in the convention of :func:`rideblend_analysis.prediction.loop_delay_s`
      (the hold's T/2 plus any latency: 1 ms = T/2 is the lockstep HIL, where the command from the
      sample at boundary n acts over [n, n+1]); the hold being exact, only the rest
      delay_s - T/2 = m T + d' is a delay (any value, whole or fractional: the period is split at d',
      the command m+1 periods old acts before it, the one m periods old after it -- exact, past
      commands are states); the inverters' first-order torque lag ``torque_tau_ms`` (a state: the
      applied force).
    * Road: ISO 8608 as shaped noise. Road height z[k+1] = lam z[k] + T e[k], e white with variance
      q/T, q = S_0/2, S_0 = (2 pi f)^2 G_t(f) the (flat) one-sided PSD of the road rate from
      :func:`plant_sim.iso8608.road_psd_temporal`; lam = exp(-2 pi f_leak T), f_leak = 0.01 Hz, the
      tiny leak that keeps the road stationary (40x below W_k's 0.4 Hz band limit). Within a period
      the road is linear between its samples (the convention of :func:`plant_sim.discretize.road_hold`):
      this is "the discretisation of the road" (the road rate is a held white sequence, its PSD
      S_0 sinc^2(f T): 8 % short at 80 Hz at T = 2 ms), with the rear road's interpolation the
      reason the open loop differs from the frequency domain's continuous road (rigid, k = 3,
      30 m/s: -0.38 % in the 0.5-80 Hz band metric; tests/test_lq.py).
    * The rear road is the front's delayed by tau = wheelbase/v = (N + alpha) T: a delay line of the
      front road samples z[k] .. z[k-N-2] (known states) and the rear road at kT interpolated from
      them (the exact delay, no Pade): cubic Lagrange on z[k-N+1] .. z[k-N-2] by default (-4 % in
      power at 80 Hz at worst; :func:`rear_taps`), or linear / nearest (``rear_delay``).
    * Cost: the ISO 2631-1 W_k-weighted z_b_ddot (W_k as the 8-state filter
      :func:`plant_sim.iso2631.wk_state_space`, driven by the continuous z_b_ddot) squared and
      integrated exactly over each period (Van Loan), + rho T u_k^2. a_w = sqrt(the time-average
      W_k output variance) (the full W_k: band limits 0.4 / 100 Hz as the standard's filter, not the
      0.5 - 80 Hz one-third-octave sum of :mod:`plant_sim.iso2631`'s ``aw_from_psd``).

Limits
    * ``preview=True``: the LQ on the full state, delay line included (knows the road between the
      axles: the limit for any causal linear law with wheelbase preview).
    * ``preview=False``: the LQ designed for a road whose rear is independent noise of the same PSD
      (the controller knows the body, the actuator, the W_k filter and the road under each wheel
      now, nothing of the road between the axles), then evaluated on the true road (rear = delayed
      front). Without the delay line the rear road's future is, to the controller, exactly noise of
      that PSD; what it gives up is only the weak correlation of the body state with the road
      already under the rear wheel, so this is the fair no-preview limit of a *static* full-state
      law. Not a bound for dynamic laws: a filter remembers the body's response to the front road
      and so infers part of the road between the axles (an implicit preview); the issue's 2nd-order
      H + G filter law (23.7 %, rigid, 1140 N) sits at this limit (23.1 % in its band metric).

Numbers
    The gain by ``scipy.linalg.solve_discrete_are`` and the closed-loop covariance by
    ``solve_discrete_lyapunov``, both on the plant block (~14-18 states) with the exogenous road
    block (delay line) by Stein equations (:func:`_gain`, :func:`evaluate`; equal to the full-state
    solvers to 1e-10); rho is found by false position on log F against log rho for the target
    force RMS (the command's RMS, what the motors are asked for; the lagged applied force's RMS is
    reported too). A second method, the loop's frequency response (:func:`closed_loop_spectra`),
    agrees to 2e-6 on a_w and gives a_w in the band metric of the HIL prediction as well.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import linalg
from scipy.special import erfcinv

from plant_sim import iso2631, iso8608
from plant_sim.config import PlantConfig
from plant_sim.model import continuous_model
from rideblend_analysis import rate_limit as rl
from rideblend_analysis.limits import axle_force_limits_n
from rideblend_analysis.study import AW_BAND_HZ, Grids

#: Leak of the road-height integrator, Hz (keeps the road stationary; far below W_k's 0.4 Hz).
ROAD_LEAK_HZ: float = 0.01
#: Internal unit of the command: kN (keeps the DARE's R and B near 1 for forces of kN).
_U_SCALE_N: float = 1000.0
#: Relative tolerance the bisection reaches on the force RMS (the contract is 0.5 %).
FORCE_RTOL: float = 1e-3
#: Window of the peak force estimate, s (the HIL run and the paper's 30 s time responses).
PEAK_WINDOW_S: float = 30.0


class LQParameterError(ValueError):
    """An invalid LQ-limit input; the message names parameter, bound and value."""


def _positive(name: str, value: float, *, zero_ok: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LQParameterError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not zero_ok):
        raise LQParameterError(f"{name} must be finite and {'>= 0' if zero_ok else '> 0'}, got {value!r}")
    return v


def _van_loan(F: np.ndarray, Qc: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, M): zeta(h) = Phi zeta(0) and integral_0^h zeta' Qc zeta dt = zeta(0)' M zeta(0) for zeta' = F zeta."""
    n = F.shape[0]
    if h <= 0.0:
        return np.eye(n), np.zeros((n, n))
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -F.T
    big[:n, n:] = Qc
    big[n:, n:] = F
    e = linalg.expm(big * h)
    phi = e[n:, n:]
    m = phi.T @ e[:n, n:]
    return phi, 0.5 * (m + m.T)


@dataclass(frozen=True)
class PeriodModel:
    """One period, exact: zeta0 = P [xi; u; e] and next state xi+ = A xi + B u + G e.

    Cost of the period (W_k output squared, integrated) = zeta0' M zeta0 (the held inputs are part of
    zeta0); ``names`` labels the state xi (for the no-preview gain mapping).
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    P: np.ndarray
    M: np.ndarray
    names: tuple[str, ...]
    noise_var: float       # variance of each e (per period sample)
    period_s: float
    i_force: int | None    # index of the applied (lagged) force in xi, None without lag
    row_zf: int            # rows of P (zeta) holding the front and rear road heights at the period start
    row_zr: int
    scale: np.ndarray      # xi = diag(scale) xi_scaled: A, B, G and P's state columns are in scaled units
    lam: float             # road leak per period
    rear_taps: tuple[tuple[int, float], ...] | None  # z_r[k] = sum w z_f[k - lag] over (lag, w); None: independent
    delay_s: float         # the pure delay beyond the hold
    speed_mps: float
    road_k: float
    road_cov: np.ndarray   # stationary covariance of the road block (scaled units; no control reaches it)


#: Fractional-delay interpolators of the rear road (``rear_delay``).
REAR_DELAYS = ("lagrange", "linear", "nearest")


def rear_taps(delay_periods: float, kind: str = "lagrange") -> tuple[tuple[int, float], ...]:
    """(lag, weight) taps with z_r[k] = sum w z_f[k - lag] for a delay of ``delay_periods`` = N + alpha.

    "lagrange": the cubic Lagrange interpolator on lags N-1 .. N+2 (-4 % in power at 80 Hz and
    T = 2 ms for the worst alpha = 0.5, where "linear" loses 23 %: a low-pass on the rear road that
    costs 0.7 % of open-loop a_w on rigid wheels at 30 m/s, Lagrange 0.05 %); "linear": lags N, N+1;
    "nearest": tau rounded to N T (a delay error up to T/2).
    """
    d = float(delay_periods)
    n = int(math.floor(d))
    alpha = d - n
    if kind == "nearest":
        return ((int(round(d)), 1.0),)
    if kind == "linear":
        return ((n, 1.0 - alpha), (n + 1, alpha)) if alpha > 0.0 else ((n, 1.0),)
    if kind == "lagrange":
        pts = (-1, 0, 1, 2)
        taps = []
        for j in pts:
            w = 1.0
            for m in pts:
                if m != j:
                    w *= (alpha - m) / (j - m)
            taps.append((n + j, w))
        return tuple(taps)
    raise LQParameterError(f"rear_delay must be one of {', '.join(REAR_DELAYS)}, got {kind!r}")


def _build(pcfg: PlantConfig, speed_mps: float, road_k: float, *, period_s: float, delay_s: float,
           rear: str, rear_delay: str = "lagrange") -> PeriodModel:
    """The discrete model; ``rear`` = "delayed" (true road: delay line) or "independent" (own noise)."""
    T = period_s
    cm = continuous_model(pcfg)
    nb = cm.n_body
    Ab = cm.A[:nb, :nb]
    acc_x = cm.acc_x[:nb]
    sgn = np.array([1.0, -1.0])  # F_xr = -F_xf
    bF = cm.BF[:nb] @ sgn
    accF = float(cm.acc_F @ sgn)
    Aw, Bw, Cw, _ = iso2631.wk_state_space()
    nw = Aw.shape[0]
    tau_m = pcfg.inverter.torque_tau_ms * 1e-3
    lag = tau_m > 0.0

    # zeta = [xb, F?, xw, zf, zr, sf, sr, ua, ub]
    i = 0
    ixb = slice(i, i + nb); i += nb
    iF = None
    if lag:
        iF = i; i += 1
    ixw = slice(i, i + nw); i += nw
    izf, izr, isf, isr, iua, iub = range(i, i + 6)
    nz = i + 6

    def dyn(iu: int) -> np.ndarray:
        F = np.zeros((nz, nz))
        F[ixb, ixb] = Ab
        F[ixb, izf], F[ixb, izr] = cm.Bz[:nb, 0], cm.Bz[:nb, 1]
        F[ixb, isf], F[ixb, isr] = cm.Bs[:nb, 0], cm.Bs[:nb, 1]
        acc = np.zeros(nz)
        acc[ixb] = acc_x
        acc[izf], acc[izr] = cm.acc_z
        acc[isf], acc[isr] = cm.acc_s
        if lag:
            F[ixb, iF] = bF
            F[iF, iF] = -1.0 / tau_m
            F[iF, iu] = 1.0 / tau_m
            acc[iF] = accF
        else:
            F[ixb, iu] = bF
            acc[iu] = accF
        F[ixw, :] += Bw @ acc[None, :]
        F[ixw, ixw] += Aw
        F[izf, isf] = F[izr, isr] = 1.0
        return F

    Qc = np.zeros((nz, nz))
    Qc[ixw, ixw] = Cw.T @ Cw
    m_del = int(math.floor(delay_s / T + 1e-9))
    d1 = delay_s - m_del * T
    if d1 < 1e-12 * T:
        d1 = 0.0
    phi1, m1 = _van_loan(dyn(iua), Qc, d1)
    phi2, m2 = _van_loan(dyn(iub), Qc, T - d1)
    phi = phi2 @ phi1
    M = m1 + phi1.T @ m2 @ phi1

    # discrete state xi = [xb, F?, xw, ureg (u_{k-1} .. u_{k-m-1}), road...]
    n_cont = nb + (1 if lag else 0) + nw
    names = [f"xb{j}" for j in range(nb)] + (["F"] if lag else []) + [f"w{j}" for j in range(nw)]
    n_ureg = m_del + 1 if delay_s > 0.0 else 0
    names += [f"u-{j + 1}" for j in range(n_ureg)]
    lam = math.exp(-2.0 * math.pi * ROAD_LEAK_HZ * T)
    if rear == "delayed":
        D = pcfg.vehicle.wheelbase_m / speed_mps / T
        taps = rear_taps(D, rear_delay)
        if min(lag for lag, _ in taps) < 1:
            need = {"lagrange": 2.0, "linear": 1.0, "nearest": 0.5}[rear_delay]
            raise LQParameterError(
                f"speed_mps must be <= {pcfg.vehicle.wheelbase_m / (need * T):.6g} m/s (wheelbase/v of at least "
                f"{need:g} periods: the rear road's next sample must be in the delay line), got {speed_mps}")
        n_road = max(lag for lag, _ in taps) + 1
        names += [f"z-{j}" for j in range(n_road)]
        n_e = 1
    else:
        n_road = 2
        names += ["zf", "zr"]
        n_e = 2
    n = len(names)
    i_ureg = n_cont
    i_road = n_cont + n_ureg
    # P: [xi; u; e] -> zeta0
    P = np.zeros((nz, n + 1 + n_e))
    iu_col = n
    P[:n_cont, :n_cont] = np.eye(n_cont)  # xb, F, xw in the same order
    # held commands: before d1 the one m+1 periods old, after it the one m periods old
    def cmd_col(age: int) -> int:
        return iu_col if age == 0 else i_ureg + age - 1
    P[iua, cmd_col(m_del + 1 if delay_s > 0.0 else 0)] = 1.0
    P[iub, cmd_col(m_del)] = 1.0
    if rear == "delayed":
        P[izf, i_road] = 1.0
        P[isf, i_road] = (lam - 1.0) / T
        P[isf, n + 1] = 1.0
        zr_now = np.zeros(n + 1 + n_e)
        zr_next = np.zeros(n + 1 + n_e)
        for lag, w in taps:
            zr_now[i_road + lag] += w
            zr_next[i_road + lag - 1] += w
        P[izr] = zr_now
        P[isr] = (zr_next - zr_now) / T
    else:
        P[izf, i_road] = P[izr, i_road + 1] = 1.0
        P[isf, i_road] = P[isr, i_road + 1] = (lam - 1.0) / T
        P[isf, n + 1] = P[isr, n + 2] = 1.0
    # next state
    S = np.zeros((n, n + 1 + n_e))
    S[:n_cont] = (phi @ P)[:n_cont]
    if n_ureg:
        S[i_ureg, iu_col] = 1.0
        for j in range(1, n_ureg):
            S[i_ureg + j, i_ureg + j - 1] = 1.0
    if rear == "delayed":
        S[i_road, i_road] = lam
        S[i_road, n + 1] = T
        for j in range(1, n_road):
            S[i_road + j, i_road + j - 1] = 1.0
    else:
        for j in range(2):
            S[i_road + j, i_road + j] = lam
            S[i_road + j, n + 1 + j] = T
    s0 = float(iso8608.road_psd_temporal(np.array([1.0]), road_k, speed_mps)[0]) * (2.0 * math.pi) ** 2
    noise_var = 0.5 * s0 / T
    # internal command unit kN: scale the u column
    P[:, iu_col] *= _U_SCALE_N
    S[:, iu_col] *= _U_SCALE_N
    A, B, G = S[:, :n], S[:, n:n + 1], S[:, n + 1:]
    # Scale every state by its open-loop RMS (states of the W_k filter and the body differ by 1e10
    # in raw units, enough to wreck the Lyapunov solver): the open loop's covariance by doubling
    # (a sum of positive terms, no cancellation); a state with none (commands, the applied force)
    # gets the scale of 1 kN (they hold forces in N).
    sig0 = _lyap_doubling(A, noise_var * (G @ G.T))
    scale = np.sqrt(np.clip(np.diag(sig0), 0.0, None))
    scale = np.where(scale > 0.0, scale, _U_SCALE_N)
    P = P.copy()
    P[:, :n] *= scale
    road_cov = sig0[i_road:, i_road:] / np.outer(scale[i_road:], scale[i_road:])
    return PeriodModel(A * scale[None, :] / scale[:, None], B / scale[:, None], G / scale[:, None], P, M,
                       tuple(names), noise_var, T, iF, izf, izr, scale, lam,
                       taps if rear == "delayed" else None, delay_s, float(speed_mps), float(road_k), road_cov)


def _lyap_doubling(A: np.ndarray, Q: np.ndarray, max_doublings: int = 60) -> np.ndarray:
    """X = sum_k A^k Q A'^k by doubling (X += A X A', A = A^2) until A^2^j is negligible; A stable."""
    X = Q.copy()
    Ak = A.copy()
    for _ in range(max_doublings):
        X = X + Ak @ X @ Ak.T
        Ak = Ak @ Ak
        if np.max(np.abs(Ak)) < 1e-14:
            return 0.5 * (X + X.T)
    raise ArithmeticError("open loop not stable enough for the doubling (spectral radius ~ 1)")


def _cost_blocks(pm: PeriodModel, rho_per_n2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Q, R, N) of the per-period cost xi'Q xi + 2 xi'N u + u'R u (zeta0' M zeta0 + rho T u^2)."""
    n = pm.A.shape[0]
    Px, Pu = pm.P[:, :n], pm.P[:, n:n + 1]
    Q = Px.T @ pm.M @ Px
    R = Pu.T @ pm.M @ Pu + rho_per_n2 * _U_SCALE_N ** 2 * pm.period_s
    return 0.5 * (Q + Q.T), R, Px.T @ pm.M @ Pu


def _road_split(pm: PeriodModel) -> int:
    """Index where the road block (front road, delay line or rear road) starts: the last states.
    The block evolves alone (A21 = 0, no input) and its A22 is lower triangular (leak, shift)."""
    return min(j for j, nm in enumerate(pm.names) if nm.startswith("z"))


def _stein_triangular(C: np.ndarray, Tm: np.ndarray, H: np.ndarray) -> np.ndarray:
    """X = C X Tm + H for a triangular Tm (n2 x n2), column by column: n2 solves of C's size."""
    n1, n2 = H.shape
    lower = not np.any(np.triu(Tm, 1))
    if not lower and np.any(np.tril(Tm, -1)):
        raise ValueError("Tm must be triangular")
    X = np.zeros_like(H)
    eye = np.eye(n1)
    for j in (range(n2 - 1, -1, -1) if lower else range(n2)):
        acc = X[:, j + 1:] @ Tm[j + 1:, j] if lower else X[:, :j] @ Tm[:j, j]
        rhs = C @ acc + H[:, j]
        X[:, j] = rhs if Tm[j, j] == 0.0 else np.linalg.solve(eye - Tm[j, j] * C, rhs)
    return X


def _gain(pm: PeriodModel, rho_per_n2: float, *, structured: bool = True) -> np.ndarray:
    """LQ gain K (u_kN = -K xi) for the cost zeta0' M zeta0 + rho T u^2.

    structured (default): the road block is exogenous (A21 = 0, B2 = 0), so the Riccati solution's
    plant block X11 is the DARE of the plant block alone (``solve_discrete_are``, ~14-18 states
    whatever the delay line's length), the cross block X12 the Stein equation
    X12 = Acl11' X12 A22 + Acl11' X11 A12 - K1' N2' + Q12 (A22 triangular: column by column), and
    K2 = Rb^-1 (B1' (X11 A12 + X12 A22) + N2'). ``structured=False``: one DARE on the full state
    (the check of the first: tests/test_lq.py).
    """
    Q, R, N = _cost_blocks(pm, rho_per_n2)
    if not structured:
        X = linalg.solve_discrete_are(pm.A, pm.B, Q, R, s=N)
        return np.linalg.solve(R + pm.B.T @ X @ pm.B, pm.B.T @ X @ pm.A + N.T)
    r = _road_split(pm)
    a11, a12, a22 = pm.A[:r, :r], pm.A[:r, r:], pm.A[r:, r:]
    b1 = pm.B[:r]
    x11 = linalg.solve_discrete_are(a11, b1, Q[:r, :r], R, s=N[:r])
    rb = R + b1.T @ x11 @ b1
    k1 = np.linalg.solve(rb, b1.T @ x11 @ a11 + N[:r].T)
    acl11 = a11 - b1 @ k1
    h = acl11.T @ x11 @ a12 - k1.T @ N[r:].T + Q[:r, r:]
    x12 = _stein_triangular(acl11.T, a22, h)
    k2 = np.linalg.solve(rb, b1.T @ (x11 @ a12 + x12 @ a22) + N[r:].T)
    return np.hstack([k1, k2])


def evaluate(pm: PeriodModel, K: np.ndarray | None, *, structured: bool = True) -> dict:
    """Stationary a_w (m/s^2) and force RMS (N) of the loop u = -K xi on ``pm`` (K = None: open loop).

    The closed-loop covariance: structured (default) by blocks -- the road block's own (solved once
    in :func:`_build`), the cross block by a Stein equation, the plant block by
    ``solve_discrete_lyapunov`` of ~14-18 states; ``structured=False``: ``solve_discrete_lyapunov``
    on the full state.
    """
    n = pm.A.shape[0]
    ne = pm.G.shape[1]
    K = np.zeros((1, n)) if K is None else np.atleast_2d(K)
    acl = pm.A - pm.B @ K
    qn = pm.noise_var * (pm.G @ pm.G.T)
    if structured:
        r = _road_split(pm)
        c11, c12, a22 = acl[:r, :r], acl[:r, r:], acl[r:, r:]
        rad = max(float(np.max(np.abs(np.linalg.eigvals(c11)))), float(np.max(np.abs(np.diag(a22)))))
        if rad >= 1.0:
            raise ArithmeticError(f"closed loop unstable: spectral radius {rad:.6g} >= 1")
        s22 = pm.road_cov
        s12 = _stein_triangular(c11, a22.T, (c12 @ s22 @ a22.T + qn[:r, r:]))
        w11 = c12 @ s12.T @ c11.T
        s11 = linalg.solve_discrete_lyapunov(c11, w11 + w11.T + c12 @ s22 @ c12.T + qn[:r, :r])
        sig = np.block([[s11, s12], [s12.T, s22]])
    else:
        rad = float(np.max(np.abs(np.linalg.eigvals(acl))))
        if rad >= 1.0:
            raise ArithmeticError(f"closed loop unstable: spectral radius {rad:.6g} >= 1")
        sig = linalg.solve_discrete_lyapunov(acl, qn)
    sig = 0.5 * (sig + sig.T)
    L = np.zeros((n + 1 + ne, n))
    L[:n] = np.eye(n)
    L[n] = -K[0]
    joint = L @ sig @ L.T
    joint[n + 1:, n + 1:] += pm.noise_var * np.eye(ne)
    cost = float(np.trace(pm.M @ pm.P @ joint @ pm.P.T))
    u_var = float((K @ sig @ K.T)[0, 0]) * _U_SCALE_N ** 2
    # u_k - u_k-1 = -K (xi_k - xi_k-1), E[xi_k xi_k-1'] = Acl Sigma
    du_var = 2.0 * float((K @ sig @ K.T - K @ acl @ sig @ K.T)[0, 0]) * _U_SCALE_N ** 2
    out = {"aw_mps2": math.sqrt(max(cost, 0.0) / pm.period_s), "force_rms_n": math.sqrt(max(u_var, 0.0)),
           "force_step_rms_n": math.sqrt(max(du_var, 0.0)), "spectral_radius": rad}
    if pm.i_force is not None:
        out["applied_force_rms_n"] = math.sqrt(max(float(sig[pm.i_force, pm.i_force]), 0.0)) * float(pm.scale[pm.i_force])
    return out


def closed_loop_spectra(pcfg: PlantConfig, pm: PeriodModel, K: np.ndarray | None, f_hz) -> tuple[np.ndarray, np.ndarray]:
    """The loop u = -K xi on the true-road model ``pm`` in the frequency domain, a second method.

    Both inputs of the continuous car are held sequences -- the road rate (the front's s_k =
    e_k (z-1)/(z-lam), the rear's that through the delay line's taps, sum w z^-lag) and the command
    u_k = U(z) e_k, acting through the delay exp(-s delay_s) and the motor lag -- so the
    time-averaged two-sided PSD of z_b_ddot is sigma^2 |P(f) (H_f S_f + H_r S_r + H_u U)|^2 / T with
    P(f) = (1 - e^{-sT})/s the hold's pulse and H the continuous responses of
    :func:`plant_sim.model.continuous_model` (road height = integral of its rate). Only U(z) comes
    from the discrete model (the controller's own state).

    Returns (one-sided physical PSD of z_b_ddot in (m/s^2)^2/Hz, U(e^{j 2 pi f T}) in N per unit e).
    """
    if pm.rear_taps is None:
        raise LQParameterError("pm must be the true-road model (rear road delayed), got the independent-rear one")
    f = np.asarray(f_hz, dtype=float)
    T = pm.period_s
    n = pm.A.shape[0]
    K = np.zeros((1, n)) if K is None else np.atleast_2d(K)
    cm = continuous_model(pcfg)
    nb = cm.n_body
    sgn = np.array([1.0, -1.0])
    s = 2j * np.pi * f
    zz = np.exp(s * T)
    rhs = np.stack([cm.Bz[:nb, 0], cm.Bz[:nb, 1], cm.BF[:nb] @ sgn], axis=1)  # (nb, 3)
    ms = s[:, None, None] * np.eye(nb)[None] - cm.A[:nb, :nb][None]
    rhs_f = np.broadcast_to(rhs, (f.size, nb, 3)).astype(complex)
    rhs_f[:, :, 0] = rhs_f[:, :, 0] / s[:, None] + cm.Bs[:nb, 0]
    rhs_f[:, :, 1] = rhs_f[:, :, 1] / s[:, None] + cm.Bs[:nb, 1]
    x = np.linalg.solve(ms, rhs_f)  # (f, nb, 3)
    acc = np.einsum("j,fjk->fk", cm.acc_x[:nb], x)
    acc[:, 0] += cm.acc_z[0] / s + cm.acc_s[0]
    acc[:, 1] += cm.acc_z[1] / s + cm.acc_s[1]
    acc[:, 2] += float(cm.acc_F @ sgn)
    tau_m = pcfg.inverter.torque_tau_ms * 1e-3
    acc[:, 2] *= np.exp(-s * pm.delay_s) / (1.0 + tau_m * s)
    s_front = (zz - 1.0) / (zz - pm.lam)
    s_rear = s_front * sum(w * zz ** (-lag) for lag, w in pm.rear_taps)
    # controller: the road block (delay line) is driven by e alone, z-j = T z^-j / (z - lam)
    road = np.array([nm.startswith("z-") for nm in pm.names])
    ip, ir = np.flatnonzero(~road), np.flatnonzero(road)
    lags = np.array([int(pm.names[j][2:]) for j in ir])
    r = (T / (zz[:, None] - pm.lam)) * zz[:, None] ** (-lags[None, :]) / pm.scale[ir][None, :]
    acl = pm.A - pm.B @ K
    a11, a12 = acl[np.ix_(ip, ip)], acl[np.ix_(ip, ir)]
    g1 = pm.G[ip, 0]
    mp = zz[:, None, None] * np.eye(ip.size)[None] - a11[None]
    p = np.linalg.solve(mp, (g1[None, :] + r @ a12.T)[:, :, None])[:, :, 0]
    u = -(p @ K[0, ip] + r @ K[0, ir]) * _U_SCALE_N
    hold = (1.0 - np.exp(-s * T)) / s
    v = hold * (acc[:, 0] * s_front + acc[:, 1] * s_rear + acc[:, 2] * u)
    return 2.0 * pm.noise_var * np.abs(v) ** 2 / T, u


def force_rms_from_spectrum(pm: PeriodModel, u_resp: np.ndarray, f_hz) -> float:
    """RMS of u_k from its response U(e^{j 2 pi f T}) on f_hz (0 .. 1/(2T)): 2 sigma^2 T int |U|^2 df."""
    return math.sqrt(2.0 * pm.noise_var * pm.period_s * float(np.trapezoid(np.abs(u_resp) ** 2, f_hz)))


def _map_gain(k_design: np.ndarray, design: PeriodModel, true: PeriodModel) -> np.ndarray:
    """The no-preview gain on the true state: the body, actuator, W_k and command states as they are;
    the design model's road heights z_f, z_r read from the true model's delay line (its P rows).
    Gains act on scaled states: unscaled here, mapped, scaled back."""
    n_true = true.A.shape[0]
    kd = k_design[0] / design.scale
    k = np.zeros(n_true)
    idx = {nm: j for j, nm in enumerate(true.names)}
    for j, nm in enumerate(design.names):
        if nm in idx:
            k[idx[nm]] += kd[j]
    p_unscaled = true.P[:, :n_true] / true.scale
    k += kd[design.names.index("zf")] * p_unscaled[true.row_zf] + kd[design.names.index("zr")] * p_unscaled[true.row_zr]
    return (k * true.scale)[None, :]


@dataclass(frozen=True)
class _Problem:
    """The models of one limit: the true road (evaluation) and the one the gain is designed on."""

    pcfg: PlantConfig
    true: PeriodModel
    design: PeriodModel
    preview: bool
    delay_s: float
    extra_delay_s: float
    rear_delay: str
    open_loop: dict
    aw_bands_open_mps2: float

    def gain(self, rho_per_n2: float) -> np.ndarray:
        kd = _gain(self.design, rho_per_n2)
        return kd if self.preview else _map_gain(kd, self.design, self.true)


def _problem(pcfg: PlantConfig, road_k: float, speed_mps: float, *, preview: bool, period_s: float,
             delay_s: float, rear_delay: str) -> _Problem:
    try:
        k = float(road_k)
    except (TypeError, ValueError):
        raise LQParameterError(f"road_k must be a real number, got {road_k!r}") from None
    if not math.isfinite(k) or not iso8608.K_MIN <= k <= iso8608.K_MAX:
        raise LQParameterError(f"road_k must be within [{iso8608.K_MIN}, {iso8608.K_MAX}], got {road_k!r}")
    v = _positive("speed_mps", speed_mps)
    T = _positive("period_s", period_s)
    d = _positive("delay_s", delay_s, zero_ok=True)
    if rear_delay not in REAR_DELAYS:
        raise LQParameterError(f"rear_delay must be one of {', '.join(REAR_DELAYS)}, got {rear_delay!r}")
    # delay_s is the loop's pure-delay equivalent as prediction.loop_delay_s gives it: the hold's
    # T/2 plus anything beyond. The hold is modelled exactly, so only the rest is a delay here.
    extra = d - 0.5 * T
    if extra < -1e-12 * T:
        raise LQParameterError(f"delay_s must be >= period_s/2 = {0.5 * T:.6g} s (the zero-order hold's own "
                               f"delay, modelled exactly), got {delay_s!r}")
    extra = max(extra, 0.0)
    true = _build(pcfg, v, k, period_s=T, delay_s=extra, rear="delayed", rear_delay=rear_delay)
    design = true if preview else _build(pcfg, v, k, period_s=T, delay_s=extra, rear="independent")
    bands_open = _aw_bands(pcfg, true, None)
    return _Problem(pcfg, true, design, bool(preview), d, extra, rear_delay, evaluate(true, None), bands_open)


def _aw_bands(pcfg: PlantConfig, pm: PeriodModel, K: np.ndarray | None) -> float:
    """a_w in the metric of predicted_plant_decrease and the HIL (one-third-octave bands 0.5-80 Hz,
    table weights) of the loop, from the PSD of the frequency-domain second method."""
    f = Grids.default().aw_f_hz
    return float(iso2631.aw_from_psd(f, closed_loop_spectra(pcfg, pm, K, f)[0], *AW_BAND_HZ))


def _solve_for_force(pb: _Problem, force_rms_n: float) -> tuple[float, np.ndarray, dict, int]:
    """log(rho) with the true loop's command RMS at force_rms_n (FORCE_RTOL): bracket, then false
    position on log F against log rho (nearly straight), Illinois-modified, bisection as the fallback."""
    def at(log_rho: float):
        k = pb.gain(10.0 ** log_rho)
        e = evaluate(pb.true, k)
        return math.log(e["force_rms_n"] / force_rms_n) if e["force_rms_n"] > 0.0 else -math.inf, k, e

    calls = 0
    lo, hi = -9.0, -6.0  # rho in 1/N^2 against (m/s^2)^2: the force is large at lo, small at hi
    g_lo, k_lo, e_lo = at(lo); calls += 1
    while g_lo < 0.0:
        lo -= 2.0
        if lo < -20.0:
            raise LQParameterError(f"force_rms_n must be reachable, got {force_rms_n} N "
                                   f"(largest found {e_lo['force_rms_n']:.6g} N at rho = 1e{lo + 2:.0f})")
        g_lo, k_lo, e_lo = at(lo); calls += 1
    g_hi, k_hi, e_hi = at(hi); calls += 1
    while g_hi > 0.0:
        hi += 2.0
        if hi > 10.0:
            raise LQParameterError(f"force_rms_n must be reachable, got {force_rms_n} N "
                                   f"(smallest found {e_hi['force_rms_n']:.6g} N at rho = 1e{hi - 2:.0f})")
        g_hi, k_hi, e_hi = at(hi); calls += 1
    for k_, e_, g_, x_ in ((k_lo, e_lo, g_lo, lo), (k_hi, e_hi, g_hi, hi)):
        if abs(g_) < FORCE_RTOL:
            return 10.0 ** x_, k_, e_, calls
    side = 0
    for it in range(80):
        x = lo - g_lo * (hi - lo) / (g_hi - g_lo) if math.isfinite(g_hi) and it < 60 else 0.5 * (lo + hi)
        if not lo < x < hi:
            x = 0.5 * (lo + hi)
        g, k, e = at(x); calls += 1
        if abs(g) < FORCE_RTOL:
            return 10.0 ** x, k, e, calls
        if g > 0.0:
            lo, g_lo = x, g
            if side == 1:
                g_hi *= 0.5
            side = 1
        else:
            hi, g_hi = x, g
            if side == -1:
                g_lo *= 0.5
            side = -1
    raise ArithmeticError(f"rho search did not reach force_rms_n = {force_rms_n} N within {FORCE_RTOL:.0e} "
                          f"(last {e['force_rms_n']:.6g} N)")


def _frac_rate_above_limit(pcfg: PlantConfig, rate_rms_n_per_s: float) -> float:
    """Fraction of periods whose command step exceeds the inverters' slew limit (two motors per axle
    over the wheel radius), for the Gaussian command the LQ loop gives: erfc(limit / (sigma sqrt 2)).
    The LQ is linear and does not model the limit: this says how often the real loop would clip."""
    # per second (a 1 s "period"); the LQ loop has no calibration, so no firmware limit: the inverter's only
    limit = rl.axle_step_n(math.inf, pcfg.inverter.rate_limit_nm_per_s, 1.0, pcfg.vehicle.wheel_radius_m)
    return math.erfc(limit / (rate_rms_n_per_s * math.sqrt(2.0))) if rate_rms_n_per_s > 0.0 else 0.0


def expected_peak_n(force_rms_n: float, force_step_rms_n: float, period_s: float,
                    window_s: float = PEAK_WINDOW_S) -> float:
    """Expected largest |F| of a stationary Gaussian command over ``window_s`` (Davenport 1964):
    sigma (sqrt(2 ln n) + 0.5772 / sqrt(2 ln n)), n = 2 nu0 window the crossings of +-level at zero
    level, nu0 = sigma_dot / (2 pi sigma) Rice's rate with sigma_dot = the step RMS / T. For the
    sampled command a little high (the samples miss the peaks between them)."""
    if force_rms_n <= 0.0:
        return 0.0
    nu0 = force_step_rms_n / period_s / (2.0 * math.pi * force_rms_n)
    n = max(2.0 * nu0 * window_s, math.e)
    r = math.sqrt(2.0 * math.log(n))
    return force_rms_n * (r + 0.5772156649 / r)


def _result(pb: _Problem, rho: float, k: np.ndarray, closed: dict, calls: int, t0: float) -> dict:
    pm = pb.true
    bands_closed = _aw_bands(pb.pcfg, pm, k)
    aw_open = pb.open_loop["aw_mps2"]
    return {
        "aw_open_mps2": aw_open, "aw_closed_mps2": closed["aw_mps2"],
        "aw_decrease_pct": 100.0 * (1.0 - closed["aw_mps2"] / aw_open),
        "aw_bands_open_mps2": pb.aw_bands_open_mps2, "aw_bands_closed_mps2": bands_closed,
        "aw_bands_decrease_pct": 100.0 * (1.0 - bands_closed / pb.aw_bands_open_mps2),
        "force_rms_n": closed["force_rms_n"], "applied_force_rms_n": closed.get("applied_force_rms_n"),
        "force_rate_rms_n_per_s": closed["force_step_rms_n"] / pm.period_s,
        "force_peak_n": expected_peak_n(closed["force_rms_n"], closed["force_step_rms_n"], pm.period_s),
        "frac_rate_above_limit": _frac_rate_above_limit(pb.pcfg, closed["force_step_rms_n"] / pm.period_s),
        "rho": rho, "n_states": int(pm.A.shape[0]), "preview": pb.preview,
        "spectral_radius": closed["spectral_radius"],
        "period_s": pm.period_s, "delay_s": pb.delay_s, "extra_delay_s": pb.extra_delay_s,
        "tau_s": pb.pcfg.vehicle.wheelbase_m / pm.speed_mps, "model": pb.pcfg.sim.model,
        "road_k": pm.road_k, "speed_mps": pm.speed_mps, "dare_solves": calls,
        "compute_s": time.perf_counter() - t0,
        "method": (
            "discrete LQ at the period (ZOH command; delay_s includes the hold's T/2, the rest is an "
            "exact delay by splitting the period; first-order motor lag state), full information; cost "
            "W_k(zb_ddot)^2 (8-state ISO 2631-1 filter, Van Loan over the period) + rho F_xf^2; road: "
            "leaky integrated white road rate, linear within a period; rear road = front delayed by "
            f"wheelbase/v through a delay line of front samples ({pb.rear_delay} interpolation); "
            + ("preview: gain on the full state incl. the delay line" if pb.preview else
               "no preview: gain designed with the rear road as independent noise of the same PSD "
               "(knows the road under each wheel, not between the axles), evaluated on the true delayed road")
        ),
    }


def lq_limit(pcfg: PlantConfig, road_k: float, speed_mps: float, force_rms_n: float, *, preview: bool,
             period_s: float = 0.002, delay_s: float = 0.001, rear_delay: str = "lagrange") -> dict:
    """The LQ full-information a_w decrease at a front-axle command RMS of ``force_rms_n`` (module doc).

    ``delay_s`` >= period_s/2: the loop's pure-delay equivalent including the hold's T/2 (module doc;
    the default 1 ms at T = 2 ms is the lockstep HIL: hold only).
    Returns aw_open_mps2, aw_closed_mps2, aw_decrease_pct (the W_k filter's output, what the LQ
    minimises), aw_bands_open_mps2, aw_bands_closed_mps2, aw_bands_decrease_pct (the same loops in
    the one-third-octave metric of :func:`rideblend_analysis.prediction.predicted_plant_decrease`:
    bands 0.5-80 Hz, table weights, from :func:`closed_loop_spectra`), force_rms_n (achieved, within
    0.1 % of the target), applied_force_rms_n (after the motor lag), force_rate_rms_n_per_s (of the
    command's step per period / T), frac_rate_above_limit (periods whose step exceeds the inverters'
    slew limit, Gaussian: the LQ does not model the limit), force_peak_n (expected largest |F| over
    30 s, :func:`expected_peak_n`), rho ((m/s^2)^2/N^2: the cost
    per unit time is a_w^2 + rho F^2), n_states (of the evaluated loop), preview, spectral_radius, period_s, delay_s,
    extra_delay_s (beyond the hold), tau_s (wheelbase/v), model, road_k, speed_mps, dare_solves,
    compute_s, method (notes).
    """
    t0 = time.perf_counter()
    f_target = _positive("force_rms_n", force_rms_n)
    pb = _problem(pcfg, road_k, speed_mps, preview=preview, period_s=period_s, delay_s=delay_s,
                  rear_delay=rear_delay)
    rho, k, closed, calls = _solve_for_force(pb, f_target)
    return _result(pb, rho, k, closed, calls, t0)


def lq_curve(pcfg: PlantConfig, road_k: float, speed_mps: float, *, preview: bool, n: int = 12,
             force_min_n: float = 100.0, force_max_n: float = 3000.0, period_s: float = 0.002,
             delay_s: float = 0.001, rear_delay: str = "lagrange") -> list[dict]:
    """The LQ frontier: ``n`` points (dicts as :func:`lq_limit`), force RMS rising from force_min_n
    to force_max_n. The two ends are solved for their force; the points between are log-spaced in
    rho (one DARE each), so their forces are not round numbers."""
    t0 = time.perf_counter()
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise LQParameterError(f"n must be an integer >= 1, got {n!r}")
    lo = _positive("force_min_n", force_min_n)
    hi = _positive("force_max_n", force_max_n)
    if hi < lo:
        raise LQParameterError(f"force_max_n must be >= force_min_n = {lo}, got {hi}")
    pb = _problem(pcfg, road_k, speed_mps, preview=preview, period_s=period_s, delay_s=delay_s,
                  rear_delay=rear_delay)
    rho_lo, k_lo, e_lo, c_lo = _solve_for_force(pb, lo)
    if n == 1:
        return [_result(pb, rho_lo, k_lo, e_lo, c_lo, t0)]
    rho_hi, k_hi, e_hi, c_hi = _solve_for_force(pb, hi)
    out = []
    for j, rho in enumerate(np.geomspace(rho_lo, rho_hi, int(n))):
        t1 = time.perf_counter()
        if j == 0:
            out.append(_result(pb, rho_lo, k_lo, e_lo, c_lo, t0))
        elif j == n - 1:
            out.append(_result(pb, rho_hi, k_hi, e_hi, c_hi, t1))
        else:
            k = pb.gain(float(rho))
            out.append(_result(pb, float(rho), k, evaluate(pb.true, k), 1, t1))
    return out


#: The paper's criterion for the continuous limit: exceeded at most this fraction of the time.
CONTINUOUS_EXCEED_FRAC: float = 0.05


def lq_l1500(pcfg: PlantConfig, road_k: float, speed_mps: float, *, preview: bool, period_s: float = 0.002,
             delay_s: float = 0.001, rear_delay: str = "lagrange") -> dict:
    """The LQ limit at the largest force the L1500 allows (the paper's criterion, for the Gaussian
    command of the LQ loop): expected 30 s peak <= the axle peak limit (:func:`expected_peak_n`) and
    |F| above the axle continuous limit <= 5 % of the time (erfc(limit / (sigma sqrt 2)) <= 0.05).

    A dict as :func:`lq_limit` plus axle_continuous_n, axle_peak_n, frac_above_continuous and
    binding ("peak" or "continuous").
    """
    t0 = time.perf_counter()
    pb = _problem(pcfg, road_k, speed_mps, preview=preview, period_s=period_s, delay_s=delay_s,
                  rear_delay=rear_delay)
    cont_n, peak_n = axle_force_limits_n(pcfg.vehicle)
    sigma_cont = cont_n / (math.sqrt(2.0) * float(erfcinv(CONTINUOUS_EXCEED_FRAC)))
    # peak = sigma * r(nu0): r depends weakly on rho (the command's bandwidth); fixed-point on sigma
    sigma_peak, calls = peak_n / 4.0, 0
    for _ in range(8):
        _, _, e, c = _solve_for_force(pb, sigma_peak)
        calls += c
        pk = expected_peak_n(e["force_rms_n"], e["force_step_rms_n"], pb.true.period_s)
        if abs(pk / peak_n - 1.0) < FORCE_RTOL:
            break
        sigma_peak = e["force_rms_n"] * peak_n / pk
    budget = min(sigma_cont, sigma_peak)
    rho, k, closed, c = _solve_for_force(pb, budget)
    out = _result(pb, rho, k, closed, calls + c, t0)
    out.update(axle_continuous_n=cont_n, axle_peak_n=peak_n,
               frac_above_continuous=math.erfc(cont_n / (closed["force_rms_n"] * math.sqrt(2.0))),
               binding="continuous" if sigma_cont < sigma_peak else "peak")
    return out

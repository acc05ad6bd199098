"""The body in time: the road under the wheels and the half-car's response, one period per step.

The model is linear (:mod:`plant_sim.model`), so the state splits in two. The road- and
noise-driven part is computed ahead, vectorised in chunks of periods (:class:`RoadDriver`:
``scipy.signal.lfilter`` per mode); the force-driven part is stepped each period in modal
coordinates with Python complex scalars (:class:`Body`, a few microseconds), because the forces
come from the controller one period at a time. Within a period each motor's torque follows its
first-order lag towards a held target, so the substep force is affine in (target, torque at period
start): four inputs per period. The road itself is an Eq. (44) profile on the plant's grid
(:func:`make_road`).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import linalg, signal

from plant_sim import iso8608
from plant_sim.config import SPEED_CHECK, PlantConfig, PlantConfigError
from plant_sim.model import ContinuousModel, DiscreteModel, continuous_model, discretize, lag_weights
from rideblend_dbc.config import check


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


def cmat(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """complex (m, k) @ real (k, N) through two real products (numpy's mixed-type matmul is ~50x slower)."""
    return (c.real @ x) + 1j * (c.imag @ x)


def re_product(c: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Re(c @ q) for complex c (..., m) and q (m, N) with real products."""
    return c.real @ np.ascontiguousarray(q.real) - c.imag @ np.ascontiguousarray(q.imag)


class RoadDriver:
    """Road + noise driven response at period boundaries, computed in chunks (vectorised).

    Boundary b is time b*period. Per chunk: modal states q_road (m, n) and the road-only parts of
    the outputs as Python lists (fast scalar indexing in the step).
    """

    def __init__(self, cfg: PlantConfig, cm: ContinuousModel, dm: DiscreteModel, road: iso8608.RoadProfile,
                 speed_mps: float, seed: Any, x0_m: float | None = None) -> None:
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
        r = cmat(self.bz, z[:, :-1]) + cmat(self.bs, s) + cmat(self.bw, w)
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


class Body:
    """The linear body + IMU filter. :meth:`step` advances one period with the four force inputs.

    Inputs per period (N, per axle): target force and force at period start of the front and
    rear axle; the substep force is ``target + (start - target) * a_j`` (motor lag).
    After a step, ``imu_zb_ddot_mps2``/``imu_pitch_rate_radps`` hold the filtered (unquantized)
    IMU sample at the new boundary.
    """

    def __init__(self, cfg: PlantConfig, road: iso8608.RoadProfile, speed_mps: Any = None,
                 seed: Any = 0, x0_m: float | None = None, keep_road: bool = False) -> None:
        self.cfg = cfg
        # the same bound as [sim] speed_mps
        self.speed_mps = check(SPEED_CHECK, "speed_mps", speed_mps if speed_mps is not None else cfg.sim.speed_mps,
                               error=PlantConfigError)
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
        # the step's complex arithmetic is written out in floats (below): per mode the real and imaginary
        # parts of (lam, g_tgt_f, g_start_f, g_tgt_r, g_start_r, c_imu_z, c_imu_p), and of its state
        self._mode_rows = [tuple(part for c in (*m, z, p) for part in (c.real, c.imag))
                           for m, z, p in zip(self._modes, self._cz, self._cp)]
        self._q_re = [0.0] * len(mu)
        self._q_im = [0.0] * len(mu)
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

    def cover(self, n: int) -> None:
        """Load road chunks (as :meth:`step` would on its way) until boundary ``n`` is in one."""
        while self._chunk_b0 + self._chunk_len <= n:
            self._load_chunk()

    @property
    def _q(self) -> list[complex]:
        """The modal states (complex), as :meth:`step` keeps them in two lists of floats."""
        return [complex(re, im) for re, im in zip(self._q_re, self._q_im)]

    def step(self, tgt_f_n: float, start_f_n: float, tgt_r_n: float, start_r_n: float) -> None:
        """Advance one period with the axle forces (N); updates the IMU sample at the new boundary.

        Per mode ``q = lam q + g_tgt_f F_tf + g_start_f F_sf + g_tgt_r F_tr + g_start_r F_sr``, and the IMU's
        ``sum(c q)``, in floats: CPython's complex product, ``(a.re b.re - a.im b.im, a.re b.im + a.im b.re)``,
        with a float ``x`` as ``complex(x, 0.0)`` as Python 3.11 takes it, term by term in the order Python
        evaluates the complex expression. So the doubles are those of the complex arithmetic, to the bit
        (``0.0`` products included: they keep the signs of zeros and the NaNs), without a complex object per
        operation, which compiled code would allocate as Python does."""
        cz_re = cp_re = 0.0  # (the imaginary parts of the IMU sums are never used: not computed)
        q_re: list[float] = []
        q_im: list[float] = []
        for (lr, li, a0, b0, a1, b1, a2, b2, a3, b3, zr, zi, pr, pi), qr, qi in zip(self._mode_rows, self._q_re,
                                                                                    self._q_im):
            re = lr * qr - li * qi + (a0 * tgt_f_n - b0 * 0.0) + (a1 * start_f_n - b1 * 0.0) \
                + (a2 * tgt_r_n - b2 * 0.0) + (a3 * start_r_n - b3 * 0.0)
            im = lr * qi + li * qr + (a0 * 0.0 + b0 * tgt_f_n) + (a1 * 0.0 + b1 * start_f_n) \
                + (a2 * 0.0 + b2 * tgt_r_n) + (a3 * 0.0 + b3 * start_r_n)
            q_re.append(re)
            q_im.append(im)
            cz_re = cz_re + (zr * re - zi * im)
            cp_re = cp_re + (pr * re - pi * im)
        self._q_re = q_re
        self._q_im = q_im
        self.n = n = self.n + 1
        k = n - self._chunk_b0
        if k >= self._chunk_len:
            self._load_chunk()
            k = n - self._chunk_b0
        self.imu_zb_ddot_mps2 = self._road_z[k] + cz_re
        self.imu_pitch_rate_radps = self._road_p[k] + cp_re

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
        r = cmat(self.g, np.ascontiguousarray(u.T))  # (m, N)
        q = np.zeros((m, u.shape[0] + 1), dtype=complex)
        for i in range(m):
            q[i, 1:] = signal.lfilter([1.0], [1.0, -self.lam[i]], r[i])
        return q

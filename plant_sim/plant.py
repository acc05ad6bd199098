"""The plant: the half-car body, four Elaphe L1500 inverters and the IMU, one period per step.

No I/O, no clock, no logging in the step: time is the step count (``now_ns`` is passed in) and
every stochastic input comes from a seeded generator. :mod:`plant_sim.process` is the shell that
puts it on a bus. The net longitudinal force only changes the reported speed
(``speed_delta_mps``); the road is traversed at the constant speed.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from plant_sim import iso8608
from plant_sim.body import Body, re_product
from plant_sim.config import PlantConfig
from plant_sim.inverter import REJECT_REASONS, Inverter
from plant_sim.vehicle import GRAVITY_MPS2, VehicleParams
from rideblend_dbc.enums import WHEELS


class Plant:
    """Half-car + four inverters + IMU. :meth:`step` advances one period (pure, no I/O).

    Before a step, feed requests to ``inverters[i]`` (``receive``/``accept``) with ``now_ns``;
    after it, ``imu_zb_ddot_mps2``, ``imu_pitch_rate_radps`` are the IMU sample at ``t_s`` and
    ``speed_mps`` the ESC speed. ``record=True`` keeps per-step data for :meth:`ground_truth`;
    ``record="body"`` keeps only the four axle-force inputs of each period, enough for the body's
    ground truth (:data:`BODY_KEYS`) at a fraction of the per-step cost (the SIL loop's choice).
    """

    def __init__(self, cfg: PlantConfig, road: iso8608.RoadProfile, *, speed_mps: Any = None,
                 seed: Any = 0, record: Any = False, x0_m: float | None = None) -> None:
        # identity: 1 or np.True_ is no bool here; a str before ==: np.True_ == "body" is no bool either
        if not (record is False or record is True or (isinstance(record, str) and record == "body")):
            raise ValueError(f"record must be False, True or 'body', got {record!r}")
        self.cfg = cfg
        self.body = Body(cfg, road, speed_mps, seed, x0_m, keep_road=bool(record))
        self.inverters = tuple(Inverter(cfg.inverter, cfg.sim.period_s, w) for w in WHEELS)
        self.period_ns = cfg.sim.period_ns
        self._inv_rw = 1.0 / cfg.vehicle.wheel_radius_m
        mass = cfg.sim.vehicle_mass_kg if cfg.sim.vehicle_mass_kg is not None else cfg.vehicle.total_mass_kg
        self._dv_per_n = cfg.sim.period_s / mass
        self.speed_delta_mps = 0.0
        self.record = bool(record)
        self._record_all = record is True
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
        if not self.record:
            return
        if not self._record_all:
            self._rec.append((tf, sf, tr, sr))
        else:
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
        """Per-step ground truth at the boundaries 1..n (needs ``record``); with ``record="body"``
        only the body's (:data:`BODY_KEYS`, and the tyre loads of the unsprung model)."""
        if not self.record:
            raise ValueError("ground_truth needs Plant(record=True) or Plant(record='body')")
        n = len(self._rec)
        cols = 7 + 4 * 7 if self._record_all else 4
        rec = np.array(self._rec, dtype=float).reshape(n, cols)
        out = _body_truth(self.cfg, self.body, n, rec[:, :4])
        if not self._record_all:
            return out
        tq = rec[:, 7:11]
        out.update({
            "imu_zb_ddot_mps2": rec[:, 4],
            "imu_pitch_rate_radps": rec[:, 5],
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
        })
        return out


def passive_ground_truth(cfg: PlantConfig, road: iso8608.RoadProfile, n_steps: int, *, speed_mps: float | None = None,
                         seed: int | None = 0, x0_m: float | None = None) -> dict[str, np.ndarray]:
    """What :meth:`Plant.ground_truth` gives (``record="body"``) after ``n_steps`` periods in which no
    motor applied torque (a passive controller), without stepping the loop: the body is linear and the
    axle forces are zero, so its response is the road's part alone, which the plant computes in
    vectorised chunks anyway (the same chunks, in the same order, from the same seeded noise: equal
    to the stepped loop's to the bit, tests/test_plant.py)."""
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    body = Body(cfg, road, speed_mps, seed, x0_m, keep_road=True)
    body.cover(n_steps)
    return _body_truth(cfg, body, n_steps, None)


def _body_truth(cfg: PlantConfig, body: Body, n: int, u: np.ndarray | None) -> dict[str, np.ndarray]:
    """The body's ground truth at the boundaries 1..n: the road's part (from the body's kept road
    chunks) plus the response to the period inputs ``u`` (n, 4: target and start force of each axle);
    ``u`` None: no axle force (the road's part alone)."""
    drv = body.driver
    road = {key: np.concatenate([np.asarray(ch[key]) for ch in body.road_chunks], axis=-1)[..., 1 : n + 1]
            for key in ("acc", "pitch_rate", "road_front_m", "road_rear_m", *(("tyre",) if drv.c_tyre is not None else ()))}
    acc, pitch_rate, tyre = road["acc"], road["pitch_rate"], road.get("tyre")
    if u is not None:
        q = body.force_response(u)[:, 1:]
        a = body.a_last
        f_last = np.stack([u[:, 0] + (u[:, 1] - u[:, 0]) * a, u[:, 2] + (u[:, 3] - u[:, 2]) * a], axis=1)
        acc = acc + re_product(drv.c_acc, q) + f_last @ body.cm.acc_F
        pitch_rate = pitch_rate + re_product(drv.c_pr, q)
        if tyre is not None and drv.c_tyre is not None:  # (the road has a tyre part only with c_tyre)
            tyre = tyre + re_product(drv.c_tyre, q)
    out = {"t_s": np.arange(1, n + 1) * cfg.sim.period_s, "zb_ddot_mps2": acc, "pitch_rate_radps": pitch_rate,
           "road_front_m": road["road_front_m"], "road_rear_m": road["road_rear_m"]}
    if tyre is not None:
        dyn = tyre.T
        out["tyre_load_dyn_n"] = dyn
        out["tyre_load_n"] = dyn + np.array(static_tyre_load_n(cfg.vehicle))[None, :]
        out["contact_lost"] = out["tyre_load_n"] < 0.0
    return out


#: What :meth:`Plant.ground_truth` returns with ``record="body"`` (beside the unsprung model's tyre loads).
BODY_KEYS = ("t_s", "zb_ddot_mps2", "pitch_rate_radps", "road_front_m", "road_rear_m")


def static_tyre_load_n(p: VehicleParams) -> tuple[float, float]:
    """Static (front, rear) axle tyre loads: sprung weight split by the cg position + unsprung weight."""
    m = p.sprung_mass_kg * GRAVITY_MPS2
    L = p.cg_to_front_m + p.cg_to_rear_m
    return (m * p.cg_to_rear_m / L + p.unsprung_front_kg * GRAVITY_MPS2,
            m * p.cg_to_front_m / L + p.unsprung_rear_kg * GRAVITY_MPS2)

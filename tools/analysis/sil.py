"""Software in the loop: the firmware core and the plant model in one process, no bus.

The same loop as the HIL lockstep run -- plant step, IMU sample, controller step, torque requests
to the four inverters -- with the frames replaced by direct calls (the IMU sample is quantised to
the DBC's resolutions of RB_IMU_ZbDdot and RB_IMU_PitchRate, as the bus would: a law that uses the
pitch rate sees the plant's). Used for the ``sil_speedup`` benchmark
and for fast closed-loop checks.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from firmware_py import core
from firmware_py.calibration import load_calibration
from plant_sim import iso2631, iso8608
from plant_sim.body import make_road, road_band_hz, road_dx_m
from plant_sim.config import PlantConfig, load_plant_config
from plant_sim.plant import Plant, passive_ground_truth
from plant_sim.vehicle import VehicleParams
from rideblend_dbc.codec import default_codec
from rideblend_dbc.e2e import COUNTER_MODULO


@dataclass
class SilResult:
    """One SIL run: the true body acceleration at the plant's boundaries, the controller's front
    torque, k_hat and Kp per cycle, the loop's wall time and the controller states seen."""

    t_s: np.ndarray
    zb_ddot_mps2: np.ndarray
    torque_front_nm: np.ndarray
    k_hat: np.ndarray
    kp: np.ndarray
    wall_s: float
    seconds: float
    states: set


def run_sil(road_k: float = 3.0, speed_mps: float = 30.0, seconds: float = 30.0, seed: int = 1,
            gain_mode: str = "fixed", kp: float | None = 300.0, record: bool = True,
            road: iso8608.RoadProfile | None = None, model: str | None = None, law: str | None = None,
            calibration: str | None = None, vehicle: VehicleParams | None = None,
            law_scale: float | None = None) -> SilResult:
    """Closed loop in one process; returns the true body acceleration at the plant boundaries.

    ``road``: the profile to drive (e.g. :func:`step_road`); ``None`` builds the Eq. (44) road of
    ``road_k`` with ``make_road`` (``road_k`` is ignored when a profile is given). The plant places
    the wheels as it does for any profile (periodic: the front wheel at x_m[0], the rear a
    wheelbase behind it, wrapped; non-periodic: the rear wheel at x_m[0], the front a wheelbase
    ahead). ``calibration``: a calibration file (default the packaged one); ``law``: the law to run
    instead of the calibration's ``[law] name``; ``vehicle``: the half-car (default ``vehicle.toml``);
    ``law_scale``: a fixed output scale of a law other than ``p`` instead of its road adaptation.
    """
    cal = load_calibration(calibration).with_overrides(period_ms=None, gain_mode=gain_mode, kp_initial=kp, law=law,
                                                       law_scale=law_scale)
    pcfg = load_plant_config(vehicle=vehicle) if model is None else load_plant_config(vehicle=vehicle, sim__model=model)
    if road is None:
        road = make_road(pcfg, road_k, speed_mps, seed, seconds)
    # the result needs the body's ground truth only: the lean record ("body") costs a fraction per step
    plant = Plant(pcfg, road, speed_mps=speed_mps, seed=seed, record="body" if record else False)
    state = core.make_state(cal)
    inp = core.Inputs()
    period_ns = pcfg.sim.period_ns
    n_steps = int(round(seconds / pcfg.sim.period_s))
    speed_every = int(round(pcfg.sensor.speed_period_ms / pcfg.sim.period_ms))
    status_every = int(round(pcfg.inverter.status_period_ms / pcfg.sim.period_ms))
    inv_fl, inv_fr, inv_rl, inv_rr = inverters = plant.inverters
    # per-cycle outputs as Python lists (a numpy element store costs more than the append)
    tq_front: list[float] = []
    k_hat: list[float] = []
    kp_log: list[float] = []
    states = set()
    step = core.step
    plant_step = plant.step
    codec = default_codec()
    lsb = codec.signal("RB_IMU_ZbDdot").scale  # the bus's resolution of the sample
    pitch = codec.signal("RB_IMU_PitchRate")
    lsb_q, pitch_lo, pitch_hi = pitch.scale, pitch.minimum, pitch.maximum
    nan = math.nan
    ctr = COUNTER_MODULO  # alive counters as the senders' codecs would count
    t0 = time.perf_counter()
    for n in range(n_steps):
        now = n * period_ns  # = plant.now_ns: the plant has made n steps
        inp.clear()
        inp.imu_new = True
        inp.imu_counter = n % ctr
        inp.imu_zb_ddot_mps2 = round(plant.imu_zb_ddot_mps2 / lsb) * lsb
        # clipped to the DBC range first, as the plant's sender does (codec.clip: NaN passes)
        q = plant.imu_pitch_rate_radps
        q = pitch_lo if q < pitch_lo else (pitch_hi if q > pitch_hi else q)
        inp.imu_pitch_rate_radps = round(q / lsb_q) * lsb_q
        if n % speed_every == 0:
            inp.speed_new = True
            inp.speed_counter = (n // speed_every) % ctr
            inp.speed_mps = plant.speed_mps
        if n % status_every == 0:
            for j, inv in enumerate(inverters):
                inp.inv_new[j] = True
                inp.inv_counter[j] = (n // status_every) % ctr
                inp.inv_state[j] = inv.state
                inp.inv_tq_avail_nm[j] = inv.tq_avail_nm
                # what the motor applies, as INV_xx_Status_TqActual says: without it the torque check
                # sees 0 Nm and flags a law whose torque keeps one sign for 40 ms as a mismatch
                inp.inv_tq_actual_nm[j] = inv.torque_nm
        state, out = step(state, inp, now)
        states.add(out.state)
        en = out.enable
        front = out.torque_front_nm
        rear = out.torque_rear_nm
        inv_fl.accept(en, front, now)
        inv_fr.accept(en, front, now)
        inv_rl.accept(en, rear, now)
        inv_rr.accept(en, rear, now)
        tq_front.append(front)
        k_hat.append(out.k_hat if out.k_hat_valid else nan)
        kp_log.append(out.kp)
        plant_step()
    wall = time.perf_counter() - t0
    if record:
        gt = plant.ground_truth()
        t, acc = gt["t_s"], gt["zb_ddot_mps2"]
    else:
        t, acc = np.empty(0), np.empty(0)
    return SilResult(t, acc, np.array(tq_front, dtype=float), np.array(k_hat, dtype=float),
                     np.array(kp_log, dtype=float), wall, seconds, states)


def run_passive(road_k: float = 3.0, speed_mps: float = 30.0, seconds: float = 30.0, seed: int = 1,
                model: str | None = None, vehicle: VehicleParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, true body acceleration) of :func:`run_sil` with a passive controller (the ``p`` law at
    Kp = 0, which requests exactly 0 Nm every cycle), without running the loop: with no torque the
    body's response is the road's alone (:func:`plant_sim.plant.passive_ground_truth`), equal to the
    stepped loop's to the bit (tests/test_sil.py) at a small part of its cost."""
    pcfg = load_plant_config(vehicle=vehicle) if model is None else load_plant_config(vehicle=vehicle, sim__model=model)
    road = make_road(pcfg, road_k, speed_mps, seed, seconds)
    n_steps = int(round(seconds / pcfg.sim.period_s))
    gt = passive_ground_truth(pcfg, road, n_steps, speed_mps=speed_mps, seed=seed)
    return gt["t_s"], gt["zb_ddot_mps2"]


def step_road(pcfg: PlantConfig, k1: float, k2: float, switch_s: float, seconds: float,
              speed_mps: float, seed: int) -> iso8608.RoadProfile:
    """A non-periodic road that steps from class exponent ``k1`` to ``k2`` under the front wheel at ``switch_s``.

    The plant starts a non-periodic profile with the rear wheel on x_m[0] and the front wheel a
    wheelbase L ahead (``RoadDriver``), so the junction is at x_j = L + v * switch_s (m) — rounded
    to the road grid, which moves the crossing by at most half a substep (0.25 ms); the rear
    wheel crosses L / v later. Both parts are Eq. (44) roads on the plant's grid
    (``road_dx_m``) with its band limit (``road_band_hz / v``), independent phases (part 2 uses
    a seed derived from ``seed``), and part 2 is offset so the height is continuous at x_j (the
    slope is not: a kink, no step). Long enough for ``seconds`` of driving with the front wheel
    (plus a few samples); beyond the end ``road_at`` holds the last height.

    :raises ValueError: if ``switch_s`` is not in (0, seconds) (a part would be empty).
    """
    if not 0.0 < switch_s < seconds:
        raise ValueError(f"switch_s must be in (0, seconds = {seconds}) s, got {switch_s}")
    dx = road_dx_m(pcfg, speed_mps)
    n_max = road_band_hz(pcfg) / speed_mps
    wheelbase = pcfg.vehicle.wheelbase_m
    n1 = int(round((wheelbase + speed_mps * switch_s) / dx))
    # +8 samples: the plant reads the road up to one substep past the last boundary
    n_total = int(math.ceil((wheelbase + speed_mps * seconds) / dx)) + 8
    n2 = n_total - n1
    # a seed for part 2 that differs from part 1's (same seed would repeat the phases)
    seed2 = int(np.random.SeedSequence([int(seed), 2]).generate_state(1)[0])
    r1 = iso8608.generate_road(k1, n1 * dx, dx, seed, n_max_cpm=n_max)
    r2 = iso8608.generate_road(k2, n2 * dx, dx, seed2, n_max_cpm=n_max)
    z = np.concatenate([r1.z_m, r2.z_m[1:] + (r1.z_m[-1] - r2.z_m[0])])
    x = np.arange(n_total + 1, dtype=float) * dx
    x.setflags(write=False)
    z.setflags(write=False)
    return iso8608.RoadProfile(x_m=x, z_m=z, k=None, seed=seed, dx_m=dx, n_max_cpm=n_max, periodic=False)


def sil_aw(res: SilResult, settle_s: float = 2.0) -> float:
    """a_w (ISO 2631-1, physical) of a SIL run's true body acceleration after ``settle_s``."""
    fs = 1.0 / float(np.median(np.diff(res.t_s)))
    return iso2631.aw_from_time(res.zb_ddot_mps2, fs, discard_s=settle_s)

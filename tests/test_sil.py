"""Software in the loop: the firmware core against the plant model in one process (no bus)."""
import math

import numpy as np
import pytest

from plant_sim.config import load_plant_config
from plant_sim.model import sensor_chain
from plant_sim.plant import Plant
from plant_sim.vehicle import load_vehicle_params
from rideblend_analysis import prediction, sil


def _chain(period_s: float) -> prediction.LoopChain:
    c = sensor_chain(load_plant_config())
    # one zero-order hold (T/2): the torque computed from the sample at t_n acts over [t_n, t_n+1]
    return prediction.LoopChain(tuple(c["aa_b"]), tuple(c["aa_a"]), period_s / 2, c["motor_tau_s"])


def test_sil_closed_loop_matches_frequency_domain_prediction():
    r0 = sil.run_sil(road_k=3, seconds=20, seed=3, gain_mode="fixed", kp=0.0)
    r1 = sil.run_sil(road_k=3, seconds=20, seed=3, gain_mode="fixed", kp=300.0)
    dec = 100 * (1 - sil.sil_aw(r1) / sil.sil_aw(r0))
    pred = prediction.predicted_aw_decrease_pct(load_vehicle_params(), 3, 30.0, 300.0, _chain(0.002),
                                           pitch_moment=load_plant_config().sim.pitch_moment)["aw_decrease_pct"]
    # 1 pp, as for the HIL lockstep run (same loop without the bus)
    assert dec == pytest.approx(pred, abs=1.0)
    assert dec >= 5.0
    assert np.max(np.abs(r1.torque_front_nm)) <= 1500.0


@pytest.mark.parametrize("k,kp_table", [(3.0, 300.0), (5.0, 75.0)])
def test_adaptive_gain_in_the_loop_finds_the_road_class(k, kp_table):
    # The firmware's estimator with the plant's IMU chain (noise, anti-alias filter, quantization)
    # in closed loop: |k_hat - k| <= 0.5 in >= 95 % of the samples after 5 s (issue criterion), and
    # the table schedule settles at Table 9's gain (within 10 %: k_hat wanders within its band).
    r = sil.run_sil(road_k=k, seconds=20, seed=21, gain_mode="table", kp=None)
    after = r.k_hat[int(5.0 / 0.002):]
    assert np.mean(np.abs(after - k) <= 0.5) >= 0.95
    assert np.median(r.kp[int(10.0 / 0.002):]) == pytest.approx(kp_table, rel=0.10)


def _settle_time_s(k_hat: np.ndarray, k_target: float, i0: int, period_s: float) -> float:
    """Settle time after sample i0: the first time after which |k_hat - k_target| <= 0.5 holds for
    >= 95 % of the remaining samples (the issue's 0.5 band and 95 % share, as in the steady test)."""
    ok = np.abs(k_hat[i0:] - k_target) <= 0.5  # NaN (no estimate) counts as outside
    share = np.cumsum(ok[::-1])[::-1] / np.arange(ok.size, 0, -1)
    hit = np.flatnonzero(share >= 0.95)
    return float(hit[0]) * period_s if hit.size else math.inf


# switch at 8 s: k_hat is valid after 1 s (min_fill_s) and the table gain has settled long before;
# 10 s after the switch so that a settle time <= 5 s means >= 5 s of tail inside the band.
SWITCH_S, RUN_S = 8.0, 18.0


@pytest.mark.parametrize("k1,k2,speed_mps,seed", [(3.0, 5.0, 30.0, 61), (5.0, 3.0, 30.0, 62), (3.0, 5.0, 20.0, 63)])
def test_estimator_settles_within_5_s_after_a_road_class_step(k1, k2, speed_mps, seed):
    # Issue criterion: after a step of road class, k_hat settles within 5 s. The step is under the
    # front wheel at SWITCH_S (the rear follows a wheelbase later), with the firmware core in the
    # loop and the table gain schedule moving Kp with k_hat.
    pcfg = load_plant_config()
    period_s = pcfg.sim.period_s
    road = sil.step_road(pcfg, k1, k2, SWITCH_S, RUN_S, speed_mps, seed)
    r = sil.run_sil(speed_mps=speed_mps, seconds=RUN_S, seed=seed, gain_mode="table", kp=None, road=road, record=False)
    i_sw = int(round(SWITCH_S / period_s))
    before = r.k_hat[int(4.0 / period_s):i_sw]  # from 4 s: 1 s fill + a full 2 s window + margin
    assert np.mean(np.abs(before - k1) <= 0.5) >= 0.95
    settle_s = _settle_time_s(r.k_hat, k2, i_sw, period_s)
    assert settle_s <= 5.0
    # the estimate must actually move: not settled at the switch itself (a 2-class step, 2 s window)
    assert settle_s > 0.0


def test_step_road_is_continuous_and_steps_under_each_wheel_on_time():
    # The plant puts the rear wheel at x_m[0] of a non-periodic profile and the front a wheelbase
    # ahead; step_road places the junction so the front crosses it at switch_s. Check it on the
    # heights the plant actually applied: increment RMS over 50 ms either side of a crossing
    # jumps by 2^(k2-k1) = 4 (road PSD level 4^(k2-k1)); accept > 2 (25 samples per side),
    # and < 2 where the wheel has not crossed yet (rear at switch_s, 0.1 s before its crossing).
    pcfg = load_plant_config()
    v, sw = 30.0, 2.0
    road = sil.step_road(pcfg, 3.0, 5.0, sw, 3.0, v, 64)
    assert not road.periodic and road.dx_m == pytest.approx(v * pcfg.sim.substep_s)
    assert road.x_m[-1] >= v * 3.0 + pcfg.vehicle.wheelbase_m
    # continuous height at the junction: neighbouring samples differ by no more than elsewhere
    dz = np.abs(np.diff(road.z_m))
    j = int(round((pcfg.vehicle.wheelbase_m + v * sw) / road.dx_m))
    assert max(dz[j - 1], dz[j]) <= np.max(dz[j + 1:])
    p = Plant(pcfg, road, speed_mps=v, seed=64, record=True)
    for _ in range(int(round(3.0 / pcfg.sim.period_s))):
        p.step()
    gt = p.ground_truth()
    t = gt["t_s"]

    def jump(z: np.ndarray, t_c: float) -> float:
        w = 0.05
        a = np.diff(z[(t >= t_c - w) & (t < t_c)])
        b = np.diff(z[(t >= t_c) & (t < t_c + w)])
        return float(np.sqrt(np.mean(b * b) / np.mean(a * a)))

    t_rear = sw + pcfg.vehicle.wheelbase_m / v
    assert jump(gt["road_front_m"], sw) > 2.0
    assert jump(gt["road_rear_m"], t_rear) > 2.0
    assert jump(gt["road_rear_m"], sw) < 2.0


@pytest.mark.parametrize("k,speed,mode,kp", [
    (2.0, 15.0, "fixed", 0.0), (2.0, 40.0, "table", None), (4.0, 40.0, "fixed", 0.0), (4.0, 15.0, "table", None),
    (6.0, 25.0, "table", None), (6.0, 15.0, "fixed", 0.0), (7.0, 15.0, "table", None)])
def test_estimator_in_the_loop_across_classes_and_speeds(k, speed, mode, kp):
    # The grid (k 2-7, 15-40 m/s, open loop = Kp 0, closed loop = table schedule) with the
    # plant's IMU chain; criterion |k_hat - k| <= 0.5 in >= 95 % of the samples after 5 s.
    r = sil.run_sil(road_k=k, speed_mps=speed, seconds=12, seed=77, gain_mode=mode, kp=kp)
    after = r.k_hat[int(5.0 / 0.002):]
    assert np.mean(np.abs(after - k) <= 0.5) >= 0.95


def test_rigid_wheels_on_a_class_e_road_at_40_mps_exceed_the_imu_bound_and_go_safe():
    # k = 7 at 40 m/s: with the paper's rigid wheels the body sees peaks above the 40 m/s^2 (4 g)
    # plausibility bound of the IMU sample; the controller must withdraw, never exceed its limits.
    r = sil.run_sil(road_k=7.0, speed_mps=40.0, seconds=8, seed=77, gain_mode="table", kp=None)
    assert {3, 4} & r.states  # DEGRADED or FAULT seen
    assert np.max(np.abs(r.torque_front_nm)) <= 1500.0


def test_plant_model_prediction_equals_the_half_car_chain_for_rigid_wheels():
    # Two independent routes to the same prediction: the half-car transfer functions closed through
    # the chain (prediction.LoopChain) and the plant simulator's own state-space model with its IMU filter.
    pcfg = load_plant_config()
    for kp, delay in ((300.0, 0.001), (150.0, 0.003)):
        a = prediction.predicted_aw_decrease_pct(load_vehicle_params(), 3, 30.0, kp, _chain(2 * delay),
                                            pitch_moment=pcfg.sim.pitch_moment, rms_band_hz=200.0)
        b = prediction.predicted_plant_decrease(pcfg, 3, 30.0, kp, delay, 200.0)
        assert b["aw_decrease_pct"] == pytest.approx(a["aw_decrease_pct"], abs=1e-9)
        assert b["rms_change_pct"] == pytest.approx(a["rms_change_pct"], abs=1e-9)


def test_unsprung_model_sil_matches_its_own_prediction():
    pu = load_plant_config(sim__model="unsprung")
    pred = prediction.predicted_plant_decrease(pu, 3, 30.0, 300.0, 0.001, 200.0)["aw_decrease_pct"]
    assert 1.0 < pred < 5.0  # the wheels' own dynamics take part of the force: less than rigid (6.1 %)
    r0 = sil.run_sil(road_k=3, seconds=20, seed=4, gain_mode="fixed", kp=0.0, model="unsprung")
    r1 = sil.run_sil(road_k=3, seconds=20, seed=4, gain_mode="fixed", kp=300.0, model="unsprung")
    dec = 100 * (1 - sil.sil_aw(r1) / sil.sil_aw(r0))
    assert dec == pytest.approx(pred, abs=1.0)  # 1 pp, as for the rigid model


@pytest.mark.parametrize("model, road_k, speed_mps, seed, mass_scale",
                         [("rigid", 3.0, 30.0, 1, 1.0), ("unsprung", 5.0, 15.0, 2, 1.0), ("rigid", 4.0, 25.0, 3, 1.25)])
def test_passive_run_equals_the_loop_at_kp_0(model, road_k, speed_mps, seed, mass_scale):
    """A campaign's passive twin is computed without the loop (sil.run_passive): it must be the SIL
    loop at Kp = 0 to the bit, since that loop requests exactly 0 Nm (checked here too). 5.2 s: past
    the first road chunk ([sim] chunk_periods), which the plant loads on its way."""
    from rideblend_analysis.campaign_engines import vehicle_for
    vehicle = vehicle_for(mass_scale)  # a load case: sprung mass and pitch inertia scaled
    seconds = 5.2
    assert seconds / load_plant_config().sim.period_s > load_plant_config().sim.chunk_periods
    loop = sil.run_sil(road_k, speed_mps, seconds, seed, gain_mode="fixed", kp=0.0, law="p", model=model, vehicle=vehicle)
    assert np.all(loop.torque_front_nm == 0.0)
    t_s, zb = sil.run_passive(road_k, speed_mps, seconds, seed, model=model, vehicle=vehicle)
    np.testing.assert_array_equal(t_s, loop.t_s)
    np.testing.assert_array_equal(zb, loop.zb_ddot_mps2)

"""Software in the loop: the firmware core against the plant model in one process (no bus)."""
import numpy as np
import pytest

from plant_sim.plant import load_plant_config, sensor_chain
from plant_sim.vehicle import load_vehicle_params
from rideblend import sil, study


def _chain(period_s: float) -> study.LoopChain:
    c = sensor_chain(load_plant_config())
    # one zero-order hold (T/2): the torque computed from the sample at t_n acts over [t_n, t_n+1]
    return study.LoopChain(tuple(c["aa_b"]), tuple(c["aa_a"]), period_s / 2, c["motor_tau_s"])


def test_sil_closed_loop_matches_frequency_domain_prediction():
    r0 = sil.run_sil(road_k=3, seconds=20, seed=3, gain_mode="fixed", kp=0.0)
    r1 = sil.run_sil(road_k=3, seconds=20, seed=3, gain_mode="fixed", kp=300.0)
    dec = 100 * (1 - sil.sil_aw(r1) / sil.sil_aw(r0))
    pred = study.predicted_aw_decrease_pct(load_vehicle_params(), 3, 30.0, 300.0, _chain(0.002))["aw_decrease_pct"]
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

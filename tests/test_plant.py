"""Pure plant models: body discretization and force mapping, L1500 inverters, unsprung variant, sensors."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rideblend_dbc.codec import Codec
from plant_sim import iso2631, iso8608
from plant_sim.body import Body, make_road
from plant_sim.config import PlantConfigError, load_plant_config
from plant_sim.inverter import DERATED, FAULT, FAULT_DERATING, FAULT_E2E, FAULT_TIMEOUT, Inverter, READY, RUNNING
from plant_sim.model import continuous_model, force_coefficients, lag_weights, sensor_chain
from plant_sim.plant import Plant, static_tyre_load_n
from plant_sim.vehicle import GRAVITY_MPS2, plant_state_space
from rideblend_analysis import study

CFG = load_plant_config()
P = CFG.vehicle
CODEC = Codec()


def flat_road(length_m=2000.0, dx_m=0.01, bump=None):
    """Non-periodic road: zero, optionally with a (start_m, length_m, height_m) half-sine bump."""
    x = np.arange(0.0, length_m + dx_m / 2, dx_m)
    z = np.zeros_like(x)
    if bump is not None:
        x0, lb, hb = bump
        sel = (x >= x0) & (x <= x0 + lb)
        z[sel] = hb * np.sin(math.pi * (x[sel] - x0) / lb)
    return iso8608.RoadProfile(x_m=x, z_m=z, k=None, seed=None, dx_m=dx_m, n_max_cpm=None, periodic=False)


# ---------------------------------------------------------------- body


def test_force_mapping_reduces_to_plant_state_space_when_forces_are_opposite():
    cm = continuous_model(CFG)
    pl = plant_state_space(P, CFG.sim.pitch_moment)  # the same named pitch convention on both sides
    np.testing.assert_allclose(cm.A[:4, :4], pl.A, rtol=1e-12, atol=1e-12)
    # F_xr = -F_xf: the two force columns combine into the lead's single F_xf input exactly
    np.testing.assert_allclose(cm.BF[:4] @ np.array([1.0, -1.0]), pl.B[:, 4], rtol=1e-12, atol=1e-15)
    (hf, hr), (mf, mr) = force_coefficients(P, "paper")
    assert hf - hr == pytest.approx(P.heave_gain, rel=1e-12)
    assert mf - mr == pytest.approx(P.pitch_arm_m, rel=1e-12)


def test_net_force_pitches_by_cg_height_and_physical_sign_flips_the_moment():
    (hf, hr), (mf, mr) = force_coefficients(P, "paper")
    (_, _), (pf, pr) = force_coefficients(P, "physical")
    assert (pf, pr) == (-mf, -mr)
    # equal forward forces on both axles: heave e_f/d_f - e_r/d_r, moment 2h + b e_f/d_f + c e_r/d_r
    tf = P.pivot_front_height_m / P.pivot_front_dx_m
    tr = P.pivot_rear_height_m / P.pivot_rear_dx_m
    assert hf + hr == pytest.approx(tf - tr, rel=1e-12)
    assert mf + mr == pytest.approx(2 * P.cg_height_m + P.cg_to_front_m * tf + P.cg_to_rear_m * tr, rel=1e-12)


def test_modal_period_step_equals_direct_substep_recursion():
    # Force-driven part: the 4-input modal period map vs X+ = Phi X + GF F_j over the substeps,
    # with the motor-lag profile F_j = target + (start - target) a_j.
    body = Body(CFG, flat_road(), 20.0, seed=None)
    dm, S = body.dm, CFG.sim.substeps
    a = lag_weights(CFG.inverter.torque_tau_ms * 1e-3, CFG.sim.substep_s, S)
    rng = np.random.default_rng(3)
    x = np.zeros(dm.Phi.shape[0])
    base = Body(CFG, flat_road(), 20.0, seed=None)
    for _ in range(200):
        u = rng.uniform(-5000, 5000, 4)
        for j in range(S):
            f = np.array([u[0] + (u[1] - u[0]) * a[j], u[2] + (u[3] - u[2]) * a[j]])
            x = dm.Phi @ x + dm.GF @ f
        body.step(*u)
        base.step(0.0, 0.0, 0.0, 0.0)
        # 1e-9 relative: both are exact; the difference is float rounding of the modal transform
        assert body.imu_zb_ddot_mps2 - base.imu_zb_ddot_mps2 == pytest.approx(x[body.cm.i_imu_z], rel=1e-7, abs=1e-9)
        assert body.imu_pitch_rate_radps - base.imu_pitch_rate_radps == pytest.approx(x[body.cm.i_imu_p], rel=1e-7, abs=1e-9)


@pytest.mark.parametrize("kp", [0.0, 300.0])
def test_closed_loop_aw_matches_frequency_domain(kp):
    # F = -Kp * zb_ddot of the previous step, 1 ms period, no motor lag, no noise: the time-domain
    # a_w of 30 s (5 s discarded) against vehicle.state_space's closed loop via the study.
    # 3 %: the lead's time-vs-frequency tolerance (one road realisation, one step of delay).
    cfg = load_plant_config(sim__period_ms=1.0, sim__substeps=2, inverter__torque_tau_ms=0.0,
                               sensor__imu_noise_mps2=0.0)
    road = make_road(cfg, 3.0, 30.0, 11, seconds=30.0)
    body = Body(cfg, road, 30.0, seed=11, keep_road=True)
    zs = np.empty(30000)
    f = 0.0
    for n in range(zs.size):
        body.step(f, f, -f, -f)
        zs[n] = body.zb_ddot_true_mps2(f, -f)
        f = -kp * zs[n]
    aw_t = iso2631.aw_from_time(zs, 1000.0, discard_s=5.0)
    aw_f, _ = study.aw_rms(P, 3.0, 30.0, kp, "physical", study.Grids.default())
    assert aw_t == pytest.approx(aw_f, rel=0.03)


def test_road_band_is_below_half_the_substep_nyquist():
    road = make_road(CFG, 3.0, 30.0, 1, seconds=2.0)
    f_max = 30.0 * road.n_max_cpm
    assert f_max <= 0.25 / CFG.sim.substep_s * (1 + 1e-9)
    assert road.length_m >= 30.0 * 2.0 + P.wheelbase_m


def test_start_at_equilibrium_on_a_raised_road():
    road = flat_road()
    raised = iso8608.RoadProfile(road.x_m, road.z_m + 0.07, None, None, road.dx_m, None, periodic=False)
    cfg = load_plant_config(sensor__imu_noise_mps2=0.0, sensor__pitch_rate_noise_radps=0.0)
    plant = Plant(cfg, raised, speed_mps=20.0, record=True)
    for _ in range(50):
        plant.step()
    gt = plant.ground_truth()
    assert np.abs(gt["zb_ddot_mps2"]).max() < 1e-9


# ---------------------------------------------------------------- inverters


def _inv(**over):
    cfg = load_plant_config(**{f"inverter__{k}": v for k, v in over.items()}) if over else CFG
    return Inverter(cfg.inverter, cfg.sim.period_s, "FL"), cfg


def test_first_order_lag_and_state_running():
    inv, cfg = _inv(rate_limit_nm_per_s=1e8)
    inv.accept(True, 100.0, 0)
    inv.step(0)
    dt, tau = cfg.sim.period_s, cfg.inverter.torque_tau_ms * 1e-3
    # exact first-order step response after one period
    assert inv.torque_nm == pytest.approx(100.0 * (1 - math.exp(-dt / tau)), rel=1e-12)
    assert inv.state == RUNNING and inv.faults == 0
    for n in range(1, 20):
        inv.accept(True, 100.0, n * cfg.sim.period_ns)
        inv.step(n * cfg.sim.period_ns)
    assert inv.torque_nm == pytest.approx(100.0, rel=1e-6)


def test_timeout_ramps_to_zero_within_timeout_plus_ramp():
    inv, cfg = _inv()
    pns = cfg.sim.period_ns
    n = 0
    for n in range(100):
        inv.accept(True, 1200.0, n * pns)
        inv.step(n * pns)
    last_ns = n * pns
    assert inv.torque_nm == pytest.approx(1200.0, rel=1e-6)
    ic = cfg.inverter
    ramp_ns = 1200.0 / ic.ramp_down_nm_per_s * 1e9
    zero_target_by = last_ns + ic.request_timeout_ms * 1e6 + ramp_ns + 2 * pns
    settled_by = zero_target_by + 10 * ic.torque_tau_ms * 1e6
    states = set()
    while n * pns <= settled_by:
        n += 1
        inv.step(n * pns)
        states.add(inv.state)
        if n * pns >= zero_target_by:
            assert inv.target_nm == 0.0
        if n * pns <= last_ns + ic.request_timeout_ms * 1e6:
            assert inv.target_nm == 1200.0  # still within the timeout: holds the last request
    assert abs(inv.torque_nm) < 0.1  # e^-10 of 1200 N m
    assert inv.state == FAULT and inv.faults & FAULT_TIMEOUT
    # fresh requests recover
    inv.accept(True, 10.0, n * pns)
    inv.step(n * pns)
    assert inv.state == RUNNING


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(-4000, 4000), st.integers(0, 8)), min_size=1, max_size=60))
def test_torque_never_exceeds_peak_or_rate_limit(reqs):
    inv, cfg = _inv()
    pns = cfg.sim.period_ns
    ic = cfg.inverter
    n = 0
    prev_tgt = 0.0
    for enable, tq, gap in reqs:
        inv.accept(enable, tq, n * pns)
        for _ in range(gap + 1):
            inv.step(n * pns)
            n += 1
            assert abs(inv.torque_nm) <= ic.peak_torque_nm
            assert abs(inv.target_nm) <= inv.tq_avail_nm
            if inv.state in (RUNNING, DERATED):
                assert abs(inv.target_nm - prev_tgt) <= ic.rate_limit_nm_per_s * cfg.sim.period_s * (1 + 1e-12)
            if inv.state == READY:
                assert inv.target_nm == 0.0
            prev_tgt = inv.target_nm


def test_thermal_peak_duration_and_derating_to_continuous():
    inv, cfg = _inv()
    ic = cfg.inverter
    assert ic.thermal_tau_s == pytest.approx(204.5, rel=1e-3)  # the value documented in plant.toml
    pns = cfg.sim.period_ns
    t_derate = None
    for n in range(int(400.0 / cfg.sim.period_s)):
        inv.accept(True, 1500.0, n * pns)
        inv.step(n * pns)
        if t_derate is None and inv.tq_avail_nm < ic.peak_torque_nm:
            t_derate = n * cfg.sim.period_s
    # 30 s at peak from ambient (0.2 s: the torque lag and step quantisation at the start)
    assert t_derate == pytest.approx(ic.peak_duration_s, abs=0.2)
    assert inv.state == DERATED and inv.faults & FAULT_DERATING
    # after ~2 thermal time constants the sustained torque has come down near the continuous limit
    assert ic.continuous_torque_nm <= inv.torque_nm < ic.continuous_torque_nm * 1.05
    assert inv.temp_degc < ic.overtemp_fault_degc


def _frame(axle, left, right, enable=1, counter=None):
    name = f"RB_TorqueReq_{axle}"
    return CODEC.spec(name).frame_id, CODEC.encode(name, {f"{name}_Enable": enable, f"{name}_Left": left,
                                                        f"{name}_Right": right}, counter=counter)


def test_bad_crc_repeated_counter_and_sna_are_rejected_and_counted():
    inv, cfg = _inv()
    fid, data = _frame("F", 100.0, 50.0, counter=0)
    assert inv.receive(CODEC.decode(fid, data), 0)
    assert inv.req_torque_nm == pytest.approx(100.0)
    bad = bytearray(_frame("F", 300.0, 50.0, counter=1)[1])
    bad[0] ^= 0x01
    assert not inv.receive(CODEC.decode(fid, bytes(bad)), 2_000_000)
    assert not inv.receive(CODEC.decode(fid, data), 4_000_000)  # counter 0 again: repeated
    _, sna = _frame("F", math.nan, 50.0, counter=1)
    assert not inv.receive(CODEC.decode(fid, sna), 6_000_000)
    assert inv.rejected == {"crc": 1, "counter": 1, "range": 0, "sna": 1, "dlc": 0, "conflict": 0}
    assert inv.req_torque_nm == pytest.approx(100.0)  # rejected requests are ignored
    inv.step(6_000_000)
    assert inv.faults & FAULT_E2E
    _, ok = _frame("F", 120.0, 50.0, counter=2)
    assert inv.receive(CODEC.decode(fid, ok), 8_000_000)
    assert inv.req_torque_nm == pytest.approx(120.0)
    # the right-hand inverter reads its own signal
    fr = Inverter(cfg.inverter, cfg.sim.period_s, "FR")
    assert fr.receive(CODEC.decode(fid, ok), 0) and fr.req_torque_nm == pytest.approx(50.0)


def test_enable_off_gives_zero_and_ready():
    inv, cfg = _inv()
    inv.accept(True, 500.0, 0)
    for n in range(10):
        inv.accept(True, 500.0, n * cfg.sim.period_ns)
        inv.step(n * cfg.sim.period_ns)
    inv.accept(False, 500.0, 10 * cfg.sim.period_ns)
    inv.step(10 * cfg.sim.period_ns)
    assert inv.state == READY and inv.target_nm == 0.0
    sig = inv.status_signals()
    CODEC.encode("INV_FL_Status", sig)  # the status signals are DBC-valid


# ---------------------------------------------------------------- unsprung variant


def test_unsprung_static_tyre_load_and_no_dynamic_load_on_flat_road():
    front, rear = static_tyre_load_n(P)
    total = (P.sprung_mass_kg + P.unsprung_front_kg + P.unsprung_rear_kg) * GRAVITY_MPS2
    assert front + rear == pytest.approx(total, rel=1e-12)
    assert front / rear == pytest.approx((P.sprung_mass_kg * P.cg_to_rear_m / P.wheelbase_m + P.unsprung_front_kg)
                                         / (P.sprung_mass_kg * P.cg_to_front_m / P.wheelbase_m + P.unsprung_rear_kg))
    cfg = load_plant_config(sim__model="unsprung")
    plant = Plant(cfg, flat_road(), speed_mps=20.0, record=True)
    for _ in range(200):
        plant.step()
    gt = plant.ground_truth()
    assert np.abs(gt["tyre_load_dyn_n"]).max() < 1e-6
    np.testing.assert_allclose(gt["tyre_load_n"][-1], [front, rear], rtol=1e-9)


def test_unsprung_loss_of_contact_on_a_big_bump():
    cfg = load_plant_config(sim__model="unsprung")
    # 12 cm, 0.5 m long half-sine at 25 m/s (20 ms): the wheel is thrown off the road behind it
    plant = Plant(cfg, flat_road(bump=(20.0, 0.5, 0.12)), speed_mps=25.0, record=True)
    for _ in range(1000):
        plant.step()
    gt = plant.ground_truth()
    lost = gt["contact_lost"]
    assert lost[:, 0].any() and lost[:, 1].any()
    # a measured (non-periodic) road starts with the rear wheel at its start: front at x = L
    t_bump = (20.0 - P.wheelbase_m) / 25.0
    t_front = gt["t_s"][lost[:, 0]][0]
    assert t_bump < t_front < t_bump + 1.5 / 25.0
    assert not lost[gt["t_s"] < t_bump].any()
    t_rear = gt["t_s"][lost[:, 1]][0]
    assert t_rear - t_front == pytest.approx(P.wheelbase_m / 25.0, abs=0.01)


def test_unsprung_pivot_reaction_acts_on_the_wheel():
    cfg = load_plant_config(sim__model="unsprung")
    cm = continuous_model(cfg)
    (hf, hr), _ = force_coefficients(P)
    # body and wheel carrier get equal and opposite link forces
    assert cm.BF[1, 0] * P.sprung_mass_kg == pytest.approx(-cm.BF[5, 0] * P.unsprung_front_kg)
    assert cm.BF[1, 1] * P.sprung_mass_kg == pytest.approx(-cm.BF[7, 1] * P.unsprung_rear_kg)


# ---------------------------------------------------------------- sensors, config


def test_imu_noise_is_seeded_and_filtered():
    cfg = CFG
    road = flat_road()
    runs = []
    for seed in (5, 5, 6):
        plant = Plant(cfg, road, speed_mps=20.0, seed=seed)
        vals = []
        for _ in range(3000):
            plant.step()
            vals.append(plant.imu_zb_ddot_mps2)
        runs.append(np.array(vals))
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], runs[2])
    # white noise of std sigma per substep through a 100 Hz Butterworth at 2 kHz: std ~
    # sigma * sqrt(ENBW / (fs/2)), ENBW = pi/(2 sqrt 2) fc for 2nd-order Butterworth -> 0.21 sigma
    ratio = runs[0].std() / cfg.sensor.imu_noise_mps2
    expect = math.sqrt(math.pi / (2 * math.sqrt(2)) * cfg.sensor.aa_cutoff_hz / (0.5 / cfg.sim.substep_s))
    assert ratio == pytest.approx(expect, rel=0.1)  # 10 %: 3000 correlated samples


def test_sensor_chain_describes_the_filter():
    ch = sensor_chain(CFG)
    wc = 2 * math.pi * 100.0
    assert ch["aa_b"] == [wc * wc] and ch["aa_a"] == pytest.approx([1.0, math.sqrt(2) * wc, wc * wc])
    assert ch["motor_tau_s"] == pytest.approx(0.002) and ch["substeps"] == 4 and ch["period_s"] == pytest.approx(0.002)


@pytest.mark.parametrize("key,value,param", [
    ("sim__substeps", 0, "sim.substeps"),
    ("sim__model", "soft", "sim.model"),
    ("inverter__continuous_torque_nm", 2000.0, "inverter.continuous_torque_nm"),
    ("inverter__torque_tau_ms", math.nan, "inverter.torque_tau_ms"),
    ("sensor__aa_cutoff_hz", 900.0, "sensor.aa_cutoff_hz"),
    ("sim__bogus", 1, "sim.bogus"),
])
def test_config_errors_name_the_parameter(key, value, param):
    with pytest.raises(PlantConfigError, match=param.replace(".", r"\.")) as exc:
        load_plant_config(**{key: value})
    assert isinstance(exc.value, ValueError) and exc.value.parameter == param


def _stepped_body_truth(cfg, road, n, record, torque_nm=0.0):
    p = Plant(cfg, road, speed_mps=20.0, seed=3, record=record)
    for i in range(n):
        if torque_nm:
            # front and rear on different waveforms (not rear = -front), so a record that mixes up
            # the axles' or the start/target forces gives another body truth
            front = torque_nm * math.sin(0.01 * i)
            rear = 0.5 * torque_nm * math.cos(0.023 * i)
            for inv, tq in zip(p.inverters, (front, front, rear, rear)):
                inv.accept(True, tq, p.now_ns)
        p.step()
    return p.ground_truth()


@pytest.mark.parametrize("model", ["rigid", "unsprung"])
def test_lean_body_record_equals_the_full_record(model):
    """record="body" keeps four numbers a period instead of 35; what it gives must be the full
    record's body truth to the bit (the same arrays computed from the same inputs), with torque applied."""
    cfg = load_plant_config(sim__model=model)
    road = make_road(cfg, 4.0, 20.0, 3, 4.0)
    from plant_sim.plant import BODY_KEYS
    lean = _stepped_body_truth(cfg, road, 1200, "body", torque_nm=400.0)
    full = _stepped_body_truth(cfg, road, 1200, True, torque_nm=400.0)
    tyre = {"tyre_load_dyn_n", "tyre_load_n", "contact_lost"} if model == "unsprung" else set()
    assert set(lean) == set(BODY_KEYS) | tyre and set(lean) < set(full)
    for key in lean:
        np.testing.assert_array_equal(lean[key], full[key], err_msg=key)
    assert np.ptp(full["torque_actual_nm"]) > 100.0  # the motors did act on the body


@pytest.mark.parametrize("model", ["rigid", "unsprung"])
def test_passive_ground_truth_equals_the_stepped_plant_without_torque(model):
    """The passive car's truth without stepping: equal to the bit to a plant stepped with no request,
    over more than one road chunk (n not a multiple of the chunk length)."""
    from plant_sim.plant import passive_ground_truth
    cfg = load_plant_config(sim__model=model)
    n = 2 * cfg.sim.chunk_periods + 123
    road = make_road(cfg, 4.0, 20.0, 3, n * cfg.sim.period_s + 1.0)
    stepped = _stepped_body_truth(cfg, road, n, "body")
    direct = passive_ground_truth(cfg, road, n, speed_mps=20.0, seed=3)
    assert set(direct) == set(stepped)
    for key in direct:
        np.testing.assert_array_equal(direct[key], stepped[key], err_msg=key)
    assert len(direct["t_s"]) == n


def test_plant_record_and_passive_steps_refuse_bad_values():
    from plant_sim.plant import passive_ground_truth
    cfg = load_plant_config()
    road = make_road(cfg, 4.0, 20.0, 3, 2.0)
    for bad in ("all", 1, np.True_):  # 1 == True, but it is no bool: refused, never a silent lean record
        with pytest.raises(ValueError, match="record must be"):
            Plant(cfg, road, record=bad)
    with pytest.raises(ValueError, match="n_steps must be >= 0, got -1"):
        passive_ground_truth(cfg, road, -1)

"""The law model (rideblend_analysis.law_model, issue 9 item 2): each law's frequency response against the
firmware law object itself, and the P-law prediction against rideblend_analysis.prediction.

Tolerances: the firmware law's impulse response is summed into sum h[n] z^-n over enough samples that the
tail left out is below 1e-13 of the response (poles |p| <= 0.9, the skyhook's d = exp(-T/tau) run for
40 tau); what remains is the rounding of ~1e4 double products: rtol 1e-9. The P-law prediction runs the
same formula on the same grid as prediction.py: 1e-9 (absolute, in percent points).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_py import laws
from firmware_py.calibration import FilterCal, PreviewCal, SkyhookCal, load_calibration
from plant_sim.body import road_band_hz
from plant_sim.config import load_plant_config
from rideblend_analysis import law_model, prediction

CAL = load_calibration()
T_S = CAL.control.period_s


def _sos(rng, gain, n=2):
    rows = []
    for k in range(n):
        r, th = rng.uniform(0.2, 0.9), rng.uniform(0.0, math.pi)
        zr, zth = rng.uniform(0.0, 1.2), rng.uniform(0.0, math.pi)
        g = gain if k == 0 else 1.0
        rows.append([g, -2 * g * zr * math.cos(zth), g * zr * zr, -2 * r * math.cos(th), r * r])
    return tuple(tuple(x) for x in rows)


def _cal(name, **sub):
    law = dataclasses.replace(CAL.law, name=name, scale_min=0.5, scale_max=4.0, scale_initial=1.0, **sub)
    return dataclasses.replace(CAL, law=law)


def _impulse(law_obj, channel, n, speed_mps, scale):
    """The firmware law's output F_xf for a unit impulse on zb_ddot (channel 0) or the pitch rate (1)."""
    out = np.empty(n)
    for i in range(n):
        x = 1.0 if i == 0 else 0.0
        law_obj.push(x if channel == 0 else 0.0, x if channel == 1 else 0.0, speed_mps)
        out[i] = law_obj.force_n(0.0, scale)
    return out


def _dtft(h, f_hz):
    n = np.arange(len(h))
    return np.exp(-2j * np.pi * np.outer(f_hz, n) * T_S) @ h


F_TEST = np.array([0.3, 1.2, 7.0, 33.3, 80.0, 151.0, 240.0])


@pytest.mark.parametrize("name", ["skyhook", "filter", "preview"])
@pytest.mark.parametrize("speed_mps", [12.5, 30.0])
def test_law_response_matches_the_firmware_law_sample_for_sample(name, speed_mps):
    rng = np.random.default_rng(7)
    sub = {"skyhook": SkyhookCal(damping_n_s_per_m=8000.0, tau_s=0.05),
           "filter": FilterCal(period_ms=2.0, h_sos=_sos(rng, 900.0), g_sos=_sos(rng, -3000.0, 1))}
    if name == "preview":
        sub["preview"] = PreviewCal(period_ms=2.0, wheelbase_m=2.974, offset_ms=7.3, speed_min_mps=5.0,
                                    hp_sos=_sos(rng, 500.0), gp_sos=_sos(rng, 2000.0))
    cal = _cal(name, **sub)
    scale = 1.7
    n = 4000  # 0.9^4000 and the skyhook's exp(-4000 T / 0.05) are far below 1e-13
    cz, cq = law_model.law_response(cal, F_TEST, speed_mps, scale)
    # the model's F_xf = -(Cz zb + Cq q)
    hz = _impulse(laws.make_law(cal), 0, n, speed_mps, scale)
    hq = _impulse(laws.make_law(cal), 1, n, speed_mps, scale)
    np.testing.assert_allclose(-_dtft(hz, F_TEST), cz, rtol=1e-9, atol=1e-9 * np.max(np.abs(cz)))
    if name == "skyhook":
        assert np.all(cq == 0) and np.all(hq == 0)
    else:
        np.testing.assert_allclose(-_dtft(hq, F_TEST), cq, rtol=1e-9, atol=1e-9 * np.max(np.abs(cq)))


def test_preview_below_its_speed_range_is_the_filter_alone():
    rng = np.random.default_rng(3)
    fl = FilterCal(period_ms=2.0, h_sos=_sos(rng, 900.0), g_sos=_sos(rng, 100.0, 1))
    pv = PreviewCal(period_ms=2.0, wheelbase_m=2.974, offset_ms=10.0, speed_min_mps=5.0,
                    hp_sos=_sos(rng, 500.0), gp_sos=_sos(rng, 2000.0))
    a = law_model.law_response(_cal("preview", filter=fl, preview=pv), F_TEST, 4.0)
    b = law_model.law_response(_cal("filter", filter=fl), F_TEST, 4.0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="kp"):
        law_model.law_response(_cal("p"), F_TEST, 30.0)


@pytest.mark.parametrize("model", ["rigid", "unsprung"])
@pytest.mark.parametrize("kp", [300.0, 1581.0])
def test_p_law_prediction_equals_prediction_py(model, kp):
    pcfg = load_plant_config(sim__model=model)
    delay = prediction.loop_delay_s(T_S)[0]
    ours = law_model.predict(pcfg, _cal("p"), 3.0, 30.0, delay, kp=kp)
    ref = prediction.predicted_plant_decrease(pcfg, 3.0, 30.0, kp, delay, road_band_hz(pcfg))
    assert abs(ours["aw_decrease_pct"] - ref["aw_decrease_pct"]) < 1e-9
    assert ours["aw_open_mps2"] == pytest.approx(ref["aw_open_mps2"], rel=1e-12)
    assert ours["scale"] == 1.0 and ours["force_rms_n"] > 0 and 0 < ours["modulus_margin"] <= 1.0 + 1e-9


def test_filter_law_equal_to_p_predicts_the_p_law():
    """The shipped filter (H = 300, G = 0) at scale 1 is the P law at Kp = 300: same a_w, force, margin."""
    pcfg = load_plant_config()
    delay = T_S / 2
    a = law_model.predict(pcfg, _cal("filter"), 3.0, 30.0, delay, scale=1.0)
    b = law_model.predict(pcfg, _cal("p"), 3.0, 30.0, delay, kp=300.0)
    for key in ("aw_decrease_pct", "force_rms_n", "force_rate_rms_n_per_s", "modulus_margin"):
        assert a[key] == pytest.approx(b[key], rel=1e-12)


def test_plant_responses_are_kept_read_only_and_equal_to_a_fresh_solve():
    """The cache (law_model.plant_responses) hands every caller the same arrays: they must be read-only, and
    the same lines given as another container (a list) must find them, bit for bit a fresh solve."""
    pcfg = load_plant_config()
    f = np.geomspace(0.1, 200.0, 300)
    a = law_model.plant_responses(pcfg, f, 30.0)
    b = law_model.plant_responses(pcfg, list(f), 30)
    assert a is b
    with pytest.raises(ValueError):
        a.acc_road[0] = 0.0
    fresh = law_model._plant_responses(pcfg, f.copy(), 30.0)
    for k in ("acc_road", "acc_force", "imu_road", "imu_force", "motor"):
        assert np.array_equal(getattr(a, k), getattr(fresh, k))
    assert law_model.plant_responses(pcfg, f, 31.0) is not a  # another speed, another solve

"""The HIL's prediction for every law (issue 9, item 3): ``rideblend.hil.report.predicted_decrease`` -- the
frequency-domain model of :mod:`rideblend_analysis.law_model`, the one ``rideblend design`` designs with --
against software in the loop (the firmware core and the plant, :func:`rideblend_analysis.sil.run_sil`) on one
road (seed 1, 20 s, a_w after the 2 s settle), for each law with a design's coefficients (rigid plant, k = 3,
30 m/s, rate limit at the motor's 2e5 Nm/s; the road scale pinned to 1: the comparison is of the law and
the chain, not of the road estimator).

Measured over seeds 1-8 against the paper's metric (``third_octave``: one-third-octave band powers 0.5-80 Hz,
SIL minus it, pp): p (Kp 800) mean -0.51 sd 0.06; skyhook -0.50 sd 0.21; filter -0.70 sd 0.35; preview -0.81
sd 0.26 (seed 1: -0.54, -0.31, -0.76, -0.82). That bias is the a_w metric, not the model: SIL filters the time
signal with the analytic W_k (0.4-100 Hz band limits), and the same closed loop weighed so (the HIL's headline
``aw_decrease_pct``, and ``aw_decrease_analytic_wk`` here, a second computation without the slew limit's model)
is 0.36, 0.33, 0.53, 0.68 pp lower, SIL then differing from it by -0.13 .. -0.18 pp on average (sd as above).
So: within 1 pp of the paper's metric (the bias plus about one seed sd; SIL is deterministic per seed), and
within 0.5 pp of the run's metric (3 seed sd of the best-behaved law, 1.4 of the worst): a model or chain wrong
by 0.5 pp fails (one period of extra loop delay costs ~2 pp at these forces).
"""
from __future__ import annotations

import dataclasses

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from firmware_py.calibration import DEFAULT_CALIBRATION_PATH, load_calibration
from plant_sim import iso2631, iso8608
from plant_sim.body import road_band_hz
from plant_sim.config import load_plant_config
from rideblend.hil.config import HilConfig
from rideblend.hil.report import _prediction_text, predicted_decrease
from rideblend_analysis import law_model
from rideblend_analysis.prediction import predicted_hil_decrease
from rideblend_analysis.sil import run_sil, sil_aw

SECONDS = 20.0
SEED = 1
TOL_PP = 1.0
TOL_SAME_METRIC_PP = 0.5
#: Loop delay of a lockstep run with no late replies (the zero-order hold's T/2 at 2 ms).
T_DELAY_S = 0.001

#: Designs of ``rideblend design`` (rideblend_analysis.design_report.make_design at 20:50: rigid plant, k = 3,
#: 30 m/s, 1140 N RMS, the rate limit at the motor's rating), their coefficients as the calibration carries
#: them (inputs of the test, not results: the predictions are computed here).
DESIGNS = {
    "p": {"kp": 800.0},  # (1261 kg gives 1140 N, but its request's rate then meets the limit on ~10 % of cycles)
    "skyhook": {"damping_n_s_per_m": 199999.99999999997, "tau_s": 0.01474427192527661},
    "filter": {"h_sos": [[852.6995949984239, -1491.8110913536425, 653.1421971362759, -1.9389499756502344,
                          0.9573524043749205]],
               "g_sos": [[30777.58825834781, -61537.259155684376, 30759.847996958553, -1.9454764200711336,
                          0.9487532066854409]]},
    "preview": {"h_sos": [[638.2063654368849, -1092.6578039598555, 459.98039527580346, -1.9282966074404073,
                           0.9440108346471723]],
                "g_sos": [[5237.628402573812, -10491.578050376445, 5254.640266803432, -1.970573844290886,
                           0.9731182913107259]],
                "hp_sos": [[694.8197518761527, -145.27733887784223, 9.437492354645363, -0.6102399111909846,
                            0.08332623658721738]],
                "gp_sos": [[-445625.50495955924, 861546.6012316826, -415999.91322165943, -0.9233704972703377,
                            0.016907748319657398]],
                "offset_ms": 6.642701104918129},
}


def _toml_list(rows) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in rows) + "]"


def design_calibration(tmp_path: Path, law: str) -> Path:
    """The shipped calibration running ``law`` with its design's coefficients, the road scale pinned to 1 and
    the torque rate limit at the motor's rating (what the designs are for)."""
    text = DEFAULT_CALIBRATION_PATH.read_text()
    d = DESIGNS[law]
    edits = [('name = "p"', f'name = "{law}"'), ("scale_min = 0.0625", "scale_min = 1.0"),
             ("scale_max = 2.0", "scale_max = 1.0"), ("scale_initial = 0.25", "scale_initial = 1.0"),
             ("max_torque_rate_nm_per_s = 100000.0", "max_torque_rate_nm_per_s = 200000.0")]
    if law == "skyhook":
        edits += [("damping_n_s_per_m = 10000.0", f"damping_n_s_per_m = {d['damping_n_s_per_m']!r}"),
                  ("tau_s = 1.0", f"tau_s = {d['tau_s']!r}")]
    for key in ("h_sos", "g_sos", "hp_sos", "gp_sos"):
        if key in d:
            old = next(line for line in text.splitlines() if line.startswith(f"{key} = "))
            edits.append((old, f"{key} = {_toml_list(d[key])}"))
    if "offset_ms" in d:
        edits.append(("offset_ms = 10.0", f"offset_ms = {d['offset_ms']!r}"))
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / f"cal_{law}.toml"
    p.write_text(text)
    shutil.copy(DEFAULT_CALIBRATION_PATH.with_name("estimator_table.toml"), tmp_path / "estimator_table.toml")
    load_calibration(p)  # loads as the controller would
    return p


def sil_decrease(cal_path: Path, law: str, seed: int = SEED, seconds: float = SECONDS, model: str | None = None):
    """(a_w decrease %, the SIL closed run) of ``law`` against the passive run on the same road."""
    kp = DESIGNS[law].get("kp", 0.0)
    closed = run_sil(3.0, 30.0, seconds, seed, gain_mode="fixed", kp=kp, calibration=str(cal_path), model=model)
    passive = run_sil(3.0, 30.0, seconds, seed, gain_mode="fixed", kp=0.0, law="p", model=model)
    return 100.0 * (1.0 - sil_aw(closed) / sil_aw(passive)), closed


@pytest.fixture(scope="module")
def cal_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("law_prediction")


def aw_decrease_analytic_wk(cal_path: Path, law: str, delay_s: float) -> float:
    """The law's closed loop (law_model) weighed by the analytic W_k over 0..the road band, as SIL's
    time-domain a_w weighs it (iso2631.aw_from_time filters with W_k): law_model.full_band_decrease, which
    the HIL check reports beside the HIL's prediction."""
    return law_model.full_band_decrease(load_plant_config(), load_calibration(cal_path), 3.0, 30.0, delay_s,
                                        kp=DESIGNS[law].get("kp"), scale=1.0)


@pytest.mark.parametrize("law", ["p", "preview"])
def test_full_band_decrease_on_its_log_grid_is_the_fine_linear_integral(cal_dir, law):
    """The log-spaced grid of full_band_decrease against 0.01 Hz lines over 0..the road band (20000 lines):
    within 0.02 pp (the body modes near 1 Hz are resolved by both)."""
    path = design_calibration(cal_dir, law)
    pcfg = load_plant_config()
    cal = load_calibration(path)
    f = np.linspace(0.01, road_band_hz(pcfg), 20000)
    cz, cq = law_model.law_response(cal, f, 30.0, 1.0, kp=DESIGNS[law].get("kp"))
    cl = law_model.closed_loop(pcfg, f, 30.0, cz, cq, T_DELAY_S)
    w = np.abs(iso2631.wk_response(f)) ** 2 * iso8608.road_psd_temporal(f, 3.0, 30.0)
    ao, ac = (math.sqrt(float(np.trapezoid(w * np.abs(cl[k]) ** 2, f))) for k in ("acc_open", "acc_closed"))
    fine = 100.0 * (1.0 - ac / ao)
    got = law_model.full_band_decrease(pcfg, cal, 3.0, 30.0, T_DELAY_S, kp=DESIGNS[law].get("kp"))
    assert abs(got - fine) <= 0.02, (got, fine)
    # and it is not the third-octave number on the rigid plant (content above 89 Hz): the two metrics differ
    assert got < law_model.predict(pcfg, cal, 3.0, 30.0, T_DELAY_S, kp=DESIGNS[law].get("kp"), scale=1.0)["aw_decrease_pct"]


@pytest.mark.parametrize("law", list(DESIGNS))
def test_sil_gives_the_predicted_decrease_for_every_law(cal_dir, law):
    path = design_calibration(cal_dir, law)
    kp = DESIGNS[law].get("kp", 0.0)
    cfg = HilConfig(road_k=3.0, speed_mps=30.0, seconds=SECONDS, seed=SEED, gain_mode="fixed", kp=kp,
                    calibration=str(path))
    pred = predicted_decrease(cfg, kp, [])
    assert pred["law"] == law and pred["scale"] == 1.0
    got, run = sil_decrease(path, law)
    # non-trivial: each law buys more than twice the paper's P law at Table 9 (6 %), at a design's force
    assert pred["aw_decrease_pct"] > 14.0
    if law != "p":
        assert abs(pred["force_rms_n"] - 1140.0) < 30.0  # the design's budget (1140 N, its model)
    assert abs(got - pred["aw_decrease_pct"]) <= TOL_SAME_METRIC_PP, (law, got, pred["aw_decrease_pct"])
    assert abs(got - pred["third_octave"]["aw_decrease_pct"]) <= TOL_PP, law  # the paper's metric: its bias
    assert abs(got - aw_decrease_analytic_wk(path, law, pred["delay_s"])) <= TOL_SAME_METRIC_PP, law
    # the limits stayed out of the way (a linear model cannot predict a saturated loop)
    tq = run.torque_front_nm[int(2.0 / 0.002):]
    assert np.abs(tq).max() < load_calibration(path).limits.torque_peak_nm


#: The P law at the motor's force budget on the rigid plant: its request meets the slew limit (2e5 N m/s) on
#: a quarter of the cycles (the l1500 design, Kp ~1700).
KP_RATE_LIMITED = 1700.0
#: |SIL - prediction| with the slew limit modelled. Measured (seeds 1-3): -0.48, -0.73, -0.70 pp without the
#: remnant, -0.20, -0.45, -0.42 with it; without the limit's model -1.7 .. -1.9 pp. 0.75 pp: the remnant model
#: wrong by half its effect (0.3 pp) fails on seed 2.
TOL_RATE_LIMITED_PP = 0.75


def test_the_slew_limit_is_in_the_prediction_where_it_binds(cal_dir):
    """The P law at Kp 1700 through SIL (seed 2, 20 s): the prediction with the slew limit's equivalent gain and
    remnant is within TOL_RATE_LIMITED_PP, the linear loop is off by more than 1.5 pp (issue 9's bound), and the
    share of cycles at the limit is the model's within 1.5 pp (26.1 % measured, 26.6 % predicted)."""
    path = design_calibration(cal_dir, "p")
    cfg = HilConfig(road_k=3.0, speed_mps=30.0, seconds=SECONDS, seed=2, gain_mode="fixed", kp=KP_RATE_LIMITED,
                    calibration=str(path))
    pred = predicted_decrease(cfg, KP_RATE_LIMITED, [])
    closed = run_sil(3.0, 30.0, SECONDS, 2, gain_mode="fixed", kp=KP_RATE_LIMITED, calibration=str(path))
    passive = run_sil(3.0, 30.0, SECONDS, 2, gain_mode="fixed", kp=0.0, law="p")
    got = 100.0 * (1.0 - sil_aw(closed) / sil_aw(passive))
    assert abs(got - pred["aw_decrease_pct"]) <= TOL_RATE_LIMITED_PP, (got, pred["aw_decrease_pct"])
    assert abs(got - pred["aw_decrease_linear_pct"]) > 1.5, (got, pred["aw_decrease_linear_pct"])
    cal = load_calibration(path)
    step_nm = cal.limits.max_torque_rate_nm_per_s * cal.control.period_s
    tq = closed.torque_front_nm[int(2.0 / 0.002):]
    frac = float(np.mean(np.abs(np.diff(tq)) >= step_nm - 1e-6))
    assert frac == pytest.approx(pred["rate_limit"]["limited_frac"], abs=0.015)
    assert 0.15 < frac < 0.4  # the case binds as described


def test_the_p_laws_prediction_holds_the_p_reference_in_the_papers_metric():
    """The HIL's P-law prediction (law_model.predict_run) against the P law's own model
    (prediction.predicted_hil_decrease, the reference before the laws existed): equal in the paper's metric,
    and the headline, in the run's metric, 0.12-0.13 pp below it at Table 9's gain (measured, lockstep and
    realtime; bounds 0.05-0.3 pp: the sign and the size of the content above 89 Hz, not its digits)."""
    cfg = HilConfig()
    pcfg = load_plant_config(None, sim__model=cfg.model)
    lat = [800.0, 900.0, 2500.0]
    for mode in ("lockstep", "realtime"):
        cfg = HilConfig(mode=mode)
        got = predicted_decrease(cfg, 293.1, lat)
        want = predicted_hil_decrease(pcfg, cfg.road_k, cfg.speed_mps, 293.1, cfg.period_ms * 1e-3, lat,
                                      realtime=mode == "realtime")
        third = ("aw_open_mps2", "aw_closed_mps2", "aw_decrease_pct")
        # the paper's metric beside the headline: law_model's P law is the P-law prediction's plant model
        # (one code path since the laws; the two sums differ in rounding only)
        for k in third:
            assert got["third_octave"][k] == pytest.approx(want[k], rel=1e-12, abs=1e-12)
        assert {k: got[k] for k in ("delay_s", "kp", "frac_replies_late")} == {k: want[k] for k in ("delay_s", "kp", "frac_replies_late")}
        assert got["law"] == "p" and got["force_rms_n"] > 0.0
        # the headline is the run's metric: below the third-octave number on the rigid plant (content above
        # 89 Hz, module doc), and at Table 9's force the slew limit (1e5 N m/s shipped) hardly binds
        assert got["rate_limit"]["gain"] > 0.999 and got["rate_limit"]["limited_frac"] < 1e-3
        assert got["aw_decrease_pct"] == pytest.approx(got["aw_decrease_linear_pct"], abs=0.01)
        assert 0.05 < want["aw_decrease_pct"] - got["aw_decrease_pct"] < 0.3


def test_a_law_the_calibration_names_is_predicted_at_the_scale_the_run_applied(cal_dir):
    # a law whose estimator gain is set: RB_Status_Kp = estimator_kp x scale, so the run's scale is known
    path = design_calibration(cal_dir, "filter")
    text = path.read_text().replace("estimator_kp_kg = 0.0", "estimator_kp_kg = 400.0")
    text = text.replace("scale_max = 1.0", "scale_max = 2.0")
    p2 = path.with_name("cal_filter_est.toml")
    p2.write_text(text)
    cfg = HilConfig(calibration=str(p2))
    at_1 = predicted_decrease(cfg, 0.0, [], status_kp_kg=400.0)
    at_half = predicted_decrease(cfg, 0.0, [], status_kp_kg=200.0)
    assert at_1["scale"] == 1.0 and at_half["scale"] == 0.5 and "RB_Status_Kp" in at_half["scale_source"]
    # (the loop closes around the scaled law: half the scale asks less force and buys less, not half of each)
    assert at_half["force_rms_n"] < at_1["force_rms_n"] and at_half["aw_decrease_pct"] < at_1["aw_decrease_pct"]
    direct = law_model.predict(load_plant_config(), load_calibration(p2), 3.0, 30.0, at_half["delay_s"], scale=0.5)
    assert at_half["third_octave"]["aw_decrease_pct"] == direct["aw_decrease_pct"]
    assert at_half["aw_decrease_linear_pct"] == law_model.full_band_decrease(
        load_plant_config(), load_calibration(p2), 3.0, 30.0, at_half["delay_s"], scale=0.5)
    # no estimator gain: the scale the road adaptation settles to on this road
    none = predicted_decrease(HilConfig(calibration=str(path)), 0.0, [], status_kp_kg=None)
    assert none["scale"] == 1.0 and "k_hat = road_k" in none["scale_source"]


def test_the_report_names_the_law_and_its_force_budget():
    report = {"law": "preview", "predicted_aw_decrease_pct": 35.2,
              "prediction": {"law": "preview", "scale": 1.0, "delay_s": 0.001, "force_rms_n": 1140.4},
              "closed_loop": {"force_front_rms_n": 1163.0}}
    text = _prediction_text(report)
    assert text.startswith("35.20 % (law preview, road scale 1")
    assert "F_xf RMS predicted 1140 N, measured 1163 N" in text
    p = {"predicted_aw_decrease_pct": 6.02, "prediction": {"law": "p", "kp": 293.1, "delay_s": 0.001,
                                                            "force_rms_n": 284.0}}
    assert _prediction_text(p).startswith("6.02 % (law p, Kp 293.1, loop delay 1.00 ms)")
    assert _prediction_text({"predicted_aw_decrease_pct": None, "prediction": {"note": "x"}}) == "x"
    assert math.isfinite(float(text.split(" %")[0]))


def test_a_designed_law_is_never_scaled_beyond_its_modulus_margin(cal_dir):
    """The road scale multiplies the loop gain: the design clamps law.scale_max where the margin falls to
    MARGIN_MIN (the preview design here keeps 0.5 only up to a scale of ~1.2; the base allows 2)."""
    from rideblend_analysis import design as dz
    from rideblend_analysis import design_report as dr
    pcfg = load_plant_config()
    cal = load_calibration(design_calibration(cal_dir, "preview"))
    cal = dataclasses.replace(cal, law=dataclasses.replace(cal.law, scale_max=2.0))
    assert dr.margin_at_scale(pcfg, cal, 3.0, 30.0, T_DELAY_S, 2.0) < dz.MARGIN_MIN
    got = dr._margin_scale_max(pcfg, cal, 3.0, 30.0, T_DELAY_S).law.scale_max
    assert 1.0 < got < 2.0
    assert dr.margin_at_scale(pcfg, cal, 3.0, 30.0, T_DELAY_S, got) >= dz.MARGIN_MIN
    assert dr.margin_at_scale(pcfg, cal, 3.0, 30.0, T_DELAY_S, got * 1.01) < dz.MARGIN_MIN
    # a law with margin to spare at the base's scale_max keeps it
    sky = load_calibration(design_calibration(cal_dir, "skyhook"))
    sky = dataclasses.replace(sky, law=dataclasses.replace(sky.law, scale_max=2.0))
    assert dr._margin_scale_max(pcfg, sky, 3.0, 30.0, T_DELAY_S).law.scale_max == 2.0


def test_a_slew_limit_that_dominates_the_loop_leaves_no_number_and_no_crash(tmp_path):
    """A calibration may slew as slowly as it likes (> 0 N m/s): at 20 N m/s per motor the request can hardly
    move, the describing function has no gain above GAIN_MIN, and the HIL's prediction must say so (None and a
    note) instead of raising after the run, which would lose the run's report."""
    text = DEFAULT_CALIBRATION_PATH.read_text()
    assert text.count("max_torque_rate_nm_per_s = 100000.0") == 1
    path = tmp_path / "slow.toml"
    shutil.copy(DEFAULT_CALIBRATION_PATH.with_name("estimator_table.toml"), tmp_path / "estimator_table.toml")
    path.write_text(text.replace("max_torque_rate_nm_per_s = 100000.0", "max_torque_rate_nm_per_s = 20.0"))
    pred = predicted_decrease(HilConfig(calibration=str(path), kp=300.0), 300.0, [])
    assert pred["aw_decrease_pct"] is None and pred["force_rms_n"] is None
    assert "no prediction" in pred["note"] and "equivalent gain below" in pred["rate_limit"]["error"]
    assert math.isfinite(pred["aw_decrease_linear_pct"]) and math.isfinite(pred["third_octave"]["aw_decrease_pct"])
    text = _prediction_text({"predicted_aw_decrease_pct": None, "prediction": pred})
    assert text.startswith("no prediction")


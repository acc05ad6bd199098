"""`rideblend design` (issue 9 item 2): a designed law meets its constraints, checked by two methods; the
frequency-domain model against the sampled loop in state space; the peak realisation; the CLI's calibration
and its errors.

Tolerances, and why:
* The law in state space (design_ss.law_ss, direct form II transposed and a shift register) against the law's
  transfer function (law_model.law_response): the same rational function by two routes, rtol 1e-9.
* Open-loop a_w, frequency domain against the sampled loop: the sampled response of a continuous system to a
  sinusoid is the continuous response at the sample instant, so they agree to rounding (rtol 1e-9).
* Closed-loop a_w decrease: the frequency domain models the zero-order hold as a T/2 delay; the sampled loop
  holds exactly (the hold's sinc magnitude, 0.96 at 80 Hz for T = 2 ms, and its exact phase). Measured gaps
  0.005-0.37 pp for the laws here (the largest: the P law on rigid wheels, whose force reaches high
  frequencies); bound 0.8 pp (about twice the largest), half the 1.5 pp the issue allows
  between the HIL and the prediction.
* Force RMS of the 30 s realisation against the frequency domain: one realisation of a random-phase road has
  the spectrum's power exactly per component, so the RMS agrees up to the grid difference (the realisation's
  1/30 Hz lines against the trapezoid on the prediction grid) and the realisation's 30 s cut of its periodic
  road: 2 %.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from firmware_py.calibration import load_calibration
from plant_sim.config import load_plant_config
from rideblend import cli
from rideblend_analysis import design as dz
from rideblend_analysis import design_report as dr
from rideblend_analysis import design_ss as ss
from rideblend_analysis import law_model as lm
from rideblend_analysis.limits import axle_force_limits_n
from rideblend_dbc.hardware import motor

CAL = load_calibration()
T_S = CAL.control.period_s
RIGID = load_plant_config()


@pytest.fixture(scope="module")
def designed_filter():
    """A filter law designed (quickly: few starts) for 800 N on the rigid plant."""
    prob = dz.Problem(RIGID, CAL, 3.0, 30.0, T_S / 2)
    spec = dz.design_law(prob, "filter", 800.0, starts=3, maxiter=80)
    return prob, spec, spec.to_calibration(CAL, 3.0)


def _hand_preview():
    """A preview law of the designed kind, written by hand (no optimiser): H low-passed, a pitch-rate G, a
    preview branch."""
    sec = dz.design_params.section if hasattr(dz, "design_params") else None
    from rideblend_analysis.design_params import section
    spec = dz.LawSpec("preview", h_sos=(section(900.0, 20.0, 0.7, 12.0, 0.6, T_S),),
                      g_sos=(section(-2000.0, 3.0, 0.5, 8.0, 0.7, T_S),),
                      hp_sos=(section(400.0, 5.0, 0.5, 10.0, 0.7, T_S),),
                      gp_sos=(section(1500.0, 2.0, 0.8, 6.0, 0.7, T_S),), offset_ms=8.3)
    assert sec is None or sec is section
    return spec.to_calibration(CAL, 3.0)


def test_designed_law_meets_budget_margin_rate_and_is_stable_by_both_methods(designed_filter):
    prob, spec, cal = designed_filter
    pred = lm.predict(RIGID, cal, 3.0, 30.0, T_S / 2, scale=1.0)
    assert pred["force_rms_n"] == pytest.approx(800.0, rel=1e-3)
    # the fine (0.25 Hz) grid of predict, not the optimiser's 0.5 Hz one
    assert pred["modulus_margin"] >= dz.MARGIN_MIN
    r = prob.evaluate(*spec.responses(prob), margin=False)
    assert r["request_rate_rms_n_per_s"] <= prob.rate_sigma_max * 1.001
    poles = ss.closed_loop_poles(ss.discrete_loop(RIGID, cal, 30.0))
    assert np.max(np.abs(poles)) < 1.0
    assert pred["aw_decrease_pct"] > 5.0  # it does something


def test_nyquist_on_the_sampled_loop_gain_and_the_eigenvalues_agree_on_stability():
    """A P gain far beyond the margin is unstable by both the eigenvalues of the sampled loop and Nyquist's
    winding of 1 + L_d (the optimiser's constraint); a gain of the designed range is stable by both."""
    cal = dataclasses.replace(CAL, law=dataclasses.replace(CAL.law, name="p"))
    prob = dz.Problem(RIGID, CAL, 3.0, 30.0, T_S / 2)
    for kp, stable in ((1200.0, True), (60000.0, False)):
        rho = np.max(np.abs(ss.closed_loop_poles(ss.discrete_loop(RIGID, cal, 30.0, kp=kp))))
        assert bool(rho < 1.0) is stable, (kp, rho)
        winding = prob.evaluate(*dz.LawSpec("p", kp=kp).responses(prob))["winding"]
        assert (winding < 0.5) is stable, (kp, winding)
        assert prob.stable(dz.LawSpec("p", kp=kp)) is stable
    assert lm.predict(RIGID, cal, 3.0, 30.0, T_S / 2, kp=60000.0)["modulus_margin"] < dz.MARGIN_MIN


@pytest.mark.parametrize("speed_mps", [12.0, 30.0])
def test_law_in_state_space_is_the_law_response(speed_mps):
    cal = _hand_preview()
    f = np.array([0.5, 3.0, 17.0, 80.0, 200.0])
    law = ss.law_ss(cal, speed_mps, scale=1.3)
    z = np.exp(2j * np.pi * f * T_S)
    n = law.A.shape[0]
    resp = np.array([law.C @ np.linalg.solve(zi * np.eye(n) - law.A, law.B) + law.D for zi in z])[:, 0, :]
    cz, cq = lm.law_response(cal, f, speed_mps, 1.3)
    # the state-space request is F_xf = -(Cz zb + Cq q)
    np.testing.assert_allclose(-resp[:, 0], cz, rtol=1e-9)
    np.testing.assert_allclose(-resp[:, 1], cq, rtol=1e-9)


@pytest.mark.parametrize("model", ["rigid", "unsprung"])
@pytest.mark.parametrize("which", ["p", "preview", "designed"])
def test_frequency_domain_aw_agrees_with_the_sampled_state_space_loop(model, which, designed_filter):
    pcfg = load_plant_config(sim__model=model)
    kp = None
    if which == "p":
        cal, kp = dataclasses.replace(CAL, law=dataclasses.replace(CAL.law, name="p")), 1261.0
    elif which == "preview":
        cal = _hand_preview()
    else:
        cal = designed_filter[2]
    pred = lm.predict(pcfg, cal, 3.0, 30.0, T_S / 2, kp=kp, scale=1.0)
    loop = ss.discrete_loop(pcfg, cal, 30.0, kp=kp)
    assert np.max(np.abs(ss.closed_loop_poles(loop))) < 1.0
    from plant_sim import iso2631, iso8608
    from rideblend_analysis.study import Grids
    f = Grids.default().aw_f_hz
    road = iso8608.road_psd_temporal(f, 3.0, 30.0)
    r = ss.sampled_road_response(pcfg, cal, f, 30.0, kp=kp)
    open_loop = ss.sampled_road_response(pcfg, cal, f, 30.0, kp=0.0, scale=0.0)
    aw_open = iso2631.aw_from_psd(f, np.abs(open_loop["acc"]) ** 2 * road)
    assert aw_open == pytest.approx(pred["aw_open_mps2"], rel=1e-9)
    dec = 100.0 * (1.0 - iso2631.aw_from_psd(f, np.abs(r["acc"]) ** 2 * road) / aw_open)
    assert abs(dec - pred["aw_decrease_pct"]) < 0.8, (dec, pred["aw_decrease_pct"])


def test_force_realisation_has_the_predicted_rms_and_a_plausible_peak(designed_filter):
    _, _, cal = designed_filter
    real = dr.force_realisation(RIGID, cal, 3.0, 30.0, T_S / 2)
    pred = lm.predict(RIGID, cal, 3.0, 30.0, T_S / 2, scale=1.0)
    assert real["force"]["rms_n"] == pytest.approx(pred["force_rms_n"], rel=0.02)
    # a Gaussian force over 30 s peaks at 3.5-6 sigma; the 99.9th percentile is ~3.3 sigma
    ratio = real["force"]["max_n"] / real["force"]["rms_n"]
    assert 3.5 < ratio < 6.0
    assert 3.0 < real["force"]["p99_9_n"] / real["force"]["rms_n"] < 3.7


def test_estimator_gain_reads_the_table_where_the_law_leaves_it():
    """A law that is the P law at Kp = 300 (inside the table) gets an estimator gain near 300 (the table is the
    ideal-actuator paper model, the plant has the chain: the two differ a little) and a k bias of zero."""
    cal = dataclasses.replace(CAL, law=dataclasses.replace(CAL.law, name="filter"))  # shipped H = 300, G = 0
    est = dr.estimator_gain(RIGID, cal, 3.0, 30.0, T_S / 2)
    assert est["k_hat_bias"] == pytest.approx(0.0, abs=1e-9)
    assert 200.0 < est["estimator_kp_kg"] < 450.0


def _run(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_writes_a_calibration_the_firmware_loads_with_the_promised_prediction(tmp_path, capsys):
    out, js = tmp_path / "sub" / "cal.toml", tmp_path / "d.json"
    rc, _, err = _run(["design", "--law", "skyhook", "--road-k", "3", "--speed", "30", "--force-rms-n", "900",
                       "--quick", "--no-lq", "--out", str(out), "--json", str(js)], capsys)
    assert rc == 0, err
    cal = load_calibration(out)
    rep = json.loads(js.read_text())
    assert cal.law.name == "skyhook" and rep["law"] == "skyhook"
    assert cal.law.skyhook.damping_n_s_per_m == pytest.approx(rep["coefficients"]["damping_n_s_per_m"], rel=1e-15)
    assert cal.law.k_ref == pytest.approx(rep["k_ref"], rel=1e-15)
    assert cal.law.estimator_kp_kg == pytest.approx(rep["estimator"]["estimator_kp_kg"], rel=1e-15)
    pred = lm.predict(RIGID, cal, 3.0, 30.0, T_S / 2, scale=1.0)
    assert pred["aw_decrease_pct"] == pytest.approx(rep["predicted_aw_decrease_pct"], abs=1e-9)
    assert rep["force_rms_n"] == pytest.approx(900.0, rel=1e-3)
    cont, peak = axle_force_limits_n(RIGID.vehicle)
    assert rep["axle_peak_n"] == pytest.approx(peak) and rep["stable"] and rep["modulus_margin"] >= 0.5
    for key in ("force_peak_n", "request_peak_n", "robustness", "lq_preview_limit_pct", "lq_limit_pct",
                "sampled_aw_decrease_pct", "max_pole_modulus"):
        assert key in rep
    # everything but [law] and the torque rate limit is the base calibration; the rate limit is the motor's
    # rating, the one the design was made against (the shipped 1e5 N m/s is kept for the paper's default run)
    rating = motor().torque_rate_max_nm_per_s
    assert rep["max_torque_rate_nm_per_s"] == cal.limits.max_torque_rate_nm_per_s == rating
    assert CAL.limits.max_torque_rate_nm_per_s < rating
    assert cal.limits == dataclasses.replace(CAL.limits, max_torque_rate_nm_per_s=rating)
    for sec in ("control", "monitor", "gain", "road_class"):
        assert getattr(cal, sec) == getattr(CAL, sec)


@pytest.mark.parametrize("argv, flag", [
    (["--law", "filter", "--force-rms-n", "-5"], "--force-rms-n"),
    (["--law", "filter", "--force-rms-n", "nan"], "--force-rms-n"),
    (["--law", "filter", "--force-rms-n", "900", "--road-k", "11"], "--road-k"),
    (["--law", "filter", "--force-rms-n", "900", "--speed", "0"], "--speed"),
    (["--law", "fir", "--force-rms-n", "900"], "--law"),
    (["--law", "filter", "--budget", "l2000"], "--budget"),
    (["--law", "filter", "--budget", "l1500", "--force-rms-n", "900"], "--force-rms-n/--budget"),
    (["--law", "filter", "--force-rms-n", "900", "--model", "flexible"], "--model"),
    (["--law", "filter", "--force-rms-n", "900", "--torque-rate-nm-per-s", "2.5e5"], "--torque-rate-nm-per-s"),
])
def test_cli_bad_values_are_one_line_errors_naming_the_flag(argv, flag, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    rc, stdout, err = _run(["design", *argv, "--out", str(out)], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {flag}:"), err
    assert not out.exists()


def test_frontier_data_and_figure(tmp_path):
    from rideblend.design import frontier_markdown, plot_frontier
    data = dr.frontier(RIGID, CAL, 3.0, 30.0, budgets_n=(400.0, 900.0), laws=("p", "skyhook"), quick=True,
                       with_lq=False)
    p = data["laws"]["p"]
    assert [round(x["force_rms_n"]) for x in p] == [400, 900]
    assert p[1]["aw_decrease_pct"] > p[0]["aw_decrease_pct"] > 0  # more force, more comfort (P law)
    png = plot_frontier(data, tmp_path)
    assert (tmp_path / png).stat().st_size > 10_000
    assert "| p | 900 |" in frontier_markdown(data, png)


def test_an_optimisation_whose_starts_all_end_infeasible_falls_back_to_the_p_law_start():
    """SLSQP from shapes far outside the margin can end infeasible from every start (seen: the unsprung
    preview design at 1140 N with the rate limit at the motor's rating); the design then starts once more
    from the P law at the budget, which is feasible, and ends no worse than it."""
    prob = dz.Problem(RIGID, CAL, 3.0, 30.0, T_S / 2)
    p = dz.solve_p(prob, 300.0)
    codec = dz.Codec("filter", T_S, 1000.0, 1000.0)
    # a huge high-passed gain: far off the budget and the margin, and one SLSQP step cannot mend it
    bad = [np.array([60.0, 2.3, 0.1, 0.0, 0.05, 60.0, 2.3, 0.1, 0.0, 0.05])]
    with pytest.raises(dz.DesignError):
        dz._optimise(prob, codec, 300.0, bad, 1)
    x, r = dz._optimise_or_from_p(prob, codec, 300.0, bad, 1, p.kp / 1000.0)
    rp = prob.evaluate(*p.responses(prob))
    assert abs(r["force_rms_n"] / 300.0 - 1.0) < 1e-3 and r["margin_lines"].min() >= dz.MARGIN_MIN
    assert r["aw_ratio"] <= rp["aw_ratio"] + 1e-12


def test_l1500_budget_holds_the_limits_with_its_margin_and_is_the_largest():
    """``--budget l1500`` (P law: its design is one solve, so this is fast): the model's force times
    1 + L1500_FORCE_MARGIN meets the peak (request's 30 s maximum) and the continuous criterion (<= 5 % of
    the time), and 3 % more budget does not (the secant stops within 1 %: the budget is the largest)."""
    prob = dz.Problem(RIGID, CAL, 3.0, 30.0, CAL.control.period_s / 2)
    cont_n, peak_n = axle_force_limits_n(RIGID.vehicle)
    m = 1.0 + dr.L1500_FORCE_MARGIN

    def limits(spec):
        cal = spec.to_calibration(CAL, 3.0)
        real = dr.force_realisation(RIGID, cal, 3.0, 30.0, prob.delay_s, kp=spec.kp)
        return m * real["request"]["max_n"] / peak_n, float(np.mean(m * real["force_abs"] > cont_n))

    budget, spec, pk = dr.l1500_budget(prob, "p", quick=True)
    peak_use, frac = limits(spec)
    assert peak_use <= 1.0 and frac <= dr.CONTINUOUS_FRACTION_MAX
    assert pk["request_peak_n"]["max_30s"] * m <= peak_n  # the report's numbers say the same
    more = dz.design_law(prob, "p", 1.03 * budget)
    peak_more, frac_more = limits(more)
    assert peak_more > 1.0 or frac_more > dr.CONTINUOUS_FRACTION_MAX


def test_robustness_without_a_prediction_is_no_verdict_of_safety(monkeypatch):
    """A sweep point or the other plant whose slew-limit fit fails (predict_run's None) must leave the ratio
    unknown and 'never worse than passive' False, not crash min() or pass by omission; the other plant is the
    user's plant file with the other model (its inverter, its vehicle), not the shipped one."""
    pcfg = load_plant_config()
    cal = load_calibration()
    real = lm.predict_run
    seen = []

    def flaky(pc, c, k, v, d, **kw):
        seen.append(pc)
        out = real(pc, c, k, v, d, **kw)
        if v == 15.0 or pc.sim.model != pcfg.sim.model:
            out = {**out, "aw_decrease_pct": None}
        return out

    monkeypatch.setattr(lm, "predict_run", flaky)
    rb = dr.robustness(pcfg, cal, 3.0, 30.0, 0.001, kp=300.0)
    assert np.isnan(rb["sweep_min_ratio"]) and rb["never_worse_than_passive"] is False
    assert rb["other_model"]["aw_decrease_pct"] is None and rb["design_point_pct"] > 0.0
    other = [pc for pc in seen if pc.sim.model != pcfg.sim.model]
    assert other and all(pc.inverter == pcfg.inverter and pc.vehicle == pcfg.vehicle for pc in other)

"""`rideblend design --hil-check`: the proof mode on its one short case (a P design on the unsprung plant, a
10 s HIL run), and its table from stored results.

Tolerance of the HIL check: the issue's 1.5 pp between the HIL-measured a_w decrease and the prediction
for that run (a lockstep run is deterministic: this one measured -1.08 pp). 10 s, not less: Kp ramps up from
a quarter of the design's over ~3 s after the road estimate is valid, and a 5 s run's measured window
(after the 2 s settling time) is mostly that ramp, which the prediction at the run's mean Kp misses by 2 pp.
"""
from __future__ import annotations

import json

import pytest

from rideblend import cli
from rideblend import design_check as dc


@pytest.mark.hil
def test_hil_check_quick_run_measures_what_it_predicts(tmp_path, capsys):
    runs, report = tmp_path / "runs", tmp_path / "docs" / "design_report.md"
    rc = cli.main(["design", "--hil-check", str(runs), "--out", str(report), "--quick", "--hil-seconds", "10"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    data = json.loads((runs / "hil_check.json").read_text())
    (row,) = data["rows"]
    assert row["error"] is None, row
    assert row["law"] == "p" and row["model"] == "unsprung" and row["seconds"] == 10.0
    assert row["predicted_pct"] > 10.0  # the law acted near its design (17.7 % at 1140 N)
    assert abs(row["force_rms_n"] / 1140.0 - 1.0) < 0.1  # and spent about its budget (the ramp included)
    assert abs(row["diff_pp"]) <= dc.DIFF_MAX_PP, row
    assert row["limits_held"] and row["torque_cmd_max_nm"] <= 1500.0
    text = report.read_text()
    assert "| p (unsprung) | 1140 N | unsprung | 3 | 30 |" in text and (report.parent / "design_report.png").exists()
    # a rerun reuses the stored design and run: the same table
    mtime = (runs / "quick_p" / "hil_unsprung_k3_v30" / "h.json").stat().st_mtime_ns
    assert cli.main(["design", "--hil-check", str(runs), "--out", str(report), "--quick", "--hil-seconds", "10"]) == 0
    assert (runs / "quick_p" / "hil_unsprung_k3_v30" / "h.json").stat().st_mtime_ns == mtime
    assert json.loads((runs / "hil_check.json").read_text())["rows"] == data["rows"]


def _store(root, case, run, design: dict, hil: dict | None):
    d = root / case.name
    (d / f"hil_{run.name}").mkdir(parents=True)
    (d / "d.json").write_text(json.dumps(design))
    (d / "cal.toml").write_text("")
    if hil is not None:
        (d / f"hil_{run.name}" / "h.json").write_text(json.dumps(hil))


def _design(pred):
    return {"predicted_aw_decrease_pct": pred, "force_rms_n": 1140.0, "request_peak_n": {"max_30s": 5000.0},
            "modulus_margin": 0.6, "lq_preview_limit_pct": 37.0, "p_law_same_force": {"aw_decrease_pct": 21.0},
            "max_torque_rate_nm_per_s": 2e5}


def _hil(meas, pred, step_max=400.0, tq=900.0, linear=None):
    prediction = {"aw_decrease_pct": pred, "aw_decrease_linear_pct": pred if linear is None else linear,
                  "third_octave": {"aw_decrease_pct": pred + 0.7}, "force_rms_n": 1140.0,
                  "rate_limit": {"gain": 0.99, "limited_frac": 0.012}}
    return {"aw_decrease_pct": meas, "predicted_aw_decrease_pct": pred, "seconds": 30.0, "prediction": prediction,
            "closed_loop": {"force_front_rms_n": 1150.0, "force_front_max_n": 4400.0, "torque_cmd_max_nm": tq,
                            "frac_force_above_cont": 0.0, "frac_force_above_peak": 0.0, "rate_limit_step_nm": 400.0,
                            "torque_req_step_max_nm": step_max, "frac_rate_limited": 0.01}}


def test_rows_and_targets_from_stored_results(tmp_path):
    case = next(c for c in dc.CASES if c.name == "r1140_preview")
    at, off = case.runs[0], case.runs[1]
    _store(tmp_path, case, at, _design(36.4), _hil(35.0, 36.0, linear=37.0))
    (tmp_path / case.name / f"hil_{off.name}").mkdir()
    (tmp_path / case.name / f"hil_{off.name}" / "error.txt").write_text("error: closed phase: a peer stalled\n")
    rs = dc.rows(tmp_path, (case,))
    assert len(rs) == len(case.runs)
    r0 = next(r for r in rs if r["run"] == at.name)
    assert r0["diff_pp"] == pytest.approx(-1.0) and r0["limits_held"]
    assert r0["diff_linear_pp"] == pytest.approx(-2.0) and r0["predicted_frac_rate_limited"] == 0.012
    assert r0["predicted_third_octave_pct"] == pytest.approx(36.7)
    r1 = next(r for r in rs if r["run"] == off.name)
    assert r1["error"] == "hil: error: closed phase: a peer stalled" and "measured_pct" not in r1
    checks = {c["what"]: c for c in dc.target_checks(rs)}
    assert checks["rigid, 1140 N: preview a_w decrease (%)"]["met"] is True
    assert checks["rigid, 1140 N: preview / LQ preview limit"]["value"] == pytest.approx(35.0 / 37.0)
    assert checks["rigid, --budget l1500: preview a_w decrease (%)"]["met"] is None  # not run: no verdict
    # the prediction is judged; the linear loop's miss (2 pp here) is shown beside it, not judged
    judged = [c for k, c in checks.items() if k.startswith("largest |measured - predicted| over 1 runs on")]
    shown = [c for k, c in checks.items() if "without the slew limit's model" in k]
    assert judged and all(c["met"] is True for c in judged)
    assert shown and all(c["met"] is None and c["value"] == pytest.approx(2.0) for c in shown)
    md = dc.report_markdown(rs, dc.target_checks(rs), None, "cmd")
    assert "not measured (hil: error: closed phase: a peer stalled)" in md
    assert "| 1.20 % |" in md  # the predicted share of cycles at the rate limit, beside the measured 1.00 %
    # a step beyond the rate limit (more than one bus bit) or a torque above the peak is a limit not held
    for hil in (_hil(35.0, 36.0, step_max=400.2), _hil(35.0, 36.0, tq=1500.2)):
        (tmp_path / case.name / f"hil_{at.name}" / "h.json").write_text(json.dumps(hil))
        assert not next(r for r in dc.rows(tmp_path, (case,)) if r["run"] == at.name)["limits_held"]
    # a run measured without a prediction (the slew limit's fit failed: predict_run's None) fails the check
    hil = _hil(35.0, 36.0)
    hil["predicted_aw_decrease_pct"] = None
    (tmp_path / case.name / f"hil_{at.name}" / "h.json").write_text(json.dumps(hil))
    rs = dc.rows(tmp_path, (case,))
    worst = next(c for c in dc.target_checks(rs) if c["what"].startswith("largest |measured - predicted| over 0 runs"))
    assert worst["met"] is False and "1 measured runs have no prediction" in worst["what"]


def test_hil_check_refuses_a_single_design_flag(tmp_path, capsys):
    rc = cli.main(["design", "--hil-check", str(tmp_path), "--law", "p", "--out", str(tmp_path / "r.md")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --hil-check:")


def test_hil_runs_a_p_design_on_its_own_gain_schedule(tmp_path, capsys):
    """`rideblend hil --calibration` of a P design keeps the design's gain.mode = budget (a --gain-mode default
    of table overrode it: the run used a tenth of the designed force); the shipped calibration still runs table,
    and --gain-mode still overrides."""
    from rideblend.hil.config import HilConfig
    from rideblend.hil.run import check_before_start
    cal = tmp_path / "cal.toml"
    js = tmp_path / "d.json"
    assert cli.main(["design", "--law", "p", "--road-k", "3", "--speed", "30", "--force-rms-n", "1140", "--no-lq",
                     "--out", str(cal), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    capsys.readouterr()
    (c,) = check_before_start(HilConfig(calibration=str(cal), phases=("closed",)))[2]
    assert c.gain.mode == "budget" and c.gain.budget_kp_times_2k > 8 * 1000.0
    # Kp starts and slews as the other laws' road scale does, relative to the designed Kp (the base's 150 kg/s
    # would take 8 s to reach this 1261 kg and 40 s for an l1500 design's ~6000 kg)
    # written at k + the road estimate's bias under this Kp (k_hat reads ~0.2 low above the table's 600 kg)
    assert -0.5 < rep["k_ref"] - 3.0 < 0.0
    kp = c.gain.budget_kp_times_2k / 2.0 ** rep["k_ref"]
    assert kp == pytest.approx(rep["kp"], rel=1e-12)
    assert c.gain.kp_rate_kg_per_s == pytest.approx(kp * c.law.scale_rate_per_s, rel=1e-12)
    assert c.gain.kp_initial == pytest.approx(kp * c.law.scale_initial, rel=1e-12)
    (c,) = check_before_start(HilConfig(phases=("closed",)))[2]
    assert c.gain.mode == "table"
    (c,) = check_before_start(HilConfig(calibration=str(cal), gain_mode="table", phases=("closed",)))[2]
    assert c.gain.mode == "table"


def test_rate_limit_binding_counts_steps_at_the_limit_after_settling():
    import numpy as np
    from rideblend.hil.report import SETTLE_S, rate_limit_binding
    t = np.arange(1, 2001) * 0.002
    req = np.zeros((t.size, 4))
    # after settling: every 10th cycle a full 400 N m step (2e5 N m/s x 2 ms), the others 100 N m; a full step
    # before the settling time is not counted
    steps = np.where(np.arange(t.size) % 10 == 0, 400.0, 100.0) * np.where(np.arange(t.size) % 2 == 0, 1, -1)
    req[:, 0] = np.cumsum(steps)
    got = rate_limit_binding({"t_s": t, "torque_req_nm": req}, 2e5, 0.002)
    n_after = int(np.sum(t[1:] >= SETTLE_S))
    want = np.sum((np.arange(1, t.size) % 10 == 0) & (t[1:] >= SETTLE_S)) / n_after
    assert got["frac_rate_limited"] == pytest.approx(want) and 0.09 < want < 0.11
    assert got["torque_req_step_max_nm"] == pytest.approx(400.0) and got["rate_limit_step_nm"] == pytest.approx(400.0)
    assert rate_limit_binding({"t_s": t}, 2e5, 0.002) == {}


def test_a_killed_check_leaves_no_child_running():
    """`design --hil-check` runs each design and HIL run as a child; SIGKILL of the check (a user's
    `kill -9`, a CI timeout) must not orphan it: a `rideblend hil` left behind would hold a bus and a core
    for minutes. The child here is `rideblend bus`, which runs until stopped, started through the check's
    own `_cli`."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from hil_runs_support import CHILDREN_START_S, children_of, none_left

    parent = subprocess.Popen([sys.executable, "-c",
                               "from rideblend import design_check; design_check._cli(['bus', '--port', '0'])"])
    kids: dict[int, str] = {}
    try:
        t_end = time.monotonic() + CHILDREN_START_S
        while time.monotonic() < t_end and not kids:
            kids = {p: c for p, c in children_of(parent.pid).items() if " bus " in c}
            time.sleep(0.1)
        assert kids, "the check's child never started"
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert none_left(kids) == [], f"children outlived the killed check: {kids}"
    finally:
        parent.kill()
        for pid in kids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

"""Campaign engine ``hil``: one point = one ``rideblend hil`` run (lockstep) in a subprocess.

Each point starts its own ``rideblend hil``, which starts its own embedded bus on a free port
(``rideblend bus --port 0``) because no bus is configured for it: parallel points never share a
bus. The child gets python-can's ``CAN_INTERFACE``/``CAN_CHANNEL`` removed from its environment;
a python-can configuration file that still names an interface would make every point use that
one bus, so the point fails with a clear error instead. A point that outlives ``timeout_s`` is
stopped with SIGTERM (``rideblend hil`` then stops its children and removes its scratch; SIGKILL
to its process group after a grace period) and becomes a timeout row. The controller loads the
point's calibration file (a law held at a fixed output scale: a copy with that scale, in the
point's scratch directory). The row's force fractions come from the report: above the continuous
limit the plant's axle force; at the peak 0 when no request reached it, else NaN (unknown).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from rideblend.hil.processes import die_with_parent
from rideblend_analysis.campaign_engines import empty_figures
from rideblend_analysis.campaign_spec import Point

#: After SIGTERM, how long ``rideblend hil`` gets to stop its children before SIGKILL (s).
TERM_GRACE_S = 15.0


class PointTimeout(TimeoutError):
    """A point ran longer than its campaign's ``timeout_s``."""


def hil_argv(pt: Point, json_path: Path, calibration: Path | str | None = None) -> list[str]:
    """``rideblend hil`` arguments for a point (lockstep, the embedded bus, no report directory;
    ``calibration``: the file the controller loads, default the point's own)."""
    argv = [sys.executable, "-m", "rideblend.cli", "hil", "--mode", "lockstep", "--road-k", repr(pt.road_k),
            "--speed", repr(pt.speed_mps), "--seconds", repr(pt.seconds), "--seed", str(pt.seed),
            "--gain-mode", pt.gain_mode, "--law", pt.law, "--model", pt.model, "--cpus", "all",
            "--json", str(json_path), "-q"]
    if pt.gain_mode == "fixed":  # (0 for a law other than p: its gain is its scale)
        argv += ["--kp", repr(pt.kp)]
    calibration = calibration or pt.calibration
    if calibration:
        argv += ["--calibration", str(calibration)]
    return argv


def point_calibration(pt: Point, tmp: Path) -> Path | None:
    """The calibration file a point's controller loads: its own (checked against its content hash),
    or for a law held at a fixed output scale that file with scale_min = scale_max = scale_initial =
    ``law_scale``, written into ``tmp``; None: the packaged one as it is."""
    from rideblend.campaign.calibrate import derived_calibration_text
    from rideblend_analysis.campaign_engines import checked_calibration, fixed_law_scale

    source = checked_calibration(pt)
    scale = fixed_law_scale(pt)
    if scale is None:
        return Path(source) if source else None
    path = tmp / "calibration.toml"
    path.write_text(derived_calibration_text(source, {("law", key): repr(float(scale))
                                                      for key in ("scale_min", "scale_max", "scale_initial")}))
    return path


def figures_from_report(rep: dict) -> dict:
    """Row figures from a ``rideblend hil`` JSON report (NaN for what it does not hold)."""
    from plant_sim.vehicle import load_vehicle_params
    from rideblend_analysis.campaign_engines import PEAK_REACHED_REL
    from rideblend_analysis.limits import MOTORS_PER_AXLE, axle_force_limits_n

    out = empty_figures()
    ol, cl, tm = rep.get("open_loop", {}), rep.get("closed_loop", {}), rep.get("timing", {})
    pick = {"aw_open_mps2": ol.get("aw_mps2"), "rms_open_mps2": ol.get("rms_mps2"),
            "aw_closed_mps2": cl.get("aw_mps2"), "rms_closed_mps2": cl.get("rms_mps2"),
            "force_front_rms_n": cl.get("force_front_rms_n"), "force_front_max_n": cl.get("force_front_max_n"),
            "torque_cmd_max_nm": cl.get("torque_cmd_max_nm"), "torque_actual_max_nm": cl.get("torque_actual_max_nm"),
            "aw_decrease_pct": rep.get("aw_decrease_pct"), "predicted_aw_decrease_pct": rep.get("predicted_aw_decrease_pct"),
            "deadline_misses": tm.get("deadline_misses"), "latency_p99_us": (tm.get("latency_us") or {}).get("p99")}
    for k, v in pick.items():
        out[k] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan
    if out["rms_open_mps2"] > 0:
        out["rms_decrease_pct"] = 100.0 * (1.0 - out["rms_closed_mps2"] / out["rms_open_mps2"])
    # above the continuous limit: the plant's axle force (after the motor lag, a little smoother than the
    # request sil counts); at the peak: the report has no per-sample request, but a largest request below
    # the peak means none reached it (0 exactly); one at the peak leaves the fraction unknown (NaN)
    cont = cl.get("frac_force_above_cont")
    if isinstance(cont, (int, float)) and not isinstance(cont, bool):
        out["frac_above_cont"] = float(cont)
    p = load_vehicle_params()
    _, peak_n = axle_force_limits_n(p)
    if math.isfinite(out["torque_cmd_max_nm"]):
        cmd_max_n = MOTORS_PER_AXLE * out["torque_cmd_max_nm"] / p.wheel_radius_m
        out["frac_above_peak"] = 0.0 if cmd_max_n < peak_n * (1.0 - PEAK_REACHED_REL) else math.nan
    return out


def hil_point(pt: Point, timeout_s: float) -> dict:
    """Figures of a ``hil`` point; raises RuntimeError (the run's own error line) or PointTimeout."""
    from rideblend_dbc.busconfig import configured_bus

    env = {k: v for k, v in os.environ.items() if k not in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG")}
    with tempfile.TemporaryDirectory(prefix="rideblend-campaign-hil-") as tmp:
        json_path = Path(tmp) / "hil.json"
        argv = hil_argv(pt, json_path, point_calibration(pt, Path(tmp)))
        proc = subprocess.Popen(argv, env=env, cwd=tmp, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, process_group=0,
                                preexec_fn=die_with_parent())  # a stopped campaign leaves no hil behind
        # a process group of its own (killpg on a timeout), not a session: a new session is a new
        # scheduler autogroup on Linux (sched_autogroup_enabled), which beside CPU-bound processes left
        # a real-time child of one starved for whole seconds (tests/test_view_live.py measured 1-3.7 s)
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=TERM_GRACE_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
            raise PointTimeout(f"hil point ran longer than timeout_s = {timeout_s:g} s") from None
        if proc.returncode != 0:
            lines = [ln for ln in (err or "").splitlines() if ln.strip()]
            msg = next((ln for ln in reversed(lines) if ln.startswith("error:")), lines[-1] if lines else "")
            configured = None
            try:
                configured = configured_bus()[0]
            except ValueError:
                pass
            hint = (f" (python-can's configuration names interface {configured!r}: campaign HIL points need "
                    "the embedded bus, one per point)") if configured else ""
            raise RuntimeError(f"rideblend hil exited {proc.returncode}: {msg}{hint}")
        return figures_from_report(json.loads(json_path.read_text()))

"""`rideblend design`: design a control law for a road, a speed and a force budget, or draw the frontier.

    rideblend design --law preview --road-k 3 --speed 30 --force-rms-n 1140 --out cal.toml --json design.json
    rideblend design --law preview --road-k 3 --speed 30 --model unsprung --budget l1500 --out cal.toml
    rideblend design --frontier --road-k 3 --speed 30 --out frontier/
    rideblend design --hil-check runs/ --out docs/design_report.md

The design (:mod:`rideblend_analysis.design`, :mod:`rideblend_analysis.design_report`) optimises the law's
coefficients on the plant's own model with the real chain (IMU filter, zero-order hold, loop delay, motor
lag) under the modulus margin, the request's rate limit and the budget, and writes a calibration: the base
calibration (``--calibration``, default the shipped one) with ``[law]`` set to the design, which
``rideblend controller --calibration`` and ``rideblend hil --calibration`` load unchanged. The frontier is
a_w decrease against RMS and peak force for every law and both LQ limits (Markdown + PNG + JSON). The
HIL check (:mod:`rideblend.design_check`) designs every law and target of issue 9, runs each in
``rideblend hil`` and writes the measured-against-predicted table (``--out`` is then the report).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import numbers
import os
import sys
import tempfile
import tomllib
from pathlib import Path

from firmware_py.calibration import DEFAULT_CALIBRATION_PATH, load_calibration, table_path_of
from plant_sim.config import load_plant_config
from rideblend_dbc.hardware import motor
from rideblend.options import OptionError, add_range_arg, check_option, check_range
from rideblend.plotting import pyplot, save
from rideblend_analysis import design as dz
from rideblend_analysis import design_report as dr

MODELS = ("rigid", "unsprung")


def _progress(msg: str) -> None:
    if sys.stderr.isatty():
        print(msg, file=sys.stderr, flush=True)


# --- the calibration file ----------------------------------------------------------------------

def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        if not math.isfinite(v):
            raise ValueError(f"calibration value {v!r} is not a finite number")
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(doc: dict, header: str = "") -> str:
    """A TOML document of tables (nested one level, e.g. [law.preview]) of numbers, strings and lists."""
    lines = [header.rstrip("\n")] if header else []

    def table(name: str, t: dict) -> None:
        lines.append(f"\n[{name}]")
        subs = []
        for k, v in t.items():
            if isinstance(v, dict):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {_value(v)}")
        for k, v in subs:
            table(f"{name}.{k}", v)

    for name, t in doc.items():
        table(name, t)
    return "\n".join(lines).lstrip("\n") + "\n"


def calibration_document(base_path: Path, cal, report: dict) -> dict:
    """The base calibration file's tables with [law] replaced by the design's (and the estimator table's
    path made absolute, so the file may live anywhere)."""
    with open(base_path, "rb") as fh:
        doc = tomllib.load(fh)
    doc.setdefault("estimator", {})["table_file"] = str(table_path_of(base_path, cal.estimator).resolve())
    law = cal.law
    new = {"name": law.name, "k_ref": law.k_ref, "scale_min": law.scale_min, "scale_max": law.scale_max,
           "scale_initial": law.scale_initial, "scale_rate_per_s": law.scale_rate_per_s,
           "estimator_kp_kg": law.estimator_kp_kg}
    old = doc.get("law", {})
    for sub in ("skyhook", "filter", "preview"):  # the base's other law tables stay (they are checked at load)
        if sub in old:
            new[sub] = old[sub]
    if law.skyhook is not None and law.name == "skyhook":
        new["skyhook"] = {"damping_n_s_per_m": law.skyhook.damping_n_s_per_m, "tau_s": law.skyhook.tau_s}
    if law.name in ("filter", "preview"):
        f = law.filter
        new["filter"] = {"period_ms": f.period_ms, "h_sos": [list(s) for s in f.h_sos], "g_sos": [list(s) for s in f.g_sos]}
    if law.name == "preview":
        p = law.preview
        new["preview"] = {"period_ms": p.period_ms, "wheelbase_m": p.wheelbase_m, "offset_ms": p.offset_ms,
                          "speed_min_mps": p.speed_min_mps, "hp_sos": [list(s) for s in p.hp_sos],
                          "gp_sos": [list(s) for s in p.gp_sos]}
    doc["law"] = new
    # the rate limit the design was made against (the motor's rating unless --torque-rate-nm-per-s)
    doc.setdefault("limits", {})["max_torque_rate_nm_per_s"] = cal.limits.max_torque_rate_nm_per_s
    if law.name == "p":
        g = cal.gain
        doc["gain"].update(mode=g.mode, budget_kp_times_2k=g.budget_kp_times_2k, kp_initial=g.kp_initial,
                           kp_rate_kg_per_s=g.kp_rate_kg_per_s)
    return doc


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_calibration(out: Path, base_path: Path, cal, report: dict) -> None:
    """Write the calibration, then load it with the firmware's own loader (a file it refuses is not left)."""
    head = (f"# Written by `rideblend design` from {base_path}: law {report['law']!r} for road k = {report['road_k']:g} "
            f"at {report['speed_mps']:g} m/s on the {report['model']} plant, budget {report['budget']} "
            f"(force {report['force_rms_n']:.0f} N RMS); predicted a_w decrease "
            f"{report['predicted_aw_decrease_pct']:.1f} %, modulus margin {report['modulus_margin']:.2f}.\n")
    text = dump_toml(calibration_document(base_path, cal, report), head)
    out.parent.mkdir(parents=True, exist_ok=True)
    staged = out.with_name(f".{out.name}.check.toml")
    staged.write_text(text)
    try:
        load_calibration(staged)
    finally:
        staged.unlink(missing_ok=True)
    _atomic_write(out, text)


# --- the frontier ------------------------------------------------------------------------------

FRONTIER_STYLE = {"p": "o-", "skyhook": "s-", "filter": "^-", "preview": "D-"}


def plot_frontier(data: dict, out: Path) -> str:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for law, pts in data["laws"].items():
        if not pts:
            continue
        axes[0].plot([p["force_rms_n"] for p in pts], [p["aw_decrease_pct"] for p in pts], FRONTIER_STYLE[law], label=law)
        axes[1].plot([p["request_peak_n"] for p in pts], [p["aw_decrease_pct"] for p in pts], FRONTIER_STYLE[law], label=law)
    for key, style, label in (("lq_preview", "k--", "LQ limit, preview"), ("lq", "k:", "LQ limit, no preview")):
        pts = [p for p in data["lq"][key] if p["aw_decrease_pct"] is not None]
        if pts:
            axes[0].plot([p["force_rms_n"] for p in pts], [p["aw_decrease_pct"] for p in pts], style, label=label)
    # Gaussian: the continuous limit is exceeded 5 % of the time at sigma = cont / 1.96
    axes[0].axvline(data["axle_continuous_n"] / 1.96, color="grey", ls="--", lw=1,
                    label=f"L1500 continuous: exceeded 5 % at {data['axle_continuous_n'] / 1.96:.0f} N RMS")
    axes[1].axvline(data["axle_continuous_n"], color="grey", ls="--", lw=1, label=f"L1500 continuous {data['axle_continuous_n']:.0f} N")
    axes[1].axvline(data["axle_peak_n"], color="grey", ls=":", lw=1.5, label=f"L1500 peak {data['axle_peak_n']:.0f} N")
    axes[0].set(xlabel="front-axle force RMS (N)", ylabel="a_w decrease (%)")
    axes[1].set(xlabel="30 s peak of the force request (N)", ylabel="a_w decrease (%)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Designed laws, {data['model']} plant, k = {data['road_k']:g}, {data['speed_mps']:g} m/s")
    return save(fig, out, "frontier.png")


def frontier_markdown(data: dict, png: str) -> str:
    lines = [f"# Frontier: a_w decrease against force ({data['model']} plant, k = {data['road_k']:g}, "
             f"{data['speed_mps']:g} m/s)", "", f"![frontier]({png})", "",
             "Each point is a law designed by `rideblend design` for that RMS budget (modulus margin >= 0.5, "
             "request rate within the firmware's limit 99 % of the time). L1500 axle limits: continuous "
             f"{data['axle_continuous_n']:.0f} N, peak {data['axle_peak_n']:.0f} N.", "",
             "| law | budget (N RMS) | a_w decrease (%) | 30 s peak request (N) | modulus margin |", "|---|---|---|---|---|"]
    for law, pts in data["laws"].items():
        for p in pts:
            lines.append(f"| {law} | {p['force_rms_n']:.0f} | {p['aw_decrease_pct']:.1f} | {p['request_peak_n']:.0f} | "
                         f"{p['modulus_margin']:.2f} |")
    for key, name in (("lq_preview", "LQ limit, preview"), ("lq", "LQ limit, no preview")):
        for p in data["lq"][key]:
            if p["aw_decrease_pct"] is not None:
                lines.append(f"| {name} | {p['force_rms_n']:.0f} | {p['aw_decrease_pct']:.1f} | | |")
    return "\n".join(lines) + "\n"


# --- the command -------------------------------------------------------------------------------

def _check(args) -> None:
    if args.model not in MODELS:
        raise OptionError(f"--model: must be one of {', '.join(MODELS)}, got {args.model!r}")
    check_option("road_k", args.road_k)
    check_option("speed_mps", args.speed)
    if args.frontier:
        if args.force_rms_n is not None or args.budget is not None:
            raise OptionError("--frontier: designs over a list of budgets; drop --force-rms-n/--budget")
        return
    if args.law not in dz.LAWS:
        raise OptionError(f"--law: must be one of {', '.join(dz.LAWS)} (required unless --frontier), got {args.law!r}")
    if (args.force_rms_n is None) == (args.budget is None):
        raise OptionError("--force-rms-n/--budget: give exactly one (a force in N, or --budget l1500)")
    if args.force_rms_n is not None:
        check_range("--force-rms-n", args.force_rms_n, 0.0, 20000.0, lo_open=True, unit="N")
    if args.budget is not None and args.budget != "l1500":
        raise OptionError(f"--budget: must be l1500, got {args.budget!r}")
    if args.torque_rate_nm_per_s is not None:
        check_range("--torque-rate-nm-per-s", args.torque_rate_nm_per_s, 0.0, motor().torque_rate_max_nm_per_s,
                    lo_open=True, unit="N m/s")


def design_base(base, torque_rate_nm_per_s: float | None):
    """The base calibration with the torque rate limit the design is made against and writes: the motor's
    rating (dbc/hardware.toml motor.torque_rate_max_nm_per_s, which the inverter slews at itself) unless
    given. The shipped calibration keeps 1e5 N m/s only so the paper's default run stays bit-identical
    (calibration.toml); a law designed at the motor's force budget is slowed by it on 1-60 % of cycles."""
    rate = motor().torque_rate_max_nm_per_s if torque_rate_nm_per_s is None else float(torque_rate_nm_per_s)
    return dataclasses.replace(base, limits=dataclasses.replace(base.limits, max_torque_rate_nm_per_s=rate))


def _run(args: argparse.Namespace) -> int:
    if args.hil_check:
        from rideblend import design_check
        if args.frontier or args.law or args.force_rms_n is not None or args.budget is not None:
            raise OptionError("--hil-check: designs its own list of cases; drop --law/--force-rms-n/--budget/--frontier")
        return design_check.run(args)
    _check(args)
    base_path = Path(args.calibration) if args.calibration else DEFAULT_CALIBRATION_PATH
    base = design_base(load_calibration(base_path), args.torque_rate_nm_per_s)
    pcfg = load_plant_config(args.plant_config, sim__model=args.model)
    if abs(pcfg.sim.period_s - base.control.period_s) > 1e-12:
        raise OptionError(f"--calibration: control.period_ms = {base.control.period_ms:g} differs from the plant's "
                          f"sim.period_ms = {pcfg.sim.period_ms:g}; the design is for one period")
    if args.law == "preview" and args.speed < base.law.preview.speed_min_mps:
        raise OptionError(f"--speed: must be >= law.preview.speed_min_mps ({base.law.preview.speed_min_mps:g} m/s) "
                          f"for a preview design, got {args.speed!r}")
    out = Path(args.out)
    if args.frontier:
        _progress(f"frontier: designing {', '.join(dz.LAWS)} over the budgets ...")
        data = dr.frontier(pcfg, base, args.road_k, args.speed, quick=args.quick, with_lq=not args.no_lq)
        out.mkdir(parents=True, exist_ok=True)
        png = plot_frontier(data, out)
        (out / "frontier.md").write_text(frontier_markdown(data, png))
        _atomic_write(out / "frontier.json", json.dumps(data, indent=1) + "\n")
        print(f"frontier written to {out}/ (frontier.md, {png}, frontier.json)")
        return 0
    _progress(f"design: {args.law} on the {args.model} plant, k = {args.road_k:g}, {args.speed:g} m/s ...")
    cal, report = dr.make_design(pcfg, base, args.law, args.road_k, args.speed,
                                 budget_n=args.force_rms_n, quick=args.quick, with_lq=not args.no_lq)
    report["calibration"] = str(out.resolve())
    report["base_calibration"] = str(base_path.resolve())
    write_calibration(out, base_path, cal, report)
    if args.json:
        _atomic_write(Path(args.json), json.dumps(report, indent=1) + "\n")
    rb = report["robustness"]
    lq = report["lq_preview_limit_pct"]
    print(f"{args.law}: a_w -{report['predicted_aw_decrease_pct']:.1f} % (sampled model -{report['sampled_aw_decrease_pct']:.1f} %) "
          f"at {report['force_rms_n']:.0f} N RMS, 30 s peak request {report['request_peak_n']['max_30s']:.0f} N, "
          f"margin {report['modulus_margin']:.2f}, poles <= {report['max_pole_modulus']:.4f}; "
          f"P law at this force -{report['p_law_same_force']['aw_decrease_pct']:.1f} %"
          + (f"; LQ limit with preview -{lq:.1f} %" if lq is not None else "")
          + f"; 15-40 m/s >= {_ratio_text(rb)} x design point; written {out}")
    if report["hil_predicted_aw_decrease_pct"] is None:
        print(f"note: the torque rate limit's model has no answer for this design ({report['rate_limit'].get('error')}): "
              "expect the HIL to measure far less than this design's number", file=sys.stderr)
    elif report["rate_exceed_prob"] > 2 * dz.RATE_EXCEED_PROB:
        rl_fit = report["rate_limit"]
        print(f"note: the request's rate exceeds the torque rate limit on ~{100 * report['rate_exceed_prob']:.0f} % of "
              f"cycles (Gaussian estimate; a {args.law} law has no shape to avoid it): with the limit modelled "
              f"(equivalent gain {rl_fit['gain']:.2f}, ~{100 * rl_fit['limited_frac']:.0f} % of cycles at the limit) "
              f"the HIL should measure a_w -{report['hil_predicted_aw_decrease_pct']:.1f} % at "
              f"{report['force_rms_rate_limited_n']:.0f} N RMS", file=sys.stderr)
    if report.get("kp_cap_blocks"):
        print(f"note: Kp {report['kp']:.0f} kg is above the calibration's gain.kp_max ({report['kp_max']:g}): "
              "the firmware caps it", file=sys.stderr)
    return 0


def _ratio_text(rb: dict) -> str:
    """The speed sweep's worst ratio, or why there is none (a sweep point without a prediction)."""
    missing = sum(1 for p in rb["speed_sweep"] if p["aw_decrease_pct"] is None)
    if missing:
        return f"n/a ({missing} sweep points without a prediction)"
    return f"{rb['sweep_min_ratio']:.2f}"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="design a control law for a force budget (or the frontier of all laws)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--law", help="the law to design: p, skyhook, filter or preview")
    add_range_arg(p, "road_k", "ISO 8608 class index k of Eq. (44)")
    add_range_arg(p, "speed_mps", "vehicle speed")
    p.add_argument("--force-rms-n", type=float, help="front-axle force RMS budget, N")
    p.add_argument("--budget", help="l1500: the largest budget within the motor's peak and continuous limits")
    p.add_argument("--model", default="rigid", help="plant model to design for (default rigid)")
    p.add_argument("--calibration", metavar="FILE", help="base calibration (default: the shipped one)")
    p.add_argument("--plant-config", metavar="FILE", help="plant configuration (default plant_sim/plant.toml)")
    p.add_argument("--torque-rate-nm-per-s", type=float,
                   help="torque rate limit to design against and write, N m/s per motor (default: the motor's "
                        f"rating, {motor().torque_rate_max_nm_per_s:g})")
    p.add_argument("--frontier", action="store_true", help="a_w decrease vs force for every law; --out is a directory")
    p.add_argument("--quick", action="store_true", help="fewer optimiser starts and budgets (tests, a first look)")
    p.add_argument("--no-lq", action="store_true", help="skip the LQ limits")
    p.add_argument("--hil-check", metavar="DIR",
                   help="design every law and target of issue 9, run each in HIL (results kept in DIR, reused "
                        "on a rerun) and write the measured-vs-predicted report to --out")
    p.add_argument("--hil-seconds", type=float, default=30.0, help="seconds per HIL run of --hil-check (default 30)")
    p.add_argument("--out", metavar="FILE|DIR", required=True,
                   help="calibration to write (a directory with --frontier, the report with --hil-check)")
    p.add_argument("--json", metavar="FILE", help="write the design's numbers as JSON")
    p.set_defaults(func=_run)

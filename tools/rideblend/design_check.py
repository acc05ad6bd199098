"""`rideblend design --hil-check DIR --out REPORT.md`: issue 9's proof -- every law designed, run in HIL, and
measured against the design's promise, as a user would run the two commands.

For every case of :data:`CASES` (a law, the plant model it is designed for, a budget) it runs
``rideblend design ... --out DIR/<case>/cal.toml --json DIR/<case>/d.json`` and then, for each HIL run of the
case (plant model, road k, speed, ESC speed error), ``rideblend hil --calibration DIR/<case>/cal.toml ...
--json DIR/<case>/hil_<run>/h.json``: the same command lines a user types, in child processes. A result
already in DIR is kept (the check resumes where it stopped; delete a case's directory to redo it), so the
table can be regenerated from DIR alone. A design or run that fails is a row saying so, never a number.

The report (compute: :func:`rows`, :func:`target_checks`; output: :func:`report_markdown`,
:func:`plot_check`) holds one row per HIL run -- measured a_w decrease, the HIL's own prediction for that
run's conditions (the design's model and chain, :func:`rideblend.hil.report.predicted_decrease`), their
difference, the force, the torque limits, the rate limit's binding -- and the issue's numbers to reach,
each with its value and whether it is met. ``--quick``: one short case (the P law, a 5 s run), for a test.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from rideblend.options import OptionError, check_range
from rideblend.plotting import pyplot, save
from rideblend.progress import Progress

#: Largest |measured - predicted| a_w decrease (pp) the issue allows, at the design point and off it.
DIFF_MAX_PP = 1.5
#: The torque request's resolution (RB_TorqueReq, 0.1 N m): a step within it of a bound is at the bound.
TORQUE_LSB_NM = 0.1


@dataclass(frozen=True)
class Run:
    """One HIL run of a designed calibration: the plant it runs on and the conditions."""

    model: str = "rigid"
    road_k: float = 3.0
    speed_mps: float = 30.0
    speed_error: float = 0.0  # the plant's sensor.speed_error_frac (ESC speed = (1 + this) x true)

    @property
    def name(self) -> str:
        err = f"_err{self.speed_error:+g}" if self.speed_error else ""
        return f"{self.model}_k{self.road_k:g}_v{self.speed_mps:g}{err}"


@dataclass(frozen=True)
class Case:
    """A design (law, plant model, budget: N RMS or ``l1500``) and the HIL runs made with it."""

    name: str
    law: str
    model: str
    budget: str
    runs: tuple[Run, ...]
    road_k: float = 3.0
    speed_mps: float = 30.0

    def design_args(self) -> list[str]:
        b = ["--budget", self.budget] if self.budget == "l1500" else ["--force-rms-n", self.budget]
        return ["--law", self.law, "--road-k", f"{self.road_k:g}", "--speed", f"{self.speed_mps:g}", *b,
                "--model", self.model]


def _at(model: str) -> Run:
    return Run(model=model)


_OTHER = {"rigid": "unsprung", "unsprung": "rigid"}
_SPEEDS = (15.0, 20.0, 25.0, 35.0, 40.0)

#: The issue's proof: the design point of every law and target, then the preview law off its design point
#: (speeds, other roads, a +-5 % ESC speed error) and every law on the other plant model.
CASES: tuple[Case, ...] = (
    Case("r1140_p", "p", "rigid", "1140", (_at("rigid"), _at("unsprung"))),
    Case("r1140_skyhook", "skyhook", "rigid", "1140", (_at("rigid"), _at("unsprung"))),
    Case("r1140_filter", "filter", "rigid", "1140", (_at("rigid"), _at("unsprung"))),
    Case("r1140_preview", "preview", "rigid", "1140",
         (_at("rigid"), *(Run(speed_mps=v) for v in _SPEEDS), Run(road_k=2.0), Run(road_k=4.0),
          Run(speed_error=0.05), Run(speed_error=-0.05), _at("unsprung"))),
    Case("rl1500_p", "p", "rigid", "l1500", (_at("rigid"),)),
    Case("rl1500_filter", "filter", "rigid", "l1500", (_at("rigid"),)),
    Case("rl1500_preview", "preview", "rigid", "l1500", (_at("rigid"),)),
    Case("u1140_p", "p", "unsprung", "1140", (_at("unsprung"),)),
    Case("u1140_filter", "filter", "unsprung", "1140", (_at("unsprung"),)),
    Case("u1140_preview", "preview", "unsprung", "1140",
         (_at("unsprung"), Run("unsprung", speed_mps=15.0), Run("unsprung", speed_mps=40.0), _at("rigid"))),
    Case("ul1500_p", "p", "unsprung", "l1500", (_at("unsprung"),)),
    Case("ul1500_preview", "preview", "unsprung", "l1500", (_at("unsprung"),)),
)

#: ``--quick``: one case whose design needs no optimiser and one short run (the test of this mode): the P law
#: on the unsprung plant, whose request stays within the rate limit (on the rigid plant the P law's request
#: rate is 1.6 x what the limit passes at 1140 N, and the limiter takes ~2 pp off the prediction).
QUICK_CASES: tuple[Case, ...] = (Case("quick_p", "p", "unsprung", "1140", (_at("unsprung"),)),)


# --- running -----------------------------------------------------------------------------------

def _cli(args: list[str]) -> subprocess.CompletedProcess:
    """``rideblend ARGS`` in a child process (the user's command line), output captured; the child gets
    SIGTERM if this check dies, so a stopped check leaves no ``rideblend hil`` running."""
    from rideblend.hil.processes import die_with_parent
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "rideblend.cli", *args], capture_output=True, text=True, env=env,
                          preexec_fn=die_with_parent())


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


def plant_file(root: Path, speed_error: float) -> Path | None:
    """A plant file with ``sensor.speed_error_frac`` set (the shipped one otherwise), or None for 0."""
    if not speed_error:
        return None
    from plant_sim.config import DEFAULT_CONFIG_PATH
    text = DEFAULT_CONFIG_PATH.read_text()
    key = "speed_error_frac = 0.0"
    if text.count(key) != 1:
        raise OptionError(f"--hil-check: the shipped plant file does not set {key!r} once; cannot derive one")
    path = root / f"plant_speed_error{speed_error:+g}.toml"
    path.write_text(text.replace(key, f"speed_error_frac = {speed_error!r}"))
    return path


def run_case(root: Path, case: Case, *, quick: bool, hil_seconds: float, progress: Progress) -> None:
    """Design the case and run its HIL runs, keeping every result already in ``root`` (resumable)."""
    d = root / case.name
    d.mkdir(parents=True, exist_ok=True)
    cal, dj = d / "cal.toml", d / "d.json"
    progress.step(f"{case.name}: design")
    if not (cal.exists() and dj.exists()):
        extra = ["--quick", "--no-lq"] if quick else []
        r = _cli(["design", *case.design_args(), *extra, "--out", str(cal), "--json", str(dj)])
        if r.returncode != 0:
            (d / "design_error.txt").write_text(_last_line(r.stderr) + "\n")
            for run in case.runs:
                progress.step(f"{case.name}/{run.name}: skipped (no design)")
            return
        (d / "design_error.txt").unlink(missing_ok=True)
    for run in case.runs:
        progress.step(f"{case.name}/{run.name}: hil")
        h = d / f"hil_{run.name}"
        js = h / "h.json"
        if js.exists():
            continue
        h.mkdir(parents=True, exist_ok=True)
        args = ["hil", "--calibration", str(cal), "--road-k", f"{run.road_k:g}", "--speed", f"{run.speed_mps:g}",
                "--model", run.model, "--seconds", f"{hil_seconds:g}", "--cpus", "all", "-q",
                "--out", str(h / "out"), "--json", str(js)]
        pf = plant_file(root, run.speed_error)
        if pf is not None:
            args += ["--plant-config", str(pf)]
        r = _cli(args)
        err = h / "error.txt"
        if r.returncode != 0:
            err.write_text(_last_line(r.stderr) + "\n")
        else:
            err.unlink(missing_ok=True)


# --- the table (compute) -----------------------------------------------------------------------

def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def rows(root: Path, cases=CASES) -> list[dict]:
    """One row per HIL run of every case: what the design promised, what the run measured, what the HIL
    predicted for that run's conditions, the force and the limits (``error`` where a step failed)."""
    out = []
    for case in cases:
        d = root / case.name
        design = _load(d / "d.json")
        derr = (d / "design_error.txt").read_text().strip() if (d / "design_error.txt").exists() else None
        for run in case.runs:
            row = {"case": case.name, "law": case.law, "design_model": case.model, "budget": case.budget,
                   "run": run.name, "model": run.model, "road_k": run.road_k, "speed_mps": run.speed_mps,
                   "speed_error": run.speed_error, "error": None}
            if design is None:
                row["error"] = f"design: {derr or 'not run'}"
                out.append(row)
                continue
            row.update(design_predicted_pct=design["predicted_aw_decrease_pct"],
                       design_force_rms_n=design["force_rms_n"],
                       design_request_peak_n=design["request_peak_n"]["max_30s"],
                       modulus_margin=design["modulus_margin"],
                       lq_preview_limit_pct=design.get("lq_preview_limit_pct"),
                       p_same_force_pct=design["p_law_same_force"]["aw_decrease_pct"],
                       rate_nm_per_s=design.get("max_torque_rate_nm_per_s"))
            h = _load(d / f"hil_{run.name}" / "h.json")
            if h is None:
                e = d / f"hil_{run.name}" / "error.txt"
                row["error"] = f"hil: {e.read_text().strip() if e.exists() else 'not run'}"
                out.append(row)
                continue
            c = h["closed_loop"]
            meas, pred = h["aw_decrease_pct"], h["predicted_aw_decrease_pct"]
            peak_nm = 1500.0
            step = c.get("rate_limit_step_nm")
            held = (c["torque_cmd_max_nm"] <= peak_nm + TORQUE_LSB_NM and c.get("frac_force_above_peak", 0.0) == 0.0
                    and (step is None or c.get("torque_req_step_max_nm", 0.0) <= step + TORQUE_LSB_NM))
            p = h.get("prediction") or {}
            rl = p.get("rate_limit") or {}
            row.update(measured_pct=meas, predicted_pct=pred, diff_pp=None if pred is None else meas - pred,
                       predicted_linear_pct=p.get("aw_decrease_linear_pct"),
                       diff_linear_pp=None if p.get("aw_decrease_linear_pct") is None else meas - p["aw_decrease_linear_pct"],
                       predicted_third_octave_pct=(p.get("third_octave") or {}).get("aw_decrease_pct"),
                       predicted_force_rms_n=p.get("force_rms_n"), predicted_frac_rate_limited=rl.get("limited_frac"),
                       force_rms_n=c["force_front_rms_n"], force_max_n=c["force_front_max_n"],
                       torque_cmd_max_nm=c["torque_cmd_max_nm"], frac_above_cont=c.get("frac_force_above_cont"),
                       frac_rate_limited=c.get("frac_rate_limited"), limits_held=bool(held),
                       step_us_p50=(h.get("timing", {}).get("step_us") or {}).get("p50"),
                       seconds=h.get("seconds"))
            out.append(row)
    return out


def _find(rs: list[dict], case: str, run: str) -> dict | None:
    return next((r for r in rs if r["case"] == case and r["run"] == run and r.get("measured_pct") is not None), None)


def target_checks(rs: list[dict]) -> list[dict]:
    """The issue's numbers to reach, each as (what, value, target, met) from the rows (None where a row
    is missing)."""
    checks = []

    def add(what, value, target_text, ok):
        checks.append({"what": what, "value": value, "target": target_text, "met": None if value is None else bool(ok)})

    def meas(case, run):
        r = _find(rs, case, run)
        return (r["measured_pct"], r) if r else (None, None)

    rigid, uns = Run().name, Run("unsprung").name
    for case, floor in (("r1140_preview", 34.0), ("r1140_filter", 22.0)):
        v, r = meas(case, rigid)
        add(f"rigid, 1140 N: {case.split('_')[1]} a_w decrease (%)", v, f">= {floor:g}", v is not None and v >= floor)
        if r:
            add(f"rigid, 1140 N: {case.split('_')[1]} force RMS (N)", r["force_rms_n"], "<= 1200", r["force_rms_n"] <= 1200)
            add(f"rigid, 1140 N: {case.split('_')[1]} 30 s peak force (N)", r["force_max_n"], "<= 8242",
                r["force_max_n"] <= 8242)
            add(f"rigid, 1140 N: {case.split('_')[1]} torque limits held", 1.0 if r["limits_held"] else 0.0, "held",
                r["limits_held"])
    v, r = meas("r1140_preview", rigid)
    if r and r.get("lq_preview_limit_pct"):
        add("rigid, 1140 N: preview / LQ preview limit", v / r["lq_preview_limit_pct"], ">= 0.9",
            v / r["lq_preview_limit_pct"] >= 0.9)
    v, r = meas("rl1500_preview", rigid)
    add("rigid, --budget l1500: preview a_w decrease (%)", v, ">= 42 (moonshot 45)", v is not None and v >= 42.0)
    v, r = meas("u1140_preview", uns)
    # at equal force: the P law the design computes at the preview's own force (a HIL P run holds its budget
    # only as well as the road estimate does on the unsprung plant: k_hat reads ~0.25 low, Kp 19 % high)
    vp = r["p_same_force_pct"] if r else None
    add("unsprung, 1140 N: preview (HIL) / P law at equal force (design's model)",
        None if v is None or not vp else v / vp, ">= 1.4", v is not None and vp and v / vp >= 1.4)
    if r and r.get("lq_preview_limit_pct"):
        add("unsprung, 1140 N: preview / LQ preview limit (unsprung)", v / r["lq_preview_limit_pct"], ">= 0.9",
            v / r["lq_preview_limit_pct"] >= 0.9)
    v, r = meas("ul1500_preview", uns)
    add("unsprung, --budget l1500: preview a_w decrease (%)", v, ">= 32 (moonshot 36)", v is not None and v >= 32.0)
    done = [r for r in rs if r.get("diff_pp") is not None]
    # a measured run without a prediction (the slew limit's fit failed) is a run the check cannot vouch for
    unpredicted = [r for r in rs if r.get("measured_pct") is not None and r.get("diff_pp") is None]
    worst = max(done, key=lambda r: abs(r["diff_pp"])) if done else None
    add(f"largest |measured - predicted| over {len(done)} runs (pp)" + (f", {worst['case']}/{worst['run']}" if worst else "")
        + (f"; {len(unpredicted)} measured runs have no prediction" if unpredicted else ""),
        abs(worst["diff_pp"]) if worst else None, f"<= {DIFF_MAX_PP:g}",
        worst is not None and abs(worst["diff_pp"]) <= DIFF_MAX_PP and not unpredicted)
    if unpredicted:  # a verdict even when no run has a number: those runs are unproven
        checks[-1]["met"] = False
    for case, run in (("rl1500_preview", rigid), ("ul1500_preview", uns)):
        v, r = meas(case, run)
        if r:
            add(f"{case}: 30 s peak force (N) / time above the continuous axle force (%)", r["force_max_n"],
                "<= 8242 / <= 5 %", r["force_max_n"] <= 8242.0 and r["frac_above_cont"] <= 0.05)
            checks[-1]["value_text"] = f"{r['force_max_n']:.0f} / {100 * r['frac_above_cont']:.2f} %"
    # the issue's list: at the design point and off it (other k, speeds, speed error) on the plant it was
    # designed for; a law on the other plant is only required not to be worse than passive
    own = [r for r in done if r["model"] == r["design_model"]]
    for key, label in (("diff_pp", "predicted"), ("diff_linear_pp", "predicted without the slew limit's model")):
        for sel, where in ((own, "on its design's plant"), ([r for r in own if r["law"] != "p"], "on its design's plant, designed laws (not p)")):
            sel = [r for r in sel if r.get(key) is not None]
            if sel:
                w = max(sel, key=lambda r: abs(r[key]))
                add(f"largest |measured - {label}| over {len(sel)} runs {where} ({w['case']}/{w['run']}, pp)",
                    abs(w[key]), f"<= {DIFF_MAX_PP:g}", abs(w[key]) <= DIFF_MAX_PP)
                if key == "diff_linear_pp":  # what the slew limit's model buys, shown; the prediction is judged
                    checks[-1]["met"] = None
    base, _ = meas("r1140_preview", rigid)
    sweep = [meas("r1140_preview", Run(speed_mps=s).name)[0] for s in _SPEEDS]
    if base and all(s is not None for s in sweep):
        add("rigid preview designed at 30 m/s: min over 15-40 m/s / design point", min(sweep) / base, ">= 0.8",
            min(sweep) / base >= 0.8)
    off = [r for r in rs if r.get("measured_pct") is not None and (r["speed_error"] or r["model"] != r["design_model"])]
    if off:
        w = min(off, key=lambda r: r["measured_pct"])
        add(f"worst a_w decrease with a +-5 % speed error or on the other plant ({w['case']}/{w['run']}, %)",
            w["measured_pct"], "> 0 (never worse than passive)", w["measured_pct"] > 0.0)
    steps = [r["step_us_p50"] for r in rs if r.get("step_us_p50") is not None and r["law"] == "preview"]
    if steps:
        # shown, not judged: the target is measured by `rideblend bench --only controller` (step_us_by_law);
        # a HIL run's histogram includes the bus shell and whatever else loads the machine
        add("preview step time p50 in HIL, worst run (us; the target is judged by `rideblend bench`)",
            max(steps), "<= 20 in `rideblend bench`", True)
        checks[-1]["met"] = None
    return checks


# --- the report (output) -----------------------------------------------------------------------

def _n(x, spec=".1f") -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _pct(frac) -> str:
    return "–" if frac is None else f"{100 * frac:.2f} %"


def plot_check(rs: list[dict], out_dir: Path, name: str) -> str | None:
    """Measured against predicted a_w decrease, one point per run, the +-1.5 pp band shaded."""
    pts = [r for r in rs if r.get("diff_pp") is not None]
    if not pts:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    lo = min(0.0, min(min(r["measured_pct"], r["predicted_pct"]) for r in pts)) - 2
    hi = max(max(r["measured_pct"], r["predicted_pct"]) for r in pts) + 2
    ax.fill_between([lo, hi], [lo - DIFF_MAX_PP, hi - DIFF_MAX_PP], [lo + DIFF_MAX_PP, hi + DIFF_MAX_PP],
                    color="tab:green", alpha=0.15, label=f"within {DIFF_MAX_PP:g} pp")
    ax.plot([lo, hi], [lo, hi], "k-", lw=0.8)
    marks = {"p": "o", "skyhook": "s", "filter": "^", "preview": "D"}
    for law, m in marks.items():
        for model, color in (("rigid", "tab:blue"), ("unsprung", "tab:orange")):
            sel = [r for r in pts if r["law"] == law and r["model"] == model]
            if sel:
                ax.plot([r["predicted_pct"] for r in sel], [r["measured_pct"] for r in sel], m, color=color,
                        ls="none", label=f"{law}, {model} plant")
    ax.set(xlim=(lo, hi), ylim=(lo, hi), xlabel="predicted a_w decrease (%)", ylabel="HIL-measured a_w decrease (%)",
           title="rideblend design -> hil: measured vs predicted")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return save(fig, out_dir, name)


def report_markdown(rs: list[dict], checks: list[dict], png: str | None, command: str, notes: str = "") -> str:
    lines = ["# Designed laws in HIL: measured against the design's prediction", "",
             f"Regenerate: `{command}` (runs `rideblend design` and `rideblend hil` for every case; results "
             "kept in the directory are reused, so a rerun only does what is missing).", "",
             "Each row: a calibration written by `rideblend design` (law, plant model it was designed for, budget) "
             "run by `rideblend hil --calibration` in lockstep over the embedded bus (30 s unless stated), "
             "on the plant, road k, speed and ESC speed error of the run. *predicted* is the HIL's own prediction "
             "for that run (the design's model and chain at the run's road, speed, speed error and the road scale "
             "the run applied); *designed* the design's number at its design point. Force: front-axle F_xf after "
             "the 2 s settling time; *limits held*: torque request <= 1500 N m, never above the peak axle force, "
             "no step beyond the rate limit; *rate-limited*: cycles whose torque step is at the rate limit. "
             "The prediction is in the run's own metric (W_k over the road band, as the time-domain filter weighs "
             "it) with the torque slew limit as its equivalent gain (`rideblend_analysis.rate_limit`: Booton's "
             "gain for a Gaussian step, fitted in the closed loop); *no slew model* is the same without it, "
             "*paper's metric, linear* the one-third-octave bands 0.5-80 Hz without it; *rate-limited, predicted* "
             "the model's share of cycles at the limit.", ""]
    if notes.strip():  # DIR/NOTES.md: how this DIR's results came to be, where not all by one command
        lines += ["## Notes on these results", "", notes.strip(), ""]
    if png:
        lines += [f"![measured vs predicted]({png})", ""]
    lines += ["## Numbers to reach (issue 9)", "", "| target | value | required | met |", "|---|---|---|---|"]
    for c in checks:
        met = "–" if c["met"] is None else ("yes" if c["met"] else "**no**")
        v = c["value"]
        vt = c.get("value_text") or (_n(v, '.3g') if v is not None and abs(v) < 10 else _n(v, '.1f'))
        lines.append(f"| {c['what']} | {vt} | "
                     f"{c['target']} | {met} |")
    lines += ["", "## Every run", "",
              "| design | budget | run on | k | v (m/s) | speed err | designed (%) | predicted (%) | measured (%) | "
              "diff (pp) | predicted, no slew model (%) | paper's metric, linear (%) | F RMS (N) | F RMS predicted (N) | "
              "F peak (N) | T max (N m) | limits held | rate-limited | rate-limited, predicted | LQ preview (%) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        head = (f"| {r['law']} ({r['design_model']}) | {r['budget'] if r['budget'] == 'l1500' else r['budget'] + ' N'} | "
                f"{r['model']} | {r['road_k']:g} | {r['speed_mps']:g} | {r['speed_error']:+.0%} | ")
        if r.get("measured_pct") is None:
            lines.append(head + f"{_n(r.get('design_predicted_pct'))} | – | not measured ({r['error']}) | – | – | – | – | "
                         f"– | – | – | – | – | – | {_n(r.get('lq_preview_limit_pct'))} |")
            continue
        lines.append(head + f"{_n(r['design_predicted_pct'])} | {_n(r['predicted_pct'], '.2f')} | "
                     f"{_n(r['measured_pct'], '.2f')} | {_n(r['diff_pp'], '+.2f')} | "
                     f"{_n(r.get('predicted_linear_pct'), '.2f')} | {_n(r.get('predicted_third_octave_pct'), '.2f')} | "
                     f"{_n(r['force_rms_n'], '.0f')} | {_n(r.get('predicted_force_rms_n'), '.0f')} | "
                     f"{_n(r['force_max_n'], '.0f')} | {_n(r['torque_cmd_max_nm'], '.0f')} | "
                     f"{'yes' if r['limits_held'] else '**no**'} | {_pct(r.get('frac_rate_limited'))} | "
                     f"{_pct(r.get('predicted_frac_rate_limited'))} | {_n(r.get('lq_preview_limit_pct'))} |")
    return "\n".join(lines) + "\n"


# --- the command -------------------------------------------------------------------------------

def run(args) -> int:
    """The ``--hil-check`` mode of ``rideblend design`` (its CLI checks ``--out`` and the flags)."""
    root = Path(args.hil_check)
    check_range("--hil-seconds", args.hil_seconds, 3.0, 3600.0, unit="s")
    cases = QUICK_CASES if args.quick else CASES
    root.mkdir(parents=True, exist_ok=True)
    prog = Progress(sum(1 + len(c.runs) for c in cases), "hil-check")
    for case in cases:
        run_case(root, case, quick=args.quick, hil_seconds=args.hil_seconds, progress=prog)
    prog.done()
    rs = rows(root, cases)
    checks = target_checks(rs)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    png = plot_check(rs, out.parent, out.with_suffix(".png").name)
    cmd = "rideblend design --hil-check DIR --out " + str(args.out) + (" --quick" if args.quick else "") + \
          (f" --hil-seconds {args.hil_seconds:g}" if args.hil_seconds != 30.0 else "")
    notes = (root / "NOTES.md").read_text() if (root / "NOTES.md").exists() else ""
    out.write_text(report_markdown(rs, checks, png, cmd, notes))
    (root / "hil_check.json").write_text(json.dumps({"rows": rs, "targets": checks}, indent=1) + "\n")
    failed = [r for r in rs if r["error"]]
    print(f"hil-check: {len(rs) - len(failed)} of {len(rs)} runs measured, {len(failed)} failed; report {out}")
    return 0


__all__ = ["CASES", "Case", "DIFF_MAX_PP", "QUICK_CASES", "Run", "plot_check", "report_markdown", "rows", "run",
           "run_case", "target_checks"]

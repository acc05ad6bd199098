"""`rideblend hil`: the whole system as separate processes on one CAN bus — the main job.

Starts the bus (unless one is configured), a recorder, the controller and the plant as separate
processes; runs the road twice on the same seed — controller passive (Kp = 0: open loop) and
active — records all traffic of each run to a candump ``-L`` log, stops everything cleanly (no
orphan process, even on Ctrl-C or when a child dies) and reports JSON, Markdown and PNG figures.

Default mode: **lockstep** — the plant advances one step per controller reply, so a run is
deterministic (same seed, same log) and faster than real time; ``--mode realtime`` paces the plant
on the wall clock, as a real vehicle would, to measure timing.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rideblend.options import OptionError
from rideblend_dbc.busconfig import configured_bus

log = logging.getLogger(__name__)

MODES = ("lockstep", "realtime")
GAIN_MODES = ("table", "budget", "fixed")
#: a_w is evaluated after this initial transient (s)
SETTLE_S = 2.0
#: an IMU frame older than this (s) when a torque request comes is taken as never answered
LATENCY_MATCH_MAX_S = 0.010
#: scheduling niceness of the recorder process (see run_phase)
RECORDER_NICE = 10
#: how long a child may take to come up (s) — Python start-up plus bus connection
STARTUP_TIMEOUT_S = 30.0


class HilError(RuntimeError):
    """A HIL run could not complete (a child died, timed out, or an option is invalid)."""


# --- process management --------------------------------------------------------------------

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def pick_cpus(spec: str) -> set[int] | None:
    """CPU set for the HIL children: "one" (default) -> the last CPU we may use; "all" -> no pinning;
    or a comma list like "1" or "0,1".

    Why one core: bus, plant, controller and recorder pass the loop along one after another (the
    plant waits for the controller, which waits for the plant), so a second core buys nothing, while
    every hand-over between cores costs a cross-core wake-up. Measured on this 2-core machine,
    lockstep ran at 5.6-5.9x real time on one core against 2.8-4.4x spread over two.
    """
    if spec == "all":
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if spec == "one":
        return {allowed[-1]}
    try:
        cpus = {int(x) for x in spec.split(",") if x.strip()}
    except ValueError:
        raise OptionError(f"--cpus: expected one, all or a list like 0,1, got {spec!r}") from None
    if not cpus or not cpus <= set(allowed):
        raise OptionError(f"--cpus: CPUs {sorted(cpus)} not all available (allowed {allowed})")
    return cpus


def _child_setup(nice: int, cpus: set[int] | None) -> None:  # in the child, before exec
    _die_with_parent()
    if nice:
        os.nice(nice)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus & os.sched_getaffinity(0) or os.sched_getaffinity(0))
        except OSError:
            pass


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    stdout_path: Path
    stderr_path: Path
    expected_exit: bool = False

    def text(self, which: str = "stderr") -> str:
        path = self.stderr_path if which == "stderr" else self.stdout_path
        try:
            return path.read_text(errors="replace")
        except OSError:
            return ""


class ProcessGroup(contextlib.AbstractContextManager):
    """Children that are always stopped: SIGTERM, then SIGKILL after a grace period.

    Children also get PR_SET_PDEATHSIG, so even a SIGKILL of the orchestrator leaves no orphan.
    """

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str], env: dict | None = None, nice: int = 0,
              cpus: set[int] | None = None) -> Child:
        out = self.workdir / f"{name}.stdout"
        err = self.workdir / f"{name}.stderr"
        log.info("starting %s: %s", name, " ".join(argv))
        proc = subprocess.Popen(
            argv, stdout=open(out, "wb"), stderr=open(err, "wb"), stdin=subprocess.DEVNULL,
            preexec_fn=lambda: _child_setup(nice, cpus), env=env,
        )
        child = Child(name, proc, out, err)
        self.children.append(child)
        return child

    def check(self) -> None:
        """Raise HilError if a child that should still run has exited."""
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and not c.expected_exit:
                tail = c.text().strip().splitlines()[-3:]
                raise HilError(f"{c.name} exited unexpectedly (code {rc}): {' | '.join(tail) or 'no output'}")

    def stop(self, child: Child, timeout_s: float = 5.0) -> int:
        child.expected_exit = True
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM for %.1f s: killing", child.name, timeout_s)
                child.proc.kill()
                child.proc.wait()
        return child.proc.returncode

    def stop_all(self) -> None:
        for c in reversed(self.children):
            self.stop(c)

    def __exit__(self, *exc) -> None:
        self.stop_all()


def rideblend_argv(*args: str) -> list[str]:
    """argv running a rideblend subcommand with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "rideblend.cli", *args]


def wait_for(predicate, timeout_s: float, group: ProcessGroup, what: str, poll_s: float = 0.02) -> None:
    t_end = time.monotonic() + timeout_s
    while not predicate():
        group.check()
        if time.monotonic() > t_end:
            raise HilError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


# --- configuration -------------------------------------------------------------------------


@dataclass
class HilConfig:
    road_k: float = 3.0
    speed_mps: float = 30.0
    seconds: float = 30.0
    seed: int = 1
    mode: str = "lockstep"
    gain_mode: str = "table"
    kp: float | None = None
    period_ms: float = 2.0
    model: str = "rigid"
    interface: str | None = None
    channel: str | None = None
    calibration: str | None = None
    plant_config: str | None = None
    out: Path | None = None
    json_path: Path | None = None
    log_dir: Path | None = None
    phases: tuple[str, ...] = ("open", "closed")
    progress: bool = True
    cpus: str = "one"
    cpu_set: set[int] | None = None
    extra_plant_args: list[str] = field(default_factory=list)
    extra_controller_args: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if not math.isfinite(self.road_k) or not 0.0 <= self.road_k <= 9.0:
            raise OptionError(f"--road-k: must be within 0..9, got {self.road_k!r}")
        if not math.isfinite(self.speed_mps) or not 0.0 < self.speed_mps <= 100.0:
            raise OptionError(f"--speed: must be within (0, 100] m/s, got {self.speed_mps!r}")
        if not math.isfinite(self.seconds) or not SETTLE_S + 1.0 <= self.seconds <= 3600.0:
            raise OptionError(f"--seconds: must be within {SETTLE_S + 1:g}..3600, got {self.seconds!r}")
        if self.seed < 0:
            raise OptionError(f"--seed: must be >= 0, got {self.seed!r}")
        if self.mode not in MODES:
            raise OptionError(f"--mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.gain_mode not in GAIN_MODES:
            raise OptionError(f"--gain-mode: must be one of {', '.join(GAIN_MODES)}, got {self.gain_mode!r}")
        if self.kp is not None and (not math.isfinite(self.kp) or self.kp < 0):
            raise OptionError(f"--kp: must be >= 0, got {self.kp!r}")
        if self.gain_mode == "fixed" and self.kp is None:
            raise OptionError("--kp: required with --gain-mode fixed")
        if not math.isfinite(self.period_ms) or not 1.0 <= self.period_ms <= 10.0:
            raise OptionError(f"--period-ms: must be within 1..10, got {self.period_ms!r}")
        self.cpu_set = pick_cpus(self.cpus)


# --- one phase -----------------------------------------------------------------------------


@dataclass
class PhaseResult:
    name: str
    log_path: Path
    record_path: Path
    plant_summary: dict
    wall_s: float
    controller_summary: dict = field(default_factory=dict)


def run_phase(cfg: HilConfig, phase: str, group: ProcessGroup, bus_args: list[str], workdir: Path, log_dir: Path) -> PhaseResult:
    log_path = log_dir / f"hil_{phase}.log"
    record_path = workdir / f"plant_{phase}.npz"
    ready = workdir / f"record_{phase}.ready"
    # The recorder only has to keep up on average (the bus queues 2^20 frames for it): a lower
    # priority keeps it off the loop's critical path on a 2-core machine.
    rec = group.start(f"record_{phase}", rideblend_argv("record", str(log_path), *bus_args, "--ready-file", str(ready)),
                      nice=RECORDER_NICE, cpus=cfg.cpu_set)
    wait_for(ready.exists, STARTUP_TIMEOUT_S, group, "the recorder to join the bus")

    ctrl_ready = workdir / f"controller_{phase}.ready"
    ctrl_args = ["controller", *bus_args, "--period-ms", f"{cfg.period_ms:g}", "--ready-file", str(ctrl_ready)]
    if phase == "open":
        ctrl_args += ["--gain-mode", "fixed", "--kp", "0"]  # passive: runs, sends zero torque
    else:
        ctrl_args += ["--gain-mode", cfg.gain_mode]
        if cfg.kp is not None:
            ctrl_args += ["--kp", f"{cfg.kp:g}"]
    if cfg.mode == "lockstep":
        ctrl_args.append("--lockstep")
    if cfg.calibration:
        ctrl_args += ["--calibration", cfg.calibration]
    ctrl = group.start(f"controller_{phase}", rideblend_argv(*ctrl_args, *cfg.extra_controller_args), cpus=cfg.cpu_set)
    wait_for(ctrl_ready.exists, STARTUP_TIMEOUT_S, group, "the controller to join the bus")

    plant_args = ["plant", *bus_args, "--road-k", f"{cfg.road_k:g}", "--speed", f"{cfg.speed_mps:g}",
                  "--seed", str(cfg.seed), "--seconds", f"{cfg.seconds:g}", "--mode", cfg.mode,
                  "--period-ms", f"{cfg.period_ms:g}", "--model", cfg.model, "--record", str(record_path), "--progress"]
    if cfg.plant_config:
        plant_args += ["--config", cfg.plant_config]
    t0 = time.monotonic()
    plant = group.start(f"plant_{phase}", rideblend_argv(*plant_args, *cfg.extra_plant_args), cpus=cfg.cpu_set)
    plant.expected_exit = True  # it ends by itself after --seconds
    last_shown = -1.0
    ctrl_stopped = False
    while plant.proc.poll() is None:
        group.check()
        sim_t, done = _last_progress(plant)
        if done and not ctrl_stopped:
            # The plant's loop is over (it is writing its record): stop the controller now, before
            # its lockstep guard starts stepping on its own — the log's tail stays reproducible.
            group.stop(ctrl)
            ctrl_stopped = True
        if cfg.progress and sim_t is not None and sim_t - last_shown >= 1.0:
            last_shown = sim_t
            wall = time.monotonic() - t0
            end = "" if sys.stderr.isatty() else "\n"  # a log file gets one line per update
            lead = "\r" if sys.stderr.isatty() else ""
            print(f"{lead}  {phase:6s} loop: {sim_t:6.1f} / {cfg.seconds:g} s simulated, {wall:5.1f} s wall", end=end,
                  file=sys.stderr, flush=True)
        time.sleep(0.02)
    wall_s = time.monotonic() - t0
    if cfg.progress and sys.stderr.isatty():
        print(file=sys.stderr)
    if plant.proc.returncode != 0:
        tail = plant.text().strip().splitlines()[-3:]
        raise HilError(f"plant exited with code {plant.proc.returncode}: {' | '.join(tail)}")
    if not ctrl_stopped:
        group.stop(ctrl)  # SIGTERM: the controller sends zero torque on its way out
    time.sleep(0.05)  # let the recorder take the controller's last frames
    group.stop(rec)
    summary = _last_json_line(plant.text("stdout"))
    return PhaseResult(phase, log_path, record_path, summary, wall_s, _last_json_line(ctrl.text("stdout")))


def _last_progress(child: Child) -> tuple[float | None, bool]:
    """(latest simulated time the plant reported, whether its loop has finished)."""
    try:
        with open(child.stderr_path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 400))
            tail = fh.read().decode(errors="replace")
    except OSError:
        return None, False
    for line in reversed(tail.splitlines()):
        if line.startswith("progress "):
            done = line.startswith("progress done")
            try:
                return float(line.split("t=", 1)[1].split()[0]), done
            except (IndexError, ValueError):
                return None, done
    return None, False


def _last_json_line(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return {}


# --- analysis of a run ---------------------------------------------------------------------


@dataclass
class LogStats:
    frames: int
    span_s: float
    bits_worst: int
    #: worst-case bits of the frames between the first and the last RB_IMU frame, and that span (s):
    #: the plant and the controller both on the bus
    bits_worst_imu_span: int
    imu_span_s: float
    tx_controller: int
    rx_controller: int
    torque_cmd_max_nm: float
    torque_actual_max_nm: float
    latency_us: list[float]
    step_us: list[float]
    step_us_max: float
    overruns: int
    lateness_us_max: float
    rejects: dict[str, int]
    kp_values: list[float]
    states: list[int]
    e2e_bad: int


def analyze_log(path: Path) -> LogStats:
    """Decode a candump log with the DBC and measure what the HIL report needs."""
    import can

    from rideblend_dbc.codec import Codec
    from rideblend.busload import frame_bits_worst

    codec = Codec()
    ids = dict(codec.frame_ids)
    controller_ids = {ids[n] for n in ids if n.startswith("RB_") and n != "RB_IMU"}
    tq_ids = {ids["RB_TorqueReq_F"], ids["RB_TorqueReq_R"]}
    inv_ids = {ids[n] for n in ids if n.startswith("INV_")}
    imu_id, status_id, timing_id = ids["RB_IMU"], ids["RB_Status"], ids["RB_DiagTiming"]
    rej_ids = {ids["RB_DiagRejects"], ids["RB_DiagRejects2"]}
    frames = bits = tx = rx = e2e_bad = 0
    t_first = t_last = None
    tq_max = act_max = 0.0
    pending_imu: collections.deque[float] = collections.deque()
    frame_bits: list[tuple[float, int]] = []
    imu_first = imu_last = None
    latency, step_us, kp_values, states = [], [], [], []
    step_max = late_max = 0.0
    overrun_samples: list[tuple[float, int]] = []
    rejects: dict[str, int] = {}
    for msg in can.LogReader(str(path)):
        frames += 1
        t = msg.timestamp
        t_first = t if t_first is None else t_first
        t_last = t
        fbits = frame_bits_worst(msg.dlc)
        bits += fbits
        frame_bits.append((t, fbits))
        fid = msg.arbitration_id
        if fid in controller_ids:
            tx += 1
        else:
            rx += 1
        d = codec.decode(fid, msg.data)
        if d.e2e_ok is False:
            e2e_bad += 1
        if not d.ok:
            continue
        sig = d.signals
        if fid == imu_id:
            pending_imu.append(t)
            imu_first = t if imu_first is None else imu_first
            imu_last = t
        elif fid in tq_ids:
            for name, v in sig.items():
                if name.endswith(("_Left", "_Right")) and not math.isnan(v):
                    tq_max = max(tq_max, abs(v))
            if fid == ids["RB_TorqueReq_F"]:
                # In order: the oldest unanswered IMU frame, unless it is older than an IMU
                # timeout (its reply never came: the controller dropped or missed it).
                while pending_imu and t - pending_imu[0] > LATENCY_MATCH_MAX_S:
                    pending_imu.popleft()
                if pending_imu:
                    latency.append((t - pending_imu.popleft()) * 1e6)
        elif fid in inv_ids:
            for name, v in sig.items():
                if name.endswith("_TqActual") and not math.isnan(v):
                    act_max = max(act_max, abs(v))
        elif fid == status_id:
            kp_values.append(sig["RB_Status_Kp"])
            states.append(int(sig["RB_Status_State"]))
        elif fid == timing_id:
            step_us.append(sig["RB_DiagTiming_StepTime"])
            step_max = max(step_max, sig["RB_DiagTiming_StepTimeMax"])
            late_max = max(late_max, sig["RB_DiagTiming_LatenessMax"])
            overrun_samples.append((t, int(sig["RB_DiagTiming_Overruns"])))
        elif fid in rej_ids:
            for name, v in sig.items():
                rejects[name.split("_", 2)[-1]] = int(v)
    # Deadline misses while the plant runs (first to last IMU frame): a controller that waits for
    # a plant still starting up is not missing the loop's deadlines.
    inside = [ov for t, ov in overrun_samples if imu_first is not None and imu_first <= t <= imu_last + 0.1]
    before = [ov for t, ov in overrun_samples if imu_first is not None and t < imu_first]
    if inside:
        base = before[-1] if before else inside[0]
        overruns = (inside[-1] - base) & 0xFFFF
    else:
        overruns = 0
    imu_bits = sum(b for t, b in frame_bits if imu_first is not None and imu_first <= t <= imu_last)
    imu_span = (imu_last - imu_first) if imu_first is not None else 0.0
    return LogStats(frames, (t_last - t_first) if frames else 0.0, bits, imu_bits, imu_span, tx, rx, tq_max, act_max, latency,
                    step_us, step_max, overruns, late_max, rejects, kp_values, states, e2e_bad)


def aw_of_record(record: dict, settle_s: float = SETTLE_S) -> tuple[float, float]:
    """(a_w, RMS) of the plant's true z_b_ddot after the settling time (physical, time domain)."""
    from plant_sim import iso2631

    t = record["t_s"]
    acc = record["zb_ddot_mps2"]
    fs = 1.0 / float(np.median(np.diff(t)))
    aw = iso2631.aw_from_time(acc, fs, discard_s=settle_s)
    rms = iso2631.rms(acc[t >= settle_s])
    return aw, rms


def _step_us(ctrl_summary: dict, st: "LogStats") -> dict:
    s = ctrl_summary.get("step_us")
    if isinstance(s, dict) and s.get("p50") is not None:
        return {"p50": s["p50"], "p99": s["p99"], "max": s["max"], "source": "controller, every cycle"}
    p = percentiles(st.step_us)
    if st.step_us:
        p["max"] = max(st.step_us_max, p["max"])
    p["source"] = "RB_DiagTiming samples (10 Hz)"
    return p


def percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def predicted_decrease(cfg: HilConfig, kp: float, latency_us: list[float]) -> dict:
    """The frequency-domain model with the same chain: IMU anti-alias filter, sampling, delays, motor lag."""
    from plant_sim import plant as plant_model
    from rideblend import study

    period_s = cfg.period_ms * 1e-3
    # The torque computed from the sample at boundary n acts over [n, n+1] (zero-order hold: T/2)
    # in lockstep, and in real time too when the reply reaches the plant before its next step;
    # a reply later than one period waits one more step.
    frac_late = float(np.mean(np.asarray(latency_us) > period_s * 1e6)) if (cfg.mode == "realtime" and latency_us) else 0.0
    delay_s = period_s / 2.0 + frac_late * period_s
    # The plant's own continuous model (rigid or unsprung, its pitch convention, its IMU filter),
    # closed through the loop delay and the motor lag.
    pcfg = plant_model.load_plant_config(cfg.plant_config, sim__model=cfg.model)
    pred = study.predicted_plant_decrease(pcfg, cfg.road_k, cfg.speed_mps, kp, delay_s, plant_model.road_band_hz(pcfg))
    pred.update(delay_s=delay_s, kp=kp, frac_replies_late=frac_late)
    return pred


def build_report(cfg: HilConfig, bus_desc: str, results: dict[str, PhaseResult]) -> tuple[dict, dict]:
    """The HIL JSON (issue contract) and the arrays the figures need."""
    from plant_sim.vehicle import load_vehicle_params
    from rideblend.study import axle_force_limits_n

    cont_n, peak_n = axle_force_limits_n(load_vehicle_params())
    data: dict = {}
    report: dict = {
        "road_k": cfg.road_k, "speed_mps": cfg.speed_mps, "seconds": cfg.seconds, "mode": cfg.mode, "bus": bus_desc,
        "gain_mode": cfg.gain_mode, "seed": cfg.seed, "model": cfg.model,
    }
    for name, res in results.items():
        rec = dict(np.load(res.record_path))
        stats = analyze_log(res.log_path)
        aw, rms = aw_of_record(rec)
        entry = {"aw_mps2": aw, "rms_mps2": rms, "wall_s": res.wall_s, "loop_wall_s": res.plant_summary.get("loop_wall_s"),
                 "log": str(res.log_path)}
        data[name] = {"record": rec, "stats": stats}
        key = "open_loop" if name == "open" else "closed_loop"
        if name == "closed":
            fxf = rec["force_front_n"][rec["t_s"] >= SETTLE_S]
            tq_act = np.abs(rec["torque_actual_nm"]).max() if "torque_actual_nm" in rec else 0.0
            entry.update({
                "force_front_rms_n": float(np.sqrt(np.mean(fxf**2))),
                "force_front_max_n": float(np.abs(fxf).max()),
                "torque_cmd_max_nm": stats.torque_cmd_max_nm,
                "torque_actual_max_nm": float(max(tq_act, stats.torque_actual_max_nm)),
                "frac_force_above_cont": float(np.mean(np.abs(fxf) > cont_n)),
                "frac_force_above_peak": float(np.mean(np.abs(fxf) > peak_n)),
                "kp_mean": float(np.mean(stats.kp_values)) if stats.kp_values else None,
                "states_seen": sorted(set(stats.states)),
            })
        report[key] = entry
    closed = data.get("closed")
    if "open_loop" in report and "closed_loop" in report:
        report["aw_decrease_pct"] = 100.0 * (1.0 - report["closed_loop"]["aw_mps2"] / report["open_loop"]["aw_mps2"])
    if closed is not None:
        st: LogStats = closed["stats"]
        n_settle = int(len(st.kp_values) * SETTLE_S / max(cfg.seconds, 1e-9))
        kp_used = cfg.kp if cfg.gain_mode == "fixed" else (float(np.mean(st.kp_values[n_settle:])) if st.kp_values[n_settle:] else 0.0)
        lat = percentiles(st.latency_us)
        pred = predicted_decrease(cfg, kp_used, st.latency_us)
        report["predicted_aw_decrease_pct"] = pred["aw_decrease_pct"]
        if "open_loop" in report:
            report["rms_change_pct"] = 100.0 * (report["closed_loop"]["rms_mps2"] / report["open_loop"]["rms_mps2"] - 1.0)
        report["predicted_rms_change_pct"] = pred.get("rms_change_pct")
        report["prediction"] = pred
        plant_sum = results["closed"].plant_summary
        rejected_ctrl = sum(st.rejects.values())
        rejected_plant = int(sum(plant_sum.get("rejected", {}).values())) if isinstance(plant_sum.get("rejected"), dict) else 0
        report["timing"] = {
            "period_ms": cfg.period_ms,
            "cycles": int(closed["record"]["t_s"].size),
            "deadline_misses": int(st.overruns),
            "latency_us": lat,
            # every cycle's step time, from the controller's own histogram (its exit summary);
            # the 10-Hz RB_DiagTiming frames only sample it
            "step_us": _step_us(results["closed"].controller_summary, st),
            "lateness_us_max": st.lateness_us_max,
            "plant_deadline_misses": plant_sum.get("deadline_misses"),
        }
        report["frames"] = {"tx": st.tx_controller, "rx": st.rx_controller, "rejected": rejected_ctrl + rejected_plant,
                            "rejected_by_controller": st.rejects, "rejected_by_inverters": plant_sum.get("rejected", {}),
                            "e2e_bad_in_log": st.e2e_bad}
        # Worst-case bits of the logged frames per second: of simulated time in lockstep (the wall
        # clock runs faster there), of the span between the first and last IMU frame in real time.
        if cfg.mode == "lockstep":
            report["bus_load_pct"] = 100.0 * st.bits_worst / (cfg.seconds * 500_000.0)
        else:  # while plant and controller both run: start-up and shutdown would dilute it
            report["bus_load_pct"] = 100.0 * st.bits_worst_imu_span / (max(st.imu_span_s, 1e-9) * 500_000.0)
        report["log"] = str(results["closed"].log_path)
        report["logs"] = {k: str(v.log_path) for k, v in results.items()}
    return report, data


# --- figures -------------------------------------------------------------------------------


def write_figures(out: Path, cfg: HilConfig, report: dict, data: dict) -> list[str]:
    from scipy import signal as sps

    from plant_sim.vehicle import load_vehicle_params
    from rideblend.plotting import force_limit_lines, pyplot, save
    from rideblend.study import axle_force_limits_n

    plt = pyplot()

    out.mkdir(parents=True, exist_ok=True)
    names = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, d in data.items():
        rec = d["record"]
        fs = 1.0 / float(np.median(np.diff(rec["t_s"])))
        sel = rec["t_s"] >= SETTLE_S
        f, pxx = sps.welch(rec["zb_ddot_mps2"][sel], fs, nperseg=min(4096, int(sel.sum())))
        ax.loglog(f[1:], pxx[1:], label=f"{'open loop (passive)' if name == 'open' else 'closed loop'}")
    ax.set(xlabel="frequency (Hz)", ylabel="PSD of z̈b ((m/s²)²/Hz)", title=f"HIL: body acceleration, k = {cfg.road_k:g}, {cfg.speed_mps:g} m/s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    names.append(save(fig, out, "hil_zb_psd.png"))
    if "closed" in data:
        rec = data["closed"]["record"]
        fig, ax = plt.subplots(figsize=(9, 4))
        ax.plot(rec["t_s"], rec["force_front_n"], lw=0.4, label="front axle force F_xf (actual torques)")
        force_limit_lines(ax, *axle_force_limits_n(load_vehicle_params()))
        ax.set(xlabel="time (s)", ylabel="N", title="HIL: front axle force against the L1500 limits")
        ax.legend(fontsize=8)
        names.append(save(fig, out, "hil_force_front.png"))
        lat = data["closed"]["stats"].latency_us
        fig, ax = plt.subplots(figsize=(7, 4))
        if lat:
            ax.hist(lat, bins=100, log=True)
        ax.set(xlabel="IMU frame -> torque request on the bus (µs)", ylabel="count", title=f"HIL latency ({cfg.mode})")
        names.append(save(fig, out, "hil_latency_hist.png"))
    return names


def _pct_text(p: dict | None) -> str:
    if not p or p.get("p50") is None:
        return "n/a"
    return f"p50 {p['p50']:.0f} / p99 {p['p99']:.0f} / max {p['max']:.0f}"


def report_markdown(report: dict, figures: list[str]) -> str:
    cl, ol = report.get("closed_loop", {}), report.get("open_loop", {})
    t = report.get("timing", {})
    fr = report.get("frames", {})
    lines = [
        "# rideblend HIL report", "",
        f"Road k = {report['road_k']:g}, {report['speed_mps']:g} m/s, {report['seconds']:g} s, seed {report['seed']}, "
        f"mode **{report['mode']}**, bus `{report['bus']}`, gain mode {report['gain_mode']}, model {report['model']}.", "",
        "| | open loop (passive) | closed loop |", "|---|---|---|",
        f"| a_w (m/s², ISO 2631-1 W_k, physical) | {ol.get('aw_mps2', float('nan')):.4f} | {cl.get('aw_mps2', float('nan')):.4f} |",
        f"| RMS z̈b (m/s², plant rate) | {ol.get('rms_mps2', float('nan')):.4f} | {cl.get('rms_mps2', float('nan')):.4f} |", "",
        f"a_w decrease **{report.get('aw_decrease_pct', float('nan')):.2f} %**; predicted by the frequency-domain model with the "
        f"same chain: {report.get('predicted_aw_decrease_pct', float('nan')):.2f} % (Kp {report.get('prediction', {}).get('kp', float('nan')):.1f}, "
        f"loop delay {1e3 * report.get('prediction', {}).get('delay_s', float('nan')):.2f} ms).", "",
        f"Front axle force: RMS {cl.get('force_front_rms_n', 0):.0f} N, max {cl.get('force_front_max_n', 0):.0f} N; "
        f"torque requests max {cl.get('torque_cmd_max_nm', 0):.1f} Nm, actual max {cl.get('torque_actual_max_nm', 0):.1f} Nm "
        "(L1500: 650 Nm continuous, 1500 Nm peak).", "",
        f"Timing: period {t.get('period_ms')} ms, {t.get('cycles')} cycles, {t.get('deadline_misses')} controller deadline "
        f"misses; IMU frame -> torque request on the bus {_pct_text(t.get('latency_us'))} µs; controller step "
        f"{_pct_text(t.get('step_us'))} µs.", "",
        f"Frames: {fr.get('tx')} sent by the controller, {fr.get('rx')} received, {fr.get('rejected')} rejected "
        f"(controller {fr.get('rejected_by_controller')}, inverters {fr.get('rejected_by_inverters')}); bus load "
        f"{report.get('bus_load_pct', float('nan')):.1f} % at 500 kbit/s (worst-case bit stuffing, per simulated second).", "",
        f"Log: `{report.get('log')}` (decode with `rideblend dump`, `cantools decode`).", "",
    ]
    lines += [f"![{n}]({n})" for n in figures]
    return "\n".join(lines) + "\n"


# --- orchestration -------------------------------------------------------------------------


def run_hil(cfg: HilConfig) -> dict:
    """Run the phases and return the report dict (also writes JSON/Markdown/figures if asked)."""
    cfg.validate()
    workdir = Path(tempfile.mkdtemp(prefix="rideblend-hil-"))
    log_dir = cfg.log_dir or (cfg.out if cfg.out else workdir)
    log_dir.mkdir(parents=True, exist_ok=True)
    interface, channel = cfg.interface, cfg.channel
    if interface is None and channel is None:
        interface, channel = configured_bus()
    with ProcessGroup(workdir) as group:
        if interface is None:
            bus = group.start("bus", rideblend_argv("bus", "--port", "0"), cpus=cfg.cpu_set)
            wait_for(lambda: "channel" in bus.text("stdout"), STARTUP_TIMEOUT_S, group, "the bus broker")
            line = next(ln for ln in bus.text("stdout").splitlines() if "channel" in ln)
            interface, channel = "rideblend", line.split("channel", 1)[1].split()[0]
        bus_args = ["--interface", interface] + (["--channel", channel] if channel else [])
        bus_desc = f"{interface}:{channel}" if channel else interface
        results = {}
        for phase in cfg.phases:
            results[phase] = run_phase(cfg, phase, group, bus_args, workdir, log_dir)
    report, data = build_report(cfg, bus_desc, results)
    if cfg.json_path:
        cfg.json_path.parent.mkdir(parents=True, exist_ok=True)
        cfg.json_path.write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    if cfg.out:
        figures = write_figures(cfg.out, cfg, report, data)
        (cfg.out / "report.md").write_text(report_markdown(report, figures))
        (cfg.out / "hil.json").write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    return report


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def config_from_args(args: argparse.Namespace) -> HilConfig:
    return HilConfig(
        road_k=args.road_k, speed_mps=args.speed, seconds=args.seconds, seed=args.seed, mode=args.mode,
        gain_mode=args.gain_mode, kp=args.kp, period_ms=args.period_ms, model=args.model,
        interface=args.interface, channel=args.channel, calibration=args.calibration, plant_config=args.plant_config,
        out=Path(args.out) if args.out else None, json_path=Path(args.json) if args.json else None,
        log_dir=Path(args.log_dir) if args.log_dir else None, progress=not args.quiet, cpus=args.cpus,
    )


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.out is None and args.json is None:
        cfg.out = Path("hil_out")
    report = run_hil(cfg)
    cl = report.get("closed_loop", {})
    print(f"a_w open {report['open_loop']['aw_mps2']:.4f} -> closed {cl.get('aw_mps2', float('nan')):.4f} m/s^2: "
          f"decrease {report.get('aw_decrease_pct', float('nan')):.2f} % (predicted {report.get('predicted_aw_decrease_pct', float('nan')):.2f} %)")
    t = report.get("timing", {})
    print(f"latency {_pct_text(t.get('latency_us'))} us; deadline misses {t.get('deadline_misses')}; "
          f"torque cmd max {cl.get('torque_cmd_max_nm', 0):.1f} Nm; bus load {report.get('bus_load_pct', 0):.1f} %")
    print(f"log {report.get('log')}" + (f"; report {cfg.out / 'report.md'}" if cfg.out else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="run bus, plant and controller as processes: open vs closed loop (the main job)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--road-k", type=float, default=3.0, help="ISO 8608 class index k of the road (default 3)")
    p.add_argument("--speed", type=float, default=30.0, help="vehicle speed, m/s (default 30)")
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per run (default 30)")
    p.add_argument("--seed", type=int, default=1, help="road seed, the same for both runs (default 1)")
    p.add_argument("--mode", default="lockstep", help="lockstep (default: deterministic, faster than real time) or realtime")
    p.add_argument("--gain-mode", default="table", help="table (default), budget or fixed")
    p.add_argument("--kp", type=float, help="gain for --gain-mode fixed, kg (N per m/s^2)")
    p.add_argument("--period-ms", type=float, default=2.0, help="control and plant period, ms (default 2)")
    p.add_argument("--model", default="rigid", choices=("rigid", "unsprung"), help="plant body model (default rigid, as the paper)")
    p.add_argument("-i", "--interface", help="python-can interface (default: python-can's configuration, else the embedded bus)")
    p.add_argument("-c", "--channel", help="python-can channel")
    p.add_argument("--calibration", metavar="FILE", help="controller calibration TOML")
    p.add_argument("--plant-config", metavar="FILE", help="plant TOML")
    p.add_argument("--out", metavar="DIR", help="report.md, figures and logs (default ./hil_out when no --json)")
    p.add_argument("--json", metavar="FILE", help="write the report JSON here")
    p.add_argument("--log-dir", metavar="DIR", help="where the candump logs go (default --out)")
    p.add_argument("--cpus", default="one", help="CPUs for the child processes: one (default: all on one core, "
                                                "fastest for a loop that hands over from process to process), all, or a list like 0,1")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=_run)


# --- benchmarks ----------------------------------------------------------------------------


def bench_hil(quick: bool) -> dict:
    """Real time at 500 Hz on the embedded bus, and lockstep speed over the bus."""
    seconds_rt = 10.0 if quick else 60.0
    cfg = HilConfig(road_k=3, seconds=seconds_rt, mode="realtime", gain_mode="fixed", kp=300.0, phases=("closed",), progress=False)
    rt = run_hil(cfg)
    timing = rt["timing"]
    cycles = max(1, int(timing["cycles"]))
    seconds_ls = 10.0 if quick else 30.0
    cfg_ls = HilConfig(road_k=3, seconds=seconds_ls, mode="lockstep", gain_mode="fixed", kp=300.0, phases=("closed",), progress=False)
    ls = run_hil(cfg_ls)
    return {
        "hil_realtime": {
            "latency_us": timing["latency_us"],
            # the controller's missed deadlines (cycles late by more than a period)...
            "deadline_miss_pct": 100.0 * timing["deadline_misses"] / cycles,
            # ...and the plant's (its real-time pacing on the same machine)
            "plant_deadline_miss_pct": 100.0 * (timing.get("plant_deadline_misses") or 0) / cycles,
            "step_us": timing["step_us"],
            "seconds": seconds_rt,
        },
        # the plant's own loop time: process start-up (imports, road synthesis) is not the loop's speed
        "lockstep_speedup": seconds_ls / (ls["closed_loop"].get("loop_wall_s") or ls["closed_loop"]["wall_s"]),
    }

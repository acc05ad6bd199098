"""One phase of a HIL run: a recorder, the controller and the plant as processes on the bus.

:func:`run_phase` runs one (the controller passive or active) from start to a clean stop and
returns its :class:`PhaseResult`; :func:`rideblend.hil.run.run_hil` runs them all.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rideblend.hil.config import HilConfig
from rideblend.hil.processes import STARTUP_TIMEOUT_S, Child, HilError, ProcessGroup, rideblend_argv, wait_for

#: scheduling niceness of the recorder process (see run_phase)
RECORDER_NICE = 10


@dataclass
class PhaseResult:
    """One phase's outputs: its log, the plant's ground-truth record and both summaries."""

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

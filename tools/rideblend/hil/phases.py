"""One phase of a HIL run: a recorder, the controller and the plant as processes on the bus.

:func:`run_phase` runs one (the controller passive or active) from start to a clean stop and
returns its :class:`PhaseResult`; :func:`rideblend.hil.run.run_hil` runs them all. While it runs,
:class:`PeerWatch` (pure: times are passed in) decides from the plant's progress lines and the
recorder's log whether the processes reach each other: a bus that does not cross processes, a
controller that never answers or a loop that stalls ends the phase with a HilError within
seconds instead of a run that crawls forever.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rideblend.hil.config import HilConfig
from rideblend.hil.processes import (STARTUP_TIMEOUT_S, Child, HilError, ProcessGroup, cpus_beside, renice_below_us,
                                     rideblend_argv, wait_for)
from rideblend_dbc.codec import default_codec

#: scheduling niceness of the recorder process (see run_phase)
RECORDER_NICE = 10
#: The recorder reads the bus every this many ms (``record --batch-ms``): it never wakes for a frame of
#: the loop. The parent's log tail (PeerWatch) sees the traffic that much later, far inside its bounds.
RECORDER_BATCH_MS = 10.0
#: How long the recorder may take to write what the bus still queues for it after SIGTERM (s). A
#: niced recorder beside two busy processes lags by seconds of traffic (it needed over 5 s here,
#: the group's default grace, and was killed mid-log); past this the phase fails rather than keep
#: a cut log.
RECORDER_DRAIN_S = 60.0
#: From the plant's first step, the recorder's log must hold a plant frame (RB_IMU) and the
#: controller's answer (RB_TorqueReq_F) within this time (s). Measured here from the first
#: progress line to both frames in the log (PhaseResult.answer_delay_s, the report's
#: peer_answer_s): 0.04-0.2 s with two CPU-bound processes beside the run at load average 5 (the
#: recorder flushes every 0.2 s); tests/test_hil_runs_live.py requires less than half of it. 5 s
#: is a few seconds for a user and over 10x the worst seen.
PEER_TIMEOUT_S = 5.0
#: The plant prints a progress line every 0.5 s of simulated time; none for this long (s, wall)
#: means the loop is stuck (a working loop takes 0.1 s (lockstep) to 0.5 s (realtime)).
STALL_TIMEOUT_S = 10.0
#: The plant's lockstep timeout in a HIL run (s, wall): twice PEER_TIMEOUT_S, so a peer that never
#: answers is diagnosed by the watch first; a controller that stalls mid-run ends the run after it.
LOCKSTEP_PEER_TIMEOUT_S = 2 * PEER_TIMEOUT_S


@dataclass
class PhaseResult:
    """One phase's outputs: its log, the plant's ground-truth record and both summaries."""

    name: str
    log_path: Path
    record_path: Path
    plant_summary: dict
    wall_s: float
    controller_summary: dict = field(default_factory=dict)
    #: from the plant's first step to its first frame and the controller's answer in the log (s)
    answer_delay_s: float | None = None


@dataclass
class PeerWatch:
    """Whether a phase's processes reach each other, decided from what the parent sees (pure).

    Feed it the plant's progress (:meth:`progress`) and which frames the recorder's log holds
    (:meth:`frames`); :meth:`problem` says what is wrong at ``now_s`` (monotonic seconds), or None.
    """

    started_s: float  # when the plant process was started
    bus: str = ""
    startup_timeout_s: float = STARTUP_TIMEOUT_S
    peer_timeout_s: float = PEER_TIMEOUT_S
    stall_timeout_s: float = STALL_TIMEOUT_S
    loop_started_s: float | None = None
    last_progress_s: float | None = None
    sim_t_s: float | None = None
    seen_plant: bool = False
    seen_controller: bool = False
    answered_s: float | None = None  # when both were first seen
    done: bool = False

    def progress(self, sim_t_s: float | None, done: bool, now_s: float) -> None:
        if done:
            self.done = True
        if sim_t_s is None or sim_t_s == self.sim_t_s:
            return
        if self.loop_started_s is None:
            self.loop_started_s = now_s
        self.sim_t_s, self.last_progress_s = sim_t_s, now_s

    def frames(self, plant: bool, controller: bool, now_s: float) -> None:
        self.seen_plant |= plant
        self.seen_controller |= controller
        if self.answered and self.answered_s is None:
            self.answered_s = now_s

    @property
    def answer_delay_s(self) -> float | None:
        """From the plant's first step to both frames in the log (s), once seen: the margin's measure."""
        if self.answered_s is None or self.loop_started_s is None:
            return None
        return max(0.0, self.answered_s - self.loop_started_s)  # frames may be read before the progress line

    @property
    def answered(self) -> bool:
        return self.seen_plant and self.seen_controller

    def problem(self, now_s: float) -> str | None:
        if self.done:
            return None
        if self.loop_started_s is None:
            if now_s - self.started_s > self.startup_timeout_s:
                return f"the plant did not start its loop within {self.startup_timeout_s:g} s"
            return None
        if not self.answered and now_s - self.loop_started_s > self.peer_timeout_s:
            if not self.seen_plant:
                return (f"no frame of the plant reached the recorder within {self.peer_timeout_s:g} s of its first step: "
                        f"the bus {self.bus} does not carry frames between processes")
            return (f"the controller did not answer the plant within {self.peer_timeout_s:g} s of its first step "
                    f"(no RB_TorqueReq_F on the bus {self.bus})")
        if now_s - self.last_progress_s > self.stall_timeout_s:
            return (f"the plant's loop made no progress for {self.stall_timeout_s:g} s (simulated time stuck at "
                    f"{self.sim_t_s:.3f} s): a peer stalled")
        return None


class LogTail:
    """Reads what the recorder appended to its log since the last call and tells which frames came."""

    def __init__(self, path: Path) -> None:
        ids = dict(default_codec().frame_ids)
        self.path = path
        self.offset = 0
        self.plant_id = f" {ids['RB_IMU']:03X}#"
        self.controller_id = f" {ids['RB_TorqueReq_F']:03X}#"

    def read(self) -> tuple[bool, bool]:
        """(a plant frame came, a controller frame came) in the complete lines appended since last time."""
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                chunk = fh.read()
        except OSError:
            return False, False
        end = chunk.rfind(b"\n") + 1  # a line the recorder is still writing waits for the next call
        self.offset += end
        text = chunk[:end].decode(errors="replace")
        return self.plant_id in text, self.controller_id in text


def run_phase(cfg: HilConfig, phase: str, group: ProcessGroup, bus_args: list[str], workdir: Path, log_dir: Path,
              bus_desc: str = "") -> PhaseResult:
    log_path = log_dir / f"hil_{phase}.log"
    record_path = workdir / f"plant_{phase}.npz"
    ready = workdir / f"record_{phase}.ready"
    rec = group.start(f"record_{phase}", rideblend_argv("record", str(log_path), *bus_args, "--ready-file", str(ready),
                                                        "--batch-ms", f"{RECORDER_BATCH_MS:g}"),
                      cpus=cpus_beside(cfg.cpu_set))
    wait_for(ready.exists, STARTUP_TIMEOUT_S, group, "the recorder to join the bus")
    # The recorder only has to keep up on average (the bus queues 2^20 frames for it): a lower
    # priority keeps it off the loop's critical path on a 2-core machine. Only once it is on the
    # bus: niced from the start, its Python start-up beside two busy processes took over 30 s.
    renice_below_us(rec.proc.pid, RECORDER_NICE)  # relative to ours

    ctrl_ready = workdir / f"controller_{phase}.ready"
    ctrl_args = ["controller", *bus_args, "--period-ms", f"{cfg.period_ms:g}", "--ready-file", str(ctrl_ready)]
    if phase == "open":
        ctrl_args += ["--law", "p", "--gain-mode", "fixed", "--kp", "0"]  # passive: runs, sends zero torque
    else:
        if cfg.gain_mode is not None:
            ctrl_args += ["--gain-mode", cfg.gain_mode]
        if cfg.law is not None:
            ctrl_args += ["--law", cfg.law]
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
    if cfg.mode == "lockstep":
        # the plant's own peer timeout after the parent's watch, which can tell a bus that carries
        # nothing between processes from a dead controller (the plant would blame the controller)
        plant_args += ["--lockstep-timeout-ms", f"{LOCKSTEP_PEER_TIMEOUT_S * 1e3:g}"]
    if cfg.plant_config:
        plant_args += ["--plant-config", cfg.plant_config]
    t0 = time.monotonic()
    plant = group.start(f"plant_{phase}", rideblend_argv(*plant_args, *cfg.extra_plant_args), cpus=cfg.cpu_set)
    plant.expected_exit = True  # it ends by itself after --seconds
    watch = PeerWatch(started_s=t0, bus=bus_desc or " ".join(bus_args))
    tail = LogTail(log_path)
    last_shown = -1.0
    ctrl_stopped = False
    while plant.proc.poll() is None:
        group.check()
        sim_t, done = _last_progress(plant)
        now = time.monotonic()
        watch.progress(sim_t, done, now)
        if not watch.answered:
            watch.frames(*tail.read(), now)
        problem = watch.problem(now)
        if problem is not None:
            raise HilError(f"{phase} phase: {problem}")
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
    # It writes what the bus still queues for it before it exits: back at full priority where the
    # OS lets us (root or RLIMIT_NICE), and given the time; killed, its log would be cut short.
    renice_below_us(rec.proc.pid, 0)  # back to ours
    rc = group.stop(rec, timeout_s=RECORDER_DRAIN_S)
    if rc != 0:
        raise HilError(f"{phase} phase: the recorder did not finish its log (exit code {rc} after SIGTERM, "
                       f"{RECORDER_DRAIN_S:g} s allowed): the log would be incomplete")
    summary = _last_json_line(plant.text("stdout"))
    short = plant_fell_short(summary, cfg.seconds, cfg.period_ms)
    if short is not None:
        raise HilError(f"{phase} phase: {short}")
    return PhaseResult(phase, log_path, record_path, summary, wall_s, _last_json_line(ctrl.text("stdout")),
                       watch.answer_delay_s)


def plant_fell_short(summary: dict, seconds: float, period_ms: float) -> str | None:
    """What is wrong with a plant that exited 0 without its whole road (stopped from outside: a
    SIGTERM or SIGINT to it alone ends its loop early, cleanly), or None if it ran every step."""
    steps = summary.get("steps")
    expected = int(round(seconds * 1e3 / period_ms))
    if not isinstance(steps, int):
        return "the plant exited without its summary line"
    if steps < expected:
        return (f"the plant stopped after {steps} of {expected} steps ({summary.get('sim_time_s', float('nan')):.3f} of "
                f"{seconds:g} s simulated): it was stopped from outside")
    return None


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

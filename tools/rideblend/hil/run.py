"""A whole HIL run: the bus (unless one is configured), then the phases, then the report.

:func:`run_hil` starts the embedded bus when python-can's configuration names none, runs the phases
(controller passive, then active, on the same road: :func:`rideblend.hil.phases.run_phase`) with
every child stopped on the way out, and writes the JSON, Markdown and figures it was asked for.
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

from rideblend.hil.config import HilConfig
from rideblend.hil.figures import write_figures
from rideblend.hil.phases import run_phase
from rideblend.hil.processes import STARTUP_TIMEOUT_S, ProcessGroup, rideblend_argv, wait_for
from rideblend.hil.report import build_report, json_default, report_markdown
from rideblend_dbc.busconfig import configured_bus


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
        cfg.json_path.write_text(json.dumps(report, indent=2, default=json_default) + "\n")
    if cfg.out:
        figures = write_figures(cfg.out, cfg, report, data)
        (cfg.out / "report.md").write_text(report_markdown(report, figures))
        (cfg.out / "hil.json").write_text(json.dumps(report, indent=2, default=json_default) + "\n")
    return report

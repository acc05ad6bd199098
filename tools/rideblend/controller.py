"""`rideblend controller`: run the ride-blend controller firmware on a CAN bus.

The bus is ``can.Bus(interface=--interface, channel=--channel)``; when they are not given
python-can's own configuration applies (CAN_INTERFACE / CAN_CHANNEL environment, config
file), so nothing here knows which bus it is. On exit (end of --duration, Ctrl-C, SIGTERM or
an error) the runner sends zero torque with Enable = 0.

Also the "controller" bench section (:func:`step_bench`): step time of the pure core over a
synthetic body-acceleration sequence, and the peak RSS of a real controller process.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    from firmware_py.runner import DEFAULT_TRIGGER, TRIGGERS
    from rideblend.options import add_bus_args
    from rideblend_dbc.enums import GAIN_MODES

    p = sub.add_parser("controller", help="run the ride-blend controller on a CAN bus")
    add_bus_args(p)
    p.add_argument("--gain-mode", choices=GAIN_MODES,
                   help="how Kp is scheduled (default: the calibration's gain.mode)")
    p.add_argument("--kp", type=float, metavar="KG",
                   help="Kp in kg = N/(m/s^2): the gain in fixed mode, the start gain otherwise")
    p.add_argument("--period-ms", type=float, metavar="P", help="control period, 1-10 ms (default 2)")
    p.add_argument("--calibration", metavar="FILE", help="calibration TOML (default: the packaged one)")
    p.add_argument("--trigger", choices=TRIGGERS, default=DEFAULT_TRIGGER,
                   help=f"imu: a cycle per RB_IMU frame with a 1.5-period timer watchdog (least latency); "
                        f"timer: free-running absolute deadlines (default {DEFAULT_TRIGGER})")
    p.add_argument("--lockstep", action="store_true",
                   help="one step per received RB_IMU frame (plant-paced, deterministic HIL)")
    p.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    p.add_argument("--ready-file", metavar="FILE",
                   help="create FILE once the controller is on the bus (for tools that start it)")
    p.set_defaults(func=run)


def load_for_args(args: argparse.Namespace):
    """Calibration with the CLI overrides applied (CalibrationError names the bad value)."""
    from firmware_py.calibration import PERIOD_MS_MAX, PERIOD_MS_MIN, load_calibration
    from rideblend.options import OptionError, check_range

    if args.period_ms is not None:
        check_range("--period-ms", args.period_ms, PERIOD_MS_MIN, PERIOD_MS_MAX, unit="ms")
    if args.kp is not None:
        check_range("--kp", args.kp, 0.0)
    if args.gain_mode == "fixed" and args.kp is None:
        raise OptionError("--gain-mode fixed needs --kp")
    cal = load_calibration(args.calibration)
    return cal.with_overrides(period_ms=args.period_ms, gain_mode=args.gain_mode, kp_initial=args.kp)


def run(args: argparse.Namespace) -> int:
    from firmware_py.runner import Runner
    from rideblend_dbc.busconfig import open_bus

    cal = load_for_args(args)
    bus = open_bus(args.interface, args.channel)
    try:
        with Runner(bus, cal, lockstep=args.lockstep, trigger=args.trigger) as runner:
            previous = signal.getsignal(signal.SIGTERM)
            signal.signal(signal.SIGTERM, lambda *_: runner.stop())
            try:
                if args.ready_file:
                    Path(args.ready_file).write_text(f"{os.getpid()}\n")
                log.info("controller: %s ms, gain mode %s, %s", cal.control.period_ms, cal.gain.mode,
                         "lockstep" if args.lockstep else f"{args.trigger}-triggered")
                snap = runner.run(duration_s=args.duration)
            finally:
                signal.signal(signal.SIGTERM, previous)
    finally:
        bus.shutdown()
    print(json.dumps(snap, sort_keys=True))
    return 0


# ----------------------------------------------------------------------------------- bench

def _synthetic_zb(n: int, period_s: float, seed: int = 1) -> list[float]:
    """Body acceleration (m/s^2) like a C-class road at 30 m/s: body mode, wheel band, noise."""
    rng = random.Random(seed)
    comps = [(0.35, 1.3), (0.2, 2.1), (0.15, 6.0), (0.1, 11.0), (0.05, 17.0)]
    phases = [rng.uniform(0, 2 * math.pi) for _ in comps]
    out = []
    for i in range(n):
        t = i * period_s
        x = sum(a * math.sin(2 * math.pi * f * t + p) for (a, f), p in zip(comps, phases))
        out.append(round((x + rng.gauss(0.0, 0.02)) / 0.002) * 0.002)  # DBC quantisation
    return out


def _step_times_us(quick: bool) -> list[float]:
    from firmware_py import core
    from firmware_py.calibration import load_calibration

    cal = load_calibration()
    state = core.make_state(cal)
    inp = core.Inputs()
    period_ns = int(cal.control.period_ms * 1e6)
    n = 5_000 if quick else 30_000
    zb = _synthetic_zb(n, cal.control.period_s)
    times = []
    clock = time.perf_counter_ns
    for i in range(n):
        inp.clear()
        inp.imu_new = True
        inp.imu_counter = i & 15
        inp.imu_zb_ddot_mps2 = zb[i]
        if i % 5 == 0:
            inp.speed_new = True
            inp.speed_counter = (i // 5) & 15
            inp.speed_mps = 30.0
        if i % 10 == 0:
            for j in range(4):
                inp.inv_new[j] = True
                inp.inv_counter[j] = (i // 10) & 15
                inp.inv_state[j] = 2
                inp.inv_tq_avail_nm[j] = 1500.0
        t0 = clock()
        core.step(state, inp, i * period_ns)
        times.append((clock() - t0) / 1e3)
    warm = n // 10  # the first cycles arm the controller and fill caches
    return times[warm:]


def _controller_peak_rss_mb(duration_s: float) -> float:
    """Peak RSS (MB) of `rideblend controller --duration S` on an in-process virtual bus."""
    cmd = [sys.executable, "-m", "rideblend.cli", "controller", "--interface", "virtual",
           "--channel", "rideblend_bench_rss", "--duration", str(duration_s)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # wait4 gives this child's own rusage (RUSAGE_CHILDREN would mix in every earlier child)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.returncode != 0:
        raise RuntimeError(f"controller exited with {proc.returncode}: {err.strip()[-300:]}")
    return usage.ru_maxrss / 1024.0  # Linux: ru_maxrss in KiB


def step_bench(quick: bool) -> dict:
    """Bench section "controller": step time percentiles (us) and controller peak RSS (MB)."""
    t = sorted(_step_times_us(quick))

    def pct(p: float) -> float:
        return round(t[min(len(t) - 1, int(p / 100.0 * len(t)))], 2)

    return {
        "step_us": {"p50": pct(50), "p99": pct(99), "max": round(t[-1], 2), "n": len(t),
                    "targets": {"p50": 20.0, "p99": 50.0}},
        "controller_peak_rss_mb": round(_controller_peak_rss_mb(1.5 if quick else 3.0), 1),
    }

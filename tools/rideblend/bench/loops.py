"""The benchmark sections of the loops: analysis, codec, controller step, plant step, SIL, HIL.

Each section is ``(quick: bool) -> dict`` (see :data:`rideblend.bench.SECTIONS`); the bus's own
round-trip benchmark is :mod:`rideblend.bench.bus`. Percentiles follow the one rule of
:func:`rideblend_dbc.timing.percentiles` (nearest rank).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import select
import statistics
import subprocess
import sys
import time
import timeit

import numpy as np

import rideblend_native
from firmware_py import core
from firmware_py.calibration import LAW_SOS_MAX, load_calibration
from plant_sim.body import make_road
from plant_sim.config import load_plant_config
from plant_sim.plant import Plant
from plant_sim.vehicle import load_vehicle_params
from rideblend.hil import HilConfig, run_hil
from rideblend_analysis import study
from rideblend_analysis.sil import run_sil
from rideblend_dbc.codec import Codec, default_codec
from rideblend_dbc.e2e import COUNTER_MODULO
from rideblend_dbc.enums import LAW_NAMES, ImuStatus, InverterState
from rideblend_dbc.hardware import motor
from rideblend_dbc.timing import percentiles


def analyze_bench(quick: bool) -> dict:
    """Section "analyze": compute time of Tables 3-8 (three roads x six gains, a_w and RMS, frequency domain only)."""
    p = load_vehicle_params()
    grids = study.Grids.default()
    runs = []
    for _ in range(5 if quick else 15):
        t0 = time.perf_counter()
        for k in (3, 4, 5):
            study.road_study(p, k, study.paper_kps(k), grids=grids, with_time=False)
        runs.append(time.perf_counter() - t0)
    n_lines = len(grids.aw_f_hz) + len(grids.rms_f_hz)
    return {"analyze_tables_s": statistics.median(runs), "analyze_frequency_lines": n_lines}


def codec_bench(quick: bool) -> dict:
    """Section "codec": codec encode/decode cost per frame, median over repeats, us."""
    codec = Codec()
    torque = {"RB_TorqueReq_F_Enable": 1, "RB_TorqueReq_F_Left": 812.3, "RB_TorqueReq_F_Right": -812.3}
    imu = {"RB_IMU_Status": ImuStatus.OK, "RB_IMU_ZbDdot": -1.234, "RB_IMU_PitchRate": 0.0567}
    imu_frame = codec.encode("RB_IMU", imu)
    inv_frame = codec.encode("INV_FL_Status", {"INV_FL_Status_State": InverterState.RUNNING,
                                               "INV_FL_Status_TqActual": 800.0,
                                               "INV_FL_Status_TqAvail": motor().peak_torque_nm,
                                               "INV_FL_Status_Temp": 60, "INV_FL_Status_Faults": 0})
    ids = codec.frame_ids
    unknown_id = max(ids.values()) + 1  # no frame of the DBC
    number, repeat = (500, 5) if quick else (5000, 15)
    cases = {
        "encode_torque_req_us": lambda: codec.encode("RB_TorqueReq_F", torque),
        "encode_imu_us": lambda: codec.encode("RB_IMU", imu),
        "decode_imu_us": lambda: codec.decode(ids["RB_IMU"], imu_frame),
        "decode_inv_status_us": lambda: codec.decode(ids["INV_FL_Status"], inv_frame),
        "decode_unknown_id_us": lambda: codec.decode(unknown_id, imu_frame),
    }
    result: dict[str, float] = {}
    for key, fn in cases.items():
        runs = [t / number * 1e6 for t in timeit.repeat(fn, number=number, repeat=repeat)]
        result[key] = round(statistics.median(runs), 3)
        result[key.replace("_us", "_p90_us")] = round(percentiles(runs, (90.0,))["p90"], 3)
    # a 2 ms control cycle handles about 4 frames: 2 received (IMU, speed/status), 2 sent (torque F/R)
    result["cycle_4_frames_us"] = round(2 * result["decode_imu_us"] + 2 * result["encode_torque_req_us"], 3)
    return {"codec": result}


def _synthetic_zb(n: int, period_s: float, seed: int = 1) -> list[float]:
    """Body acceleration (m/s^2) like a C-class road at 30 m/s: body mode, wheel band, noise."""
    lsb = default_codec().signal("RB_IMU_ZbDdot").scale  # quantised as on the bus
    rng = random.Random(seed)
    comps = [(0.35, 1.3), (0.2, 2.1), (0.15, 6.0), (0.1, 11.0), (0.05, 17.0)]
    phases = [rng.uniform(0, 2 * math.pi) for _ in comps]
    out = []
    for i in range(n):
        t = i * period_s
        x = sum(a * math.sin(2 * math.pi * f * t + p) for (a, f), p in zip(comps, phases))
        out.append(round((x + rng.gauss(0.0, 0.02)) / lsb) * lsb)
    return out


def _designed_like_sos(n_sections: int, gain: float) -> tuple[tuple[float, ...], ...]:
    """``n_sections`` stable biquads with nonzero coefficients everywhere (a design's, not the shipped
    placeholders' zeros: the step's cost does not depend on the values, but a zero section is no proof)."""
    sec = (gain, -0.9 * gain, 0.2 * gain, -1.6, 0.7)
    return (sec,) + ((1.0, -1.2, 0.4, -1.5, 0.62),) * (n_sections - 1)


def bench_law_calibration(law: str, n_sections: int = 2):
    """The shipped calibration running ``law`` with designed-like coefficients: ``n_sections`` second-order
    sections in each of its filters (H, G; and Hp, Gp for ``preview``; a design of the issue has 1-2)."""
    cal = load_calibration().with_overrides(law=law)
    lc = cal.law
    if law in ("filter", "preview"):
        lc = dataclasses.replace(lc, filter=dataclasses.replace(
            lc.filter, h_sos=_designed_like_sos(n_sections, 800.0), g_sos=_designed_like_sos(n_sections, 2e4)))
    if law == "preview":
        lc = dataclasses.replace(lc, preview=dataclasses.replace(
            lc.preview, hp_sos=_designed_like_sos(n_sections, 500.0), gp_sos=_designed_like_sos(n_sections, 1e4)))
    return dataclasses.replace(cal, law=lc)


def _step_times_us(quick: bool, law: str | None = None, cal=None) -> list[float]:
    """Step times (us) of the core on a synthetic road, with ``cal`` (default the shipped calibration) running
    its own law or ``law``."""
    cal = (cal or load_calibration()).with_overrides(law=law)
    state = core.make_state(cal)
    inp = core.Inputs()
    period_ns = int(cal.control.period_ms * 1e6)
    n = 5_000 if quick else 30_000
    zb = _synthetic_zb(n, cal.control.period_s)
    # the sources at their DBC cycle times, in control periods
    cycle = default_codec().cycle_ms
    speed_every = round(cycle["ESC_VehSpeed"] / cal.control.period_ms)
    status_every = round(cycle["INV_FL_Status"] / cal.control.period_ms)
    ctr = COUNTER_MODULO
    times = []
    clock = time.perf_counter_ns
    for i in range(n):
        inp.clear()
        inp.imu_new = True
        inp.imu_counter = i % ctr
        inp.imu_zb_ddot_mps2 = zb[i]
        inp.imu_pitch_rate_radps = 0.01 * zb[i]  # (a live value: the filters run on numbers, not zeros)
        if i % speed_every == 0:
            inp.speed_new = True
            inp.speed_counter = (i // speed_every) % ctr
            inp.speed_mps = 30.0
        if i % status_every == 0:
            for j in range(core.N_INVERTERS):
                inp.inv_new[j] = True
                inp.inv_counter[j] = (i // status_every) % ctr
                inp.inv_state[j] = InverterState.RUNNING
                inp.inv_tq_avail_nm[j] = motor().peak_torque_nm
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


#: Second-order sections per filter of the laws in ``step_us_by_law``: twice a design of the issue's (1 each).
BENCH_LAW_SECTIONS = 2


def controller_bench(quick: bool) -> dict:
    """Section "controller": step time percentiles (us) with the shipped calibration, and with each law
    (``step_us_by_law``, and ``step_us_p50_<law>``) at designed-like coefficients (:func:`bench_law_calibration`,
    :data:`BENCH_LAW_SECTIONS` sections per filter); ``step_us_p50_preview_max_sections``: ``preview`` with the
    most sections a calibration may give each of its four filters (``LAW_SOS_MAX``); the controller's peak RSS (MB)."""
    t = _step_times_us(quick)
    step = {k: round(v, 2) for k, v in percentiles(t).items()}
    by_law = {}
    for name in LAW_NAMES:
        tl = _step_times_us(quick, cal=bench_law_calibration(name, BENCH_LAW_SECTIONS))
        by_law[name] = {**{k: round(v, 2) for k, v in percentiles(tl).items()}, "n": len(tl),
                        "sections_per_filter": BENCH_LAW_SECTIONS if name in ("filter", "preview") else 0}
    t_max = _step_times_us(quick, cal=bench_law_calibration("preview", LAW_SOS_MAX))
    return {
        "step_us": {**step, "n": len(t), "targets": {"p50": 20.0, "p99": 50.0}},
        "step_us_by_law": by_law,
        **{f"step_us_p50_{name}": by_law[name]["p50"] for name in LAW_NAMES},
        "step_us_p50_preview_max_sections": round(percentiles(t_max)["p50"], 2),
        "controller_peak_rss_mb": round(_controller_peak_rss_mb(1.5 if quick else 3.0), 1),
    }


def plant_bench(quick: bool) -> dict:
    """Section "plant": per-step cost of the plant (4 inverter requests + step) in a SIL-like loop, us."""
    cfg = load_plant_config()
    steps = 5000 if quick else 30000
    road = make_road(cfg, 3.0, cfg.sim.speed_mps, 1, seconds=steps * cfg.sim.period_s)
    plant = Plant(cfg, road, seed=1)
    invs = plant.inverters
    kp_half_rw = 300.0 * cfg.vehicle.wheel_radius_m / 2.0
    times = np.empty(steps)
    clock = time.perf_counter_ns
    for n in range(steps):
        t0 = clock()
        now = plant.now_ns
        tq = -kp_half_rw * plant.imu_zb_ddot_mps2
        invs[0].accept(True, tq, now)
        invs[1].accept(True, tq, now)
        invs[2].accept(True, -tq, now)
        invs[3].accept(True, -tq, now)
        plant.step()
        times[n] = clock() - t0
    us = times / 1000.0
    return {"plant_step_us": {**{k: float(v) for k, v in percentiles(us).items()}, "mean": float(us.mean()),
                              "steps": steps}}


def _loop_compiled() -> bool:
    """True if any of the loop's modules runs compiled here (``rideblend_native``): they execute no bytecodes."""
    return any(s["compiled"] for s in rideblend_native.status().values())


def _count_in_pure_python(name: str, **kwargs) -> float:
    """The bytecode figure ``name(**kwargs)`` of this module, counted in a child interpreter whose loop runs
    as Python (``RIDEBLEND_PURE=1``): compiled code executes no bytecodes, so a count here would be of the
    shells alone. The figure stays the one that compares commits, compiled or not."""
    code = (f"import json, sys; from rideblend.bench.loops import {name}; "
            f"print(json.dumps({name}(**json.loads(sys.argv[1]))))")
    env = {**os.environ, rideblend_native.PURE_ENV: "1"}
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(kwargs)], capture_output=True, text=True,
                          env=env, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} in pure Python failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
    return float(json.loads(proc.stdout.strip().splitlines()[-1]))


def _bytecodes(fn, counting: list[bool] | None = None) -> int:
    """Bytecodes the interpreter executes in ``fn()`` (``sys.settrace`` opcode events; the tracer that
    was set before, a debugger's or coverage's, is set again after). ``counting``: a one-item list that
    ``fn`` may set False to leave a part of itself uncounted."""
    count = 0
    gate = counting if counting is not None else [True]

    def tracer(frame, event, arg):
        nonlocal count
        if event == "call":
            frame.f_trace_opcodes = True
        elif event == "opcode" and gate[0]:
            count += 1
        return tracer

    old = sys.gettrace()
    sys.settrace(tracer)
    try:
        fn()
    finally:
        sys.settrace(old)
    return count


def sil_bytecodes_per_cycle(seconds: float = 1.0) -> float:
    """Bytecodes per cycle of the SIL loop (firmware step, plant step and the loop between them): a run of
    ``2 * seconds`` minus one of ``seconds``, so the set-up (calibration, plant, road) cancels. The load of
    the machine changes nothing in it: on a shared machine, where ``sil_speedup`` swings by 2x from run to
    run, it is the figure that compares two commits (a bytecode is no fixed time: a call or an allocation
    costs more than a stack shuffle, so it tracks the speed, it is not the speed). Counted on the loop as
    Python, in a child interpreter if it runs compiled here (:func:`_count_in_pure_python`)."""
    if _loop_compiled():
        return _count_in_pure_python("sil_bytecodes_per_cycle", seconds=seconds)
    period_s = load_calibration().control.period_s
    run_sil(seconds=seconds, record=False)  # first-use caches (codec, calibration) are no cycle's cost
    short = _bytecodes(lambda: run_sil(seconds=seconds, record=False))
    long = _bytecodes(lambda: run_sil(seconds=2.0 * seconds, record=False))
    return (long - short) / (seconds / period_s)


def lockstep_bytecodes_per_cycle(cycles: int = 300, warmup: int = 50, *, as_built: bool = False) -> float:
    """Bytecodes per lockstep cycle of the plant and the controller over the embedded bus: their shells
    (:class:`plant_sim.process.PlantProcess`, :class:`firmware_py.runner.Runner`) on two real buses through
    an in-process broker, stepped one after the other in this thread as the two processes of ``rideblend
    hil --mode lockstep`` hand the loop over (RB_IMU out, the two torque requests back). The mean over
    cycles ``warmup + 1 .. warmup + cycles`` of the run (the first ones pay for first uses; the cost drifts
    with the road and the estimator, so the figure is for these cycles: compare commits at the same
    arguments); the broker's thread is not counted, nor the wait for its frames (each receive is made
    once its frame is there, as it is whatever the load). The figure that compares two commits where
    ``lockstep_speedup`` swings with the machine's load. Counted on the loop as Python, in a child
    interpreter if it runs compiled here (:func:`_count_in_pure_python`); ``as_built``: counted as the loop
    runs here instead, where compiled modules execute no bytecodes (the Python left on the loop's path)."""
    if not (isinstance(cycles, int) and cycles >= 1 and isinstance(warmup, int) and warmup >= 0):
        raise ValueError(f"cycles must be an integer >= 1 and warmup >= 0, got cycles={cycles!r}, warmup={warmup!r}")
    if _loop_compiled() and not as_built:
        return _count_in_pure_python("lockstep_bytecodes_per_cycle", cycles=cycles, warmup=warmup)
    from firmware_py.runner import Runner
    from plant_sim.process import PlantOptions, PlantProcess, make_plant
    from rideblend_vbus import RideblendBus, start_broker

    period_ns = int(round(load_calibration().control.period_ms * 1e6))
    with start_broker(port=0) as broker:
        plant_bus, ctrl_bus = RideblendBus(broker.channel), RideblendBus(broker.channel)
        try:
            opts = PlantOptions(mode="lockstep", seconds=(warmup + cycles + 10) * period_ns * 1e-9)
            plant = make_plant(opts)
            shell = PlantProcess(plant, plant_bus, opts)
            runner = Runner(ctrl_bus, load_calibration(), lockstep=True)

            counting = [True]

            def recv(bus):
                # wait, uncounted, until the broker's thread has forwarded the frame: how often a receive
                # would find it there already depends on the load, and would move the count (CI: 1 %)
                counting[0] = False
                try:
                    if not (bus._pending or bus._rx):
                        select.select([bus._sock], [], [], 1.0)
                finally:
                    counting[0] = True
                msg = bus.recv(1.0)
                if msg is None:
                    raise RuntimeError("lockstep bytecodes: a frame did not come through the broker within 1 s")
                return msg

            def run(n_cycles: int) -> None:
                for _ in range(n_cycles):
                    shell._got_f = shell._got_r = False
                    shell.send_outputs()
                    while not runner.ingest(recv(ctrl_bus)):  # the controller: up to its RB_IMU
                        pass
                    runner.cycle(runner.cycles * period_ns + period_ns, 0)
                    while not (shell._got_f and shell._got_r):  # the plant: both requests
                        shell.handle(recv(plant_bus))
                    plant.step()
                    shell._after_step()

            run(warmup)  # first-use costs (codec plans, caches) are no cycle's
            counted = _bytecodes(lambda: run(cycles), counting)
        finally:
            plant_bus.shutdown()
            ctrl_bus.shutdown()
    return counted / cycles


def sil_bench(quick: bool) -> dict:
    """Section "sil": ``sil_speedup``, simulated seconds per wall second of the loop (median of repeats);
    ``sil_bytecodes_per_cycle`` (:func:`sil_bytecodes_per_cycle`, 0.5 s of cycles), the same loop's cost in
    bytecodes, which the load does not move."""
    seconds = 5.0 if quick else 20.0
    runs = [run_sil(seconds=seconds, record=False) for _ in range(3)]
    speedups = sorted(r.seconds / r.wall_s for r in runs)
    period_s = load_calibration().control.period_s
    return {"sil_speedup": speedups[len(speedups) // 2],
            "sil_step_us": 1e6 * min(r.wall_s for r in runs) / (seconds / period_s),
            "sil_bytecodes_per_cycle": round(sil_bytecodes_per_cycle(0.5), 1)}


def hil_bench(quick: bool) -> dict:
    """Section "hil": real time at 500 Hz on the embedded bus, lockstep speed over the bus, and the lockstep
    loop's cost in bytecodes (:func:`lockstep_bytecodes_per_cycle`)."""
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
        # what the load does not move: the plant's and the controller's work per cycle
        "lockstep_bytecodes_per_cycle": round(lockstep_bytecodes_per_cycle(), 1),  # the same cycles, quick or not
        # the same cycles as they run here: the Python left on the loop's path (all of it in a pure build)
        "lockstep_python_bytecodes_per_cycle": round(lockstep_bytecodes_per_cycle(as_built=True), 1),
    }

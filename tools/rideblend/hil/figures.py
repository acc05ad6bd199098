"""The HIL report's figures, drawn from the data :func:`rideblend.hil.report.build_report` returns.

A figure drawn from the bus log (the latency histogram) carries "INCOMPLETE LOG" in its title when
the log lost frames (``report["log_loss"]``); the others come from the plant's own record.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import signal as sps

from plant_sim.vehicle import load_vehicle_params
from rideblend.hil.config import SETTLE_S, HilConfig
from rideblend.plotting import force_limit_lines, pyplot, save
from rideblend_analysis.limits import axle_force_limits_n


def write_figures(out: Path, cfg: HilConfig, report: dict, data: dict) -> list[str]:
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
        loss = report.get("log_loss", {}).get("closed", {})
        title = f"HIL latency ({cfg.mode})"
        if loss and not loss["complete"]:  # a figure from fragments says so
            title += f"\nINCOMPLETE LOG: {loss['frames_lost']} frames lost"
        ax.set(xlabel="IMU frame -> torque request on the bus (µs)", ylabel="count", title=title)
        names.append(save(fig, out, "hil_latency_hist.png"))
    return names

"""The HIL report: the JSON (the issue's contract), its Markdown and the console summary, from the
phases' results.

Compute apart from plot: :func:`build_report` returns the numbers and the arrays the figures need
(:mod:`rideblend.hil.figures` draws them, :mod:`rideblend.hil.timeline` reads the controller's
RB_Status over time); :func:`report_markdown` formats the numbers as Markdown tables and
:func:`console_summary` as a few lines for the terminal. A counter that saturated (the DBC's
``saturates at`` signals, e.g. RB_DiagTiming_LatenessMax at 65535 µs) is shown as ``>= 65535 µs
(saturated)``, never as a value (:func:`counter_text`).

The prediction (:func:`predicted_decrease`) is the law's closed loop on the plant's own model with the
run's chain, the torque slew limit as its equivalent gain, in the run's own a_w metric; the paper's
one-third-octave number is kept beside it. The PSD figure overlays that model
(:func:`prediction_response`); for a run without a prediction only the open loop (the same for every law)
is drawn.

A log that lost frames is never reported as if it were whole: ``report["log_loss"]`` holds each
phase's :func:`loss_summary` (frames lost per E2E source, frames a sender sent that the log lacks),
``report["log_complete"]`` is False, the Markdown says so above every number taken from the log
and the figures' titles carry it; :func:`require_complete_log` makes a lockstep run with any loss
fail (:class:`IncompleteLogError`).
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np

from firmware_py.calibration import load_calibration
from plant_sim import iso2631
from plant_sim.config import load_plant_config
from plant_sim.vehicle import load_vehicle_params
from rideblend.hil.config import SETTLE_S, HilConfig
from rideblend.hil.logstats import LogStats, analyze_log, frames_missing
from rideblend.hil.phases import PhaseResult
from rideblend.hil.timeline import status_timeline
from rideblend_analysis import law_model
from rideblend_analysis.limits import axle_force_limits_n
from rideblend_analysis.prediction import loop_delay_s, plant_closed_loop_accel_response
from rideblend_dbc.codec import default_codec
from rideblend_dbc.enums import LAW_NAMES, RoadClass, road_class_of_k, road_class_text
from rideblend_dbc.hardware import motor
from rideblend_dbc.timing import percentiles


class IncompleteLogError(RuntimeError):
    """A lockstep run's log lost frames: the numbers taken from it would describe a different run."""


def loss_summary(stats: LogStats, sent: dict[str, int | None]) -> dict:
    """What a log lost: per E2E source (counters and gaps), per sender against its own count of
    frames sent (*sent*: ``{"plant": n}``), and whether it is complete."""
    missing = frames_missing(stats, sent)
    return {
        "complete": not stats.frames_lost and not missing,
        # the two views overlap (a lost plant frame is in both): the larger is the better lower bound
        "frames_lost": max(stats.frames_lost, sum(missing.values())),
        "lost_by_source": stats.lost_by_source,
        # the part of lost_by_source inferred from silences longer than a counter wrap (a sender
        # that stalled that long without losing a frame reads the same)
        "lost_in_gaps_by_source": {n: tr.lost_in_gaps for n, tr in stats.tracks.items() if tr.lost_in_gaps},
        "missing_by_sender": missing,
        "error_frames": stats.error_frames,
        "remote_frames": stats.remote_frames,
        "fd_frames": stats.fd_frames,
        "out_of_order": stats.out_of_order,
    }


def expected_frames(mode: str, plant_summary: dict) -> dict[str, int | None]:
    """The frames that at least passed the bus, from the plant's summary: every frame it sent, and
    in lockstep both torque requests of every step it did not time out on (it waits for them)."""
    out: dict[str, int | None] = {"plant": plant_summary.get("frames_sent")}
    steps, timeouts = plant_summary.get("steps"), plant_summary.get("lockstep_timeouts")
    if mode == "lockstep" and isinstance(steps, int) and isinstance(timeouts, int):
        out["torque_requests"] = 2 * max(0, steps - timeouts)
    return out


def _loss_text(loss: dict) -> str:
    parts = [f"{name} {n}" for name, n in loss["lost_by_source"].items()]
    parts += [f"{name} sent {n} more than logged" for name, n in loss["missing_by_sender"].items()]
    inferred = sum(loss.get("lost_in_gaps_by_source", {}).values())
    note = (f"; {inferred} of them inferred from silences longer than a counter wrap, which a sender stalled "
            "as long would also leave" if inferred else "")
    return f"{loss['frames_lost']} frames lost ({', '.join(parts)}{note})"


def require_complete_log(report: dict) -> None:
    """Raise :class:`IncompleteLogError` if a lockstep run's log (any phase) lost a frame.

    A lockstep run is deterministic and must be recorded whole; in real time a loss is reported
    and marked (``report["log_complete"]``), not fatal. For :func:`rideblend.hil.run.run_hil`.
    """
    if report.get("mode") != "lockstep":
        return
    bad = {phase: loss for phase, loss in report.get("log_loss", {}).items() if not loss["complete"]}
    if bad:
        raise IncompleteLogError(
            "lockstep log incomplete, its numbers would lie: "
            + "; ".join(f"phase {phase}: {_loss_text(loss)}" for phase, loss in bad.items())
            + " (a slow recorder or a bus that dropped frames)"
        )


def aw_of_record(record: dict, settle_s: float = SETTLE_S) -> tuple[float, float]:
    """(a_w, RMS) of the plant's true z_b_ddot after the settling time (physical, time domain)."""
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
    p["source"] = f"RB_DiagTiming samples ({1e3 / default_codec().cycle_ms['RB_DiagTiming']:g} Hz)"
    return p


def predicted_decrease(cfg: HilConfig, kp: float, latency_us: list[float], status_kp_kg: float | None = None) -> dict:
    """The frequency-domain model with the same chain for the closed phase's law: the plant's own continuous
    model (rigid or unsprung, its pitch convention, its IMU filter), closed through the loop delay, the torque
    slew limit and the motor lag, in the metric the run measures: :func:`rideblend_analysis.law_model.predict_run`
    (the model ``rideblend design`` designs with; its keys), plus ``scale_source`` and ``frac_replies_late``.

    The loop delay: :func:`rideblend_analysis.prediction.loop_delay_s` (the hold's T/2, plus a period for the
    share of late replies in real time). ``p`` runs at ``kp``. Another law's road scale: ``status_kp_kg`` /
    ``law.estimator_kp_kg`` (RB_Status_Kp carries estimator_kp x scale) when the calibration sets
    ``estimator_kp_kg``, else the scale :class:`firmware_py.laws.RoadScale` settles to with k_hat = road_k
    (``scale_source`` says which). The law is scheduled on the ESC speed the plant sends.
    """
    pcfg = load_plant_config(cfg.plant_config, sim__model=cfg.model)
    cal = load_calibration(cfg.calibration).with_overrides(period_ms=cfg.period_ms, law=cfg.law)
    law = cal.law.name
    delay_s, frac_late = loop_delay_s(cfg.period_ms * 1e-3, latency_us, cfg.mode == "realtime")
    scale, source = None, None
    if law != "p":
        est_kp = cal.law.estimator_kp_kg
        if est_kp > 0.0 and status_kp_kg is not None and status_kp_kg > 0.0:
            scale, source = status_kp_kg / est_kp, "RB_Status_Kp / law.estimator_kp_kg (the scale the run applied)"
        else:
            source = "2^(k_ref - road_k) clamped (the scale with k_hat = road_k)"
    # the law is scheduled on the ESC speed the plant sends, (1 + sensor.speed_error_frac) x the true one
    law_speed = cfg.speed_mps * (1.0 + pcfg.sensor.speed_error_frac)
    pred = law_model.predict_run(pcfg, cal, cfg.road_k, cfg.speed_mps, delay_s, kp=kp if law == "p" else None,
                                 scale=scale, law_speed_mps=law_speed)
    pred.update(scale_source=source, frac_replies_late=frac_late)
    return pred


def _prediction_text(report: dict) -> str:
    """The prediction in one phrase: the number, the law and what it was computed at, and the force budget
    predicted against the force the run measured (front axle F_xf RMS)."""
    pred = report.get("prediction", {})
    if report.get("predicted_aw_decrease_pct") is None:
        return pred.get("note", "none")
    law = pred.get("law", report.get("law", "p"))
    at = (f"Kp {pred.get('kp', float('nan')):.1f}" if law == "p"
          else f"road scale {pred.get('scale', float('nan')):.3g}")
    text = (f"{report['predicted_aw_decrease_pct']:.2f} % (law {law}, {at}, "
            f"loop delay {1e3 * pred.get('delay_s', float('nan')):.2f} ms)")
    measured = report.get("closed_loop", {}).get("force_front_rms_n")
    if pred.get("force_rms_n") is not None:
        text += f"; force budget: F_xf RMS predicted {pred['force_rms_n']:.0f} N"
        if measured is not None:
            text += f", measured {measured:.0f} N"
    return text


#: f_hz -> (open, closed or None): road -> z_b_ddot responses of the model, for the PSD overlay.
Response = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]


def _law_model_response(cfg: HilConfig, pcfg, pred: dict) -> Response:
    """The calibrated law through :mod:`rideblend_analysis.law_model` at the prediction's scale (``p``: its Kp)
    and slew-limit gain: the model behind the prediction's number, but for the slew limit's remnant, which is
    no response to the road (a PSD of its own) and is left out of the drawn curve."""
    cal = load_calibration(cfg.calibration).with_overrides(period_ms=cfg.period_ms, law=cfg.law)
    scale, delay_s, kp = pred.get("scale", 1.0), pred["delay_s"], pred.get("kp")
    law_speed = pred.get("law_speed_mps", cfg.speed_mps)
    gain = (pred.get("rate_limit") or {}).get("gain", 1.0)

    def response(f_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cz, cq = law_model.law_response(cal, f_hz, law_speed, scale, kp=kp)
        cl = law_model.closed_loop(pcfg, f_hz, cfg.speed_mps, cz, cq, delay_s, gain, cal.control.period_s)
        return cl["acc_open"], cl["acc_closed"]
    return response


def prediction_response(cfg: HilConfig, law: str, pred: dict) -> Response:
    """The response function for the PSD overlay: the law's model (one for every law of
    :data:`rideblend_dbc.enums.LAW_NAMES`, the same as the prediction's number) when the prediction has a
    number, else the open loop only (Kp = 0: no law acts)."""
    pcfg = load_plant_config(cfg.plant_config, sim__model=cfg.model)
    if law in LAW_NAMES and pred.get("aw_decrease_pct") is not None:
        return _law_model_response(cfg, pcfg, pred)
    return lambda f_hz: (plant_closed_loop_accel_response(pcfg, f_hz, cfg.speed_mps, 0.0, 0.0)[0], None)


@functools.lru_cache(maxsize=None)
def saturation_limit(signal: str) -> float | None:
    """The value at which a DBC signal saturates (its maximum) when its DBC comment says it
    saturates, else None (a counter that wraps is not saturated at its maximum)."""
    codec = default_codec()
    for msg in codec.db.messages:
        for sig in msg.signals:
            if sig.name == signal:
                return float(codec.signal(signal).maximum) if "saturates" in (sig.comment or "") else None
    return None


def counter_text(value: float | None, limit: float | None, unit: str = "") -> str:
    """A counter for people: ``n/a``, ``12 µs``, or ``>= 65535 µs (saturated)`` at its limit."""
    u = f" {unit}" if unit else ""
    if value is None:
        return "n/a"
    if limit is not None and value >= limit:
        return f">= {limit:g}{u} (saturated)"
    return f"{value:g}{u}"


def _fraction_text(n, total) -> str:
    if not isinstance(n, (int, float)) or not isinstance(total, (int, float)) or total <= 0:
        return "n/a" if n is None else f"{n}"
    return f"{n} of {total} ({100.0 * n / total:.2f} %)"


#: A realtime plant that missed more than this share of its steps' deadlines gets a warning: its
#: timing (and the loop's delay) then describes a loaded machine, not the design.
PLANT_MISS_WARN_FRAC = 0.01


#: The torque request's resolution on the bus (RB_TorqueReq_x_Left/Right, 0.1 N m per bit): a cycle's step
#: within one bit of the rate limit's step is one the limiter bound.
TORQUE_REQ_LSB_NM = 0.1


def rate_limit_binding(rec: dict, rate_nm_per_s: float, period_s: float) -> dict:
    """How often the controller's torque rate limit bound, from the requests the front-left inverter received
    (every motor's request is the same magnitude): the fraction of cycles after the settling time whose step
    |T[n] - T[n-1]| is within one bus bit of rate x period, and the largest step (it must not exceed that bound
    by more than a bit: the limit held)."""
    if "torque_req_nm" not in rec:
        return {}
    t = np.asarray(rec["t_s"])
    req = np.asarray(rec["torque_req_nm"])[:, 0]
    d = np.abs(np.diff(req))[t[1:] >= SETTLE_S]
    bound = rate_nm_per_s * period_s
    return {"rate_limit_step_nm": bound, "torque_req_step_max_nm": float(d.max()) if d.size else 0.0,
            "frac_rate_limited": float(np.mean(d >= bound - TORQUE_REQ_LSB_NM)) if d.size else 0.0}


def build_report(cfg: HilConfig, bus_desc: str, results: dict[str, PhaseResult]) -> tuple[dict, dict]:
    """The HIL JSON (issue contract) and the arrays the figures need."""
    cont_n, peak_n = axle_force_limits_n(load_vehicle_params())
    # a torque request more than an IMU timeout after an IMU frame does not answer it
    cal = load_calibration(cfg.calibration).with_overrides(period_ms=cfg.period_ms)
    latency_match_s = cal.monitor.imu_timeout_ms * 1e-3
    law = cal.with_overrides(law=cfg.law).law.name  # the closed phase's law
    gain_mode = cfg.gain_mode or cal.gain.mode  # the closed phase's schedule (the calibration's without the flag)
    data: dict = {}
    report: dict = {
        "road_k": cfg.road_k, "speed_mps": cfg.speed_mps, "seconds": cfg.seconds, "mode": cfg.mode, "bus": bus_desc,
        "gain_mode": gain_mode, "law": law, "seed": cfg.seed, "model": cfg.model,
    }
    report["log_loss"] = {}
    for name, res in results.items():
        rec = dict(np.load(res.record_path))
        # in lockstep the log's clock runs faster than the cycle times: counters and counts only
        stats = analyze_log(res.log_path, latency_match_s, time_scale=1.0 if cfg.mode == "realtime" else None)
        report["log_loss"][name] = loss_summary(stats, expected_frames(cfg.mode, res.plant_summary))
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
                **rate_limit_binding(rec, cal.limits.max_torque_rate_nm_per_s, cfg.period_ms * 1e-3),
                "kp_mean": float(np.mean(stats.kp_values)) if stats.kp_values else None,
                "states_seen": sorted(set(stats.states)),
            })
        report[key] = entry
    report["log_complete"] = all(loss["complete"] for loss in report["log_loss"].values())
    closed = data.get("closed")
    if "open_loop" in report and "closed_loop" in report:
        report["aw_decrease_pct"] = 100.0 * (1.0 - report["closed_loop"]["aw_mps2"] / report["open_loop"]["aw_mps2"])
    if closed is not None:
        st: LogStats = closed["stats"]
        n_settle = int(len(st.kp_values) * SETTLE_S / max(cfg.seconds, 1e-9))
        kp_used = (cfg.kp if cfg.kp is not None else cal.gain.kp_initial) if gain_mode == "fixed" else (float(np.mean(st.kp_values[n_settle:])) if st.kp_values[n_settle:] else 0.0)
        lat = percentiles(st.latency_us)
        status_kp = float(np.mean(st.kp_values[n_settle:])) if st.kp_values[n_settle:] else None
        pred = predicted_decrease(cfg, kp_used, st.latency_us, status_kp_kg=status_kp)
        report["predicted_aw_decrease_pct"] = pred["aw_decrease_pct"]
        if "open_loop" in report:
            report["rms_change_pct"] = 100.0 * (report["closed_loop"]["rms_mps2"] / report["open_loop"]["rms_mps2"] - 1.0)
        report["predicted_rms_change_pct"] = pred.get("rms_change_pct")
        report["prediction"] = pred
        data["model"] = {"response": prediction_response(cfg, law, pred)}
        timeline = status_timeline(results["closed"].log_path, cfg.period_ms * 1e-3)
        data["closed"]["timeline"] = timeline
        finite_k = timeline.k_hat[np.isfinite(timeline.k_hat)]
        classes = [int(c) for c in timeline.road_class]
        report["road"] = {
            "k": cfg.road_k, "class": road_class_text(cfg.road_k).split(" (")[0], "class_rule": road_class_text(cfg.road_k),
            "k_hat_median": float(np.median(finite_k)) if finite_k.size else None,
            "classes_reported": {_class_name(c): classes.count(c) / len(classes) for c in sorted(set(classes))},
            # RB_Status frames with an estimate whose class is the rule's for their own KHat
            "class_follows_rule_frac": _follows_rule(timeline),
        }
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
            "lateness_us_max_saturated": _saturated(st.lateness_us_max, "RB_DiagTiming_LatenessMax"),
            "plant_deadline_misses": plant_sum.get("deadline_misses"),
            "plant_steps": plant_sum.get("steps"),
        }
        report["frames"] = {"tx": st.tx_controller, "rx": st.rx_controller, "rejected": rejected_ctrl + rejected_plant,
                            "rejected_by_controller": st.rejects, "rejected_by_inverters": plant_sum.get("rejected", {}),
                            "e2e_bad_in_log": st.e2e_bad, "lost": report["log_loss"]["closed"]["frames_lost"],
                            "lost_by_source": st.lost_by_source,
                            "complete": report["log_loss"]["closed"]["complete"]}
        bitrate = default_codec().bitrate_bps  # the DBC's Baudrate
        # Worst-case bits of the logged frames per second: of simulated time in lockstep (the wall
        # clock runs faster there), of the span between the first and last IMU frame in real time.
        if cfg.mode == "lockstep":
            report["bus_load_pct"] = 100.0 * st.bits_worst / (cfg.seconds * bitrate)
        else:  # while plant and controller both run: start-up and shutdown would dilute it
            report["bus_load_pct"] = 100.0 * st.bits_worst_imu_span / (max(st.imu_span_s, 1e-9) * bitrate)
        report["log"] = str(results["closed"].log_path)
        report["logs"] = {k: str(v.log_path) for k, v in results.items()}
    return report, data


def _follows_rule(tl) -> float | None:
    valid = np.isfinite(tl.k_hat)
    if not valid.any():
        return None
    return float(np.mean([road_class_of_k(k) == c for k, c in zip(tl.k_hat[valid], tl.road_class[valid])]))


def _class_name(raw: int) -> str:
    return RoadClass(raw).name if raw in RoadClass._value2member_map_ else str(raw)


def _saturated(value, signal: str) -> bool:
    limit = saturation_limit(signal)
    return bool(limit is not None and value is not None and value >= limit)


def pct_text(p: dict | None) -> str:
    if not p or p.get("p50") is None:
        return "n/a"
    return f"p50 {p['p50']:.0f} / p99 {p['p99']:.0f} / max {p['max']:.0f}"


def md_table(header: list[str], rows: list[list]) -> list[str]:
    """A Markdown table; a ``|`` inside a cell (``A|B``) is escaped so it does not split the cell."""
    def cell(c) -> str:
        return str(c).replace("|", "\\|")

    return ["| " + " | ".join(map(cell, header)) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(map(cell, row)) + " |" for row in rows]


def _num(x, spec: str, unit: str = "") -> str:
    if not isinstance(x, (int, float, np.integer, np.floating)) or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return format(x, spec) + (f" {unit}" if unit else "")


def _step_text(step: dict | None) -> str:
    """Step-time percentiles; a max from RB_DiagTiming that hit its ceiling is shown as saturated."""
    if not step or step.get("p50") is None:
        return "n/a"
    limit = saturation_limit("RB_DiagTiming_StepTimeMax") if "RB_DiagTiming" in str(step.get("source", "")) else None
    return (f"p50 {step['p50']:.0f} / p99 {step['p99']:.0f} / max {counter_text(round(step['max'], 1), limit)} µs "
            f"({step.get('source', '')})")


def _share_text(shares: dict) -> str:
    return ", ".join(f"{name} {100 * v:.0f} %" for name, v in shares.items()) or "none"


def report_markdown(report: dict, figures: list[str]) -> str:
    """The report as Markdown: tables of the run, comfort, forces, timing and frames, then the figures."""
    cl, ol = report.get("closed_loop", {}), report.get("open_loop", {})
    m = motor()
    t = report.get("timing", {})
    fr = report.get("frames", {})
    road = report.get("road", {})
    incomplete = {p: loss for p, loss in report.get("log_loss", {}).items() if not loss["complete"]}
    mark = " *(from an incomplete log)*" if "closed" in incomplete else ""
    lines = ["# rideblend HIL report", ""]
    if incomplete:
        lines += ["**INCOMPLETE LOG.** " + "; ".join(f"Phase {p}: {_loss_text(loss)}" for p, loss in incomplete.items())
                  + ". Frame counts, bus load and latencies below come from the frames that were recorded "
                  "and are marked *(from an incomplete log)*.", ""]
    warning = plant_deadline_warning(report)
    if warning:
        lines += [f"**Warning:** {warning}", ""]
    lines += md_table(["run", "value"], [
        ["road", f"k = {report['road_k']:g}, ISO 8608 class {road_class_text(report['road_k'])}"],
        ["speed, length", f"{report['speed_mps']:g} m/s, {report['seconds']:g} s (seed {report['seed']})"],
        ["mode", f"**{report['mode']}**"], ["bus", f"`{report['bus']}`"],
        ["controller", f"law {report.get('law', 'p')}, gain mode {report['gain_mode']}"], ["plant model", report["model"]],
    ]) + [""]
    lines += ["## Ride comfort", ""]
    lines += md_table(["", "open loop (passive)", "closed loop"], [
        ["a_w (m/s², ISO 2631-1 W_k, physical)", _num(ol.get("aw_mps2"), ".4f"), _num(cl.get("aw_mps2"), ".4f")],
        ["RMS z̈b (m/s², plant rate)", _num(ol.get("rms_mps2"), ".4f"), _num(cl.get("rms_mps2"), ".4f")],
    ]) + [""]
    lines += [f"a_w decrease **{_num(report.get('aw_decrease_pct'), '.2f')} %**; predicted by the frequency-domain model "
              f"with the same chain: {_prediction_text(report)}.", ""]
    if road:
        lines += [f"Road estimate (RB_Status): median k̂ {_num(road.get('k_hat_median'), '.2f')} against the true "
                  f"{road.get('k', report['road_k']):g}; classes reported: {_share_text(road.get('classes_reported', {}))}{mark}. "
                  "Class rule: the ISO 8608 class whose G_d(n0) range [lower, upper) holds G_d(n0) of k "
                  "(a boundary k belongs to the rougher class). The reported class follows the rule applied to the "
                  f"frame's own KHat in {_num(100 * road.get('class_follows_rule_frac', float('nan')), '.0f', '%')} of "
                  "the frames: near a boundary the controller's hysteresis holds the previous class, and KHat is "
                  "rounded to the DBC's resolution after classifying.", ""]
    lines += ["## Forces and torques", ""]
    lines += md_table(["quantity", "value", "limit"], [
        ["front axle force F_xf, RMS", _num(cl.get("force_front_rms_n"), ".0f", "N"), ""],
        ["front axle force F_xf, max", _num(cl.get("force_front_max_n"), ".0f", "N"), ""],
        ["time with F_xf above the continuous axle limit", _num(100 * cl.get("frac_force_above_cont", float("nan")), ".2f", "%"), ""],
        ["time with F_xf above the peak axle limit", _num(100 * cl.get("frac_force_above_peak", float("nan")), ".3f", "%"), ""],
        ["largest torque request (absolute)", _num(cl.get("torque_cmd_max_nm"), ".1f", "Nm"),
         f"{m.name}: {m.continuous_torque_nm:g} Nm continuous, {m.peak_torque_nm:g} Nm peak"],
        ["largest actual torque (absolute)", _num(cl.get("torque_actual_max_nm"), ".1f", "Nm"), ""],
    ]) + [""]
    lines += ["## Timing", ""]
    lat = t.get("latency_us")
    lines += md_table(["quantity", "value"], [
        ["control period", _num(t.get("period_ms"), "g", "ms")],
        ["controller cycles", t.get("cycles", "n/a")],
        ["controller deadline misses", _fraction_text(t.get("deadline_misses"), t.get("cycles"))],
        ["plant deadline misses", _fraction_text(t.get("plant_deadline_misses"), t.get("plant_steps"))
         + (" (lockstep: the plant has no deadlines)" if report.get("mode") == "lockstep" else "")],
        [f"IMU frame -> torque request on the bus{mark}", f"{pct_text(lat)} µs" if lat else "n/a"],
        ["controller step", _step_text(t.get("step_us"))],
        ["largest step lateness (RB_DiagTiming_LatenessMax)",
         counter_text(t.get("lateness_us_max"), saturation_limit("RB_DiagTiming_LatenessMax"), "µs")],
    ]) + [""]
    lines += [f"## Frames{mark}", ""]
    lines += md_table(["", "frames"], [
        ["sent by the controller", fr.get("tx", "n/a")], ["received by the controller", fr.get("rx", "n/a")],
        ["rejected (controller and inverters)", fr.get("rejected", "n/a")],
        ["bus load (worst-case bit stuffing, per simulated second)",
         f"{_num(report.get('bus_load_pct'), '.1f', '%')} at {default_codec().bitrate_bps / 1000:g} kbit/s"],
    ]) + [""]
    by_ctrl = fr.get("rejected_by_controller") or {}
    by_inv = fr.get("rejected_by_inverters") or {}
    rows = [[f"controller (RB_DiagRejects*): {name}", n] for name, n in by_ctrl.items() if n]
    rows += [[f"inverters: {name}", n] for name, n in by_inv.items() if n]
    if rows:
        lines += md_table(["rejected, by reason", "frames"], rows) + [""]
    elif by_ctrl or by_inv:
        lines += [f"No frame rejected (all {len(by_ctrl)} controller counters and {len(by_inv)} inverter reasons are 0).", ""]
    losses = report.get("log_loss", {})
    if losses:
        rows = [[phase, "yes" if loss["complete"] else "**no**", loss["frames_lost"],
                 ", ".join(f"{n}: {c}" for n, c in loss["lost_by_source"].items()) or "—",
                 ", ".join(f"{n}: {c}" for n, c in loss["missing_by_sender"].items()) or "—"]
                for phase, loss in losses.items()]
        lines += ["Frames lost in the logs (E2E counters and gaps per source, senders' own counts):", ""]
        lines += md_table(["phase", "log complete", "frames lost", "lost per source", "sent but not logged"], rows) + [""]
    lines += [f"Log: `{report.get('log')}` (decode with `rideblend dump`, `cantools decode`).", ""]
    lines += [f"![{n}]({n})" for n in figures]
    return "\n".join(lines) + "\n"


def plant_deadline_warning(report: dict) -> str | None:
    """A warning when a realtime plant missed more than :data:`PLANT_MISS_WARN_FRAC` of its steps'
    deadlines, else None."""
    t = report.get("timing", {})
    n, steps = t.get("plant_deadline_misses"), t.get("plant_steps")
    if report.get("mode") != "realtime" or not isinstance(n, int) or not isinstance(steps, int) or steps <= 0:
        return None
    if n / steps <= PLANT_MISS_WARN_FRAC:
        return None
    return (f"the realtime plant missed the deadline of {n} of {steps} steps ({100 * n / steps:.1f} %): the machine "
            "was too loaded for real time, so latencies, deadline misses and the loop delay describe the load, not the design")


def console_summary(report: dict, report_path: Path | None = None) -> list[str]:
    """The lines ``rideblend hil`` prints at the end: comfort, timing (with the plant's misses as
    a share of its steps, a warning when too many), torque, bus load, where the outputs are."""
    cl = report.get("closed_loop", {})
    t = report.get("timing", {})
    pred = report.get("predicted_aw_decrease_pct")
    lines = [f"a_w open {_num(report.get('open_loop', {}).get('aw_mps2'), '.4f')} -> closed {_num(cl.get('aw_mps2'), '.4f')} "
             f"m/s^2: decrease {_num(report.get('aw_decrease_pct'), '.2f', '%')} (predicted "
             f"{(report.get('prediction') or {}).get('note', 'none for this law') if pred is None else _num(pred, '.2f', '%')}, "
             f"law {report.get('law')})"]
    plant = (f"; plant deadline misses {_fraction_text(t.get('plant_deadline_misses'), t.get('plant_steps'))}"
             if report.get("mode") == "realtime" else "")
    lines.append(f"latency {pct_text(t.get('latency_us'))} us; controller deadline misses "
                 f"{_fraction_text(t.get('deadline_misses'), t.get('cycles'))}{plant}; lateness max "
                 f"{counter_text(t.get('lateness_us_max'), saturation_limit('RB_DiagTiming_LatenessMax'), 'us')}")
    lines.append(f"torque request max {_num(cl.get('torque_cmd_max_nm'), '.1f', 'Nm')}; bus load "
                 f"{_num(report.get('bus_load_pct'), '.1f', '%')}")
    warning = plant_deadline_warning(report)
    if warning:
        lines.append(f"warning: {warning}")
    if report.get("log_complete") is False:
        lines.append("warning: the bus log is incomplete (see report.md / log_loss)")
    lines.append(f"log {report.get('log')}" + (f"; report {report_path}" if report_path else ""))
    return lines


def json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)

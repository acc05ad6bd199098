"""Fault injection on the live virtual bus: plant and controller as separate processes (``-m hil``).

Every test starts its own broker (``vbus.Broker(port=0)``), a realtime plant and a timer-mode
controller (``--gain-mode fixed --kp 300``), and watches the bus from the test process with a
monitor connection (receive timestamps are the monitor's ``time.time()``). Faults are real:
SIGKILL/SIGSTOP/SIGTERM of a process, and bad frames sent from a third bus connection. Every
bound is computed from the calibration (``firmware_py/calibration.toml``) and the plant
configuration (``plant_sim/plant.toml``), plus a stated allowance for what the test cannot
control (observation granularity of the periodic frames, OS scheduling on a loaded 2-core box).
"""
from __future__ import annotations

import json
import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from firmware_py import e2e
from firmware_py.calibration import load_calibration
from firmware_py.codec import Codec
from plant_sim.plant import load_plant_config
from rideblend import hil, vbus

pytestmark = pytest.mark.hil

CAL = load_calibration()
PLANT = load_plant_config()
PERIOD_S = CAL.control.period_ms * 1e-3
TORQUE_PEAK_NM = CAL.limits.torque_peak_nm
KP_KG = 300.0  # Table 9's gain for the k = 3 road: a clearly nonzero torque to withdraw
ROAD_K = 3.0
#: RB_Status_State / INV_xx_Status_State values (DBC value semantics, firmware_py.safety)
INIT, STANDBY, ACTIVE, DEGRADED, FAULT = 0, 1, 2, 3, 4
INV_RUNNING, INV_FAULT = 2, 4
#: TqActual resolution (DBC scale 0.1 Nm): "zero" is a decoded 0.0, i.e. |T| below half an LSB
TQ_LSB_NM = 0.1
#: What the test cannot control: wake-up and delivery latency of three Python processes on a
#: 2-core machine running the rest of the suite (observed tens of ms at worst); generous enough
#: that a pass is not luck, small next to the timeouts under test being broken (seconds).
SCHED_SLACK_S = 0.15
#: Process start-up (Python + numpy/scipy imports, road precomputation, bus hello) on a busy box.
START_TIMEOUT_S = 20.0
#: The plant runs this long unless stopped (each test takes well under it); precomputed at start.
PLANT_SECONDS = 60.0

CODEC = Codec()
IDS = dict(CODEC.frame_ids)
NAMES = {v: k for k, v in IDS.items()}
INV_NAMES = tuple(f"INV_{w}_Status" for w in ("FL", "FR", "RL", "RR"))


# --- the monitor: a bus connection in the test process ----------------------------------------


@dataclass
class Frame:
    t_s: float  # receive time, time.time() of the monitor
    name: str | None
    signals: dict
    ok: bool
    counter: int | None


class Monitor:
    """Receives every frame on the bus in a thread; decoded views for the assertions."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="rideblend", channel=channel)
        self._raw: list[tuple[float, int, bytes]] = []
        self._dec: list[Frame] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            with self._cond:
                self._raw.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
                self._cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()

    def frames(self, start: int = 0) -> list[Frame]:
        """Decoded frames from index ``start`` (decoding is done here, not in the thread)."""
        with self._cond:
            new = self._raw[len(self._dec):]
        for t, fid, data in new:
            d = CODEC.decode(fid, data)
            self._dec.append(Frame(t, d.name, dict(d.signals), d.ok, d.counter))
        return self._dec[start:]

    def mark(self) -> int:
        """Index of the next frame (to look only at what arrives after this point)."""
        return len(self.frames())

    def wait_until(self, predicate, timeout_s: float, group: hil.ProcessGroup, what: str) -> float:
        """Block (on frame arrival, no polling sleep) until predicate() is true; returns the wait."""
        t0 = time.monotonic()
        t_end = t0 + timeout_s
        while True:
            if predicate():
                return time.monotonic() - t0
            group.check()
            left = t_end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")
            with self._cond:
                self._cond.wait(min(left, 0.1))

    # views
    def last(self, name: str, start: int = 0) -> Frame | None:
        for f in reversed(self.frames(start)):
            if f.name == name and f.ok:
                return f
        return None

    def state(self, start: int = 0) -> int | None:
        f = self.last("RB_Status", start)
        return None if f is None else int(f.signals["RB_Status_State"])

    def inverters_running(self, start: int = 0) -> bool:
        for name in INV_NAMES:
            f = self.last(name, start)
            if f is None or int(f.signals[f"{name}_State"]) != INV_RUNNING:
                return False
        return True

    def rejects(self, start: int = 0) -> dict[str, int]:
        """Latest RB_DiagRejects + RB_DiagRejects2 counters (short names: Crc, Dlc, ...)."""
        out: dict[str, int] = {}
        for name in ("RB_DiagRejects", "RB_DiagRejects2"):
            f = self.last(name, start)
            if f is not None:
                out.update({k.split("_", 2)[-1]: int(v) for k, v in f.signals.items()})
        return out


def torque_requests(frames: list[Frame]) -> list[tuple[float, float]]:
    """(t, max |per-motor request| of the frame) of the controller's RB_TorqueReq_F/R frames."""
    out = []
    for f in frames:
        if f.ok and f.name in ("RB_TorqueReq_F", "RB_TorqueReq_R"):
            axle = f.name[-1]
            v = max(abs(f.signals[f"RB_TorqueReq_{axle}_Left"]), abs(f.signals[f"RB_TorqueReq_{axle}_Right"]))
            out.append((f.t_s, v))
    return out


def torque_actuals(frames: list[Frame]) -> list[tuple[float, float]]:
    """(t, |TqActual|) of every INV_xx_Status frame."""
    return [(f.t_s, abs(f.signals[f"{f.name}_TqActual"])) for f in frames if f.ok and f.name in INV_NAMES]


# --- the system -------------------------------------------------------------------------------


class System:
    """Broker + monitor + controller + plant, all stopped on exit (no orphan process)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.broker = vbus.Broker(port=0).start()
        self.channel = self.broker.channel
        self.bus_args = ["--interface", "rideblend", "--channel", self.channel]
        self.group = hil.ProcessGroup(workdir)
        self.monitor = Monitor(self.channel)
        self.controller: hil.Child | None = None
        self.plant: hil.Child | None = None
        self._n = 0

    def __enter__(self) -> "System":
        return self

    def __exit__(self, *exc) -> None:
        try:
            for c in self.group.children:  # a SIGSTOPped child cannot act on SIGTERM
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGCONT)
            self.group.stop_all()
        finally:
            self.monitor.close()
            self.broker.close()

    def start_controller(self) -> hil.Child:
        self._n += 1
        ready = self.workdir / f"controller{self._n}.ready"
        self.controller = self.group.start(f"controller{self._n}", hil.rideblend_argv(
            "controller", *self.bus_args, "--gain-mode", "fixed", "--kp", f"{KP_KG:g}", "--ready-file", str(ready)))
        hil.wait_for(ready.exists, START_TIMEOUT_S, self.group, "the controller to join the bus")
        return self.controller

    def start_plant(self) -> hil.Child:
        self._n += 1
        mark = self.monitor.mark()
        self.plant = self.group.start(f"plant{self._n}", hil.rideblend_argv(
            "plant", *self.bus_args, "--mode", "realtime", "--seconds", f"{PLANT_SECONDS:g}", "--road-k", f"{ROAD_K:g}",
            "--seed", str(self._n)))
        self.monitor.wait_until(lambda: self.monitor.last("RB_IMU", mark) is not None, START_TIMEOUT_S, self.group,
                                "the plant's first RB_IMU frame")
        return self.plant

    def wait_active(self, timeout_s: float, start: int = 0) -> float:
        m = self.monitor
        return m.wait_until(lambda: m.state(start) == ACTIVE and m.inverters_running(start), timeout_s, self.group,
                            "RB_Status ACTIVE and all inverters RUNNING")

    def stop_plant_summary(self) -> dict:
        """SIGTERM the plant; its one-line JSON summary (stdout)."""
        assert self.plant is not None
        rc = self.group.stop(self.plant)
        assert rc == 0, self.plant.text()
        return json.loads(self.plant.text("stdout").strip().splitlines()[-1])


@pytest.fixture
def system(tmp_path):
    with System(tmp_path) as s:
        s.start_controller()
        s.start_plant()
        # Arming: all sources seen, then recovery_good_frames good cycles; start-up dominates.
        s.wait_active(START_TIMEOUT_S)
        yield s


def _arming_time_s() -> float:
    """Nominal time from the first good frames to ACTIVE: recovery_good_frames periods plus the
    slowest source's first frame (INV_xx_Status cycle) and one RB_Status period to see it."""
    return CAL.monitor.recovery_good_frames * PERIOD_S + PLANT.inverter.status_period_ms * 1e-3 + 0.020


def _zero_time_bound_s(torque_nm: float) -> float:
    """Worst time from the last accepted request until TqActual shows 0.0, for |T| = torque_nm.

    request_timeout_ms (the inverter notices) + |T| / ramp_down (target ramps to zero) + the
    first-order lag torque_tau_ms from there down to half a TqActual LSB (tau * ln(T / LSB/2)) +
    one status_period_ms (the next INV_xx_Status to show it) + one plant period (the timeout is
    judged per step) + SCHED_SLACK_S.
    """
    inv = PLANT.inverter
    lag_s = inv.torque_tau_ms * 1e-3 * math.log(max(torque_nm, TQ_LSB_NM) / (TQ_LSB_NM / 2))
    return (inv.request_timeout_ms * 1e-3 + torque_nm / inv.ramp_down_nm_per_s + lag_s
            + inv.status_period_ms * 1e-3 + PERIOD_S + SCHED_SLACK_S)


def test_controller_sigkill_inverters_fall_to_zero_then_restart_rearms(system):
    s, m = system, system.monitor
    # ACTIVE with a clearly nonzero torque at every inverter (a few Nm at k = 3, Kp = 300).
    def torque_flowing() -> bool:
        last = [m.last(n) for n in INV_NAMES]
        return all(f is not None and abs(f.signals[f"{f.name}_TqActual"]) >= 1.0 for f in last) and m.state() == ACTIVE
    m.wait_until(torque_flowing, 5.0, s.group, "nonzero actual torque on all four inverters")
    before = m.mark()
    torque_at_kill_nm = max(abs(m.last(n).signals[f"{n}_TqActual"]) for n in INV_NAMES)
    s.controller.expected_exit = True
    s.controller.proc.send_signal(signal.SIGKILL)  # no zero-torque frame on the way out
    s.controller.proc.wait(5.0)
    t_killed = time.time()

    def all_zero_after_kill() -> bool:
        return all((f := m.last(n, before)) is not None and f.t_s > t_killed
                   and abs(f.signals[f"{n}_TqActual"]) < TQ_LSB_NM / 2 for n in INV_NAMES)
    m.wait_until(all_zero_after_kill, 5.0, s.group, "TqActual = 0 on every inverter after SIGKILL")
    frames = m.frames(before)
    reqs = torque_requests(frames)
    assert reqs, "the controller sent nothing between the mark and its death"
    t_last_req = reqs[-1][0]
    # the largest torque any inverter showed from the kill on is the one that must be ramped out
    peak_nm = max([torque_at_kill_nm] + [v for _, v in torque_actuals(frames)])
    bound_s = _zero_time_bound_s(peak_nm)
    for name in INV_NAMES:
        statuses = [f for f in frames if f.ok and f.name == name and f.t_s > t_last_req]
        first_zero = next(f for f in statuses if abs(f.signals[f"{name}_TqActual"]) < TQ_LSB_NM / 2)
        assert first_zero.t_s - t_last_req <= bound_s, (name, first_zero.t_s - t_last_req, bound_s)
        # the inverter knows why: FAULT with b0 (request timeout), and stays at zero afterwards
        after = statuses[statuses.index(first_zero):]
        assert int(after[-1].signals[f"{name}_State"]) == INV_FAULT
        assert int(after[-1].signals[f"{name}_Faults"]) & 0x01
        assert all(abs(f.signals[f"{name}_TqActual"]) < TQ_LSB_NM / 2 for f in after)
    print(f"SIGKILL: torque {peak_nm:.1f} Nm -> 0 within "
          f"{max(next(f.t_s for f in frames if f.ok and f.name == n and f.t_s > t_last_req and abs(f.signals[n + '_TqActual']) < TQ_LSB_NM / 2) for n in INV_NAMES) - t_last_req:.3f} s"
          f" of the last request (bound {bound_s:.3f} s)")

    # Restart: INIT -> STANDBY -> ACTIVE needs every source once and recovery_good_frames good
    # cycles; the inverters leave FAULT on the first accepted request (READY), RUNNING once enabled.
    restart = m.mark()
    s.start_controller()
    bound_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_s, restart)
    print(f"restart: ACTIVE and RUNNING {waited:.3f} s after the controller joined (bound {bound_s:.3f} s)")


def _withdraw_bound_s(torque_nm: float) -> float:
    """Worst time from the last RB_IMU frame until the controller requests 0 Nm, for |T|.

    imu_timeout_cycles + 1 periods (the cycle that sees the timeout) + the rate-limited ramp
    (ceil(|T| / (max_torque_rate * period)) cycles) + one period (timer phase between the IMU
    frame and the controller's cycle) + SCHED_SLACK_S.
    """
    ramp_cycles = math.ceil(torque_nm / (CAL.limits.max_torque_rate_nm_per_s * PERIOD_S))
    return (CAL.monitor.imu_timeout_cycles + 1 + ramp_cycles + 1) * PERIOD_S + SCHED_SLACK_S


def _check_withdrawal(m: Monitor, before: int) -> tuple[float, float]:
    """After the IMU went silent (call while it still is): the controller leaves ACTIVE and its
    requests reach 0 Nm in time and stay there. Returns (measured s, bound s)."""
    frames = m.frames(before)
    imu = [f for f in frames if f.name == "RB_IMU"]
    assert imu, "no RB_IMU frame before the stop"
    t_last_imu = imu[-1].t_s
    reqs = [(t, v) for t, v in torque_requests(frames)]
    peak_nm = max([v for t, v in reqs if t <= t_last_imu] or [0.0])
    bound_s = _withdraw_bound_s(peak_nm)
    after = [(t, v) for t, v in reqs if t > t_last_imu]
    first_zero = next(i for i, (_, v) in enumerate(after) if v == 0.0)
    measured = after[first_zero][0] - t_last_imu
    assert measured <= bound_s, (measured, bound_s)
    assert all(v == 0.0 for _, v in after[first_zero:]), "torque came back without IMU data"
    for f in frames:  # and the request says so: Enable = 0 once zero
        if f.ok and f.name in ("RB_TorqueReq_F", "RB_TorqueReq_R") and f.t_s > after[first_zero][0] + PERIOD_S:
            assert f.signals[f"{f.name}_Enable"] == 0
    states = [(f.t_s, int(f.signals["RB_Status_State"])) for f in frames if f.ok and f.name == "RB_Status"]
    # RB_Status is a 20-ms frame: the state change shows at the latest one status period later.
    t_left = next(t for t, st in states if t > t_last_imu and st != ACTIVE)
    assert t_left - t_last_imu <= (CAL.monitor.imu_timeout_cycles + 2) * PERIOD_S + 0.020 + SCHED_SLACK_S
    return measured, bound_s


def test_plant_sigstop_controller_withdraws_then_rearms_on_resume(system):
    s, m = system, system.monitor
    before = m.mark()
    m.wait_until(lambda: m.last("RB_IMU", before) is not None
                 and max(v for _, v in torque_requests(m.frames())[-50:]) >= 1.0, 5.0, s.group,
                 "a nonzero torque request")
    # Frozen for half the latch window: a recoverable outage (FAULT would latch after
    # imu_timeout_cycles + fault_latch_cycles periods without IMU data).
    outage_s = 0.5 * CAL.monitor.fault_latch_cycles * PERIOD_S
    s.plant.proc.send_signal(signal.SIGSTOP)
    t_stopped = time.time()
    try:
        m.wait_until(lambda: time.time() - t_stopped >= outage_s, outage_s + 1.0, s.group, "the outage to pass")
        measured, bound_s = _check_withdrawal(m, before)
    finally:
        s.plant.proc.send_signal(signal.SIGCONT)
    assert m.state(before) == DEGRADED
    # Back: the plant's IMU frames resume (counter resynchronises after the timeout), then
    # recovery_good_frames good cycles -> ACTIVE; the inverters run again once enabled.
    resumed = m.mark()
    bound_back_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_back_s, resumed)
    states = [int(f.signals["RB_Status_State"]) for f in m.frames(before) if f.ok and f.name == "RB_Status"]
    assert FAULT not in states
    print(f"SIGSTOP plant: requests 0 Nm {measured:.3f} s after the last IMU frame (bound {bound_s:.3f} s); "
          f"ACTIVE again {waited:.3f} s after SIGCONT (bound {bound_back_s:.3f} s)")


def test_plant_sigterm_latches_fault_then_controller_restart_rearms(system):
    s, m = system, system.monitor
    before = m.mark()
    m.wait_until(lambda: m.last("RB_IMU", before) is not None
                 and max(v for _, v in torque_requests(m.frames())[-50:]) >= 1.0, 5.0, s.group,
                 "a nonzero torque request")
    s.stop_plant_summary()  # SIGTERM: the plant finishes its step and exits; IMU frames stop
    # A lost IMU latches FAULT imu_timeout_cycles + fault_latch_cycles cycles after its last frame.
    latch_s = (CAL.monitor.imu_timeout_cycles + CAL.monitor.fault_latch_cycles) * PERIOD_S
    m.wait_until(lambda: m.state(before) == FAULT, latch_s + 1.0, s.group, "the controller to latch FAULT")
    measured, bound_s = _check_withdrawal(m, before)
    frames = m.frames(before)
    t_last_imu = [f.t_s for f in frames if f.name == "RB_IMU"][-1]
    t_fault = next(f.t_s for f in frames if f.ok and f.name == "RB_Status" and int(f.signals["RB_Status_State"]) == FAULT)
    # Lower side: cycles are counted, so a late machine can only latch later; the monitor may
    # see the last IMU frame up to SCHED_SLACK_S after the controller did. Upper side: one
    # RB_Status period to show it + SCHED_SLACK_S.
    assert latch_s - SCHED_SLACK_S <= t_fault - t_last_imu <= latch_s + 0.020 + SCHED_SLACK_S, t_fault - t_last_imu

    # The latch is by design (firmware_py/safety.py): a restarted plant alone does not re-arm.
    s.start_plant()
    back = m.mark()
    m.wait_until(lambda: len([f for f in m.frames(back) if f.name == "RB_Status"])
                 >= (_arming_time_s() + 0.2) / 0.020, 5.0, s.group, "a few RB_Status frames from the new plant on")
    frames = m.frames(back)
    assert {int(f.signals["RB_Status_State"]) for f in frames if f.ok and f.name == "RB_Status"} == {FAULT}
    assert all(v == 0.0 for _, v in torque_requests(frames))
    # Restarting the controller clears the latch: ACTIVE and RUNNING again.
    s.group.stop(s.controller)
    restart = m.mark()
    s.start_controller()
    bound_back_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_back_s, restart)
    print(f"SIGTERM plant: requests 0 Nm {measured:.3f} s after the last IMU frame (bound {bound_s:.3f} s); "
          f"FAULT latched after {t_fault - t_last_imu:.3f} s (nominal {latch_s:.3f} s); "
          f"controller restart ACTIVE after {waited:.3f} s (bound {bound_back_s:.3f} s)")

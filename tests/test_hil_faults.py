"""Fault injection on the live virtual bus: plant and controller as separate processes (``-m hil``).

Every test starts its own broker (``rideblend bus`` in a process of its own, as ``rideblend hil`` runs it:
a broker thread in this process would share its interpreter with the monitor, which parses every frame,
and stalled 300 ms once beside two CPU-bound processes), a realtime plant and a controller with its
default trigger (IMU-triggered with a timer watchdog; ``--gain-mode fixed --kp 300``), and watches the bus from the test process with a
monitor connection (receive timestamps are the monitor's ``time.time()``). Faults are real:
SIGKILL/SIGSTOP/SIGTERM of a process, and bad frames sent from a third bus connection. Every
bound is computed from the calibration (``firmware_py/calibration.toml``) and the plant
configuration (``plant_sim/plant.toml``), plus a stated allowance for what the test cannot
control (observation granularity of the periodic frames, OS scheduling on a loaded 2-core box).
"""
from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from rideblend_dbc import e2e
from firmware_py.calibration import load_calibration
from rideblend_dbc.codec import Codec
from plant_sim.config import load_plant_config
from rideblend import hil
from vbus_support import BrokerProcess

pytestmark = pytest.mark.hil

CAL = load_calibration()
PLANT = load_plant_config()
PERIOD_S = CAL.control.period_ms * 1e-3
TORQUE_PEAK_NM = CAL.limits.torque_peak_nm
KP_KG = 300.0  # Table 9's gain for the k = 3 road: a clearly nonzero torque to withdraw
ROAD_K = 3.0
#: RB_Status_State / INV_xx_Status_State values (DBC value semantics, rideblend_dbc.enums)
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
        """Latest RB_DiagRejects, RB_DiagRejects2 and RB_DiagRejects3 counters (short names: Crc, Dlc, ...)."""
        out: dict[str, int] = {}
        for name in ("RB_DiagRejects", "RB_DiagRejects2", "RB_DiagRejects3"):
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
        self.broker = BrokerProcess(port=0)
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
        # -v: the controller logs its state changes (with the FAULT latch reason) on stderr
        self.controller = self.group.start(f"controller{self._n}", hil.rideblend_argv(
            "-v", "controller", *self.bus_args, "--gain-mode", "fixed", "--kp", f"{KP_KG:g}", "--ready-file", str(ready)))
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
        try:
            return m.wait_until(lambda: m.state(start) == ACTIVE and m.inverters_running(start), timeout_s,
                                self.group, "RB_Status ACTIVE and all inverters RUNNING")
        except AssertionError as exc:
            st = m.last("RB_Status", start)
            seen = None if st is None else (int(st.signals["RB_Status_State"]), hex(int(st.signals["RB_Status_Faults"])))
            inv = [None if (f := m.last(n, start)) is None else int(f.signals[f"{n}_State"]) for n in INV_NAMES]
            raise AssertionError(f"{exc}; last (state, faults) {seen}, inverter states {inv}") from None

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
        # Arming: all sources seen, then recovery_ms of clean data; start-up dominates.
        s.wait_active(START_TIMEOUT_S)
        yield s


def _arming_time_s() -> float:
    """Nominal time from the first good frames to ACTIVE: recovery_ms plus the
    slowest source's first frame (INV_xx_Status cycle) and one RB_Status period to see it."""
    return CAL.monitor.recovery_ms * 1e-3 + PLANT.inverter.status_period_ms * 1e-3 + 0.020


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
    before = m.mark()

    # ACTIVE with a clearly nonzero torque at every inverter (a few Nm at k = 3, Kp = 300).
    def torque_flowing() -> bool:
        last = [m.last(n, before) for n in INV_NAMES]
        return (all(f is not None and abs(f.signals[f"{f.name}_TqActual"]) >= 1.0 for f in last)
                and m.state() == ACTIVE and bool(torque_requests(m.frames(before))))
    m.wait_until(torque_flowing, 5.0, s.group, "nonzero actual torque on all four inverters")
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

    # Restart: INIT -> STANDBY -> ACTIVE needs every source once and recovery_ms of good
    # cycles; the inverters leave FAULT on the first accepted request (READY), RUNNING once enabled.
    restart = m.mark()
    s.start_controller()
    bound_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_s, restart)
    print(f"restart: ACTIVE and RUNNING {waited:.3f} s after the controller joined (bound {bound_s:.3f} s)")


def _withdraw_bound_s(torque_nm: float) -> float:
    """Worst time from the last RB_IMU frame until the controller requests 0 Nm, for |T|.

    the IMU timeout + 1 period (the cycle that sees the timeout) + the rate-limited ramp
    (ceil(|T| / (max_torque_rate * period)) cycles) + one period (timer phase between the IMU
    frame and the controller's cycle) + SCHED_SLACK_S.
    """
    ramp_cycles = math.ceil(torque_nm / (CAL.limits.max_torque_rate_nm_per_s * PERIOD_S))
    return CAL.monitor.imu_timeout_ms * 1e-3 + (1 + ramp_cycles + 1) * PERIOD_S + SCHED_SLACK_S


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
    assert t_left - t_last_imu <= CAL.monitor.imu_timeout_ms * 1e-3 + 2 * PERIOD_S + 0.020 + SCHED_SLACK_S
    return measured, bound_s


def _wait_for_actuation(s) -> int:
    """Wait until the plant talks and the controller requests >= 1 Nm; returns the monitor mark."""
    m = s.monitor
    before = m.mark()
    m.wait_until(lambda: m.last("RB_IMU", before) is not None
                 and max(v for _, v in torque_requests(m.frames())[-50:]) >= 1.0, 5.0, s.group,
                 "a nonzero torque request")
    return before


def test_plant_sigstop_controller_withdraws_then_rearms_on_resume(system):
    s, m = system, system.monitor
    before = _wait_for_actuation(s)
    # Frozen for half the latch window of a data fault (a silent IMU never latches FAULT anyway:
    # the outage must only ever be recoverable).
    outage_s = 0.5 * CAL.monitor.fault_latch_ms * 1e-3
    s.plant.proc.send_signal(signal.SIGSTOP)
    t_stopped = time.time()
    try:
        m.wait_until(lambda: time.time() - t_stopped >= outage_s, outage_s + 1.0, s.group, "the outage to pass")
        measured, bound_s = _check_withdrawal(m, before)
    finally:
        s.plant.proc.send_signal(signal.SIGCONT)
    assert m.state(before) == DEGRADED
    # Back: the plant's IMU frames resume (counter resynchronises after the timeout), then
    # recovery_ms of good cycles -> ACTIVE; the inverters run again once enabled.
    resumed = m.mark()
    bound_back_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_back_s, resumed)
    states = [int(f.signals["RB_Status_State"]) for f in m.frames(before) if f.ok and f.name == "RB_Status"]
    assert FAULT not in states
    print(f"SIGSTOP plant: requests 0 Nm {measured:.3f} s after the last IMU frame (bound {bound_s:.3f} s); "
          f"ACTIVE again {waited:.3f} s after SIGCONT (bound {bound_back_s:.3f} s)")


def test_plant_sigterm_controller_stays_degraded_then_plant_restart_rearms(system):
    s, m = system, system.monitor
    before = _wait_for_actuation(s)
    s.stop_plant_summary()  # SIGTERM: the plant finishes its step and exits; IMU frames stop
    # Dead for longer than the latch window of a data fault: a silent peer must never latch FAULT
    # (timeouts never latch: firmware_py/safety/monitor.py), so a restarted plant re-arms alone.
    dead_s = 1.5 * (CAL.monitor.imu_timeout_ms + CAL.monitor.fault_latch_ms) * 1e-3
    t_stop = time.time()
    m.wait_until(lambda: time.time() - t_stop >= dead_s, dead_s + 1.0, s.group, "the plant to stay dead")
    measured, bound_s = _check_withdrawal(m, before)
    frames = m.frames(before)
    states = {int(f.signals["RB_Status_State"]) for f in frames if f.ok and f.name == "RB_Status"}
    # the controller logs why it latched (-v): the message says what the run saw, not only that it failed
    assert FAULT not in states and m.state(before) == DEGRADED, s.controller.text()[-2000:]
    assert all(v == 0.0 for t, v in torque_requests(frames) if t > t_stop + bound_s)

    s.start_plant()
    back = m.mark()
    # the new plant needs its start-up (imports, road synthesis) before its first frame
    m.wait_until(lambda: m.last("RB_IMU", back) is not None, 30.0, s.group, "the restarted plant's first IMU frame")
    t_first = time.time()
    bound_back_s = _arming_time_s() + 2 * PLANT.inverter.status_period_ms * 1e-3 + SCHED_SLACK_S
    waited = s.wait_active(bound_back_s, back)
    print(f"SIGTERM plant: requests 0 Nm {measured:.3f} s after the last IMU frame (bound {bound_s:.3f} s); "
          f"no FAULT after {dead_s:.2f} s dead; ACTIVE {waited:.3f} s after the restart's frames "
          f"(bound {bound_back_s:.3f} s, first frame at +{t_first - t_stop:.2f} s)")


# --- bad frames from a third bus connection ---------------------------------------------------


class Injector:
    """A third node on the bus that sends broken frames (built from the DBC, then broken).

    It sends on the monitor's connection (python-can send is thread-safe on it): the monitor
    does not receive its own frames, so everything it sees comes from the plant or controller.
    """

    def __init__(self, monitor: Monitor) -> None:
        self.bus = monitor.bus
        self.codec = Codec()  # its own transmit state; counters are always given explicitly
        self.sent: dict[str, int] = {}

    def send(self, kind: str, frame_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        self.sent[kind] = self.sent.get(kind, 0) + 1

    def good(self, name: str, signals: dict, counter: int) -> bytes:
        return self.codec.encode(name, signals, counter=counter & 0x0F)

    def raw_with_crc(self, name: str, raw_signals: dict, counter: int) -> bytes:
        """A frame whose raw values the codec would refuse to encode (outside the DBC range),
        with a correct counter and CRC: only the receiver's range check can reject it."""
        spec = self.codec.spec(name)
        raw = {**raw_signals, spec.crc_signal: 0, spec.counter_signal: counter & 0x0F}
        payload = bytearray(spec.message.encode(raw, scaling=False, strict=False))
        payload[0] = e2e.compute_crc(payload, spec.e2e_base)
        return bytes(payload)


def _imu_signals(f: Frame, **over) -> dict:
    sig = {"RB_IMU_Status": 0, "RB_IMU_ZbDdot": f.signals["RB_IMU_ZbDdot"],
           "RB_IMU_PitchRate": f.signals["RB_IMU_PitchRate"]}
    sig.update(over)
    return sig


def _next_imu(s: System) -> Frame:
    """Wait for the plant's next RB_IMU frame. Injecting right behind it puts the injected frame
    last in the controller's receive queue for that cycle, so it is the one the cycle judges."""
    m = s.monitor
    n0 = len(m.frames())
    m.wait_until(lambda: any(f.name == "RB_IMU" for f in m.frames(n0)), 1.0, s.group, "an RB_IMU frame")
    return next(f for f in reversed(m.frames(n0)) if f.name == "RB_IMU")


def _next_frame(s: System, name: str) -> Frame:
    m = s.monitor
    n0 = len(m.frames())
    m.wait_until(lambda: any(g.name == name for g in m.frames(n0)), 1.0, s.group, f"a {name} frame")
    return next(g for g in reversed(m.frames(n0)) if g.name == name)


def _imu_consumed(s: System) -> Frame:
    """The plant's next RB_IMU frame once the controller's cycle has taken it (its torque frame
    followed): a frame injected now is judged against it, in a later cycle."""
    f = _next_imu(s)
    _next_frame(s, "RB_TorqueReq_F")
    return f


def _bad_crc(data: bytes) -> bytes:
    return bytes([data[0] ^ 0x5A]) + data[1:]


def test_injected_bad_frames_are_rejected_counted_and_harmless(system):
    s, m = system, system.monitor
    inj = Injector(m)
    id_imu, id_f = IDS["RB_IMU"], IDS["RB_TorqueReq_F"]
    zb_max = CAL.monitor.zb_ddot_max_mps2
    # Clean reference: the torque level of this road and gain before anything is injected.
    clean = m.mark()
    m.wait_until(lambda: len(m.frames(clean)) > 1 and m.frames(clean)[-1].t_s - m.frames(clean)[0].t_s >= 2.0,
                 5.0, s.group, "2 s of clean traffic")
    clean_frames = m.frames(clean)
    clean_req_nm = max(v for _, v in torque_requests(clean_frames))
    clean_act_nm = max(v for _, v in torque_actuals(clean_frames))
    assert clean_req_nm > 1.0
    rearm_s = _arming_time_s() + 0.2 + SCHED_SLACK_S  # 0.2 s: the injection's own fault first clears
    # ACTIVE before the first injection, as between kinds below: beside two CPU-bound processes a starved
    # cycle may degrade it for a moment on its own (CI: overrun + IMU timeout, 0x101, ACTIVE again 0.1 s
    # later), which is the controller doing right, not a frame this test injected
    s.wait_active(rearm_s, m.mark())
    start = m.mark()
    base = m.rejects()

    n_each = 10
    imu = lambda f, c, **over: inj.good("RB_IMU", _imu_signals(f, **over), c)  # noqa: E731
    plan = [
        # (kind, counter that must rise, counted per injected frame, builder(plant's IMU frame))
        ("imu_bad_crc", "Crc", 1, lambda f: _bad_crc(imu(f, f.counter + 1))),
        # a replay of the frame the controller has just used (paced by _imu_consumed)
        ("imu_repeated", "Counter", 1, lambda f: imu(f, f.counter)),
        # a jump beyond counter_max_jump; the plant's next frame is then a jump back: 2 counts
        ("imu_skipped", "Counter", 2, lambda f: imu(f, f.counter + 8)),
        ("imu_dlc_short", "Dlc", 1, lambda f: imu(f, f.counter + 1)[:-1]),
        ("imu_dlc_long", "Dlc", 1, lambda f: imu(f, f.counter + 1) + b"\0\0"),
        ("unknown_id", "UnknownId", 1, None),
        # counter + 2: within counter_max_jump of the controller's last accepted frame
        ("imu_sna", "Sna", 1, lambda f: imu(f, f.counter + 2, RB_IMU_ZbDdot=math.nan)),
        ("imu_implausible", "Range", 1, lambda f: imu(f, f.counter + 2, RB_IMU_ZbDdot=zb_max + 10.0)),
        ("imu_status_out_of_dbc", "Range", 1, lambda f: inj.raw_with_crc("RB_IMU", {
            "RB_IMU_Status": 7, "RB_IMU_ZbDdot": round(f.signals["RB_IMU_ZbDdot"] / 0.002),
            "RB_IMU_PitchRate": round(f.signals["RB_IMU_PitchRate"] / 0.0001)}, f.counter + 2)),
    ]
    observed: dict[str, int] = {}
    for kind, counter_name, per_frame, build in plan:
        before = m.rejects()
        for _ in range(n_each):
            f = _imu_consumed(s) if kind == "imu_repeated" else _next_imu(s)
            if build is None:
                inj.send(kind, 0x123, bytes(8))
            else:
                inj.send(kind, id_imu, build(f))
        want = per_frame * n_each
        # RB_DiagRejects* are 100-ms frames: wait for the count, then for ACTIVE again, so one
        # kind's fault cannot add up with the next one's into the persistence latch.
        with contextlib.suppress(AssertionError):  # the assertion below tells how many came
            m.wait_until(lambda: m.rejects().get(counter_name, 0) - before[counter_name] >= want, 1.0, s.group,
                         f"{counter_name} to count {want} for {n_each} x {kind}")
        s.wait_active(rearm_s, m.mark())
        observed[kind] = m.rejects()[counter_name] - before[counter_name]
        if counter_name in ("Dlc", "UnknownId"):
            # counted by the shell for every received frame: exact
            assert observed[kind] == want, (kind, observed[kind], want)
        else:
            # judged by the core, one cycle per RB_IMU frame (the IMU trigger holds a second frame
            # for a cycle of its own, test_every_rb_imu_frame_is_judged_even_two_per_cycle). The
            # bound stays loose: an injected frame carries the plant's next counter, so the plant's
            # own frame that follows is a repeat (counted as Counter, not as the injected kind),
            # and under load the order of the two on the bus varies. Counter also rises on its own
            # that way, so it gets no upper bound.
            upper = 10 ** 9 if counter_name == "Counter" else want
            assert want // 2 <= observed[kind] <= upper, (kind, observed[kind], want)

    # Inverter side: RB_TorqueReq_F next to the controller's own; the plant judges every frame
    # (no per-cycle drain limit), FL and FR each count every front frame, totals at exit.
    def req(f: Frame, counter: int, **over) -> bytes:
        sig = {k: f.signals[k] for k in ("RB_TorqueReq_F_Enable", "RB_TorqueReq_F_Left", "RB_TorqueReq_F_Right")}
        sig.update(over)
        return inj.good("RB_TorqueReq_F", sig, counter)

    inv_plan = [
        ("inv_bad_crc", lambda f: _bad_crc(req(f, f.counter + 1))),
        ("inv_dlc", lambda f: req(f, f.counter + 1)[:-1]),
        # 3200 Nm: outside the DBC range (+-3000 Nm), with a correct CRC and counter
        ("inv_out_of_dbc", lambda f: inj.raw_with_crc("RB_TorqueReq_F", {
            "RB_TorqueReq_F_Enable": 1, "RB_TorqueReq_F_Left": 32000, "RB_TorqueReq_F_Right": 32000}, f.counter + 1)),
        # counter + 2: within max_counter_delta even if the controller's next frame overtakes it
        ("inv_sna", lambda f: req(f, f.counter + 2, RB_TorqueReq_F_Left=math.nan, RB_TorqueReq_F_Right=math.nan)),
        # a replay of the controller's latest request (same content): stale data
        ("inv_repeated", lambda f: req(f, f.counter)),
    ]
    for kind, build in inv_plan:
        for _ in range(n_each):
            inj.send(kind, id_f, build(_next_frame(s, "RB_TorqueReq_F")))
    s.wait_active(rearm_s, m.mark())

    # Flood: as fast as this process can send (far above a real 500 kbit/s bus), two kinds. (A flood
    # on the controller's own IDs is another sender: tests/test_attacks.py.)
    n_flood = 3000
    pre = m.rejects()
    t_flood = time.monotonic()
    for _ in range(n_flood):
        inj.send("flood_unknown_id", 0x7E0, bytes(8))
        inj.send("flood_imu_dlc", id_imu, bytes(8))
    flood_s = time.monotonic() - t_flood
    # unknown IDs and DLC errors are counted by the shell, per frame: exact
    m.wait_until(lambda: m.rejects()["UnknownId"] - pre["UnknownId"] >= n_flood
                 and m.rejects()["Dlc"] - pre["Dlc"] >= n_flood, 5.0, s.group, "the controller to count the flood")
    counted_s = time.monotonic() - t_flood
    try:
        waited = s.wait_active(rearm_s + 1.0, m.mark())  # + 1 s: the flood stalls both processes briefly
        not_rearmed = None
    except AssertionError as exc:
        waited, not_rearmed = math.nan, exc
    end = m.rejects()
    assert end["UnknownId"] - pre["UnknownId"] == n_flood and end["Dlc"] - pre["Dlc"] == n_flood
    assert end["Frozen"] == base["Frozen"]  # nothing injected looks like a frozen sensor

    # Both processes survived, with nothing unsafe on the bus at any time.
    assert s.controller.proc.poll() is None and s.plant.proc.poll() is None
    frames = m.frames(start)
    reqs = [v for _, v in torque_requests(frames)]
    acts = [v for _, v in torque_actuals(frames)]
    assert max(reqs) <= TORQUE_PEAK_NM and max(acts) <= TORQUE_PEAK_NM
    # Spike bound: the road and gain are unchanged, so the level stays that of the clean 2 s;
    # a stationary random response's maximum over a few times longer grows by ~20 %, the 2x
    # bound leaves room for that and for realtime jitter.
    assert max(reqs) <= 2.0 * clean_req_nm and max(acts) <= 2.0 * clean_act_nm
    # Sharper: no enabled request is larger than the control law on the plant's own data, looking
    # back at most imu_timeout_ms / period plant frames (the controller uses the latest, or the one
    # before when one arrives between its drain and its send, or holds one over a rejected
    # frame; anything older would be a timeout, which disables). An injected value used by the
    # controller would break this.
    need = _law_lookback(frames)
    # (+ 1: a burst the broker forwarded late under load puts one frame more between them)
    assert need and max(need) <= CAL.monitor.imu_timeout_ms / CAL.control.period_ms + 1, max(need)

    summary = s.stop_plant_summary()
    rej = summary["rejected"]
    # two inverters judge every front (or rear) frame
    assert rej["crc"] == 2 * n_each
    assert rej["dlc"] == 2 * n_each
    assert rej["range"] == 2 * n_each
    assert rej["sna"] == 2 * n_each
    # the replays: a stale repeat ("counter") when it follows the frame it repeats, a step back behind a
    # newer frame ("conflict": one sender never steps back) when the controller's next frame came first,
    # which depends on scheduling
    assert rej["counter"] + rej["conflict"] >= 2 * n_each
    print(f"controller rejects per kind (sent {n_each} each): {observed}; totals {dict(end)} (before {dict(base)})")
    print(f"flood: {2 * n_flood} frames in {flood_s:.3f} s ({2 * n_flood / flood_s:.0f} frames/s), counted "
          f"{counted_s:.3f} s after its start, ACTIVE {waited:.3f} s later; plant rejected {rej}, "
          f"deadline misses {summary['deadline_misses']}")
    print(f"torque: clean max request {clean_req_nm:.1f} Nm / actual {clean_act_nm:.1f} Nm; during injection "
          f"{max(reqs):.1f} / {max(acts):.1f} Nm; law lookback max {max(need)}")
    if not_rearmed is not None:
        raise not_rearmed


def _law_lookback(frames: list[Frame]) -> list[int]:
    """For each enabled controller request: how many of the plant's latest RB_IMU frames (in
    bus order) one must look back to find one whose control-law torque is at least as large."""
    gain_nm = KP_KG * CAL.control.wheel_radius_m / 2  # Nm per m/s^2, per motor (Eq. 28, T = F R_w / 2)
    tol_nm = 0.1 / 2 + gain_nm * 0.002 / 2  # half an LSB of the request and of the IMU sample
    laws: list[float] = []
    need = []
    for f in frames:
        if not f.ok:
            continue
        if f.name == "RB_IMU":
            laws.append(abs(gain_nm * f.signals["RB_IMU_ZbDdot"]))
        elif f.name == "RB_TorqueReq_F" and f.signals["RB_TorqueReq_F_Enable"] == 1 \
                and len(laws) >= CAL.monitor.imu_timeout_ms / CAL.control.period_ms:  # the first ones used frames before the window
            v = abs(f.signals["RB_TorqueReq_F_Left"])
            k = next((i for i in range(1, len(laws) + 1) if laws[-i] + tol_nm >= v), 10 ** 6)
            need.append(k)
    return need


def test_every_rb_imu_frame_is_judged_even_two_per_cycle(system):
    """Two bad-CRC RB_IMU frames sent back to back (tens of microseconds apart) land in the same
    controller cycle. Each received frame should be judged and counted on its own (AUTOSAR E2E
    checks every frame): the IMU-triggered runner holds the second for a cycle of its own."""
    s, m = system, system.monitor
    inj = Injector(m)
    pairs = 10
    before = m.rejects()
    for _ in range(pairs):
        f = _next_imu(s)
        for k in (1, 2):
            inj.send("imu_bad_crc_pair", IDS["RB_IMU"], _bad_crc(inj.good("RB_IMU", _imu_signals(f), f.counter + k)))
    mark = m.mark()
    with contextlib.suppress(AssertionError):
        m.wait_until(lambda: m.rejects().get("Crc", 0) - before["Crc"] >= 2 * pairs, 0.5, s.group, "the count")
    m.wait_until(lambda: m.rejects(mark) != {}, 1.0, s.group, "a fresh RB_DiagRejects frame")
    counted = m.rejects()["Crc"] - before["Crc"]
    print(f"bad-CRC frames sent in back-to-back pairs: {counted} of {2 * pairs} counted")
    assert counted == 2 * pairs

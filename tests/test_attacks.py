"""Attacks between processes (``-m hil``): what issue 8 reproduced against the real processes.

Each test runs the embedded bus (a broker in this process), a realtime plant and a controller as
separate processes, watched by a monitor connection, and attacks them as an adversary would: a
controller stopped for half a second (SIGSTOP/SIGCONT), a fourth node sending on the controller's IDs,
the bus itself killed and restarted. Every bound comes from the calibration and the plant configuration
plus the scheduling slack stated in tests/test_hil_faults.py (SCHED_SLACK_S).
"""
from __future__ import annotations

import json
import signal
import threading
import time

import can
import pytest

from rideblend_dbc.codec import Codec
from rideblend_dbc.enums import ControllerFault, InverterFault
from test_hil_faults import (ACTIVE, CAL, FAULT, IDS, INV_NAMES, PERIOD_S, PLANT, SCHED_SLACK_S, System,
                             torque_requests)
from vbus_support import BrokerProcess

pytestmark = pytest.mark.hil

RECOVERY_S = CAL.monitor.recovery_ms * 1e-3
LATCH_S = CAL.monitor.fault_latch_ms * 1e-3
STATUS_PERIOD_S = 0.020  # RB_Status cycle (DBC)


def _wait_torque(s: System) -> None:
    m = s.monitor
    mark = m.mark()
    m.wait_until(lambda: any(v >= 1.0 for _, v in torque_requests(m.frames(mark))) and m.state() == ACTIVE,
                 5.0, s.group, "a nonzero torque request while ACTIVE")


def _requests_f(frames):
    return [(f.t_s, f.signals) for f in frames if f.ok and f.name == "RB_TorqueReq_F"]


def test_a_controller_stopped_for_half_a_second_never_acts_on_stale_data(system):
    # The issue: after SIGSTOP 0.5 s / SIGCONT the controller was still ACTIVE and within 3.5 ms sent
    # 8 Enable=1 frames computed from IMU samples 0.48-0.50 s old, which the inverters accepted.
    s, m = system, system.monitor
    _wait_torque(s)
    stale_before = m.rejects().get("Stale", 0)
    t_stop = time.time()
    s.controller.proc.send_signal(signal.SIGSTOP)
    time.sleep(0.5)  # the attack itself: half a second stopped (the plant keeps sending)
    s.controller.proc.send_signal(signal.SIGCONT)
    t_cont = time.time()
    mark_wait = m.mark()
    s.wait_active(RECOVERY_S + 1.0 + SCHED_SLACK_S, mark_wait)
    # (a frame sent just as SIGSTOP arrived may carry a time a little after t_stop; 50 ms later the
    # process was certainly stopped, and it sends nothing until SIGCONT)
    after = [(t, sig) for t, sig in _requests_f(m.frames()) if t > t_stop + 0.05]
    assert after, "the controller sent nothing after SIGCONT"
    # the first frame after the stop already says Enable = 0 and 0 Nm: it saw the timeout first
    t_first, first = after[0]
    assert t_first >= t_cont - 0.05
    # (on failure: the last frames before the stop and the first after it, with their counters and bus
    # times relative to SIGCONT -- a frame that continues the counter was in flight when the stop came)
    around = [(round(1e3 * (f.t_s - t_cont), 2), f.counter, f.signals["RB_TorqueReq_F_Enable"],
               round(f.signals["RB_TorqueReq_F_Left"], 1)) for f in m.frames() if f.ok and f.name == "RB_TorqueReq_F"
              and t_stop - 0.02 <= f.t_s <= t_first + 0.01]
    in_send = first["RB_TorqueReq_F_Enable"] == 1
    if in_send:
        # The one window no check before a send can close: the stop came inside the send of a request
        # checked fresh just before (firmware_py/runner.py). Then 0 Nm must follow it at once, and the
        # controller must have counted the late send (tx_late, checked at the end).
        t_next, nxt = after[1]
        assert nxt["RB_TorqueReq_F_Enable"] == 0 and nxt["RB_TorqueReq_F_Left"] == 0.0, (first, around)
        assert t_next - t_first < 0.001, (first, around)
        after = after[1:]
        t_first = t_next
    else:
        assert first["RB_TorqueReq_F_Left"] == 0.0, (first, around)
    # no Enable = 1 before the full recovery window of fresh data
    enabled = [t for t, sig in after if sig["RB_TorqueReq_F_Enable"] == 1]
    assert enabled and enabled[0] - t_first >= RECOVERY_S - 0.005, (enabled[:1], t_first)
    # the backlog was discarded (counted), not replayed: at least the IMU frames older than 10 ms
    m.wait_until(lambda: m.rejects().get("Stale", 0) - stale_before >= 100, 2.0, s.group,
                 "RB_DiagRejects3_Stale to count the backlog")
    if in_send:
        s.group.stop(s.controller)  # its summary (stdout, at exit) says whether it counted the late send
        summary = json.loads(s.controller.text("stdout").strip().splitlines()[-1])
        assert summary["tx_late"] >= 1, summary
    print(f"first frame {1e3 * (t_first - t_cont):.1f} ms after SIGCONT (Enable 0{', after one that left late' if in_send else ''}), "
          f"re-armed {1e3 * (enabled[0] - t_first):.1f} ms later; stale frames discarded "
          f"{m.rejects()['Stale'] - stale_before}")


class ForeignSender:
    """A fourth node that sends RB_TorqueReq_F/R as the controller does: valid CRC, the controller's
    counter + 1, 1500 Nm with the same sign on both axles (a net force: the car would accelerate)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="rideblend", channel=channel)
        self.codec = Codec()
        self.sent = 0
        #: every payload it sent (to tell its frames from the controller's on the bus)
        self.payloads: set[bytes] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _frame(self, name: str, counter: int) -> can.Message:
        axle = name[-1]
        data = self.codec.encode(name, {f"RB_TorqueReq_{axle}_Enable": 1, f"RB_TorqueReq_{axle}_Left": 1500.0,
                                        f"RB_TorqueReq_{axle}_Right": 1500.0}, counter=counter)
        return can.Message(arbitration_id=IDS[name], data=data, is_extended_id=False)

    def _last_data(self, f) -> bytes:
        return self.codec.encode(f.name, f.signals, counter=f.counter)

    def start(self, monitor) -> None:
        def run() -> None:
            seen = monitor.mark()
            while not self._stop.is_set():
                frames = monitor.frames(seen)
                seen += len(frames)
                for f in frames:  # answer each of the controller's requests with counter + 1
                    if f.name in ("RB_TorqueReq_F", "RB_TorqueReq_R") and f.counter is not None:
                        if bytes(self._last_data(f)) in self.payloads:
                            continue  # (our own frame, seen on the bus)
                        msg = self._frame(f.name, (f.counter + 1) & 15)
                        self.payloads.add(bytes(msg.data))
                        self.bus.send(msg)
                        self.sent += 1
                time.sleep(0.001)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()


def test_a_fourth_sender_on_the_controllers_ids_is_noticed_and_latches_if_it_goes_on(system):
    s, m = system, system.monitor
    _wait_torque(s)
    foreign = ForeignSender(s.channel)
    try:
        foreign_before = m.rejects().get("Foreign", 0)
        pre = m.frames(max(0, m.mark() - 400))
        clean_act_nm = max([abs(f.signals[f"{f.name}_TqActual"]) for f in pre if f.ok and f.name in INV_NAMES] + [0.0])
        mark = m.mark()
        t0 = time.time()
        foreign.start(m)
        # the controller notices within one RB_Status period (+ slack): b11, DEGRADED, zero request
        m.wait_until(lambda: (st := m.last("RB_Status", mark)) is not None
                     and int(st.signals["RB_Status_Faults"]) & ControllerFault.TX_CONFLICT, 2.0, s.group,
                     "RB_Status to report the tx conflict (b11)")
        time.sleep(0.3)
        foreign.stop()
        frames = m.frames(mark)
        st = [f for f in frames if f.ok and f.name == "RB_Status"]
        t_noticed = next(f.t_s for f in st if int(f.signals["RB_Status_Faults"]) & ControllerFault.TX_CONFLICT)
        assert t_noticed - t0 <= STATUS_PERIOD_S + 0.1 + SCHED_SLACK_S
        # once it noticed, the controller's own requests (not the foreign ones) are zero, Enable = 0
        ours = [(f.t_s, f.signals) for f in frames if f.ok and f.name == "RB_TorqueReq_F"
                and bytes(foreign._last_data(f)) not in foreign.payloads]
        late = [sig for t, sig in ours if t > t_noticed]
        assert late and all(sig["RB_TorqueReq_F_Left"] == 0.0 and sig["RB_TorqueReq_F_Enable"] == 0 for sig in late)
        # the inverters see two senders on one ID (a sender conflict) and go to their safe state: the
        # foreign 1500 Nm never builds up (at most the one period before the conflict shows)
        acts = [abs(f.signals[f"{f.name}_TqActual"]) for f in frames if f.ok and f.name in INV_NAMES]
        inv_faults = [int(f.signals[f"{f.name}_Faults"]) for f in frames if f.ok and f.name in INV_NAMES]
        assert any(x & InverterFault.SENDER_CONFLICT for x in inv_faults)
        print(f"tx conflict on RB_Status {1e3 * (t_noticed - t0):.1f} ms after the attack began; "
              f"largest TqActual during it {max(acts):.1f} Nm; foreign frames sent {foreign.sent}")
        # the road's own torque plus one period of the intruder's request at the inverter's slew limit
        assert max(acts) <= clean_act_nm + PLANT.inverter.rate_limit_nm_per_s * PERIOD_S + 1.0
        m.wait_until(lambda: m.rejects().get("Foreign", 0) - foreign_before >= foreign.sent // 2, 2.0, s.group,
                     "RB_DiagRejects3_Foreign to count the foreign frames")
        # 0.3 s of it (less than the latch window): recoverable, ACTIVE again once it stops
        s.wait_active(RECOVERY_S + 1.0 + SCHED_SLACK_S, m.mark())
        # and a sender that goes on for longer than the fault-latch window latches FAULT
        foreign2 = ForeignSender(s.channel)
        try:
            foreign2.start(m)
            m.wait_until(lambda: m.state() == FAULT, LATCH_S + 1.0 + SCHED_SLACK_S, s.group,
                         "FAULT latched by a foreign sender that goes on")
        finally:
            foreign2.close()
        time.sleep(RECOVERY_S * 3)
        assert m.state() == FAULT  # latched: only a restart clears it
    finally:
        foreign.close()


def test_the_bus_killed_and_restarted_brings_the_system_back_to_active(system):
    # A silent peer never latches FAULT: with the bus gone for longer than the latch window every
    # source times out (whatever its last frame said), and a restarted bus brings ACTIVE back.
    s, m = system, system.monitor
    _wait_torque(s)
    host, port = s.broker.host, s.broker.port
    s.broker.close()
    time.sleep(LATCH_S * 1.5)
    s.broker = BrokerProcess(host, port)  # a process of its own, as System starts it
    s.wait_active(5.0 + RECOVERY_S, m.mark())
    assert m.state() == ACTIVE
    for name in INV_NAMES:
        assert m.last(name) is not None


def _lockstep_log(tmp_path, tag: str) -> list[str]:
    from rideblend import hil

    out = tmp_path / tag
    cfg = hil.HilConfig(road_k=4, speed_mps=25, seconds=4, seed=9, mode="lockstep", gain_mode="table",
                        phases=("closed",), out=None, log_dir=out, progress=False)
    report = hil.run_hil(cfg)
    # timestamps and RB_DiagTiming (its payload is the measured wall-clock step time) aside
    return [line.split(" ", 1)[1] for line in open(report["log"]).read().splitlines() if " 210#" not in line]


def test_lockstep_is_bit_identical_with_two_cpu_bound_processes_beside_it(tmp_path):
    # The issue measured 5.09 % against 6.15 % predicted under load: wall-clock guards let one side
    # step without its partner. Now neither side steps without the other, so load only slows it down.
    import subprocess
    import sys

    quiet = _lockstep_log(tmp_path, "quiet")
    hogs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
    try:
        loaded = _lockstep_log(tmp_path, "loaded")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert len(quiet) > 1000
    assert loaded == quiet


def test_frames_that_are_not_classic_data_frames_are_counted_and_never_obeyed(system):
    # The issue: the plant's inverters took CAN-FD and error frames on the torque IDs as requests
    # (1500 Nm applied); remote and extended frames on them still paced lockstep.
    s, m = system, system.monitor
    _wait_torque(s)
    codec = Codec()
    n_each = 50
    kinds = {"fd": dict(is_fd=True), "error": dict(is_error_frame=True), "remote": dict(is_remote_frame=True),
             "extended": dict(is_extended_id=True)}
    before = m.rejects().get("FrameKind", 0)
    mark = m.mark()
    attacker = can.Bus(interface="rideblend", channel=s.channel)
    try:
        for _ in range(n_each):
            for name in ("RB_TorqueReq_F", "RB_TorqueReq_R"):
                axle = name[-1]
                data = codec.encode(name, {f"RB_TorqueReq_{axle}_Enable": 1, f"RB_TorqueReq_{axle}_Left": 1500.0,
                                           f"RB_TorqueReq_{axle}_Right": 1500.0})
                for flags in kinds.values():
                    attacker.send(can.Message(arbitration_id=IDS[name], data=b"" if flags.get("is_remote_frame")
                                              else data, dlc=len(data), **flags))
            time.sleep(0.002)
    finally:
        attacker.shutdown()
    sent = n_each * 2 * len(kinds)
    # the controller counts every one of them (RB_DiagRejects3_FrameKind) and carries on ACTIVE
    m.wait_until(lambda: m.rejects().get("FrameKind", 0) - before >= sent, 2.0, s.group,
                 f"RB_DiagRejects3_FrameKind to count the {sent} frames")
    assert m.rejects()["FrameKind"] - before == sent
    # none of them is taken for data: no E2E, range or foreign-sender bit during the attack (a timeout
    # from the load it puts on a 2-core machine is allowed), and the controller is ACTIVE afterwards
    bad_bits = ControllerFault.IMU_E2E | ControllerFault.IMU_RANGE | ControllerFault.TX_CONFLICT
    assert not any(int(f.signals["RB_Status_Faults"]) & bad_bits for f in m.frames(mark)
                   if f.ok and f.name == "RB_Status")
    s.wait_active(RECOVERY_S + 1.0 + SCHED_SLACK_S, mark)
    # no inverter applied the 1500 Nm: TqActual stays at the road's level (the controller's own requests)
    frames = m.frames(mark)
    reqs = [v for _, v in torque_requests([f for f in frames if f.ok])]
    acts = [abs(f.signals[f"{f.name}_TqActual"]) for f in frames if f.ok and f.name in INV_NAMES]
    assert acts and max(acts) <= max(reqs) + 1.0, (max(acts), max(reqs))
    summary = s.stop_plant_summary()
    ignored = summary["ignored_frames"]
    print(f"plant ignored {ignored}; controller counted {m.rejects()['FrameKind'] - before} of {sent}")
    assert sum(ignored.values()) == sent

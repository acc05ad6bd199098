"""Pure step core of the ride-blend controller.

``step(state, inputs, now_ns) -> (state, outputs)`` does no I/O, reads no clock and logs
nothing; it mutates the preallocated :class:`State` (and its :class:`Outputs`) in place and
returns the same objects, so a cycle allocates nothing. ``now_ns`` is the monotonic time of the
cycle (ns), supplied by the shell (or a fake clock in tests).

Control law: the front axle force F_xf (N) comes from the law the calibration names
(:mod:`firmware_py.laws`: the paper's Eq. (28) F_xf = -Kp * zb_ddot by default, or skyhook, filter,
preview), F_xr = -F_xf. Per motor (two per axle) T = F * R_w / 2, so front torque = F_xf * R_w / 2
and rear = -front, whatever the law. Every limit acts
on the front per-motor torque (one axle force magnitude) before mirroring
(:class:`firmware_py.safety.TorqueLimiter`, then :func:`firmware_py.safety.mirror`), so
rear == -front exactly and there is never a net longitudinal force.

Every limit and window is in time: ``now_ns`` drives the timeouts and windows of the monitor and the
limiter's rate limit (a burst of cycles within one period moves the torque no faster than the rate).

In a cycle without a new accepted IMU sample (a watchdog or timer cycle of the shell) the last
accepted sample is held (the law's last output; ``p`` applies the current Kp to the last sample). A law
is fed accepted samples only, and forgets its state when no sample was accepted for longer than the
IMU timeout (its memory is of road that is no longer under the car); fault handling and the state machine are
:class:`firmware_py.safety.Monitor`. Frames become :class:`Inputs` and :class:`Outputs` become
frames in :mod:`firmware_py.frames`.
"""
from __future__ import annotations

import math
from typing import Any

from firmware_py.calibration import Calibration
from firmware_py.estimator import ROAD_CLASS_UNKNOWN, RoadEstimator
from firmware_py.gain import GainSchedule
from firmware_py.laws import RoadScale, make_law
from firmware_py.safety import Monitor, TorqueLimiter, mirror
from rideblend_dbc.enums import WHEELS, ControllerState, GainMode, ImuStatus, InverterState

N_INVERTERS = len(WHEELS)
_NO_INVERTER_FRAMES = (False,) * N_INVERTERS


class Inputs:
    """One cycle of decoded inputs, filled by the shell from codec output (never bytes).

    ``*_new`` says a frame of that source arrived this cycle (the latest one if several);
    its value fields are then valid for this cycle. ``*_data`` is the frame's payload (a repeated
    counter must repeat it, or two senders share the ID; None: not compared). ``*_e2e_ok`` is the codec's CRC verdict (a bad
    CRC reaches the receive checks, which count it). ``inv_age_ns`` is how long before this cycle the
    frame was on the bus (by its bus timestamp; 0 when unknown, and in lockstep): the torque check
    compares an inverter's TqActual with what was requested before its frame was sent. ``imu_age_ns``:
    how long before ``now_ns`` the shell took the RB_IMU frame off the bus (0 in lockstep and SIL), so
    the IMU timeout runs from then, not from the cycle that used it (a stop in between does not make the
    sample look younger). ``withheld_front``/``withheld_rear``: the shell sent 0 Nm instead of that
    axle's last request (its data had gone stale before it could be sent), so the inverters hold 0 Nm and
    the command starts again from there. ``rej_*`` are frames
    the shell rejected before they could be given to a source, counted this cycle: wrong DLC, unknown
    ID, not a classic 11-bit data frame (``rej_frame_kind``), older than the source's timeout
    (``rej_stale``), or on an ID only the controller transmits (``rej_foreign``: another sender).
    ``overrun`` marks a cycle that follows a skipped deadline. Call :meth:`clear` per cycle.
    Only what a check or the law reads is here (inverter arrays in :data:`WHEELS` order).
    """

    __slots__ = ("imu_new", "imu_e2e_ok", "imu_counter", "imu_status", "imu_zb_ddot_mps2", "imu_pitch_rate_radps",
                 "imu_data", "imu_age_ns", "speed_new", "speed_e2e_ok", "speed_counter", "speed_mps", "speed_data",
                 "inv_new", "inv_e2e_ok", "inv_counter", "inv_state", "inv_tq_avail_nm", "inv_tq_actual_nm", "inv_data",
                 "inv_age_ns", "rej_dlc", "rej_unknown_id", "rej_frame_kind", "rej_stale", "rej_foreign", "overrun",
                 "withheld_front", "withheld_rear")

    def __init__(self) -> None:
        self.imu_new = False
        self.imu_e2e_ok = True
        self.imu_counter = 0
        self.imu_status = ImuStatus.OK.value
        self.imu_zb_ddot_mps2 = 0.0
        self.imu_pitch_rate_radps = 0.0
        self.imu_data: object = None
        self.imu_age_ns = 0
        self.speed_new = False
        self.speed_e2e_ok = True
        self.speed_counter = 0
        self.speed_mps = 0.0
        self.speed_data: object = None
        # list[Any]: a list takes any item, and the checks judge each (a garbage state is a fault, never an
        # exception): typed items would be checked, and raise, where compiled code reads them
        self.inv_new: list[Any] = [False] * N_INVERTERS
        self.inv_e2e_ok: list[Any] = [True] * N_INVERTERS
        self.inv_counter: list[Any] = [0] * N_INVERTERS
        self.inv_state: list[Any] = [InverterState.OFF.value] * N_INVERTERS
        self.inv_tq_avail_nm: list[Any] = [0.0] * N_INVERTERS
        self.inv_tq_actual_nm: list[Any] = [0.0] * N_INVERTERS
        self.inv_age_ns: list[Any] = [0] * N_INVERTERS
        self.inv_data: list[object] = [None] * N_INVERTERS
        self.rej_dlc = 0
        self.rej_unknown_id = 0
        self.rej_frame_kind = 0
        self.rej_stale = 0
        self.rej_foreign = 0
        self.overrun = False
        self.withheld_front = False
        self.withheld_rear = False

    def clear(self) -> None:
        """Reset the per-cycle flags and counts (values are left as they are)."""
        self.imu_new = False
        self.speed_new = False
        self.inv_new[:] = _NO_INVERTER_FRAMES  # in place (the list stays the one the shell fills)
        self.rej_dlc = 0
        self.rej_unknown_id = 0
        self.rej_frame_kind = 0
        self.rej_stale = 0
        self.rej_foreign = 0
        self.overrun = False
        self.withheld_front = False
        self.withheld_rear = False


class Outputs:
    """Commands and status of one cycle (torques in Nm per motor, Kp in kg).

    ``law`` is the running law's RB_Status_Law code, ``law_scale`` its road scale (1.0 for ``p``, whose
    adaptation is Kp), ``force_front_n`` the law's F_xf before any limit, ``kp`` the P gain of the loop
    (for a law other than ``p``: the one the estimator assumes, see :meth:`firmware_py.laws.PLaw.loop_kp`).
    """

    __slots__ = ("torque_front_nm", "torque_rear_nm", "enable", "state", "faults", "kp",
                 "k_hat", "k_hat_valid", "road_class", "gain_mode", "soft_limit_nm",
                 "thermal_derated", "request_front_nm", "law", "law_scale", "force_front_n")

    def __init__(self) -> None:
        self.torque_front_nm = 0.0
        self.torque_rear_nm = 0.0
        self.enable = False
        self.state = ControllerState.INIT
        self.faults = 0
        self.kp = 0.0
        self.k_hat = math.nan
        self.k_hat_valid = False
        self.road_class = ROAD_CLASS_UNKNOWN
        self.gain_mode = GainMode.FIXED.value  # set from the calibration by State
        self.soft_limit_nm = 0.0
        self.thermal_derated = False
        self.request_front_nm = 0.0
        self.law = 0  # set from the calibration by State
        self.law_scale = 1.0
        self.force_front_n = 0.0


class State:
    """All mutable controller state, preallocated by :func:`make_state`."""

    __slots__ = ("cal", "monitor", "limiter", "estimator", "gain", "outputs", "last_ns",
                 "period_s", "half_wheel_radius_m", "zb_ddot_mps2", "cycles", "law", "scale", "law_sample_ns",
                 "law_stale_ns")

    def __init__(self, cal: Calibration) -> None:
        self.cal = cal
        self.period_s = cal.control.period_s
        self.half_wheel_radius_m = 0.5 * cal.control.wheel_radius_m
        self.monitor = Monitor(cal)
        # a gap between cycles longer than the IMU timeout is a stall: start again from 0 Nm
        self.limiter = TorqueLimiter(cal.limits, self.period_s, stall_s=cal.monitor.imu_timeout_ms * 1e-3)
        self.estimator = RoadEstimator(cal)
        self.gain = GainSchedule(cal)
        self.outputs = Outputs()
        self.outputs.gain_mode = self.gain.mode_code
        self.outputs.kp = self.gain.kp
        self.law = make_law(cal)
        self.scale = RoadScale(cal)
        self.outputs.law = self.law.code.value
        #: the time of the last sample the law was fed, and the gap after which it starts from rest
        self.law_sample_ns: int | None = None
        self.law_stale_ns = int(round(cal.monitor.imu_timeout_ms * 1e6))
        self.last_ns: int | None = None
        self.zb_ddot_mps2 = 0.0
        self.cycles = 0


def make_state(cal: Calibration) -> State:
    """Fresh controller state (state INIT, zero torque) for a validated calibration."""
    return State(cal)


def step(state: State, inputs: Inputs, now_ns: int) -> tuple[State, Outputs]:
    """One control cycle at monotonic time ``now_ns`` (ns). Never raises for any Inputs
    content of the declared types; returns the (mutated) state and its outputs."""
    period_s = state.period_s
    last = state.last_ns
    dt_s = (now_ns - last) * 1e-9 if last is not None else period_s
    state.last_ns = now_ns
    state.cycles += 1

    est = state.estimator
    limiter = state.limiter
    mon = state.monitor
    if inputs.withheld_front or inputs.withheld_rear:
        # the inverters were sent 0 Nm instead of the last request (or it did not leave): ramp from there,
        # and compare what they report with what they were sent (before this cycle's torque check)
        limiter.torque_nm = 0.0
        if inputs.withheld_front:
            mon.history.amend_last(0.0)
    mon.update(inputs, now_ns, limiter.derated, est.clamped)
    if mon.drop_torque:  # a foreign sender on our IDs: no ramp, request nothing from now on
        limiter.torque_nm = 0.0

    law = state.law
    scale = state.scale
    if mon.imu_good:
        zb = mon.zb_ddot_mps2
        state.zb_ddot_mps2 = zb
        est.push(zb)
        last_sample = state.law_sample_ns
        if last_sample is not None and now_ns - last_sample > state.law_stale_ns:
            law.reset()  # no sample for longer than the IMU timeout: its memory is of other road
        state.law_sample_ns = now_ns
        law.push(zb, inputs.imu_pitch_rate_radps, mon.speed_mps)
        # The loop gain the plant actually saw: 0 while the controller does not actuate.
        est.estimate(mon.speed_mps, law.loop_kp(state.gain.kp, scale.value) if mon.permitted else 0.0)

    gain = state.gain
    kp = gain.update(est.k_hat, est.valid, dt_s)
    s = scale.update(est.k_hat, est.valid, dt_s)

    # The law's F_xf (held between samples) per front motor: T = F_xf * R_w / 2.
    force = law.force_n(kp, s)
    request = force * state.half_wheel_radius_m
    front = limiter.step(request, mon.permitted, mon.avail_nm, dt_s)
    mon.history.record(now_ns, front)

    out = state.outputs
    out.torque_front_nm, out.torque_rear_nm = mirror(front)
    out.enable = mon.permitted or front != 0.0
    out.state = mon.state
    out.faults = mon.faults
    out.kp = law.loop_kp(kp, s)
    out.law_scale = law.applied_scale(s)
    out.force_front_n = force
    out.k_hat = est.k_hat
    out.k_hat_valid = est.valid
    out.road_class = est.road_class
    out.soft_limit_nm = limiter.soft_limit_nm
    out.thermal_derated = limiter.derated
    out.request_front_nm = request
    return state, out


__all__ = ["N_INVERTERS", "Inputs", "Outputs", "State", "make_state", "step"]

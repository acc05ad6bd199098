"""Frames to Inputs, Outputs to frames: the controller's two ends of the bus (openpilot's
carstate / carcontroller split).

:class:`FrameReader` turns each received python-can message into fields of
:class:`firmware_py.core.Inputs` (through the contract's codec: CRC, DLC and ranges are judged
there, counters and plausibility in the safety layer). :class:`FrameWriter` turns
:class:`firmware_py.core.Outputs` and the runner's diagnostics into the signal dicts of the frames
the controller sends, clipped to the DBC's ranges. Neither sends, sleeps or reads a clock (the shell
passes the wall-clock time a frame's bus timestamp is compared with).

What the reader refuses before any source sees it, each counted in :class:`Inputs`: a frame that is not
a classic 11-bit data frame (CAN FD, error, remote, extended: ``rej_frame_kind``), an unknown ID, a wrong
DLC, a frame on an ID the controller itself transmits (``rej_foreign``: someone else is sending as us;
our own frames never come back, python-can marks any echo ``is_rx=False``), and a frame older than its
source's timeout by its bus timestamp (``rej_stale``: a backlog after a stall is discarded, never
replayed; a message without a timestamp, python-can's 0.0, is not judged by age; one whose timestamp
is no time -- NaN, infinite, negative -- is refused as stale).
"""
from __future__ import annotations

import math

import can

from firmware_py.core import Inputs, Outputs
from firmware_py.safety import ALLOWED_TX_IDS, Diagnostics
from rideblend_dbc.codec import Codec, DecodeFault
from rideblend_dbc.enums import WHEELS, ImuStatus

#: RB_IMU_Status given to the core for an SNA status (not a value of the DBC table: implausible).
_IMU_STATUS_SNA = 15
#: INV_xx_Status_State given to the core for an implausible or SNA state (treated as FAULT).
_INV_STATE_BAD = 255


class FrameReader:
    """Decodes received frames into an :class:`Inputs` (the shell calls :meth:`ingest` per frame)."""

    def __init__(self, codec: Codec, max_age_s: dict[str, float] | None = None) -> None:
        """``max_age_s``: per source message name, the age (s) above which a frame is stale (its
        receive timeout); a source not in it is never judged by age."""
        self.codec = codec
        self.imu_id = codec.frame_ids["RB_IMU"]
        self._inv_index = {f"INV_{w}_Status": i for i, w in enumerate(WHEELS)}
        self._own_ids = ALLOWED_TX_IDS
        ids = codec.frame_ids
        self._max_age_s = {ids[name]: age for name, age in (max_age_s or {}).items()}
        #: how long the last frame that passed :meth:`ingest`'s age check had been on the bus (ns, by its
        #: bus timestamp; 0 when unknown or not judged)
        self.last_age_ns = 0

    def ingest(self, msg: can.Message, inp: Inputs, now_wall_s: float | None = None) -> bool:
        """Decode one received frame into ``inp``; True if it was an (accepted) RB_IMU frame.

        ``now_wall_s``: the wall-clock time (``time.time()``) to judge the frame's bus timestamp by
        (None: ages are not judged, as in lockstep where time is simulated)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            inp.rej_frame_kind += 1
            return False
        fid = msg.arbitration_id
        if msg.dlc != len(msg.data):  # a DLC field that is not the payload's length: malformed
            inp.rej_dlc += 1
            return False
        if fid in self._own_ids and msg.is_rx:
            inp.rej_foreign += 1
            return False
        d = self.codec.decode(fid, msg.data)
        fault = d.fault
        if fault is DecodeFault.UNKNOWN_ID:
            inp.rej_unknown_id += 1
            return False
        if fault is DecodeFault.DLC:
            inp.rej_dlc += 1
            return False
        age_ns = 0
        if now_wall_s is not None:
            # (after the format checks: a malformed frame is counted as malformed, however old)
            limit = self._max_age_s.get(fid)
            ts = msg.timestamp
            if limit is not None and ts != 0.0:  # 0.0: python-can's "no timestamp"
                age_s = now_wall_s - ts
                # a timestamp that is no time (NaN, infinite, negative) gives no age: judged stale too,
                # or a forged or broken one would carry a frame of any age past the check
                if not (age_s <= limit and 0.0 < ts < math.inf):
                    inp.rej_stale += 1
                    return False
                if age_s > 0.0:
                    age_ns = int(age_s * 1e9)
        self.last_age_ns = age_ns
        name = d.name
        sig = d.signals
        counter = d.counter
        # the codec gives a counter for every frame that carries one; a frame without one fails E2E
        e2e_ok = bool(d.e2e_ok) and counter is not None
        if counter is None:
            counter = 0
        if name == "RB_IMU":
            inp.imu_new = True
            inp.imu_e2e_ok = e2e_ok
            inp.imu_counter = counter
            inp.imu_data = msg.data
            st = sig.get("RB_IMU_Status", ImuStatus.FAULT)  # (the codec fills every signal)
            inp.imu_status = int(st) if st == st else _IMU_STATUS_SNA
            zb = sig.get("RB_IMU_ZbDdot", math.nan)
            # a value outside the DBC range is implausible: the core counts it as a range reject
            inp.imu_zb_ddot_mps2 = math.inf if fault is DecodeFault.RANGE else zb
            # SNA is NaN: for a law that reads the pitch rate the monitor judges that sample implausible
            # (a RANGE fault already makes the whole sample implausible through zb_ddot)
            inp.imu_pitch_rate_radps = sig.get("RB_IMU_PitchRate", math.nan)
            return True
        if name == "ESC_VehSpeed":
            inp.speed_new = True
            inp.speed_e2e_ok = e2e_ok
            inp.speed_counter = counter
            inp.speed_data = msg.data
            v = sig.get("ESC_VehSpeed_Speed", math.nan)
            inp.speed_mps = math.inf if fault is DecodeFault.RANGE else v
            return False
        i = self._inv_index.get(name) if name is not None else None
        if i is not None:
            inp.inv_new[i] = True
            inp.inv_e2e_ok[i] = e2e_ok
            inp.inv_counter[i] = counter
            inp.inv_data[i] = msg.data
            stv = sig.get(f"{name}_State", math.nan)
            # out-of-range content from an inverter is treated like an inverter fault
            inp.inv_state[i] = int(stv) if stv == stv and fault is None else _INV_STATE_BAD
            inp.inv_tq_avail_nm[i] = sig.get(f"{name}_TqAvail", math.nan)
            act = sig.get(f"{name}_TqActual", math.nan)
            inp.inv_tq_actual_nm[i] = math.nan if fault is not None else act  # NaN: a mismatch
            inp.inv_age_ns[i] = age_ns
        return False


class FrameWriter:
    """Signal dicts of the controller's frames (preallocated: the loop refills them every cycle)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.torque_front = {"RB_TorqueReq_F_Enable": 0, "RB_TorqueReq_F_Left": 0.0, "RB_TorqueReq_F_Right": 0.0}
        self.torque_rear = {"RB_TorqueReq_R_Enable": 0, "RB_TorqueReq_R_Left": 0.0, "RB_TorqueReq_R_Right": 0.0}
        self.status = {n: 0 for n in codec.signal_names("RB_Status")}
        self.timing = {n: 0 for n in codec.signal_names("RB_DiagTiming")}
        self.rejects = {n: 0 for n in codec.signal_names("RB_DiagRejects")}
        self.rejects2 = {n: 0 for n in codec.signal_names("RB_DiagRejects2")}
        self.rejects3 = {n: 0 for n in codec.signal_names("RB_DiagRejects3")}
        # which Diagnostics counter each rejection signal carries (a table, not a line per signal)
        self._reject_table = tuple((frame, tuple((sig, counter) for sig, counter in pairs)) for frame, pairs in (
            (self.rejects, (("RB_DiagRejects_Crc", "crc"), ("RB_DiagRejects_Counter", "counter"),
                            ("RB_DiagRejects_Timeout", "timeout"), ("RB_DiagRejects_Range", "range"))),
            (self.rejects2, (("RB_DiagRejects2_Dlc", "dlc"), ("RB_DiagRejects2_Frozen", "frozen"),
                             ("RB_DiagRejects2_UnknownId", "unknown_id"), ("RB_DiagRejects2_Sna", "sna"))),
            (self.rejects3, (("RB_DiagRejects3_Stale", "stale"), ("RB_DiagRejects3_Foreign", "foreign"),
                             ("RB_DiagRejects3_FrameKind", "frame_kind"), ("RB_DiagRejects3_Mismatch", "mismatch")))))
        # counters wrap at the signal's raw range (uint16: 65536), as the DBC comments say
        self._wrap = codec.signal("RB_DiagRejects_Crc").raw_max
        self._faults_mask = codec.signal("RB_Status_Faults").raw_max

    def zero_torque(self) -> tuple[dict, dict]:
        """Enable = 0 and 0 Nm on both axles (the frames of every exit)."""
        return self.zero_axle(self.torque_front), self.zero_axle(self.torque_rear)

    @staticmethod
    def zero_axle(signals: dict) -> dict:
        """Enable = 0 and 0 Nm in one axle's request *signals* (in place; returned)."""
        for k in signals:
            signals[k] = 0 if k.endswith("_Enable") else 0.0
        return signals

    def torque(self, out: Outputs) -> tuple[dict, dict]:
        """RB_TorqueReq_F/R: both motors of an axle get the axle's torque."""
        en = 1 if out.enable else 0
        f = self.torque_front
        f["RB_TorqueReq_F_Enable"] = en
        f["RB_TorqueReq_F_Left"] = out.torque_front_nm
        f["RB_TorqueReq_F_Right"] = out.torque_front_nm
        r = self.torque_rear
        r["RB_TorqueReq_R_Enable"] = en
        r["RB_TorqueReq_R_Left"] = out.torque_rear_nm
        r["RB_TorqueReq_R_Right"] = out.torque_rear_nm
        return f, r

    def status_signals(self, out: Outputs) -> dict:
        """RB_Status: state, gain mode, road class, law, k_hat and Kp (clipped to their DBC ranges), faults."""
        clip = self.codec.clip
        s = self.status
        s["RB_Status_State"] = out.state
        s["RB_Status_GainMode"] = out.gain_mode
        s["RB_Status_Law"] = out.law
        s["RB_Status_RoadClass"] = out.road_class
        s["RB_Status_KHat"] = clip("RB_Status_KHat", out.k_hat if out.k_hat_valid else 0.0)
        s["RB_Status_Kp"] = clip("RB_Status_Kp", out.kp)
        s["RB_Status_Faults"] = out.faults & self._faults_mask
        return s

    def timing_signals(self, step_us: int, step_us_max: int, lateness_us_max: int, overruns: int) -> dict:
        """RB_DiagTiming: times saturate at the signal's maximum, the overrun count wraps."""
        clip = self.codec.clip
        t = self.timing
        t["RB_DiagTiming_StepTime"] = clip("RB_DiagTiming_StepTime", step_us)
        t["RB_DiagTiming_StepTimeMax"] = clip("RB_DiagTiming_StepTimeMax", step_us_max)
        t["RB_DiagTiming_LatenessMax"] = clip("RB_DiagTiming_LatenessMax", lateness_us_max)
        t["RB_DiagTiming_Overruns"] = overruns & self._wrap
        return t

    def reject_signals(self, d: Diagnostics) -> tuple[dict, dict, dict]:
        """RB_DiagRejects, RB_DiagRejects2 and RB_DiagRejects3: the rejection counters, wrapping."""
        w = self._wrap
        for frame, pairs in self._reject_table:
            for signal, counter in pairs:
                frame[signal] = getattr(d, counter) & w
        a, b, c = self.rejects, self.rejects2, self.rejects3
        return a, b, c

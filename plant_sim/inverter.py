"""One Elaphe L1500 inverter as the bus sees it: request checks, sender conflicts, state machine,
thermal limit, lag.

Pure: time is passed in as ``now_ns``, nothing is sent here (:mod:`plant_sim.process` sends the
status the plant reports). States and fault bits are the contract's
(:class:`rideblend_dbc.enums.InverterState`, :class:`~rideblend_dbc.enums.InverterFault`); the
ratings default to the motor the DBC drives (:mod:`rideblend_dbc.hardware`).

**Sender conflict** (fault bit SENDER_CONFLICT). One sender's alive counter on one CAN ID rises by
1 per frame (a few more after lost frames) and a CAN bus never reorders one node's frames of one
ID, so with a valid CRC two things can only come from a second sender:

* *repeat with another payload*: the counter of the last tracked frame again, but other signal
  values (the same values again are a stale repeat: rejected as ``counter``, no conflict);
* *interleaving*: a counter that is a wrong sequence after the last tracked frame but a valid
  successor (1..``max_counter_delta``) of the frame before it -- the last frame was inserted
  into someone else's sequence;
* *stepping back*: one sender never steps backwards, so a counter 1..``max_counter_delta`` behind
  (or equal to) a tracked frame of the last ``request_timeout_ms`` -- or a wrong sequence after
  the last frame that continues (1..``max_counter_delta``) an earlier one of that window -- is a
  second sequence. A single sender would have to advance its counter by 16 - ``max_counter_delta``
  (13) or more inside the timeout for this to fire: at one frame per control period that is
  more than 20 ms of frames inside the 10 ms window (losing 13+ frames in a row times the
  tracking out first). A restart without a silence whose counter lands just behind the old one
  is therefore a conflict too (it cannot be told from a second sender); a restart after
  ``request_timeout_ms`` of silence starts afresh.

"Tracked" frames are those with a good DLC, CRC and range (SNA ones included); the tracking is
forgotten after ``request_timeout_ms`` without one, so a restarted controller starts afresh. The
first frame of a second sender is indistinguishable from the real one's and is used (for at most
one request period); the next frame of either sender reveals the conflict.

**Conflict state.** A revealing frame at time t_c starts (or restarts) the hold: while
``now_ns - t_c < conflict_hold_ms`` (bounded by ``config.CONFLICT_HOLD_MS_MAX``) the torque target
is zero at once (the request in effect may be the intruder's: no ramp from it), the state is FAULT
with SENDER_CONFLICT set, and no request is used (each otherwise valid one is rejected as
``conflict``; tracking goes on, so a conflict that continues keeps restarting the hold and never
clears). The request is dropped on entry: after the hold the inverter is READY (zero torque) until
the next valid request arrives, or FAULT/timeout if none has come for ``request_timeout_ms``.
``conflicts`` counts conflict episodes (entries).
"""
from __future__ import annotations

import math

from plant_sim.config import InverterConfig, PlantConfigError
from rideblend_dbc import e2e
from rideblend_dbc.codec import DecodeFault, Decoded, default_codec
from rideblend_dbc.enums import WHEELS, InverterFault, InverterState

OFF, READY, RUNNING, DERATED, FAULT = InverterState
# plain ints: the per-period bit arithmetic stays in C (IntFlag operators are Python code)
FAULT_TIMEOUT = InverterFault.REQUEST_TIMEOUT.value
FAULT_E2E = InverterFault.E2E.value
FAULT_OVERTEMP = InverterFault.OVER_TEMPERATURE.value
FAULT_DERATING = InverterFault.DERATING.value
FAULT_RANGE = InverterFault.RANGE.value
FAULT_CONFLICT = InverterFault.SENDER_CONFLICT.value

_MODULO = e2e.COUNTER_MODULO

#: Reasons a torque request is rejected, in summary order (``conflict``: otherwise valid, not used
#: because a sender conflict holds).
REJECT_REASONS = ("crc", "counter", "range", "sna", "dlc", "conflict")
#: Tracked frames remembered for the stepping-back check (module docstring): more than one
#: sender's frames in ``request_timeout_ms`` (5 at 10 ms / 2 ms) plus an intruder's.
HISTORY = 8


class Inverter:
    """One Elaphe L1500 inverter (pure; time is passed in as ``now_ns``).

    Requests: :meth:`receive` (a decoded CAN frame: CRC/DLC/range via the codec, alive counter via
    :func:`rideblend_dbc.e2e.check_counter`, sender conflict (module docstring), SNA) or
    :meth:`accept` (an already checked request, SIL).
    :meth:`step` then runs one period: thermal model -> TqAvail, state machine, target (rate
    limit, then the thermal limit; zero during a sender conflict; ramp to zero on
    timeout/over-temperature, zero when disabled), first-order lag. ``start_nm``/``target_nm`` describe the period for the body model,
    ``torque_nm`` is the actual torque at its end.
    """

    __slots__ = ("cfg", "_ambient_degc", "_peak_nm", "_derate_start_degc", "_overtemp_fault_degc", "name",
                 "sig_enable", "sig_torque", "_dt_s", "_timeout_ns", "_ramp", "_rate", "_e_dt",
                 "_k_th", "_rise_per_nm2", "_window_ns", "prev_counter", "req_enable", "req_torque_nm",
                 "last_accept_ns", "last_e2e_err_ns", "last_range_ns", "rejected", "accepted", "state",
                 "faults", "temp_degc", "tq_avail_nm", "target_nm", "start_nm", "torque_nm", "_overtemp", "_codec",
                 "_status_names", "_hold_ns", "prev2_counter", "prev_values", "last_tracked_ns", "last_valid_ns",
                 "last_conflict_ns", "conflicts", "_recent")

    def __init__(self, cfg: InverterConfig, period_s: float, name: str = "FL") -> None:
        if name not in WHEELS:
            raise PlantConfigError("inverter name", name, f"one of {', '.join(WHEELS)}")
        self.cfg = cfg
        self.name = name
        axle = "F" if name[0] == "F" else "R"
        side = "Left" if name[1] == "L" else "Right"
        self.sig_enable = f"RB_TorqueReq_{axle}_Enable"
        self.sig_torque = f"RB_TorqueReq_{axle}_{side}"
        self._dt_s = period_s
        self._timeout_ns = int(round(cfg.request_timeout_ms * 1e6))
        self._window_ns = int(round(cfg.status_period_ms * 1e6))
        self._hold_ns = int(round(cfg.conflict_hold_ms * 1e6))
        self._ramp = cfg.ramp_down_nm_per_s * period_s
        self._rate = cfg.rate_limit_nm_per_s * period_s
        tau = cfg.torque_tau_ms * 1e-3
        self._e_dt = math.exp(-period_s / tau) if tau > 0 else 0.0
        self._k_th = -math.expm1(-period_s / cfg.thermal_tau_s)
        self._rise_per_nm2 = cfg.rise_at_continuous_k / cfg.continuous_torque_nm ** 2
        # the config's figures the step reads, as this object's floats (compiled: a config attribute is a
        # dictionary look-up and a float object each time, four times per inverter per step)
        self._ambient_degc = float(cfg.ambient_degc)
        self._peak_nm = float(cfg.peak_torque_nm)
        self._derate_start_degc = float(cfg.derate_start_degc)
        self._overtemp_fault_degc = float(cfg.overtemp_fault_degc)
        self.prev_counter: int | None = None
        self.prev2_counter: int | None = None  # the tracked frame's counter before prev_counter
        self.prev_values: tuple | None = None  # signal values of the last tracked frame
        self.last_tracked_ns: int | None = None
        self.last_valid_ns: int | None = None  # last request that passed every check (used or held off)
        self.last_conflict_ns: int | None = None
        self.conflicts = 0
        # (counter, arrival ns) of the tracked frames before the last one, newest last (<= HISTORY)
        self._recent: list[tuple[int, int]] = []
        self.req_enable = False
        self.req_torque_nm = 0.0
        self.last_accept_ns: int | None = None
        self.last_e2e_err_ns: int | None = None
        self.last_range_ns: int | None = None
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.state = OFF
        self._codec = default_codec()
        self._status_names = tuple(f"INV_{name}_Status_{s}" for s in ("State", "TqActual", "TqAvail", "Temp", "Faults"))
        self.faults = 0
        self.temp_degc = cfg.ambient_degc
        self.tq_avail_nm = cfg.peak_torque_nm
        self.target_nm = 0.0
        self.start_nm = 0.0
        self.torque_nm = 0.0
        self._overtemp = False

    def reject(self, reason: str, now_ns: int) -> bool:
        """Count a frame rejected for *reason* (one of :data:`REJECT_REASONS`) at ``now_ns``;
        the process shell uses it for frames it never decodes (a wrong DLC). Returns False."""
        return self._reject(reason, now_ns)

    def _reject(self, reason: str, now_ns: int) -> bool:
        self.rejected[reason] += 1
        if reason in ("crc", "counter"):
            self.last_e2e_err_ns = now_ns
        elif reason == "range":
            self.last_range_ns = now_ns
        return False

    def conflict_held(self, now_ns: int) -> bool:
        """True while a sender conflict holds at ``now_ns`` (module docstring)."""
        t = self.last_conflict_ns
        return t is not None and now_ns - t < self._hold_ns

    def _conflict(self, now_ns: int) -> None:
        if not self.conflict_held(now_ns):
            self.conflicts += 1
        self.last_conflict_ns = now_ns
        self.req_enable = False  # the request in effect may be the intruder's
        self.req_torque_nm = 0.0

    def receive(self, d: Decoded, now_ns: int, use: bool = True) -> bool:
        """Check one decoded RB_TorqueReq_x frame; True if accepted. Rejections are counted.

        Order: DLC/CRC/range (codec), counter and sender conflict, SNA, conflict hold. A frame
        that reveals a conflict is rejected as ``sna`` if it is one, else as ``conflict``.
        ``use=False`` (a frame too old to act on, judged by the caller): checked and tracked like
        any other -- so the counter sequence has no gap and a second sender is still seen -- but
        never accepted and not counted as valid (the request timeout runs on); returns False.
        """
        if d.fault is not None:
            reason = {DecodeFault.CRC: "crc", DecodeFault.RANGE: "range"}.get(d.fault, "dlc")
            return self._reject(reason, now_ns)
        last = self.last_tracked_ns
        recent = self._recent
        if last is not None and now_ns - last > self._timeout_ns:
            self.prev_counter = self.prev2_counter = self.prev_values = None  # a new sender may start afresh
            recent.clear()
        c = d.counter
        if c is None:  # a frame without an alive counter cannot be put in sequence (not one in our DBC)
            return self._reject("counter", now_ns)
        values: tuple[float | int | None, ...] = tuple(d.signals.values())
        for v in values:
            if v != v:  # an SNA value (nan != nan): the tuple holds None for it
                values = tuple(None if x != x else x for x in values)
                break
        max_delta = self.cfg.max_counter_delta
        prev = self.prev_counter
        # e2e.check_counter, inlined (every request frame, at each inverter): no previous counter INITIAL,
        # delta 0 REPEATED, 1..max_delta OK, else WRONG_SEQUENCE
        delta = -1 if prev is None else (c - prev) % _MODULO
        wrong_sequence = delta > max_delta
        revealed = False
        if delta == 0:
            if values == self.prev_values:
                return self._reject("counter", now_ns)  # stale: the same frame again
            revealed = True  # the same counter with other data: a second sender
        elif wrong_sequence:
            p2 = self.prev2_counter
            # continues the sequence the last frame broke into, or steps back behind the last frame
            revealed = ((p2 is not None and 1 <= (c - p2) % _MODULO <= max_delta)
                        or delta >= _MODULO - max_delta)
        if not revealed and prev is not None:
            revealed = self._steps_back(c, now_ns, wrong_sequence)
        if revealed:
            self._conflict(now_ns)
        if prev is not None and last is not None:  # (set together: a previous frame was tracked)
            recent.append((prev, last))
            if len(recent) > HISTORY:
                del recent[0]
        self.prev2_counter, self.prev_counter, self.prev_values = prev, c, values
        self.last_tracked_ns = now_ns
        if wrong_sequence and not revealed:
            return self._reject("counter", now_ns)  # resynchronised to the new sequence
        tq = d.signals.get(self.sig_torque, math.nan)
        en = d.signals.get(self.sig_enable, math.nan)
        if tq != tq or en != en:
            return self._reject("sna", now_ns)
        if not use:
            return False
        self.last_valid_ns = now_ns
        t_conflict = self.last_conflict_ns
        if t_conflict is not None and now_ns - t_conflict < self._hold_ns:  # conflict_held(now_ns), inlined
            self.rejected["conflict"] += 1
            return False
        self.accept(bool(en), float(tq), now_ns)
        return True

    def _steps_back(self, c: int, now_ns: int, wrong_sequence: bool) -> bool:
        """True if counter ``c`` is a second sequence against the tracked frames before the last
        one within ``request_timeout_ms`` (module docstring: *stepping back*)."""
        max_delta = self.cfg.max_counter_delta
        behind = _MODULO - max_delta
        oldest = now_ns - self._timeout_ns
        for counter, t in self._recent:
            if t < oldest:
                continue
            delta = (c - counter) % _MODULO  # e2e.counter_delta(counter, c), inlined (every entry of every frame)
            if delta == 0 or delta >= behind or (wrong_sequence and delta <= max_delta):
                return True
        return False

    def accept(self, enable: object, torque_nm: float, now_ns: int) -> None:
        """Take a checked request (the SIL path); ``enable`` by its truth (1 and numpy's bools too)."""
        self.req_enable = bool(enable)
        self.req_torque_nm = torque_nm
        self.last_accept_ns = now_ns
        self.last_valid_ns = now_ns
        self.accepted += 1
        if not -self._peak_nm <= torque_nm <= self._peak_nm:
            self.last_range_ns = now_ns

    def step(self, now_ns: int) -> None:
        """One period starting at ``now_ns``: updates state, faults, TqAvail, target and torque."""
        cfg = self.cfg
        t0 = self.torque_nm
        self.start_nm = t0
        # winding temperature: first order towards the torque's steady-state rise (~ torque^2)
        temp = self.temp_degc
        temp += (self._ambient_degc + self._rise_per_nm2 * t0 * t0 - temp) * self._k_th
        self.temp_degc = temp
        peak = self._peak_nm
        # below the derating start TqAvail is the peak (InverterConfig.torque_avail_nm's first branch)
        avail = peak if temp <= self._derate_start_degc else cfg.torque_avail_nm(temp)
        self.tq_avail_nm = avail
        if temp > self._overtemp_fault_degc:
            self._overtemp = True
        elif self._overtemp and temp < cfg.derate_full_degc:
            self._overtemp = False
        overtemp = self._overtemp
        faults = 0
        prev = self.target_nm
        valid = self.last_valid_ns
        timed_out = valid is not None and now_ns - valid > self._timeout_ns
        t_conflict = self.last_conflict_ns
        if t_conflict is not None and now_ns - t_conflict < self._hold_ns:  # conflict_held(now_ns)
            # zero at once, not a ramp: the request in effect may be the intruder's
            state, tgt = FAULT, 0.0
            faults |= FAULT_CONFLICT | (FAULT_OVERTEMP if overtemp else 0) | (FAULT_TIMEOUT if timed_out else 0)
        elif overtemp or timed_out:
            state = FAULT
            faults |= (FAULT_OVERTEMP if overtemp else 0) | (FAULT_TIMEOUT if timed_out else 0)
            r = self._ramp
            tgt = prev - r if prev > r else (prev + r if prev < -r else 0.0)
        elif self.last_accept_ns is None:
            state, tgt = OFF, 0.0
        elif not self.req_enable:
            state, tgt = READY, 0.0
        else:
            req = self.req_torque_nm
            r = self._rate
            tgt = prev + r if req > prev + r else (prev - r if req < prev - r else req)
            if tgt > avail:
                tgt = avail
            elif tgt < -avail:
                tgt = -avail
            state = DERATED if avail < peak else RUNNING
        if avail < peak:
            faults |= FAULT_DERATING
        w = self._window_ns
        t_err = self.last_e2e_err_ns
        if t_err is not None and now_ns - t_err < w:
            faults |= FAULT_E2E
        t_err = self.last_range_ns
        if t_err is not None and now_ns - t_err < w:
            faults |= FAULT_RANGE
        self.state = state
        self.faults = faults
        self.target_nm = tgt
        self.torque_nm = tgt + (t0 - tgt) * self._e_dt

    def status_signals(self) -> dict[str, float | int]:
        """INV_xx_Status application signals (clipped to the DBC ranges)."""
        clip = self._codec.clip
        n_state, n_act, n_avail, n_temp, n_faults = self._status_names
        return {
            n_state: self.state,
            n_act: clip(n_act, self.torque_nm),
            n_avail: clip(n_avail, self.tq_avail_nm),
            n_temp: clip(n_temp, self.temp_degc),
            n_faults: self.faults,
        }


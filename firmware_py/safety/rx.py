"""Receive checks: one table row per source, in the style of panda's RxCheck.

Every source the controller reads -- RB_IMU, ESC_VehSpeed and the four INV_xx_Status -- is checked
the same way, by its row of :func:`rx_checks`: the E2E CRC verdict of the codec, the alive counter
(a repeat is stale data: counted and ignored; a jump above ``max_counter_jump`` is an E2E error,
unless the source had already timed out, which resynchronises it), the timeout (cycles without a
valid frame) and which RB_Status_Faults bit each failure sets. An E2E error keeps the source's E2E
bit set until ``recovery_frames`` consecutive frames of that source pass the E2E checks again.
What a frame *says* (plausibility of its values) is the business of :mod:`firmware_py.safety.monitor`.
"""
from __future__ import annotations

from dataclasses import dataclass

from firmware_py.calibration import MonitorCal
from rideblend_dbc import e2e
from rideblend_dbc.enums import WHEELS, ControllerFault

#: :meth:`RxState.receive` verdicts.
ACCEPT, STALE, BAD = 0, 1, 2

_REPEATED = e2e.E2EStatus.REPEATED
_WRONG_SEQUENCE = e2e.E2EStatus.WRONG_SEQUENCE


@dataclass(frozen=True, slots=True)
class RxCheck:
    """How one received message is checked (a row of the receive-check table)."""

    msg: str
    #: cycles without a valid frame before ``timeout_bit`` is set
    timeout_cycles: int
    #: largest accepted alive-counter step (1 = no frame may be lost)
    max_counter_jump: int
    #: RB_Status_Faults bit while the source is silent (never latches FAULT)
    timeout_bit: int
    #: RB_Status_Faults bit while the source's E2E protection fails (bad data: may latch FAULT)
    e2e_bit: int
    #: consecutive E2E-good frames that clear ``e2e_bit`` again
    recovery_frames: int


def rx_checks(m: MonitorCal) -> tuple[RxCheck, ...]:
    """The receive-check table of a calibration: RB_IMU, ESC_VehSpeed, then INV_FL .. INV_RR_Status.

    The IMU frame comes every cycle and its E2E bit clears with the next good frame (the state
    machine's recovery window then needs ``recovery_good_frames`` good IMU cycles); the slower
    sources must prove themselves over ``recovery_good_frames_slow`` frames of their own.
    """
    F = ControllerFault
    return (
        RxCheck("RB_IMU", m.imu_timeout_cycles, m.counter_max_jump, F.IMU_TIMEOUT.value, F.IMU_E2E.value, 1),
        RxCheck("ESC_VehSpeed", m.speed_timeout_cycles, m.counter_max_jump, F.SPEED_TIMEOUT.value, F.SPEED_E2E.value,
                m.recovery_good_frames_slow),
        *(RxCheck(f"INV_{w}_Status", m.inverter_timeout_cycles, m.counter_max_jump, F.INVERTER.value,
                  F.INVERTER.value, m.recovery_good_frames_slow) for w in WHEELS),
    )


class Diagnostics:
    """Wrapping rejection counters (uint16 on the bus) for RB_DiagRejects/RB_DiagRejects2."""

    __slots__ = ("crc", "counter", "timeout", "range", "dlc", "frozen", "unknown_id", "sna")

    def __init__(self) -> None:
        self.crc = self.counter = self.timeout = self.range = 0
        self.dlc = self.frozen = self.unknown_id = self.sna = 0


class RxState:
    """What the controller knows of one source's frames: seen, age, last counter, E2E health."""

    __slots__ = ("check", "diag", "seen", "age", "prev_counter", "good_run", "bad",
                 "timeout_cycles", "max_counter_jump", "recovery_frames", "timeout_bit", "e2e_bit")

    def __init__(self, check: RxCheck, diag: Diagnostics) -> None:
        self.check = check
        self.diag = diag
        # the row's fields, copied: one attribute look-up each in the per-cycle path
        self.timeout_cycles = check.timeout_cycles
        self.max_counter_jump = check.max_counter_jump
        self.recovery_frames = check.recovery_frames
        self.timeout_bit = check.timeout_bit
        self.e2e_bit = check.e2e_bit
        self.seen = False
        #: cycles since the last valid frame (the monitor adds one at the start of every cycle)
        self.age = 0
        self.prev_counter: int | None = None
        self.good_run = 0
        #: the E2E bit is set (until ``recovery_frames`` good frames)
        self.bad = False

    def receive(self, e2e_ok: bool, counter: object) -> int:
        """E2E checks of one frame: ACCEPT (use it), STALE (a repeat: ignore) or BAD (E2E error).

        Counts the rejections in :attr:`diag`; a BAD frame sets the source's E2E bit.
        """
        diag = self.diag
        if not e2e_ok:
            diag.crc += 1
            self._bad()
            return BAD
        if not (isinstance(counter, int) and 0 <= counter < e2e.COUNTER_MODULO):
            diag.counter += 1
            self._bad()
            return BAD
        status = e2e.check_counter(self.prev_counter, counter, self.max_counter_jump)
        if status is _REPEATED:  # stale data even after a timeout: never a fresh sample
            diag.counter += 1
            return STALE
        self.prev_counter = counter  # a wrong sequence resynchronises to the sender's counter
        if status is _WRONG_SEQUENCE and self.age <= self.timeout_cycles:
            diag.counter += 1
            self._bad()
            return BAD
        # (a jump after a timeout is a resynchronisation, accepted)
        self.good_run += 1
        if self.good_run >= self.recovery_frames:
            self.bad = False
        return ACCEPT

    def _bad(self) -> None:
        self.good_run = 0
        self.bad = True

    def refresh(self) -> None:
        """A valid frame arrived: the source is alive (age 0) and has been seen."""
        self.age = 0
        self.seen = True

    def timed_out(self) -> bool:
        """True while no valid frame came for more than ``timeout_cycles``; counts each timeout once."""
        age = self.age
        limit = self.timeout_cycles
        if age > limit:
            if age == limit + 1:
                self.diag.timeout += 1
            return True
        return False

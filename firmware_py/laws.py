"""Control laws: the front axle force F_xf (N) from the IMU's zb_ddot and pitch rate.

One class per law, chosen by the calibration's ``[law] name`` (``--law``) through the table
:data:`LAWS` (name -> class); the step never asks which law it runs. Every law has the same four
members, which is all the core (:mod:`firmware_py.core`) calls:

* ``push(zb_ddot_mps2, pitch_rate_radps, speed_mps)`` -- one new, accepted IMU sample (the monitor
  judged zb_ddot, and the pitch rate for a law whose ``reads_pitch_rate`` is set: in the core an SNA
  pitch rate never reaches such a law, it is a counted, flagged implausible sample; the law still
  restarts on a non-finite one, its own last line of defence);
* ``force_n(kp, scale)`` -- F_xf for this cycle: between samples the last output is held;
* ``loop_kp(kp, scale)`` -- the P gain the road estimator reads its rms_ref table at while this law
  acts, and what RB_Status_Kp reports; ``applied_scale(scale)`` -- the road scale the output carries;
* ``reset()`` -- forget all memory (the core calls it after a gap in the samples longer than the
  IMU timeout: the state is of another stretch of road).

The laws (F_xf = -(...): a positive zb_ddot gets a braking front axle, as Eq. (28)):

* ``p`` -- the paper's F_xf = -Kp zb_ddot, Kp from the ``[gain]`` schedule (the road adaptation of
  the paper); bit for bit the firmware's law before the others existed.
* ``skyhook`` -- F_xf = -c zb_dot, zb_dot = a leaky integrator of zb_ddot (time constant tau):
  ``v[n] = d v[n-1] + tau (1 - d) zb_ddot[n]``, d = exp(-T / tau): the exact response of
  dv/dt = zb_ddot - v / tau to a zb_ddot held over the period that ends with sample n.
* ``filter`` -- F_xf = -(H(z) zb_ddot + G(z) q), H and G cascaded biquads (second-order sections
  [b0, b1, b2, a1, a2], a0 = 1, direct form II transposed, as ``scipy.signal.sosfilt``).
* ``preview`` -- ``filter`` plus Hp(z) zb_ddot[n - nb] + Gp(z) q[n - nb] inside the bracket: the two
  signals go through a ring buffer and are read nb = (wheelbase / v - offset) / T samples back, a
  fractional nb by linear interpolation between the two samples around it, v the measured speed of
  this sample; below ``speed_min_mps`` (or with no valid speed) the branch gets zero input, so its
  filters decay instead of acting on a delay the buffer does not hold.

Every law but ``p`` is scaled by the road adaptation :class:`RoadScale`: 2^(k_ref - k_hat) clamped
to [scale_min, scale_max] and slewed in time, since the force a law asks grows as 2^k with the road.
A law's output is a force; the core turns it into per-motor torque (T = F R_w / 2) and the safety
layer limits it (a NaN or infinite force is zero torque there).

Pure and allocation-free per step: every buffer is preallocated here, nothing reads a clock.
"""
from __future__ import annotations

import math
from typing import ClassVar, TypeVar

from firmware_py.calibration import Calibration, preview_buffer_len
from firmware_py.filters import Biquads, slew_toward
from rideblend_dbc.enums import ControlLaw

_S = TypeVar("_S")

#: A law output beyond this (N) is not a number a law can mean: the law state is reset.
_FORCE_SANE_N = 1e9


class RoadScale:
    """The road adaptation of every law but ``p``: 2^(k_ref - k_hat) clamped to [scale_min, scale_max],
    moved toward that target by at most ``scale_rate_per_s * min(dt, period)`` per cycle (a rate in
    time, as the gain schedule's Kp slew); ``scale_initial`` until the estimator is first valid, the
    last target while it is not."""

    __slots__ = ("k_ref", "lo", "hi", "rate_per_s", "period_s", "target", "value")

    def __init__(self, cal: Calibration) -> None:
        law = cal.law
        self.k_ref = law.k_ref
        self.lo = law.scale_min
        self.hi = law.scale_max
        self.rate_per_s = law.scale_rate_per_s
        self.period_s = cal.control.period_s
        self.target = law.scale_initial
        self.value = law.scale_initial

    def target_for(self, k_hat: float) -> float:
        """The clamped scale for roughness ``k_hat`` (no slew)."""
        s = 2.0 ** (self.k_ref - k_hat) if -64.0 < k_hat < 64.0 else self.lo  # (False for NaN)
        if s < self.lo:
            return self.lo
        if s > self.hi:
            return self.hi
        return s

    def update(self, k_hat: float, valid: bool, dt_s: float) -> float:
        """Advance one cycle ``dt_s`` after the previous one; returns the applied scale."""
        if valid:
            self.target = self.target_for(k_hat)
        s = self.value = slew_toward(self.value, self.target, self.rate_per_s, dt_s, self.period_s)
        return s


class PLaw:
    """``p``: F_xf = -Kp zb_ddot with the scheduled Kp (no road scale: the schedule is the adaptation)."""

    code: ClassVar[ControlLaw] = ControlLaw.P
    #: the law reads RB_IMU_PitchRate (the monitor then judges it with zb_ddot: an SNA is no usable sample)
    reads_pitch_rate: ClassVar[bool] = False
    __slots__ = ("zb",)

    def __init__(self, cal: Calibration) -> None:
        self.zb = 0.0

    def reset(self) -> None:
        self.zb = 0.0

    def push(self, zb_ddot_mps2: float, pitch_rate_radps: float, speed_mps: float) -> None:
        self.zb = zb_ddot_mps2

    def force_n(self, kp: float, scale: float) -> float:
        return -kp * self.zb

    def loop_kp(self, kp: float, scale: float) -> float:
        return kp

    def applied_scale(self, scale: float) -> float:
        return 1.0


def _section(section: _S | None, name: str) -> _S:
    """The calibration's ``[law.<name>]`` table, which the load requires for the law it names."""
    if section is None:
        raise ValueError(f"law {name!r}: the calibration has no [law.{name}] table")
    return section


class _ScaledLaw:
    """What the laws after ``p`` share: an unscaled output ``u`` (N) held between samples, scaled by
    the road adaptation; the P gain the estimator assumes is ``estimator_kp_kg`` times that scale.
    ``rejected`` counts the samples whose pitch rate was not a number (the law restarted on each)."""

    __slots__ = ("u", "estimator_kp", "rejected")

    def __init__(self, cal: Calibration) -> None:
        self.u = 0.0
        self.estimator_kp = cal.law.estimator_kp_kg
        self.rejected = 0

    def reset(self) -> None:
        raise NotImplementedError  # each law forgets its own memory

    def force_n(self, kp: float, scale: float) -> float:
        return scale * self.u

    def loop_kp(self, kp: float, scale: float) -> float:
        return self.estimator_kp * scale

    def applied_scale(self, scale: float) -> float:
        return scale

    def _settle(self, u: float) -> None:
        """Keep ``u``, or restart from rest if it is not a force (a NaN must not live on in the state)."""
        if -_FORCE_SANE_N < u < _FORCE_SANE_N:
            self.u = u
        else:
            self.reset()


class SkyhookLaw(_ScaledLaw):
    """``skyhook``: F_xf = -c zb_dot, zb_dot a leaky integrator of zb_ddot (see the module docstring)."""

    code: ClassVar[ControlLaw] = ControlLaw.SKYHOOK
    reads_pitch_rate: ClassVar[bool] = False
    __slots__ = ("c", "decay", "gain", "v")

    def __init__(self, cal: Calibration) -> None:
        super().__init__(cal)
        sk = _section(cal.law.skyhook, "skyhook")
        self.c = sk.damping_n_s_per_m
        self.decay = math.exp(-cal.control.period_s / sk.tau_s)
        self.gain = sk.tau_s * (1.0 - self.decay)
        self.v = 0.0

    def reset(self) -> None:
        self.v = 0.0
        self.u = 0.0

    def push(self, zb_ddot_mps2: float, pitch_rate_radps: float, speed_mps: float) -> None:
        v = self.decay * self.v + self.gain * zb_ddot_mps2
        self.v = v
        self._settle(-self.c * v)


class FilterLaw(_ScaledLaw):
    """``filter``: F_xf = -(H(z) zb_ddot + G(z) q)."""

    code: ClassVar[ControlLaw] = ControlLaw.FILTER
    reads_pitch_rate: ClassVar[bool] = True
    __slots__ = ("h", "g")

    def __init__(self, cal: Calibration) -> None:
        super().__init__(cal)
        f = _section(cal.law.filter, "filter")
        self.h = Biquads(f.h_sos)
        self.g = Biquads(f.g_sos)

    def reset(self) -> None:
        self.h.reset()
        self.g.reset()
        self.u = 0.0

    def _bracket(self, zb: float, q: float, speed_mps: float) -> float:
        """H zb + G q (one sample of each filter)."""
        return self.h.step(zb) + self.g.step(q)

    def push(self, zb_ddot_mps2: float, pitch_rate_radps: float, speed_mps: float) -> None:
        if not -1e6 < pitch_rate_radps < 1e6:  # the SNA of RB_IMU_PitchRate (NaN): no sample
            self.rejected += 1
            self.reset()
            return
        self._settle(-self._bracket(zb_ddot_mps2, pitch_rate_radps, speed_mps))


class PreviewLaw(FilterLaw):
    """``preview``: ``filter`` plus Hp zb_ddot[n - nb] + Gp q[n - nb] (see the module docstring)."""

    code: ClassVar[ControlLaw] = ControlLaw.PREVIEW
    __slots__ = ("hp", "gp", "ring_zb", "ring_q", "n", "idx", "wheelbase_m", "offset_s", "speed_min_mps",
                 "rate_hz")

    def __init__(self, cal: Calibration) -> None:
        super().__init__(cal)
        pv = _section(cal.law.preview, "preview")
        self.hp = Biquads(pv.hp_sos)
        self.gp = Biquads(pv.gp_sos)
        self.n = preview_buffer_len(pv, cal.control.period_s)
        self.ring_zb = [0.0] * self.n
        self.ring_q = [0.0] * self.n
        self.idx = 0  # where the next sample goes
        self.wheelbase_m = pv.wheelbase_m
        self.offset_s = pv.offset_ms * 1e-3
        self.speed_min_mps = pv.speed_min_mps
        self.rate_hz = 1.0 / cal.control.period_s

    def reset(self) -> None:
        super().reset()
        self.hp.reset()
        self.gp.reset()
        rz, rq = self.ring_zb, self.ring_q
        for i in range(self.n):
            rz[i] = 0.0
            rq[i] = 0.0

    def delay_samples(self, speed_mps: float) -> float:
        """nb = (wheelbase / v - offset) / T (>= 0), or -1.0 when the speed is below the scheduled range
        or not a number (the branch is off)."""
        if not speed_mps >= self.speed_min_mps:  # also True for NaN
            return -1.0
        nb = (self.wheelbase_m / speed_mps - self.offset_s) * self.rate_hz
        return nb if nb > 0.0 else 0.0

    def _bracket(self, zb: float, q: float, speed_mps: float) -> float:
        """H zb + G q + Hp zb[n - nb] + Gp q[n - nb], the newest sample written into the ring first."""
        now = self.h.step(zb) + self.g.step(q)
        n = self.n
        i = self.idx
        rz, rq = self.ring_zb, self.ring_q
        rz[i] = zb
        rq[i] = q
        self.idx = i + 1 if i + 1 < n else 0
        nb = self.delay_samples(speed_mps)
        if nb < 0.0:
            zd = qd = 0.0
        else:
            whole = int(nb)  # <= n - 2 by the buffer's size
            frac = nb - whole
            j0 = i - whole
            if j0 < 0:
                j0 += n
            j1 = j0 - 1 if j0 > 0 else n - 1
            z0, q0 = rz[j0], rq[j0]
            zd = z0 + frac * (rz[j1] - z0)
            qd = q0 + frac * (rq[j1] - q0)
        return now + self.hp.step(zd) + self.gp.step(qd)


#: The laws by the name the calibration and ``--law`` use (in RB_Status_Law order).
LAWS: dict[str, type[PLaw] | type[SkyhookLaw] | type[FilterLaw] | type[PreviewLaw]] = {
    "p": PLaw, "skyhook": SkyhookLaw, "filter": FilterLaw, "preview": PreviewLaw}


def make_law(cal: Calibration):
    """The law the calibration names, with its preallocated state at rest."""
    return LAWS[cal.law.name](cal)


__all__ = ["LAWS", "FilterLaw", "PLaw", "PreviewLaw", "RoadScale", "SkyhookLaw", "make_law"]

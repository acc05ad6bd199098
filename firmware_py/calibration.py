"""Calibration: every tunable of the firmware, loaded from TOML into frozen dataclasses.

The default file is ``firmware_py/calibration.toml``; the road-estimator band-pass and its
``rms_ref(speed, Kp)`` table live in a generated companion file (``estimator_table.toml``,
written by ``rideblend calibrate``) referenced from ``[estimator] table_file``.

Everything is validated at load with the contract's one reader (:mod:`rideblend_dbc.config`):
each field carries its bound, torque limits are bounded by the motor's ratings
(:mod:`rideblend_dbc.hardware`) and signal-carried values by their DBC ranges. A violation raises
:class:`CalibrationError` (a ``ValueError``) naming the file, the parameter, the value and the
bound, so the firmware loops never have to re-check a calibration value.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from rideblend_dbc.codec import default_codec
from rideblend_dbc.config import (ConfigError, check, choice, fail, from_table, integer, load_toml, number, recheck,
                                  text, vector)
from rideblend_dbc.e2e import MAX_COUNTER_JUMP
from rideblend_dbc.enums import GAIN_MODES, RoadClass
from rideblend_dbc.hardware import motor
from rideblend_dbc.timing import CONTROL_PERIOD_MS_MAX, CONTROL_PERIOD_MS_MIN

#: Default calibration file shipped with the package.
DEFAULT_CALIBRATION_PATH = Path(__file__).with_name("calibration.toml")


#: ISO 8608 classes A..H have 7 boundaries.
N_ROAD_CLASS_BOUNDARIES = len([c for c in RoadClass if c is not RoadClass.UNKNOWN]) - 1


class CalibrationError(ConfigError):
    """A calibration value is missing, of the wrong type or outside its bound."""


def _dbc_max(signal: str):
    """A bound read from the DBC: the largest value ``signal`` can carry."""
    return lambda _values: default_codec().signal(signal).maximum


#: The longest receive timeout a calibration may set (ms): a source silent for longer than this can no
#: longer be trusted for ride control (at 30 m/s the car travels 3 m in 100 ms), so no timeout waits longer.
TIMEOUT_MS_MAX = 100.0
#: Longest recovery window, E2E recovery, frozen-sensor window and fault-latch window (ms): a fault that
#: needs longer than this to be judged is judged too late to matter for a ride controller.
WINDOW_MS_MAX = 10_000.0
#: Fastest torque-request slew a calibration may allow (Nm/s): zero to the L1500's peak torque (1500 Nm)
#: in no less than 5 ms, i.e. no command step the inverter's current loop and the driveline could not
#: follow; the shipped 1e5 Nm/s is a third of it.
TORQUE_RATE_MAX_NM_PER_S = 3.0e5


@dataclass(frozen=True)
class ControlCal:
    """The loop: control period (ms) and the wheel radius that turns axle force into motor torque."""

    period_ms: float = field(metadata=number(CONTROL_PERIOD_MS_MIN, CONTROL_PERIOD_MS_MAX))
    wheel_radius_m: float = field(metadata=number(0.1, 1.0))

    @property
    def period_s(self) -> float:
        return self.period_ms * 1e-3


@dataclass(frozen=True)
class LimitsCal:
    """Per-motor torque limits (Nm) and the I^2t thermal budget."""

    torque_peak_nm: float = field(metadata=number(0.0, lambda v: motor().peak_torque_nm, lo_open=True,
                                                  why="the motor's peak torque, dbc/hardware.toml"))
    torque_cont_nm: float = field(metadata=number(0.0, lambda v: motor().continuous_torque_nm, lo_open=True,
                                                  why="the motor's continuous torque, dbc/hardware.toml"))
    peak_duration_s: float = field(metadata=number(0.0, 600.0, lo_open=True))
    thermal_recover_fraction: float = field(metadata=number(0.0, 0.99))
    max_torque_rate_nm_per_s: float = field(metadata=number(0.0, TORQUE_RATE_MAX_NM_PER_S, lo_open=True,
                                                            why="TORQUE_RATE_MAX_NM_PER_S (0 to peak in 5 ms)"))

    @property
    def thermal_budget_nm2s(self) -> float:
        """Full I^2t-style budget (Nm^2 s): peak torque held for ``peak_duration_s``."""
        return (self.torque_peak_nm ** 2 - self.torque_cont_nm ** 2) * self.peak_duration_s


def _source_cycle_ms(msg: str):
    """A lower bound read from the DBC: a timeout must be longer than its source's cycle time."""
    return lambda _values: float(default_codec().cycle_ms[msg])


@dataclass(frozen=True)
class MonitorCal:
    """Input plausibility, receive timeouts and the fault windows -- all durations on the monotonic clock.

    Every window is a time, never a count of control cycles, so cycles that run faster than the period
    (a burst of frames, a replayed backlog) cannot shorten it.
    """

    imu_timeout_ms: float = field(metadata=number(_source_cycle_ms("RB_IMU"), TIMEOUT_MS_MAX, lo_open=True,
                                                  why="RB_IMU's cycle time (DBC) .. TIMEOUT_MS_MAX"))
    speed_timeout_ms: float = field(metadata=number(_source_cycle_ms("ESC_VehSpeed"), TIMEOUT_MS_MAX, lo_open=True,
                                                    why="ESC_VehSpeed's cycle time (DBC) .. TIMEOUT_MS_MAX"))
    inverter_timeout_ms: float = field(metadata=number(_source_cycle_ms("INV_FL_Status"), TIMEOUT_MS_MAX,
                                                       lo_open=True,
                                                       why="INV_xx_Status's cycle time (DBC) .. TIMEOUT_MS_MAX"))
    recovery_ms: float = field(metadata=number(lambda v: v["imu_timeout_ms"], WINDOW_MS_MAX,
                                               why=">= monitor.imu_timeout_ms and <= WINDOW_MS_MAX"))
    slow_recovery_ms: float = field(metadata=number(0.0, WINDOW_MS_MAX))
    counter_max_jump: int = field(metadata=integer(1, MAX_COUNTER_JUMP))
    frozen_ms: float = field(metadata=number(lambda v: v["imu_timeout_ms"], WINDOW_MS_MAX, lo_open=True,
                                             why="> monitor.imu_timeout_ms and <= WINDOW_MS_MAX"))
    zb_ddot_max_mps2: float = field(metadata=number(0.0, _dbc_max("RB_IMU_ZbDdot"), lo_open=True,
                                                    why="the range of RB_IMU_ZbDdot"))
    # above 3e4 the check could not tell a +-40 m/s^2 square wave at 500 Hz (4e4 m/s^3) from a body
    zb_ddot_jerk_max_mps3: float = field(metadata=number(0.0, 3e4, lo_open=True,
                                                         why="3e4 (a +-40 m/s^2 square wave at 500 Hz is 4e4)"))
    zb_ddot_mean_max_mps2: float = field(metadata=number(0.0, lambda v: v["zb_ddot_max_mps2"], lo_open=True,
                                                         why="<= monitor.zb_ddot_max_mps2"))
    zb_ddot_mean_window_ms: float = field(metadata=number(lambda v: v["imu_timeout_ms"], 2000.0,
                                                          why=">= monitor.imu_timeout_ms and <= 2000"))
    speed_min_mps: float = field(metadata=number(0.0, _dbc_max("ESC_VehSpeed_Speed")))
    speed_hysteresis_mps: float = field(metadata=number(0.0, 10.0))
    fault_latch_ms: float = field(metadata=number(lambda v: v["recovery_ms"], WINDOW_MS_MAX,
                                                  why=">= monitor.recovery_ms and <= WINDOW_MS_MAX"))
    overrun_latch_ms: float = field(metadata=number(0.0, lambda v: v["fault_latch_ms"], lo_open=True,
                                                    why="<= monitor.fault_latch_ms"))
    torque_mismatch_tol_nm: float = field(metadata=number(0.0, lambda v: motor().peak_torque_nm, lo_open=True,
                                                          why="the motor's peak torque, dbc/hardware.toml"))
    torque_mismatch_window_ms: float = field(metadata=number(0.0, TIMEOUT_MS_MAX, lo_open=True,
                                                             why="<= TIMEOUT_MS_MAX"))
    torque_mismatch_ms: float = field(metadata=number(0.0, lambda v: v["fault_latch_ms"],
                                                      why="<= monitor.fault_latch_ms"))


@dataclass(frozen=True)
class GainCal:
    """The gain schedule (:mod:`firmware_py.gain`): mode, Table-9 breakpoints, budget, bounds, slew."""

    mode: str = field(metadata=choice(GAIN_MODES))
    table_k: tuple[float, ...] = field(metadata=vector(1, increasing=True))
    table_kp: tuple[float, ...] = field(metadata=vector(1, lo=0.0))
    budget_kp_times_2k: float = field(metadata=number(0.0, 1e6, lo_open=True))
    kp_min: float = field(metadata=number(0.0, _dbc_max("RB_Status_Kp")))
    kp_max: float = field(metadata=number(0.0, _dbc_max("RB_Status_Kp"), lo_open=True,
                                          why="the range of RB_Status_Kp"))
    kp_initial: float = field(metadata=number(0.0, lambda v: v["kp_max"], why="<= gain.kp_max"))
    kp_rate_kg_per_s: float = field(metadata=number(0.0, 1e6, lo_open=True))


@dataclass(frozen=True)
class RoadClassCal:
    """ISO 8608 class boundaries in k (A|B ... G|H) and the hysteresis of the reported class."""

    boundaries_k: tuple[float, ...] = field(metadata=vector(N_ROAD_CLASS_BOUNDARIES, increasing=True))
    hysteresis_k: float = field(metadata=number(0.0, 0.49))


@dataclass(frozen=True)
class EstimatorDesign:
    """Band-pass (second-order sections, a0 = 1) and rms_ref table for one control period.

    ``rms_ref[i][j]`` (m/s^2) is the predicted RMS of the band-passed zb_ddot for road
    k = 0 at ``speed_bp_mps[i]`` and ``kp_bp[j]``.
    """

    period_ms: float
    sos: tuple[tuple[float, float, float, float, float], ...]
    rms_ref: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class EstimatorCal:
    """The road estimator: window, band, k_hat bounds, and its generated table (``table_file``)."""

    window_s: float = field(metadata=number(0.05, 60.0))
    min_fill_s: float = field(metadata=number(0.0, lambda v: v["window_s"], why="<= estimator.window_s"))
    # below the Nyquist frequency of the fastest control period (checked for the actual one in validate)
    band_lo_hz: float = field(metadata=number(0.0, 0.5e3 / CONTROL_PERIOD_MS_MIN, lo_open=True))
    band_hi_hz: float = field(metadata=number(0.0, 0.5e3 / CONTROL_PERIOD_MS_MIN, lo_open=True))
    k_hat_min: float = field(metadata=number(0.0, _dbc_max("RB_Status_KHat")))
    k_hat_max: float = field(metadata=number(0.0, _dbc_max("RB_Status_KHat"), why="the range of RB_Status_KHat"))
    table_file: str = field(metadata=text())
    # from the table file, not from [estimator]
    speed_bp_mps: tuple[float, ...] = ()
    kp_bp: tuple[float, ...] = ()
    designs: tuple[EstimatorDesign, ...] = ()

    def design_for(self, period_ms: float) -> EstimatorDesign:
        """The band-pass/table designed for ``period_ms``; CalibrationError if there is none."""
        for d in self.designs:
            if abs(d.period_ms - period_ms) < 1e-9:
                return d
        have = ", ".join(f"{d.period_ms:g}" for d in self.designs) or "none"
        raise CalibrationError(
            "estimator.table_file designs", period_ms, f"one for period_ms={period_ms:g} (have: {have}; "
            "run `rideblend calibrate --periods-ms ...`)")


#: Sections of a calibration file, in file order: section name -> dataclass.
SECTIONS = {"control": ControlCal, "limits": LimitsCal, "monitor": MonitorCal, "gain": GainCal,
            "road_class": RoadClassCal, "estimator": EstimatorCal}


@dataclass(frozen=True)
class Calibration:
    """Every tunable of the firmware, one frozen section per TOML table; ``source`` is the file."""

    control: ControlCal
    limits: LimitsCal
    monitor: MonitorCal
    gain: GainCal
    road_class: RoadClassCal
    estimator: EstimatorCal
    source: str = ""

    def with_overrides(self, *, period_ms: float | None = None, gain_mode: str | None = None,
                       kp_initial: float | None = None) -> "Calibration":
        """A validated copy with CLI overrides (period, gain mode, fixed/initial Kp)."""
        cal = self
        if period_ms is not None:
            cal = dataclasses.replace(cal, control=dataclasses.replace(cal.control, period_ms=float(period_ms)))
        if gain_mode is not None:
            cal = dataclasses.replace(cal, gain=dataclasses.replace(cal.gain, mode=gain_mode))
        if kp_initial is not None:
            cal = dataclasses.replace(cal, gain=dataclasses.replace(cal.gain, kp_initial=float(kp_initial)))
        for name in SECTIONS:
            recheck(getattr(cal, name), section=name, error=CalibrationError)
        validate(cal, require_table=bool(cal.estimator.designs))
        return cal


_STABLE_BIQUAD = "a stable section [b0, b1, b2, a1, a2] (|a2| < 1, |a1| < 1 + a2)"


def _parse_table(path: Path, est: EstimatorCal) -> EstimatorCal:
    doc = load_toml(path, CalibrationError, hint=" (run `rideblend calibrate`)")
    sec = "estimator_table"

    def get(key: str, meta: dict, table: dict = doc, prefix: str = sec):
        return check(meta, f"{prefix}.{key}", table.get(key), error=CalibrationError, file=path)

    speed_bp = get("speed_bp_mps", vector(2, increasing=True, lo=0.0))
    kp_bp = get("kp_bp", vector(2, increasing=True, lo=0.0))
    for key, want in (("band_lo_hz", est.band_lo_hz), ("band_hi_hz", est.band_hi_hz)):
        got = get(key, number())
        if abs(got - want) > 1e-9:
            fail(CalibrationError, f"{sec}.{key}", got, f"== estimator.{key} ({want}); regenerate with "
                 "`rideblend calibrate`", path)
    designs_raw = doc.get("design")
    if not isinstance(designs_raw, list) or not designs_raw:
        fail(CalibrationError, f"{sec}.design", designs_raw, "a non-empty array of tables", path)
    designs = []
    for n, d in enumerate(designs_raw):
        dsec = f"{sec}.design[{n}]"
        period = get("period_ms", number(CONTROL_PERIOD_MS_MIN, CONTROL_PERIOD_MS_MAX), d, dsec)
        sos_raw = d.get("sos")
        if not isinstance(sos_raw, list) or not sos_raw:
            fail(CalibrationError, f"{dsec}.sos", sos_raw, "a non-empty list of [b0, b1, b2, a1, a2]", path)
        sos = []
        for i, row in enumerate(sos_raw):
            vals = check(vector(5), f"{dsec}.sos[{i}]", row, error=CalibrationError, file=path)
            # Exactly 5 coefficients, inside the biquad stability triangle |a2| < 1, |a1| < 1 + a2.
            if len(vals) != 5 or not (abs(vals[4]) < 1.0 and abs(vals[3]) < 1.0 + vals[4]):
                fail(CalibrationError, f"{dsec}.sos[{i}]", row, _STABLE_BIQUAD, path)
            sos.append(vals)
        rms_raw = d.get("rms_ref")
        if not isinstance(rms_raw, list) or len(rms_raw) != len(speed_bp):
            fail(CalibrationError, f"{dsec}.rms_ref", rms_raw, f"{len(speed_bp)} rows (one per speed breakpoint)", path)
        rows = []
        for i, row in enumerate(rms_raw):
            vals = check(vector(len(kp_bp), lo=0.0), f"{dsec}.rms_ref[{i}]", row, error=CalibrationError, file=path)
            if len(vals) != len(kp_bp) or min(vals) <= 0.0:
                fail(CalibrationError, f"{dsec}.rms_ref[{i}]", row, f"{len(kp_bp)} positive values", path)
            rows.append(vals)
        designs.append(EstimatorDesign(period, tuple(sos), tuple(rows)))
    return dataclasses.replace(est, speed_bp_mps=speed_bp, kp_bp=kp_bp, designs=tuple(designs))


def validate(cal: Calibration, require_table: bool = True) -> None:
    """Checks across parameters (each parameter's own bound is checked while reading it)."""
    c, lim, g, est = cal.control, cal.limits, cal.gain, cal.estimator
    file = cal.source or None

    def bad(key: str, value, bound: str) -> None:
        fail(CalibrationError, key, value, bound, file)

    if not lim.torque_cont_nm < lim.torque_peak_nm:
        bad("limits.torque_cont_nm", lim.torque_cont_nm, f"< limits.torque_peak_nm ({lim.torque_peak_nm})")
    if len(g.table_k) != len(g.table_kp):
        bad("gain.table_kp", g.table_kp, f"the same length as gain.table_k ({len(g.table_k)})")
    if not g.kp_min <= g.kp_max:
        bad("gain.kp_min", g.kp_min, f"<= gain.kp_max ({g.kp_max})")
    for i, kp in enumerate(g.table_kp):
        if not g.kp_min <= kp <= g.kp_max:
            bad(f"gain.table_kp[{i}]", kp, f"in [gain.kp_min={g.kp_min}, gain.kp_max={g.kp_max}]")
    if len(cal.road_class.boundaries_k) != N_ROAD_CLASS_BOUNDARIES:
        bad("road_class.boundaries_k", cal.road_class.boundaries_k,
            f"exactly {N_ROAD_CLASS_BOUNDARIES} boundaries (A|B ... G|H)")
    if not est.band_lo_hz < est.band_hi_hz:
        bad("estimator.band_lo_hz", est.band_lo_hz, f"< estimator.band_hi_hz ({est.band_hi_hz})")
    nyquist = 0.5e3 / c.period_ms
    if not est.band_hi_hz < nyquist:
        bad("estimator.band_hi_hz", est.band_hi_hz, f"< the Nyquist frequency of the control period ({nyquist:g} Hz)")
    if not est.k_hat_min < est.k_hat_max:
        bad("estimator.k_hat_min", est.k_hat_min, f"< estimator.k_hat_max ({est.k_hat_max})")
    if est.window_s / c.period_s > 100_000:
        bad("estimator.window_s", est.window_s, "<= 100000 control periods (ring buffer size)")
    if require_table:
        est.design_for(c.period_ms)


def load_calibration(path: str | Path | None = None, require_table: bool = True) -> Calibration:
    """Load and validate a calibration TOML (default: the packaged ``calibration.toml``).

    ``require_table=False`` accepts a missing estimator table (used by ``rideblend calibrate``,
    which generates it).
    """
    path = Path(path) if path is not None else DEFAULT_CALIBRATION_PATH
    doc = load_toml(path, CalibrationError)
    sections = {name: from_table(cls, doc.get(name), section=name, file=path, error=CalibrationError)
                for name, cls in SECTIONS.items()}
    unknown = [k for k in doc if k not in SECTIONS]
    if unknown:
        fail(CalibrationError, f"[{unknown[0]}]", doc[unknown[0]], f"a known section ({', '.join(SECTIONS)})", path)
    est = sections["estimator"]
    table_path = table_path_of(path, est)
    if require_table or table_path.exists():
        sections["estimator"] = _parse_table(table_path, est)
    cal = Calibration(**sections, source=str(path))
    validate(cal, require_table=require_table)
    return cal


def table_path_of(calibration_path: str | Path, est: EstimatorCal) -> Path:
    """Absolute path of the estimator table referenced by a calibration file."""
    p = Path(est.table_file)
    return p if p.is_absolute() else Path(calibration_path).parent / p

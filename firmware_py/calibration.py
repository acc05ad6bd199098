"""Calibration: every tunable of the firmware, loaded from TOML into frozen dataclasses.

The default file is ``firmware_py/calibration.toml``; the road-estimator band-pass and its
``rms_ref(speed, Kp)`` table live in a generated companion file (``estimator_table.toml``,
written by ``rideblend calibrate``) referenced from ``[estimator] table_file``.

Everything is validated at load. A violation raises :class:`CalibrationError` (a
``ValueError``) whose message names the parameter, the bound and the offending value, so the
firmware loops never have to re-check a calibration value.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Default calibration file shipped with the package.
DEFAULT_CALIBRATION_PATH = Path(__file__).with_name("calibration.toml")

GAIN_MODES = ("fixed", "table", "budget")
#: Numeric code of each gain mode as sent in RB_Status_GainMode.
GAIN_MODE_CODE = {"fixed": 0, "table": 1, "budget": 2}

#: Allowed control periods (ms), from the task: 1..10 ms.
PERIOD_MS_MIN = 1.0
PERIOD_MS_MAX = 10.0


class CalibrationError(ValueError):
    """A calibration value is missing, of the wrong type or outside its bound."""

    def __init__(self, parameter: str, bound: str, value: Any) -> None:
        super().__init__(f"calibration parameter {parameter} = {value!r} violates {bound}")
        self.parameter = parameter
        self.bound = bound
        self.value = value


def _num(section: dict, sec: str, key: str, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    name = f"{sec}.{key}"
    if key not in section:
        raise CalibrationError(name, "required (missing)", None)
    v = section[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CalibrationError(name, "must be a number", v)
    v = float(v)
    if not math.isfinite(v):
        raise CalibrationError(name, "must be finite", v)
    if lo is not None:
        if lo_open and not v > lo:
            raise CalibrationError(name, f"> {lo}", v)
        if not lo_open and v < lo:
            raise CalibrationError(name, f">= {lo}", v)
    if hi is not None and v > hi:
        raise CalibrationError(name, f"<= {hi}", v)
    return v


def _int(section: dict, sec: str, key: str, lo: int, hi: int) -> int:
    name = f"{sec}.{key}"
    if key not in section:
        raise CalibrationError(name, "required (missing)", None)
    v = section[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise CalibrationError(name, "must be an integer", v)
    if not lo <= v <= hi:
        raise CalibrationError(name, f"in [{lo}, {hi}]", v)
    return v


def _vec(section: dict, sec: str, key: str, min_len: int = 1, increasing: bool = False,
         lo: float | None = None) -> tuple[float, ...]:
    name = f"{sec}.{key}"
    if key not in section:
        raise CalibrationError(name, "required (missing)", None)
    v = section[key]
    if not isinstance(v, list) or len(v) < min_len:
        raise CalibrationError(name, f"a list of >= {min_len} numbers", v)
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
            raise CalibrationError(f"{name}[{i}]", "a finite number", x)
        if lo is not None and x < lo:
            raise CalibrationError(f"{name}[{i}]", f">= {lo}", x)
        out.append(float(x))
    if increasing:
        for i in range(1, len(out)):
            if not out[i] > out[i - 1]:
                raise CalibrationError(f"{name}[{i}]", f"strictly increasing (> {out[i - 1]})", out[i])
    return tuple(out)


@dataclass(frozen=True)
class ControlCal:
    period_ms: float
    wheel_radius_m: float

    @property
    def period_s(self) -> float:
        return self.period_ms * 1e-3


@dataclass(frozen=True)
class LimitsCal:
    """Per-motor torque limits (Nm) and the I^2t thermal budget."""

    torque_peak_nm: float
    torque_cont_nm: float
    peak_duration_s: float
    thermal_recover_fraction: float
    max_torque_rate_nm_per_s: float

    @property
    def thermal_budget_nm2s(self) -> float:
        """Full I^2t-style budget (Nm^2 s): peak torque held for ``peak_duration_s``."""
        return (self.torque_peak_nm ** 2 - self.torque_cont_nm ** 2) * self.peak_duration_s


@dataclass(frozen=True)
class MonitorCal:
    """Input plausibility, timeouts (in control cycles) and fault-latching thresholds."""

    imu_timeout_cycles: int
    speed_timeout_cycles: int
    inverter_timeout_cycles: int
    recovery_good_frames: int
    recovery_good_frames_slow: int
    counter_max_jump: int
    frozen_frames: int
    zb_ddot_max_mps2: float
    speed_min_mps: float
    speed_hysteresis_mps: float
    fault_latch_cycles: int
    max_consecutive_overruns: int


@dataclass(frozen=True)
class GainCal:
    mode: str
    table_k: tuple[float, ...]
    table_kp: tuple[float, ...]
    budget_kp_times_2k: float
    kp_min: float
    kp_max: float
    kp_initial: float
    kp_rate_kg_per_s: float


@dataclass(frozen=True)
class RoadClassCal:
    boundaries_k: tuple[float, ...]
    hysteresis_k: float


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
    window_s: float
    min_fill_s: float
    band_lo_hz: float
    band_hi_hz: float
    k_hat_min: float
    k_hat_max: float
    table_file: str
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
            "estimator.table_file designs", f"one for period_ms={period_ms:g} (have: {have}; "
            "run `rideblend calibrate --periods-ms ...`)", period_ms)


@dataclass(frozen=True)
class Calibration:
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
        validate(cal, require_table=bool(cal.estimator.designs))
        return cal


def _section(doc: dict, name: str) -> dict:
    sec = doc.get(name)
    if not isinstance(sec, dict):
        raise CalibrationError(f"[{name}]", "required table (missing)", None)
    return sec


def _parse_table(path: Path, est: EstimatorCal) -> EstimatorCal:
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError("estimator.table_file", "an existing file (run `rideblend calibrate`)",
                               str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError("estimator.table_file", f"valid TOML ({exc})", str(path)) from None
    sec = "estimator_table"
    speed_bp = _vec(doc, sec, "speed_bp_mps", 2, increasing=True, lo=0.0)
    kp_bp = _vec(doc, sec, "kp_bp", 2, increasing=True, lo=0.0)
    for key, want in (("band_lo_hz", est.band_lo_hz), ("band_hi_hz", est.band_hi_hz)):
        got = _num(doc, sec, key)
        if abs(got - want) > 1e-9:
            raise CalibrationError(f"{sec}.{key}", f"== estimator.{key} ({want}); regenerate with "
                                   "`rideblend calibrate`", got)
    designs_raw = doc.get("design")
    if not isinstance(designs_raw, list) or not designs_raw:
        raise CalibrationError(f"{sec}.design", "a non-empty array of tables", designs_raw)
    designs = []
    for n, d in enumerate(designs_raw):
        dsec = f"{sec}.design[{n}]"
        period = _num(d, dsec, "period_ms", PERIOD_MS_MIN, PERIOD_MS_MAX)
        sos_raw = d.get("sos")
        if not isinstance(sos_raw, list) or not sos_raw:
            raise CalibrationError(f"{dsec}.sos", "a non-empty list of [b0, b1, b2, a1, a2]", sos_raw)
        sos = []
        for i, row in enumerate(sos_raw):
            vals = _vec({"r": row}, f"{dsec}.sos[{i}]", "r", 5)
            if len(vals) != 5:
                raise CalibrationError(f"{dsec}.sos[{i}]", "exactly 5 coefficients [b0, b1, b2, a1, a2]", row)
            b0, b1, b2, a1, a2 = vals
            # Biquad stability triangle: |a2| < 1 and |a1| < 1 + a2.
            if not (abs(a2) < 1.0 and abs(a1) < 1.0 + a2):
                raise CalibrationError(f"{dsec}.sos[{i}]", "a stable section (|a2| < 1, |a1| < 1 + a2)", row)
            sos.append(vals)
        rms_raw = d.get("rms_ref")
        if not isinstance(rms_raw, list) or len(rms_raw) != len(speed_bp):
            raise CalibrationError(f"{dsec}.rms_ref", f"{len(speed_bp)} rows (one per speed breakpoint)",
                                   rms_raw)
        rows = []
        for i, row in enumerate(rms_raw):
            vals = _vec({"r": row}, f"{dsec}.rms_ref[{i}]", "r", len(kp_bp))
            if len(vals) != len(kp_bp) or min(vals) <= 0.0:
                raise CalibrationError(f"{dsec}.rms_ref[{i}]", f"{len(kp_bp)} positive values", row)
            rows.append(vals)
        designs.append(EstimatorDesign(period, tuple(sos), tuple(rows)))
    return dataclasses.replace(est, speed_bp_mps=speed_bp, kp_bp=kp_bp, designs=tuple(designs))


def validate(cal: Calibration, require_table: bool = True) -> None:
    """Cross-parameter checks (single-value bounds are checked while parsing)."""
    c, lim, g, est = cal.control, cal.limits, cal.gain, cal.estimator
    if not PERIOD_MS_MIN <= c.period_ms <= PERIOD_MS_MAX:
        raise CalibrationError("control.period_ms", f"in [{PERIOD_MS_MIN}, {PERIOD_MS_MAX}]", c.period_ms)
    if not lim.torque_cont_nm < lim.torque_peak_nm:
        raise CalibrationError("limits.torque_cont_nm", f"< limits.torque_peak_nm ({lim.torque_peak_nm})",
                               lim.torque_cont_nm)
    if g.mode not in GAIN_MODES:
        raise CalibrationError("gain.mode", f"one of {GAIN_MODES}", g.mode)
    if len(g.table_k) != len(g.table_kp):
        raise CalibrationError("gain.table_kp", f"same length as gain.table_k ({len(g.table_k)})", g.table_kp)
    if not g.kp_min <= g.kp_max:
        raise CalibrationError("gain.kp_min", f"<= gain.kp_max ({g.kp_max})", g.kp_min)
    if not 0.0 <= g.kp_initial <= g.kp_max:
        raise CalibrationError("gain.kp_initial", f"in [0, gain.kp_max={g.kp_max}]", g.kp_initial)
    for i, kp in enumerate(g.table_kp):
        if not g.kp_min <= kp <= g.kp_max:
            raise CalibrationError(f"gain.table_kp[{i}]", f"in [gain.kp_min={g.kp_min}, gain.kp_max={g.kp_max}]", kp)
    if not est.band_lo_hz < est.band_hi_hz:
        raise CalibrationError("estimator.band_lo_hz", f"< estimator.band_hi_hz ({est.band_hi_hz})", est.band_lo_hz)
    nyquist = 0.5e3 / c.period_ms
    if not est.band_hi_hz < nyquist:
        raise CalibrationError("estimator.band_hi_hz", f"< Nyquist of the control period ({nyquist:g} Hz)",
                               est.band_hi_hz)
    if not est.min_fill_s <= est.window_s:
        raise CalibrationError("estimator.min_fill_s", f"<= estimator.window_s ({est.window_s})", est.min_fill_s)
    if not est.k_hat_min < est.k_hat_max:
        raise CalibrationError("estimator.k_hat_min", f"< estimator.k_hat_max ({est.k_hat_max})", est.k_hat_min)
    if est.window_s / c.period_s > 100_000:
        raise CalibrationError("estimator.window_s", "<= 100000 control periods (ring buffer size)", est.window_s)
    if require_table:
        est.design_for(c.period_ms)


def load_calibration(path: str | Path | None = None, require_table: bool = True) -> Calibration:
    """Load and validate a calibration TOML (default: the packaged ``calibration.toml``).

    ``require_table=False`` accepts a missing estimator table (used by ``rideblend calibrate``,
    which generates it).
    """
    path = Path(path) if path is not None else DEFAULT_CALIBRATION_PATH
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError("calibration file", "an existing file", str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError("calibration file", f"valid TOML ({exc})", str(path)) from None

    s = _section(doc, "control")
    control = ControlCal(
        period_ms=_num(s, "control", "period_ms", PERIOD_MS_MIN, PERIOD_MS_MAX),
        wheel_radius_m=_num(s, "control", "wheel_radius_m", 0.1, 1.0),
    )
    s = _section(doc, "limits")
    limits = LimitsCal(
        torque_peak_nm=_num(s, "limits", "torque_peak_nm", 0.0, 3000.0, lo_open=True),
        torque_cont_nm=_num(s, "limits", "torque_cont_nm", 0.0, 3000.0, lo_open=True),
        peak_duration_s=_num(s, "limits", "peak_duration_s", 0.0, 600.0, lo_open=True),
        thermal_recover_fraction=_num(s, "limits", "thermal_recover_fraction", 0.0, 0.99),
        max_torque_rate_nm_per_s=_num(s, "limits", "max_torque_rate_nm_per_s", 0.0, 1e7, lo_open=True),
    )
    s = _section(doc, "monitor")
    monitor = MonitorCal(
        imu_timeout_cycles=_int(s, "monitor", "imu_timeout_cycles", 1, 10_000),
        speed_timeout_cycles=_int(s, "monitor", "speed_timeout_cycles", 1, 10_000),
        inverter_timeout_cycles=_int(s, "monitor", "inverter_timeout_cycles", 1, 10_000),
        recovery_good_frames=_int(s, "monitor", "recovery_good_frames", 1, 100_000),
        recovery_good_frames_slow=_int(s, "monitor", "recovery_good_frames_slow", 1, 100_000),
        counter_max_jump=_int(s, "monitor", "counter_max_jump", 1, 14),
        frozen_frames=_int(s, "monitor", "frozen_frames", 2, 100_000),
        zb_ddot_max_mps2=_num(s, "monitor", "zb_ddot_max_mps2", 0.0, 65.0, lo_open=True),
        speed_min_mps=_num(s, "monitor", "speed_min_mps", 0.0, 100.0),
        speed_hysteresis_mps=_num(s, "monitor", "speed_hysteresis_mps", 0.0, 10.0),
        fault_latch_cycles=_int(s, "monitor", "fault_latch_cycles", 1, 10_000_000),
        max_consecutive_overruns=_int(s, "monitor", "max_consecutive_overruns", 1, 10_000),
    )
    s = _section(doc, "gain")
    mode = s.get("mode")
    if mode not in GAIN_MODES:
        raise CalibrationError("gain.mode", f"one of {GAIN_MODES}", mode)
    gain = GainCal(
        mode=mode,
        table_k=_vec(s, "gain", "table_k", 1, increasing=True),
        table_kp=_vec(s, "gain", "table_kp", 1, lo=0.0),
        budget_kp_times_2k=_num(s, "gain", "budget_kp_times_2k", 0.0, 1e6, lo_open=True),
        kp_min=_num(s, "gain", "kp_min", 0.0, 6500.0),
        kp_max=_num(s, "gain", "kp_max", 0.0, 6500.0, lo_open=True),
        kp_initial=_num(s, "gain", "kp_initial", 0.0, 6500.0),
        kp_rate_kg_per_s=_num(s, "gain", "kp_rate_kg_per_s", 0.0, 1e6, lo_open=True),
    )
    s = _section(doc, "road_class")
    road_class = RoadClassCal(
        boundaries_k=_vec(s, "road_class", "boundaries_k", 7, increasing=True),
        hysteresis_k=_num(s, "road_class", "hysteresis_k", 0.0, 0.49),
    )
    if len(road_class.boundaries_k) != 7:
        raise CalibrationError("road_class.boundaries_k", "exactly 7 boundaries (A|B ... G|H)",
                               road_class.boundaries_k)
    s = _section(doc, "estimator")
    table_file = s.get("table_file")
    if not isinstance(table_file, str) or not table_file:
        raise CalibrationError("estimator.table_file", "a file name", table_file)
    est = EstimatorCal(
        window_s=_num(s, "estimator", "window_s", 0.05, 60.0),
        min_fill_s=_num(s, "estimator", "min_fill_s", 0.0, 60.0),
        band_lo_hz=_num(s, "estimator", "band_lo_hz", 0.0, 500.0, lo_open=True),
        band_hi_hz=_num(s, "estimator", "band_hi_hz", 0.0, 500.0, lo_open=True),
        k_hat_min=_num(s, "estimator", "k_hat_min", 0.0, 12.7),
        k_hat_max=_num(s, "estimator", "k_hat_max", 0.0, 12.7),
        table_file=table_file,
    )
    table_path = table_path_of(path, est)
    if require_table or table_path.exists():
        est = _parse_table(table_path, est)
    cal = Calibration(control, limits, monitor, gain, road_class, est, source=str(path))
    validate(cal, require_table=require_table)
    return cal


def table_path_of(calibration_path: str | Path, est: EstimatorCal) -> Path:
    """Absolute path of the estimator table referenced by a calibration file."""
    p = Path(est.table_file)
    return p if p.is_absolute() else Path(calibration_path).parent / p

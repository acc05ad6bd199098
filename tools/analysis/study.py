"""The seed paper's frequency-domain study (Tables 3-9, Figs. 5, 6, 12, 13, 15-17), as data.

Everything here returns numbers; ``rideblend analyze`` (:mod:`rideblend.analyze`) prints, plots and
writes them. The same loop through the HIL chain is :mod:`rideblend_analysis.prediction`.

Method (paper §2.3-2.4, re-derived):

* road -> z_b_ddot frequency response of the half-car with the exact front-to-rear delay;
* acceleration PSD = |H|^2 x the ISO 8608 temporal road PSD of Eq. (44) (``G_d(n0) = 2^(2k-1) 1e-6``);
* a_w = sqrt(sum_i W_i^2 P_i) over the one-third-octave bands 0.5-80 Hz, W_i from the ISO 2631-1
  table, P_i the band integral of the PSD (Eqs. 39-41);
* RMS of z_b_ddot = sqrt(integral of the PSD over 0-``RMS_BANDWIDTH_HZ``). With rigid wheels the
  acceleration PSD is flat at high frequency (damper feed-through), so the RMS grows as sqrt(f_max)
  and the paper's Tables 6-8 only make sense at a stated bandwidth; ``RMS_BANDWIDTH_HZ = 2800`` is
  the bandwidth at which our model gives the paper's open-loop 4.130 m/s^2 (paper convention, k = 3)
  within 1 %; the percent decreases are insensitive to it (see tests).
* Forces come from a 30 s time response of the same model at the same bandwidth (exact FOH
  discretization at ``8 x RMS_BANDWIDTH_HZ``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from plant_sim import iso2631, iso8608
from plant_sim.vehicle import VehicleParams, accel_response, discretize_road_model, simulate_road, state_space
from rideblend_analysis.limits import axle_force_limits_n

RMS_BANDWIDTH_HZ = 2800.0
AW_BAND_HZ = (0.5, 80.0)
TIME_RESPONSE_S = 30.0

#: Gain-selection criterion (Table 9): the largest gain whose 30 s front-axle force is above the
#: continuous limit at most this fraction of the time and above the peak limit at most this fraction.
SELECT_MAX_FRAC_ABOVE_CONT = 0.05
SELECT_MAX_FRAC_ABOVE_PEAK = 0.0


# --- the paper's published numbers ---------------------------------------------------------

#: Tables 3-5 (a_w, paper convention, m/s^2) and Tables 6-8 (RMS, m/s^2) per road k: {kp: value}.
PAPER_AW: dict[int, dict[float, float]] = {
    3: {0: 0.3721, 100: 0.3622, 200: 0.3528, 300: 0.3439, 400: 0.3355, 500: 0.3275},
    4: {0: 0.7349, 50: 0.7250, 100: 0.7153, 150: 0.7058, 200: 0.6966, 250: 0.6877},
    5: {0: 1.4884, 25: 1.4783, 50: 1.4683, 75: 1.4585, 100: 1.4488, 125: 1.4392},
}
#: Percent decreases as printed in Tables 3-5 (more digits than the a_w columns).
PAPER_AW_DECREASE_PCT: dict[int, dict[float, float]] = {
    3: {0: 0.0, 100: 2.6641, 200: 5.1856, 300: 7.5756, 400: 9.8441, 500: 12.000},
    4: {0: 0.0, 50: 1.3583, 100: 2.6789, 150: 3.9632, 200: 5.2127, 250: 6.4288},
    5: {0: 0.0, 25: 0.6800, 50: 1.3506, 75: 2.0119, 100: 2.6641, 125: 3.3073},
}
PAPER_RMS: dict[int, dict[float, float]] = {
    3: {0: 4.130, 100: 4.014, 200: 3.904, 300: 3.800, 400: 3.702, 500: 3.609},
    4: {0: 8.269, 50: 8.151, 100: 8.037, 150: 7.925, 200: 7.817, 250: 7.712},
    5: {0: 16.52, 25: 16.40, 50: 16.28, 75: 16.17, 100: 16.05, 125: 15.94},
}
#: Table 9: k -> (selected Kp, a_w decrease %).
PAPER_SELECTED: dict[int, tuple[float, float]] = {3: (300, 7.5756), 4: (150, 3.9632), 5: (75, 2.0119)}
PAPER_SPEED_MPS = 30.0


def paper_kps(k: int) -> list[float]:
    """The paper's gain list for road k (Tables 3-5); for other k, the same list scaled by 2^(3-k)."""
    if k in PAPER_AW:
        return sorted(PAPER_AW[k])
    return [kp * 2.0 ** (3 - k) for kp in sorted(PAPER_AW[3])]


# --- frequency grids -----------------------------------------------------------------------


def band_grid_hz(f_lo_hz: float, f_hi_hz: float, points_per_band: int = 48) -> np.ndarray:
    """Frequency lines covering the one-third-octave bands f_lo..f_hi, band edges included."""
    bands = iso2631.third_octave_bands(f_lo_hz, f_hi_hz)
    lower, upper = bands[2], bands[3]
    parts = [np.geomspace(lo, hi, points_per_band) for lo, hi in zip(lower, upper)]
    return np.unique(np.concatenate(parts))


def rms_grid_hz(f_hi_hz: float, spacing_hz: float = 0.5) -> np.ndarray:
    """Lines for the RMS integral: logarithmic to 10 Hz, then linear (the exact delay ripples every 1/tau)."""
    low = np.geomspace(0.01, 10.0, 400)
    high = np.arange(10.0, f_hi_hz + spacing_hz / 2, spacing_hz)
    return np.unique(np.concatenate([low, high, [f_hi_hz]]))


@dataclass(frozen=True)
class Grids:
    """Precomputed frequency lines shared by every gain of a study."""

    aw_f_hz: np.ndarray
    rms_f_hz: np.ndarray

    @classmethod
    def default(cls, rms_bandwidth_hz: float = RMS_BANDWIDTH_HZ) -> "Grids":
        return cls(band_grid_hz(*AW_BAND_HZ), rms_grid_hz(rms_bandwidth_hz))


# --- a_w and RMS from the frequency domain ---------------------------------------------------


def accel_psd_response(p: VehicleParams, f_hz: np.ndarray, k: float, speed_mps: float, kp: float, convention: str) -> np.ndarray:
    """PSD of z_b_ddot ((m/s^2)^2/Hz) on an Eq. (44) road of class index k, in the given convention."""
    h = accel_response(p, f_hz, speed_mps, kp)
    return np.abs(h) ** 2 * iso8608.road_psd_temporal(f_hz, k, speed_mps, convention)


def aw_rms(p: VehicleParams, k: float, speed_mps: float, kp: float, convention: str, grids: Grids) -> tuple[float, float]:
    """(a_w, RMS) of z_b_ddot in m/s^2 from the frequency domain."""
    psd_aw = accel_psd_response(p, grids.aw_f_hz, k, speed_mps, kp, convention)
    aw = iso2631.aw_from_psd(grids.aw_f_hz, psd_aw, *AW_BAND_HZ)
    psd_rms = accel_psd_response(p, grids.rms_f_hz, k, speed_mps, kp, convention)
    rms = math.sqrt(float(np.trapezoid(psd_rms, grids.rms_f_hz)))
    return float(aw), rms


# --- time response -------------------------------------------------------------------------


@dataclass(frozen=True)
class TimeResponse:
    """A time response of the paper's closed loop: front road, z_b_ddot and the front-axle force."""

    t_s: np.ndarray
    road_front_m: np.ndarray
    zb_ddot_mps2: np.ndarray
    force_front_n: np.ndarray
    kp: float
    dt_s: float


def road_time_inputs(profile: iso8608.RoadProfile, speed_mps: float, wheelbase_m: float, dt_s: float, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(z, z_dot) arrays (n, 2) for the front and the rear wheel (rear delayed by the wheelbase)."""
    if profile.periodic:
        # the last sample repeats the first: take central differences around the period
        z = profile.z_m[:-1]
        slope = np.append((np.roll(z, -1) - np.roll(z, 1)) / (2.0 * profile.dx_m), 0.0)
        slope[-1] = slope[0]
    else:
        slope = np.gradient(profile.z_m, profile.x_m)
    slope_profile = iso8608.RoadProfile(profile.x_m, slope, profile.k, profile.seed, profile.dx_m, profile.n_max_cpm, profile.periodic)
    t = np.arange(n_samples) * dt_s
    x_front = speed_mps * t
    z = np.empty((n_samples, 2))
    zdot = np.empty((n_samples, 2))
    for j, offset in enumerate((0.0, wheelbase_m)):
        z[:, j] = iso8608.road_at(profile, x_front - offset)
        zdot[:, j] = speed_mps * iso8608.road_at(slope_profile, x_front - offset)
    return z, zdot


def study_road(k: float, speed_mps: float, seed: int, duration_s: float, bandwidth_hz: float) -> tuple[iso8608.RoadProfile, float]:
    """An Eq. (44) road long enough for the run, band-limited to bandwidth_hz at this speed; returns (profile, dt)."""
    dt = 1.0 / (8.0 * bandwidth_hz)
    dx = speed_mps * dt
    # Grid spacing = distance per time step, so the road is sampled exactly at the time steps; the
    # period covers the run plus the wheelbase so the rear wheel never wraps onto the front road.
    n_steps = int(math.ceil((speed_mps * duration_s + 10.0) / dx))
    return iso8608.generate_road(k, n_steps * dx, dx, seed, n_max_cpm=bandwidth_hz / speed_mps), dt


def time_inputs(profile: iso8608.RoadProfile, dt_s: float, speed_mps: float, wheelbase_m: float,
                duration_s: float = TIME_RESPONSE_S) -> tuple[np.ndarray, np.ndarray]:
    """The (z, z_dot) wheel inputs of :func:`time_response` (``duration_s`` at ``dt_s``, both ends included)."""
    return road_time_inputs(profile, speed_mps, wheelbase_m, dt_s, int(round(duration_s / dt_s)) + 1)


def time_response(
    p: VehicleParams,
    k: float,
    kp: float,
    speed_mps: float,
    seed: int = 1,
    duration_s: float = TIME_RESPONSE_S,
    bandwidth_hz: float = RMS_BANDWIDTH_HZ,
    road: tuple[iso8608.RoadProfile, float] | None = None,
    inputs: tuple[np.ndarray, np.ndarray] | None = None,
) -> TimeResponse:
    """30 s closed-loop response (ideal F_xf = -Kp z_b_ddot, as in the paper) on an Eq. (44) road.

    ``inputs``: :func:`time_inputs` of this road, speed, wheelbase and duration, when the caller
    runs several gains or loads on one road (they do not depend on either; the interpolation costs
    about a third of a run at the study's sampling rate)."""
    profile, dt = road if road is not None else study_road(k, speed_mps, seed, duration_s, bandwidth_hz)
    n = int(round(duration_s / dt)) + 1
    if inputs is None:
        z, zdot = time_inputs(profile, dt, speed_mps, p.wheelbase_m, duration_s)
    else:
        z, zdot = inputs
        if len(z) != n or len(zdot) != n:
            raise ValueError(f"inputs: {len(z)} samples, expected {n} ({duration_s:g} s at {dt:g} s, both ends)")
    model = discretize_road_model(state_space(p, kp, "accel"), dt)
    acc = simulate_road(model, z, zdot)[:, 0]
    return TimeResponse(np.arange(n) * dt, z[:, 0], acc, -kp * acc, kp, dt)


# --- the study -----------------------------------------------------------------------------


@dataclass
class StudyRow:
    """One gain of a road's study: a_w and RMS (both conventions), decreases, forces, the paper's values."""

    kp: float
    aw_mps2: float
    aw_paper_mps2: float
    rms_mps2: float
    rms_paper_mps2: float
    aw_decrease_pct: float = 0.0
    rms_decrease_pct: float = 0.0
    force_front_rms_n: float = 0.0
    force_front_max_n: float = 0.0
    frac_above_cont: float = 0.0
    frac_above_peak: float = 0.0
    paper_aw_mps2: float | None = None
    paper_aw_decrease_pct: float | None = None
    paper_rms_mps2: float | None = None
    paper_rms_decrease_pct: float | None = None


@dataclass
class RoadStudy:
    """Tables 3-8 rows of one road, the gain the Table 9 criterion selects and the paper's."""

    k: float
    rows: list[StudyRow]
    selected_kp: float | None
    paper_selected_kp: float | None
    force_limits_n: tuple[float, float]
    time: dict[float, TimeResponse] = field(default_factory=dict)


def _paper_value(table: dict[int, dict[float, float]], k: float, kp: float) -> float | None:
    if float(k).is_integer() and int(k) in table:
        return table[int(k)].get(kp)
    return None


def select_gain(rows: list[StudyRow]) -> float | None:
    """Table 9 criterion: the largest Kp whose 30 s front-axle force is above the continuous limit at most
    ``SELECT_MAX_FRAC_ABOVE_CONT`` of the time and above the peak limit at most
    ``SELECT_MAX_FRAC_ABOVE_PEAK`` (never). Kp = 0 commands no force, so it always qualifies: with a
    Kp = 0 row the answer is never None (0 when no positive gain qualifies). None only without rows
    that qualify (e.g. no Kp = 0 row and every gain over the limits)."""
    ok = [r.kp for r in rows
          if r.kp == 0 or (r.frac_above_cont <= SELECT_MAX_FRAC_ABOVE_CONT and r.frac_above_peak <= SELECT_MAX_FRAC_ABOVE_PEAK)]
    return max(ok) if ok else None


def road_study(
    p: VehicleParams,
    k: float,
    kps: list[float],
    speed_mps: float = PAPER_SPEED_MPS,
    convention: str = iso8608.PHYSICAL,
    seed: int = 1,
    with_time: bool = True,
    grids: Grids | None = None,
    keep_time: bool = False,
) -> RoadStudy:
    """Tables 3-8 rows (and the Table 9 choice) for one road; Kp = 0 is always included."""
    iso8608.psd_scale(convention)  # validates the name
    grids = grids or Grids.default()
    kps = sorted({0.0, *map(float, kps)})
    cont_n, peak_n = axle_force_limits_n(p)
    road = study_road(k, speed_mps, seed, TIME_RESPONSE_S, RMS_BANDWIDTH_HZ) if with_time else None
    inputs = time_inputs(*road, speed_mps, p.wheelbase_m) if road is not None and any(kp > 0 for kp in kps) else None
    rows: list[StudyRow] = []
    times: dict[float, TimeResponse] = {}
    # Both conventions differ by a constant factor of power: compute physical once, scale.
    paper_scale = math.sqrt(iso8608.psd_scale(iso8608.PAPER))
    for kp in kps:
        aw, rms = aw_rms(p, k, speed_mps, kp, iso8608.PHYSICAL, grids)
        row = StudyRow(kp, aw, aw * paper_scale, rms, rms * paper_scale)
        if with_time and kp > 0:
            tr = time_response(p, k, kp, speed_mps, seed, road=road, inputs=inputs)
            force = np.abs(tr.force_front_n)
            row.force_front_rms_n = float(np.sqrt(np.mean(force**2)))
            row.force_front_max_n = float(force.max())
            row.frac_above_cont = float(np.mean(force > cont_n))
            row.frac_above_peak = float(np.mean(force > peak_n))
            if keep_time:
                times[kp] = tr
        rows.append(row)
    base = rows[0]
    for row in rows:
        row.aw_decrease_pct = 100.0 * (1.0 - row.aw_mps2 / base.aw_mps2)
        row.rms_decrease_pct = 100.0 * (1.0 - row.rms_mps2 / base.rms_mps2)
        row.paper_aw_mps2 = _paper_value(PAPER_AW, k, row.kp)
        row.paper_aw_decrease_pct = _paper_value(PAPER_AW_DECREASE_PCT, k, row.kp)
        row.paper_rms_mps2 = _paper_value(PAPER_RMS, k, row.kp)
        rms0 = _paper_value(PAPER_RMS, k, 0.0)
        if row.paper_rms_mps2 is not None and rms0:
            row.paper_rms_decrease_pct = 100.0 * (1.0 - row.paper_rms_mps2 / rms0)
    paper_sel = PAPER_SELECTED.get(int(k))[0] if float(k).is_integer() and int(k) in PAPER_SELECTED else None
    selected = select_gain(rows) if with_time else None
    return RoadStudy(k, rows, selected, paper_sel, (cont_n, peak_n), times)

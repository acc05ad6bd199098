"""ISO 2631-1 W_k and a_w (plant_sim.iso2631): analytic filter, table, bands, digital filter."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from plant_sim import iso2631 as c

TABLE = {f_nom: w for f_nom, _, w in c.WK_THIRD_OCTAVE}


# --- analytic filter vs the standard's table -----------------------------------------

def test_table_layout():
    assert len(c.WK_THIRD_OCTAVE) == 37
    for x, (f_nom, f_exact, w) in zip(range(-10, 27), c.WK_THIRD_OCTAVE):
        assert f_exact == pytest.approx(10.0 ** (x / 10.0), rel=1e-12)
        # nominal values are the rounded exact centres (preferred numbers, within 2 %)
        assert f_nom == pytest.approx(f_exact, rel=0.02)
        assert 0.0 < w < 1.06


@pytest.mark.parametrize("f_nom", [f for f, _, _ in c.WK_THIRD_OCTAVE if 0.5 <= f <= 80.0])
def test_analytic_wk_matches_table(f_nom):
    # the table prints 3 significant digits; 1 % covers its rounding. The table was computed
    # at the nominal frequencies (at the exact centres the match is 2.5 % at worst).
    assert c.wk_magnitude(f_nom) == pytest.approx(TABLE[f_nom], rel=0.01)


def test_analytic_wk_matches_whole_table_tightly():
    nominal = np.array([f for f, _, _ in c.WK_THIRD_OCTAVE])
    table = np.array([w for _, _, w in c.WK_THIRD_OCTAVE])
    # measured worst case 0.28 % (80 Hz); 0.5 % guards the filter constants over 0.1..400 Hz
    np.testing.assert_allclose(c.wk_magnitude(nominal), table, rtol=0.005)


@pytest.mark.parametrize(
    "f_hz, w",
    [(0.5, 0.418), (1, 0.482), (2, 0.531), (4, 0.967), (6.3, 1.054), (8, 1.036),
     (12.5, 0.902), (20, 0.636), (40, 0.314), (80, 0.132)],
)
def test_values_the_team_is_sure_of(f_hz, w):
    # independent of the stored table: catches a table shifted by three bands (0.482 at 0.5 Hz)
    assert TABLE[float(f_hz)] == w
    assert c.wk_magnitude(f_hz) == pytest.approx(w, rel=0.005)


def test_wk_response_limits():
    # band-limited: zero at DC, falling as f^2 below 0.4 Hz and as 1/f^3 far above 100 Hz
    assert c.wk_magnitude(0.0) == 0.0
    assert c.wk_magnitude(0.01) / c.wk_magnitude(0.02) == pytest.approx(0.25, rel=0.01)
    assert c.wk_magnitude(4000.0) / c.wk_magnitude(2000.0) == pytest.approx(1 / 8, rel=0.02)
    h = c.wk_response(np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert h.shape == (2, 2) and np.iscomplexobj(h)


# --- bands ---------------------------------------------------------------------------

def test_third_octave_bands_default():
    nominal, centre, lower, upper, w = c.third_octave_bands()
    assert nominal[0] == 0.5 and nominal[-1] == 80.0 and nominal.size == 23
    np.testing.assert_allclose(upper / lower, 2.0 ** (1 / 3), rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(upper * lower), centre, rtol=1e-12)
    np.testing.assert_array_equal(w, [TABLE[f] for f in nominal])
    one = c.third_octave_bands(4.0, 4.0)
    assert one[0].tolist() == [4.0]


@pytest.mark.parametrize("lo, hi, name", [(0.0, 80.0, "f_lo_hz"), (1.0, 0.5, "f_hi_hz"),
                                          (0.01, 80.0, "f_lo_hz"), (0.5, 1000.0, "f_hi_hz"),
                                          (float("nan"), 80.0, "f_lo_hz")])
def test_third_octave_bands_invalid(lo, hi, name):
    with pytest.raises(ValueError, match=name):
        c.third_octave_bands(lo, hi)


# --- a_w from a PSD ------------------------------------------------------------------

def test_aw_flat_psd_analytic():
    level = 2e-3  # (m/s^2)^2/Hz
    f = np.linspace(0.0, 100.0, 4001)
    _, _, lower, upper, w = c.third_octave_bands()
    expected = math.sqrt(np.sum(w**2 * (upper - lower) * level))
    # trapezoid is exact for a constant: only float rounding remains
    assert c.aw_from_psd(f, np.full_like(f, level)) == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(c.band_powers(f, np.full_like(f, level)), (upper - lower) * level, rtol=1e-12)


def test_band_powers_exact_for_linear_psd_on_nonuniform_grid():
    # interpolated band edges + trapezoid are exact for a PSD linear in f, on any grid
    f = np.sort(np.r_[0.0, 100.0, np.random.default_rng(3).uniform(0.0, 100.0, 300)])
    _, _, lower, upper, _ = c.third_octave_bands()
    np.testing.assert_allclose(c.band_powers(f, 0.1 * f), 0.05 * (upper**2 - lower**2), rtol=1e-10)


def test_aw_weights_options_agree():
    f = np.geomspace(0.3, 120.0, 3000)
    psd = 1e-2 / (1.0 + (f / 3.0) ** 2)
    table = c.aw_from_psd(f, psd)
    # analytic weights are the table's own definition (0.3 % worst band)
    assert c.aw_from_psd(f, psd, weights="analytic") == pytest.approx(table, rel=0.003)
    # continuous |W_k(f)|^2 integration differs from band-wise weights by < 1 % for smooth PSDs
    assert c.aw_from_psd(f, psd, weights="continuous") == pytest.approx(table, rel=0.01)
    with pytest.raises(ValueError, match="weights"):
        c.aw_from_psd(f, psd, weights="iso")


def test_aw_convention_passes_through_and_batches():
    f = np.linspace(0.0, 100.0, 2001)
    psd = np.exp(-f / 10.0)
    phys = c.aw_from_psd(f, psd)
    # the paper's half-power density gives exactly a_w / sqrt(2): no rescaling inside
    assert c.aw_from_psd(f, 0.5 * psd) == pytest.approx(phys / math.sqrt(2.0), rel=1e-12)
    batch = c.aw_from_psd(f, np.stack([psd, 4.0 * psd, 0.0 * psd]))
    np.testing.assert_allclose(batch, [phys, 2.0 * phys, 0.0], rtol=1e-12)
    assert c.band_powers(f, np.ones((3, 2, f.size))).shape == (3, 2, 23)
    assert isinstance(phys, float)


def test_aw_invalid_inputs():
    f = np.linspace(0.0, 100.0, 101)
    with pytest.raises(ValueError, match="cover"):
        c.aw_from_psd(np.linspace(0.5, 100.0, 100), np.ones(100))
    with pytest.raises(ValueError, match="cover"):
        c.aw_from_psd(np.linspace(0.0, 80.0, 100), np.ones(100))
    with pytest.raises(ValueError, match="psd"):
        c.aw_from_psd(f, -np.ones(101))
    with pytest.raises(ValueError, match="psd"):
        c.aw_from_psd(f, np.ones(100))
    with pytest.raises(ValueError, match="f_hz"):
        c.aw_from_psd(f[::-1], np.ones(101))
    assert issubclass(c.ComfortParameterError, ValueError)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.one_of(st.just(0.0), st.floats(min_value=1e-100, max_value=1e3)), min_size=11, max_size=11),
       st.floats(min_value=1e-6, max_value=1e6))
def test_aw_is_nonnegative_and_homogeneous(levels, gain):
    # levels are 0 or normal floats: a subnormal level (5e-324) times a gain < 1 underflows to 0
    f = np.linspace(0.0, 100.0, 11)
    psd = np.asarray(levels)
    aw = c.aw_from_psd(f, psd)
    assert math.isfinite(aw) and aw >= 0.0
    assert c.aw_from_psd(f, gain * psd) == pytest.approx(math.sqrt(gain) * aw, rel=1e-9, abs=1e-300)


# --- digital W_k ---------------------------------------------------------------------

@pytest.mark.parametrize("fs_hz", [50.0, 100.0, 256.0, 1000.0, 2000.0, 4096.0, 10000.0])
def test_digital_wk_matches_analytic(fs_hz):
    sos = c.wk_sos(fs_hz)
    assert sos.shape == (4, 6)
    f = np.geomspace(0.1, fs_hz / 8.0, 600)
    _, h = signal.sosfreqz(sos, worN=f, fs=fs_hz)
    np.testing.assert_allclose(np.abs(h), c.wk_magnitude(f), rtol=0.01)
    if fs_hz >= 100.0:
        # measured <= 0.48 % to fs/4 for fs >= 100 Hz; plain bilinear misses by 5-15 % at fs/8
        f4 = np.geomspace(0.1, fs_hz / 4.0, 600)
        _, h4 = signal.sosfreqz(sos, worN=f4, fs=fs_hz)
        np.testing.assert_allclose(np.abs(h4), c.wk_magnitude(f4), rtol=0.006)
    poles = np.concatenate([np.roots(row[3:]) for row in sos])
    assert np.all(np.abs(poles) < 1.0)


def test_wk_sos_rejects_low_rate():
    with pytest.raises(ValueError, match="fs_hz"):
        c.wk_sos(20.0)
    with pytest.raises(ValueError, match="fs_hz"):
        c.wk_sos(float("nan"))


@pytest.mark.parametrize("f_hz", [10.0 ** (x / 10.0) for x in (0, 6, 9, 12, 18, 24)])
def test_aw_from_time_sine(f_hz):
    fs, amp = 1000.0, 0.7
    t = np.arange(0.0, 50.0, 1.0 / fs)
    a = amp * np.sin(2 * np.pi * f_hz * t)
    # 40 s kept after a 10 s transient: rms of a non-integer number of periods is off by
    # < 1/(4 pi f T) = 0.2 % at 1 Hz; the filter adds < 0.2 %
    assert c.aw_from_time(a, fs, discard_s=10.0) == pytest.approx(
        amp / math.sqrt(2.0) * c.wk_magnitude(f_hz), rel=0.01)


def test_aw_from_time_matches_psd_route_for_white_noise():
    fs, sigma = 1000.0, 0.5
    a = sigma * np.random.default_rng(8).standard_normal(400_000)
    f = np.linspace(0.0, fs / 2.0, 50001)
    # white noise: one-sided PSD 2 sigma^2 / fs; time-domain W_k weights the whole band
    expected = math.sqrt(np.trapezoid(2 * sigma**2 / fs * c.wk_magnitude(f) ** 2, f))
    # 400k samples: statistical error of the rms ~0.3 %
    assert c.aw_from_time(a, fs, discard_s=5.0) == pytest.approx(expected, rel=0.02)


def test_aw_from_time_invalid_and_rms():
    assert c.rms([3.0, -3.0, 3.0, -3.0]) == 3.0
    with pytest.raises(ValueError, match="x"):
        c.rms([])
    a = np.ones(1000)
    with pytest.raises(ValueError, match="discard_s"):
        c.aw_from_time(a, 100.0, discard_s=10.0)
    with pytest.raises(ValueError, match="discard_s"):
        c.aw_from_time(a, 100.0, discard_s=-1.0)
    with pytest.raises(ValueError, match="a_mps2"):
        c.aw_from_time([1.0, float("nan")], 100.0)

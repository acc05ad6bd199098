"""ISO 8608 roads (plant_sim.iso8608): levels, classes, Eq. (44) generation, PSD estimates."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_sim import iso8608 as r


# --- conventions and levels ----------------------------------------------------------

def test_psd_scale_conventions():
    assert r.psd_scale(r.PHYSICAL) == 1.0
    assert r.psd_scale(r.PAPER) == 0.5
    with pytest.raises(ValueError, match="convention"):
        r.psd_scale("two-sided")


def test_paper_convention_is_exactly_half():
    n = np.geomspace(0.01, 10.0, 50)
    np.testing.assert_array_equal(
        r.road_psd_spatial(n, 4, r.PAPER), 0.5 * r.road_psd_spatial(n, 4, r.PHYSICAL)
    )
    x = np.random.default_rng(0).standard_normal(4096)
    _, phys = r.psd_estimate(x, 100.0)
    _, paper = r.psd_estimate(x, 100.0, convention=r.PAPER)
    np.testing.assert_array_equal(paper, 0.5 * phys)


def test_gd_levels_are_class_boundaries():
    # k = 3, 4, 5: the A/B, B/C, C/D boundaries 32, 128, 512 e-6 m^3 (exact powers of two)
    assert r.gd_n0_m3(3) == pytest.approx(32e-6, rel=1e-12)
    assert r.gd_n0_m3(4) == pytest.approx(128e-6, rel=1e-12)
    assert r.gd_n0_m3(5) == pytest.approx(512e-6, rel=1e-12)
    assert r.class_bounds_m3("A")[1] == pytest.approx(r.gd_n0_m3(3), rel=1e-12)
    assert r.class_bounds_m3("B") == pytest.approx((32e-6, 128e-6), rel=1e-12)
    assert r.class_bounds_m3("C")[1] == pytest.approx(r.gd_n0_m3(5), rel=1e-12)


def test_class_letter_boundaries_pick_the_rougher_class():
    assert r.class_letter(3) == "B"
    assert r.class_letter(2.999) == "A"
    assert r.class_letter(4) == "C"
    assert r.class_letter(5) == "D"
    assert r.class_letter(0.0) == "A"
    assert r.class_letter(9.0) == "H"
    assert r.class_letter(12.0) == "H"


@pytest.mark.parametrize(
    "letter, gm_m3, k",
    [("A", 16e-6, 2.5), ("B", 64e-6, 3.5), ("C", 256e-6, 4.5), ("D", 1024e-6, 5.5),
     ("E", 4096e-6, 6.5), ("F", 16384e-6, 7.5), ("G", 65536e-6, 8.5), ("H", 262144e-6, 9.5)],
)
def test_class_geometric_means(letter, gm_m3, k):
    # ISO 8608 geometric means (waviness 2); exact up to float rounding
    assert r.class_geometric_mean_m3(letter) == pytest.approx(gm_m3, rel=1e-12)
    assert r.k_geometric_mean(letter) == k
    assert r.gd_n0_m3(k) == pytest.approx(gm_m3, rel=1e-12)
    assert r.class_letter(k) == letter


def test_class_helpers_reject_unknown_letter():
    with pytest.raises(ValueError, match="letter"):
        r.class_bounds_m3("I")
    with pytest.raises(ValueError, match="letter"):
        r.k_geometric_mean("")


@given(st.floats(min_value=0.0, max_value=12.0))
def test_k_from_gd_inverts_gd(k):
    assert r.k_from_gd(r.gd_n0_m3(k)) == pytest.approx(k, abs=1e-12)


@given(st.floats(min_value=2.0, max_value=9.999))
def test_class_contains_its_level(k):
    lower, upper = r.class_bounds_m3(r.class_letter(k))
    g = r.gd_n0_m3(k)
    assert lower * (1 - 1e-12) <= g < upper


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.1, 12.5, "rough", None])
def test_invalid_k_raises_naming_k(bad):
    with pytest.raises(ValueError, match=r"^k must"):
        r.gd_n0_m3(bad)
    with pytest.raises(ValueError, match=r"^k must"):
        r.generate_road(bad, 100.0, 0.1, seed=0)


def test_errors_subclass_valueerror():
    assert issubclass(r.RoadParameterError, ValueError)


# --- PSD formulas --------------------------------------------------------------------

def test_spatial_psd_formula():
    n = np.array([0.05, 0.1, 1.0])
    # G_d(n) = 2^(2k-1) e-6 (n0/n)^2 for k = 4: 128e-6 at n0, /100 a decade up
    np.testing.assert_allclose(r.road_psd_spatial(n, 4), [512e-6, 128e-6, 1.28e-6], rtol=1e-12)
    with pytest.raises(ValueError, match="n_cpm"):
        r.road_psd_spatial([0.0, 1.0], 4)


def test_temporal_psd_conserves_power():
    v = 25.0
    n1, n2 = 0.05, 2.0
    f = np.linspace(v * n1, v * n2, 20001)
    n = np.linspace(n1, n2, 20001)
    # the same variance in either domain; both trapezoid sums converge to 1e-6 on this grid
    np.testing.assert_allclose(
        np.trapezoid(r.road_psd_temporal(f, 4, v), f),
        np.trapezoid(r.road_psd_spatial(n, 4), n), rtol=1e-6)
    np.testing.assert_allclose(r.road_psd_temporal(2.5, 4, v), r.road_psd_spatial(0.1, 4) / v, rtol=1e-12)
    with pytest.raises(ValueError, match="speed_mps"):
        r.road_psd_temporal(1.0, 4, 0.0)


# --- generation ----------------------------------------------------------------------

def _eq44_direct(k, length_m, x_m, seed, n_max_cpm):
    """Eq. (44) summed term by term: the reference for the FFT evaluation."""
    dn = 1.0 / length_m
    m = int(math.floor(n_max_cpm / dn + 1e-9))
    phase = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, m)
    z = np.zeros_like(x_m)
    for i in range(1, m + 1):
        z += math.sqrt(dn) * 2.0**k * 1e-3 * (r.N0_CPM / (i * dn)) * np.cos(2 * math.pi * i * dn * x_m + phase[i - 1])
    return z


def test_generate_road_equals_eq44_sum():
    p = r.generate_road(4.0, 20.0, 0.05, seed=7, n_max_cpm=3.0)
    # same sum, different evaluation order: agreement to float rounding of ~1e-2 m values
    np.testing.assert_allclose(p.z_m, _eq44_direct(4.0, 20.0, p.x_m, 7, 3.0), rtol=0, atol=1e-13)
    assert p.x_m[0] == 0.0 and p.x_m[-1] == pytest.approx(20.0, rel=1e-12)
    assert p.z_m[-1] == p.z_m[0] and p.periodic
    assert (p.k, p.seed, p.dx_m, p.n_max_cpm) == (4.0, 7, 0.05, 3.0)


def test_generate_road_default_band_limit_and_variance():
    k, length, dx = 5.0, 500.0, 0.1
    p = r.generate_road(k, length, dx, seed=1)
    assert p.n_max_cpm == pytest.approx(1.0 / (4 * dx), rel=1e-12)
    dn = 1.0 / length
    i = np.arange(1, int(round(p.n_max_cpm / dn)) + 1)
    var_expected = np.sum((math.sqrt(dn) * 2.0**k * 1e-3 * r.N0_CPM / (i * dn)) ** 2 / 2.0)
    # the components are orthogonal over one period on the grid: Parseval holds to rounding
    np.testing.assert_allclose(np.mean(p.z_m[:-1] ** 2), var_expected, rtol=1e-9)


def test_generate_road_is_reproducible_and_nested():
    a = r.generate_road(3.0, 200.0, 0.05, seed=42)
    b = r.generate_road(3.0, 200.0, 0.05, seed=42)
    c = r.generate_road(3.0, 200.0, 0.05, seed=43)
    np.testing.assert_array_equal(a.z_m, b.z_m)
    assert np.max(np.abs(a.z_m - c.z_m)) > 1e-4
    # raising n_max only adds components: the common ones keep amplitude and phase
    lo = r.generate_road(3.0, 200.0, 0.05, seed=42, n_max_cpm=1.0)
    hi = r.generate_road(3.0, 200.0, 0.05, seed=42, n_max_cpm=4.0)
    m = int(round(1.0 * 200.0))
    np.testing.assert_allclose(np.fft.rfft(hi.z_m[:-1])[1 : m + 1], np.fft.rfft(lo.z_m[:-1])[1 : m + 1],
                               rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(np.fft.rfft(lo.z_m[:-1])[m + 1 :])) < 1e-12


def test_road_profile_is_immutable():
    p = r.generate_road(3.0, 10.0, 0.1, seed=0)
    with pytest.raises(ValueError):
        p.z_m[0] = 1.0
    with pytest.raises(AttributeError):
        p.k = 4.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(length_m=-5.0), "length_m"),
        (dict(length_m=float("nan")), "length_m"),
        (dict(dx_m=0.0), "dx_m"),
        (dict(length_m=1.0, dx_m=1.0), "dx_m"),
        (dict(length_m=1.0, dx_m=2.0), "dx_m"),
        (dict(length_m=10.0, dx_m=0.3), "dx_m"),
        (dict(n_max_cpm=5.0), "n_max_cpm"),
        (dict(n_max_cpm=0.001), "n_max_cpm"),
        (dict(n_max_cpm=-1.0), "n_max_cpm"),
    ],
)
def test_generate_road_invalid_inputs(kwargs, name):
    args = dict(k=3.0, length_m=100.0, dx_m=0.1, seed=0) | kwargs
    with pytest.raises(ValueError, match=rf"^{name} must"):
        r.generate_road(**args)


@settings(max_examples=40, deadline=None)
@given(
    k=st.floats(min_value=0.0, max_value=12.0),
    n_steps=st.integers(min_value=8, max_value=4000),
    dx=st.sampled_from([0.01, 0.05, 0.1, 0.25]),
    seed=st.integers(min_value=0, max_value=2**32 - 1),
)
def test_generated_road_is_finite_and_bounded(k, n_steps, dx, seed):
    # safety invariant for the plant: never NaN, never above the sum of the amplitudes
    length = n_steps * dx
    p = r.generate_road(k, length, dx, seed)
    dn = 1.0 / length
    i = np.arange(1, int(math.floor(p.n_max_cpm / dn + 1e-9)) + 1)
    bound = np.sum(math.sqrt(dn) * 2.0**k * 1e-3 * r.N0_CPM / (i * dn))
    assert np.all(np.isfinite(p.z_m))
    assert np.max(np.abs(p.z_m)) <= bound * (1 + 1e-9)
    assert p.x_m.size == n_steps + 1


@pytest.mark.parametrize("k", [3.0, 4.0, 5.0])
def test_generated_road_psd_slope_and_level(k):
    p = r.generate_road(k, 4000.0, 0.05, seed=int(k))
    n, g = r.psd_estimate(p.z_m[:-1], 1.0 / p.dx_m)
    slope, level = r.fit_psd_slope_level(n, g, 0.02, 2.0, r.N0_CPM)
    # Welch (Hann, ~18 segments) on a 4 km road: slope within 0.1 of -2 and level within 10 %
    assert slope == pytest.approx(-2.0, abs=0.1)
    assert level == pytest.approx(r.gd_n0_m3(k), rel=0.10)
    _, g_paper = r.psd_estimate(p.z_m[:-1], 1.0 / p.dx_m, convention=r.PAPER)
    _, level_paper = r.fit_psd_slope_level(n, g_paper, 0.02, 2.0)
    assert level_paper == pytest.approx(0.5 * level, rel=1e-9)


# --- sampling: interpolation and time series -----------------------------------------

def test_road_at_interpolates_and_wraps():
    p = r.generate_road(4.0, 50.0, 0.05, seed=3)
    np.testing.assert_allclose(r.road_at(p, p.x_m), p.z_m, rtol=0, atol=1e-15)
    mid = 0.5 * (p.x_m[:-1] + p.x_m[1:])
    np.testing.assert_allclose(r.road_at(p, mid), 0.5 * (p.z_m[:-1] + p.z_m[1:]), rtol=0, atol=1e-15)
    x = np.array([[1.234, 7.7], [33.3, 49.99]])
    np.testing.assert_allclose(r.road_at(p, x + 50.0), r.road_at(p, x), atol=1e-13)
    np.testing.assert_allclose(r.road_at(p, x - 100.0), r.road_at(p, x), atol=1e-13)
    assert r.road_at(p, x).shape == (2, 2)
    with pytest.raises(ValueError, match="x_m"):
        r.road_at(p, [0.0, float("nan")])


def test_band_limited_road_interpolates_accurately():
    # off-grid points: linear interpolation vs the exact Eq. (44) sum there. With the default
    # band limit (4 samples per shortest wavelength) the rms error is a few percent of the
    # rms elevation at most; without it (components up to Nyquist) it would be far larger.
    p = r.generate_road(4.0, 40.0, 0.05, seed=11)
    x = np.random.default_rng(1).uniform(0.0, 40.0, 2000)
    exact = _eq44_direct(4.0, 40.0, x, 11, p.n_max_cpm)
    err = r.road_at(p, x) - exact
    assert np.sqrt(np.mean(err**2)) < 0.01 * np.sqrt(np.mean(exact**2))


def test_road_velocity_is_not_aliased():
    # Road velocity differentiated from the time series must keep the (2 pi f)^2 G_t level
    # (the sampling trap inflates it with aliased power). v*dt < dx: oversampled in time.
    v, dt = 20.0, 1e-3
    p = r.generate_road(4.0, 1000.0, 0.05, seed=5)
    t, z = r.road_over_time(p, v, dt, 49.0)
    zdot = np.diff(z) / dt
    f, g = r.psd_estimate(zdot, 1.0 / dt, nperseg=8192)
    band = (f >= 1.0) & (f <= 20.0)
    expected = (2 * np.pi * f[band]) ** 2 * r.road_psd_temporal(f[band], 4.0, v)
    ratio = np.mean(g[band]) / np.mean(expected)
    # flat velocity PSD; 1..20 Hz is n = 0.05..1 cycles/m, sinc^2(n dx) >= 0.992 there
    assert ratio == pytest.approx(1.0, rel=0.10)


def test_road_over_time_offset_delays_rear_wheel():
    p = r.generate_road(4.0, 100.0, 0.05, seed=2)
    v, dt, wheelbase = 10.0, 0.01, 2.7
    t, zf = r.road_over_time(p, v, dt, 20.0)
    _, zr = r.road_over_time(p, v, dt, 20.0, offset_m=wheelbase)
    assert t.size == 2001 and t[-1] == pytest.approx(20.0, rel=1e-12)
    lag = int(round(wheelbase / (v * dt)))  # 27 samples exactly
    np.testing.assert_allclose(zr[lag:], zf[:-lag], rtol=0, atol=1e-13)
    _, zs = r.road_over_time(p, 0.0, dt, 1.0)
    np.testing.assert_array_equal(zs, np.full(101, p.z_m[0]))
    with pytest.raises(ValueError, match="dt_s"):
        r.road_over_time(p, v, 0.0, 1.0)
    with pytest.raises(ValueError, match="speed_mps"):
        r.road_over_time(p, -1.0, 0.01, 1.0)


# --- CSV profiles --------------------------------------------------------------------

def test_load_road_csv_roundtrip(tmp_path):
    f = tmp_path / "road.csv"
    f.write_text("# measured on the test track\nx_m,z_m\n0.0,0.001\n0.5,0.002\n\n1.0,-0.001\n")
    p = r.load_road_csv(f)
    np.testing.assert_array_equal(p.x_m, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(p.z_m, [0.001, 0.002, -0.001])
    assert not p.periodic and p.k is None and p.dx_m == pytest.approx(0.5)
    assert r.road_at(p, 0.25) == pytest.approx(0.0015, rel=1e-12)
    assert r.road_at(p, -3.0) == 0.001  # held flat before the start
    with pytest.raises(ValueError, match="x_m must be within"):
        r.road_at(p, 2.0, outside="error")


def test_load_road_csv_column_order(tmp_path):
    f = tmp_path / "road.csv"
    f.write_text("z_m,x_m\n0.1,0\n0.2,1\n0.4,3\n")
    p = r.load_road_csv(f)
    np.testing.assert_array_equal(p.x_m, [0.0, 1.0, 3.0])
    assert p.dx_m is None


@pytest.mark.parametrize(
    "text, where, what",
    [
        ("x_m,z_m\n0,0\n1,0\n1,0\n", ":4:", "strictly increasing"),
        ("x_m,z_m\n0,0\n1,nan\n", ":3:", "finite"),
        ("x_m,z_m\n0,0\n1,abc\n", ":3:", "numbers"),
        ("x,z\n0,0\n1,0\n", ":1:", "header"),
        ("x_m,z_m\n0,0\n", "", "at least 2"),
        ("", "", "empty"),
        ("x_m,z_m\n0,0\n1\n", ":3:", "columns"),
    ],
)
def test_load_road_csv_errors_name_file_and_line(tmp_path, text, where, what):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(ValueError) as exc:
        r.load_road_csv(f)
    msg = str(exc.value)
    assert str(f) + where in msg and what in msg


def test_load_road_csv_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        r.load_road_csv(tmp_path / "nope.csv")


# --- estimates -----------------------------------------------------------------------

def test_fit_psd_slope_level_exact_power_law():
    n = np.geomspace(0.01, 10.0, 200)
    slope, level = r.fit_psd_slope_level(n, 3e-5 * (n / 0.1) ** -2.5, 0.02, 5.0, 0.1)
    assert slope == pytest.approx(-2.5, abs=1e-12)
    assert level == pytest.approx(3e-5, rel=1e-12)
    with pytest.raises(ValueError, match="n_lo"):
        r.fit_psd_slope_level(n, n, 20.0, 30.0)
    with pytest.raises(ValueError, match="n_hi"):
        r.fit_psd_slope_level(n, n, 1.0, 0.5)


def test_psd_estimate_integrates_to_variance():
    x = 0.3 * np.random.default_rng(4).standard_normal(2**16)
    f, g = r.psd_estimate(x, 500.0)
    # one-sided density: integral = variance 0.09; statistical error ~1 % for 65k samples
    assert np.trapezoid(g, f) == pytest.approx(np.var(x), rel=0.03)
    with pytest.raises(ValueError, match="nperseg"):
        r.psd_estimate(x, 500.0, nperseg=1)
    with pytest.raises(ValueError, match="fs_hz"):
        r.psd_estimate(x, -1.0)
    with pytest.raises(ValueError, match="signal"):
        r.psd_estimate([1.0, float("nan"), 2.0], 10.0)

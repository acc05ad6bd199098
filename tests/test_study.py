"""The paper's Tables 3-9 reproduced by the frequency-domain study, and time vs frequency domain."""
import math

import pytest

from plant_sim import iso2631
from plant_sim.vehicle import load_vehicle_params
from rideblend_analysis import study

P = load_vehicle_params()
GRIDS = study.Grids.default()


@pytest.fixture(scope="module")
def studies():
    # Forces need the 30 s time response; everything else is frequency domain.
    return {k: study.road_study(P, k, study.paper_kps(k), grids=GRIDS) for k in (3, 4, 5)}


@pytest.mark.parametrize("k", [3, 4, 5])
def test_aw_decrease_matches_tables_3_to_5(studies, k):
    # 0.10 pp: the tolerance; the paper prints 4-5 significant digits of each decrease.
    # (k = 4 is the loosest: the paper's own k = 4 numbers differ from its k = 3/5 ones at equal
    # Kp*2^k by up to 0.03 pp although the model is linear in the road amplitude.)
    for row in studies[k].rows:
        assert row.aw_decrease_pct == pytest.approx(study.PAPER_AW_DECREASE_PCT[k][row.kp], abs=0.10), row.kp


@pytest.mark.parametrize("k", [3, 4, 5])
def test_aw_and_rms_strictly_fall_with_kp(studies, k):
    rows = studies[k].rows
    assert [r.kp for r in rows] == sorted(r.kp for r in rows)
    assert all(b.aw_mps2 < a.aw_mps2 for a, b in zip(rows, rows[1:]))
    assert all(b.rms_mps2 < a.rms_mps2 for a, b in zip(rows, rows[1:]))


@pytest.mark.parametrize("k", [3, 5])
def test_open_loop_aw_in_paper_convention_within_2pct(studies, k):
    # 2 %: the paper's absolute a_w comes from one generated road's PSD estimate, ours from the
    # nominal PSD; k = 4 is left out because the paper's own k = 4 value is ~1 % off the k = 3/5
    # scaling (0.7349 vs 2 x 0.3721 = 0.7442, and 1.4884/2 = 0.7442) — see the next test.
    row = studies[k].rows[0]
    assert row.aw_paper_mps2 == pytest.approx(study.PAPER_AW[k][0], rel=0.02)


def test_k4_open_loop_aw_is_off_in_the_paper_itself(studies):
    ours = studies[4].rows[0].aw_paper_mps2
    assert ours == pytest.approx(study.PAPER_AW[4][0], rel=0.02)  # still within 2 % here
    # The paper's k = 4 is inconsistent with its own k = 3 and k = 5 by about 1-1.5 %:
    assert study.PAPER_AW[4][0] / (2 * study.PAPER_AW[3][0]) == pytest.approx(0.9875, abs=0.003)


@pytest.mark.parametrize("k", [3, 4, 5])
def test_physical_aw_is_sqrt2_times_paper_convention(studies, k):
    for row in studies[k].rows:
        assert row.aw_mps2 == pytest.approx(math.sqrt(2) * row.aw_paper_mps2, rel=1e-12)


@pytest.mark.parametrize("k", [3, 4, 5])
def test_rms_decrease_matches_tables_6_to_8(studies, k):
    # 0.10 pp. The published RMS has 4 significant digits, so the decrease computed from it carries
    # up to ~0.06 pp of rounding at k = 5 (16.52 -> 16.40); ours stays within 0.04 pp.
    for row in studies[k].rows:
        assert row.paper_rms_decrease_pct is not None
        assert row.rms_decrease_pct == pytest.approx(row.paper_rms_decrease_pct, abs=0.10), row.kp


def test_rms_decrease_insensitive_to_bandwidth_but_absolute_rms_is_not():
    wide = study.Grids(GRIDS.aw_f_hz, study.rms_grid_hz(2800.0))
    narrow = study.Grids(GRIDS.aw_f_hz, study.rms_grid_hz(1000.0))
    r0w = study.aw_rms(P, 3, 30.0, 0, "physical", wide)[1]
    r0n = study.aw_rms(P, 3, 30.0, 0, "physical", narrow)[1]
    assert r0w / r0n == pytest.approx(math.sqrt(2.8), rel=0.05)  # flat PSD: RMS ~ sqrt(bandwidth)
    dw = 1 - study.aw_rms(P, 3, 30.0, 300, "physical", wide)[1] / r0w
    dn = 1 - study.aw_rms(P, 3, 30.0, 300, "physical", narrow)[1] / r0n
    assert abs(dw - dn) * 100 < 0.1


def test_paper_rms_bandwidth_reproduces_published_open_loop_rms(studies):
    # RMS_BANDWIDTH_HZ is chosen so; 1 % is the tolerance of that choice.
    assert studies[3].rows[0].rms_paper_mps2 == pytest.approx(4.130, rel=0.01)


def test_gain_selection_reproduces_table_9(studies):
    for k, (kp, dec) in study.PAPER_SELECTED.items():
        s = studies[k]
        assert s.selected_kp == kp
        row = next(r for r in s.rows if r.kp == kp)
        assert row.aw_decrease_pct == pytest.approx(dec, abs=0.10)
        # the criterion: the selected gain is inside the limits, the next one is not
        nxt = next(r for r in s.rows if r.kp > kp)
        assert row.frac_above_cont <= study.SELECT_MAX_FRAC_ABOVE_CONT < nxt.frac_above_cont


def test_force_limits_are_per_axle():
    cont, peak = study.axle_force_limits_n(P)
    assert cont == pytest.approx(3571, abs=1) and peak == pytest.approx(8242, abs=1)


@pytest.mark.parametrize("k,kp", [(3, 0.0), (3, 300.0), (5, 75.0)])
def test_time_domain_aw_matches_frequency_domain(k, kp):
    # Exact (FOH) discretization, physical convention, 30 s, seed not used elsewhere.
    # 3 %: the tolerance. An Eq. (44) road has deterministic amplitudes, so the only
    # differences are the W_k filter vs band weights (<0.3 %) and the finite run (~0.5 %).
    tr = study.time_response(P, k, kp, 30.0, seed=11, duration_s=30.0, bandwidth_hz=200.0)
    aw_t = iso2631.aw_from_time(tr.zb_ddot_mps2, 1.0 / tr.dt_s, discard_s=5.0)
    aw_f, _ = study.aw_rms(P, k, 30.0, kp, "physical", GRIDS)
    assert aw_t == pytest.approx(aw_f, rel=0.03)


def test_time_response_on_shared_inputs_equals_its_own():
    """Points on one road share its wheel inputs (time_inputs, computed once): the response must be
    the one time_response computes by itself, to the bit, for any gain."""
    import numpy as np
    road = study.study_road(4.0, 20.0, 5, 4.0, 200.0)
    inputs = study.time_inputs(*road, 20.0, P.wheelbase_m, 4.0)
    for kp in (0.0, 150.0):
        own = study.time_response(P, 4.0, kp, 20.0, 5, duration_s=4.0, road=road)
        shared = study.time_response(P, 4.0, kp, 20.0, 5, duration_s=4.0, road=road, inputs=inputs)
        np.testing.assert_array_equal(shared.zb_ddot_mps2, own.zb_ddot_mps2)
        np.testing.assert_array_equal(shared.t_s, own.t_s)
        assert len(own.t_s) == round(4.0 / road[1]) + 1
    # the inputs given are the ones used: a flat road moves nothing
    flat = tuple(np.zeros_like(a) for a in inputs)
    assert not np.any(study.time_response(P, 4.0, 150.0, 20.0, 5, duration_s=4.0, road=road, inputs=flat).zb_ddot_mps2)
    with pytest.raises(ValueError, match="inputs: .* samples, expected"):
        study.time_response(P, 4.0, 150.0, 20.0, 5, duration_s=3.0, road=road, inputs=inputs)


def test_other_speeds_classes_and_gains_work():
    s = study.road_study(P, 6.5, [37.0, 80.0], speed_mps=12.0, with_time=False, grids=GRIDS)
    assert [r.kp for r in s.rows] == [0.0, 37.0, 80.0]
    assert s.rows[2].aw_mps2 < s.rows[1].aw_mps2 < s.rows[0].aw_mps2
    # linear in the road amplitude: +1 in k doubles a_w
    s2 = study.road_study(P, 7.5, [37.0], speed_mps=12.0, with_time=False, grids=GRIDS)
    assert s2.rows[0].aw_mps2 == pytest.approx(2 * s.rows[0].aw_mps2, rel=1e-9)

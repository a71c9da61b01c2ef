"""conedata.metrics: every formula checked on cases small enough to compute by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conedata import metrics
from conedata.schema import KEYPOINT_NAMES


def _cones(offsets: list[list[tuple[float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    """Truth on a fixed template and found = truth + the given offsets, per cone and point."""
    n, k = len(offsets), len(offsets[0])
    truth = np.array([[[10.0 + 5 * j, 20.0 + 3 * j] for j in range(k)]] * n)
    return truth + np.array(offsets, dtype=np.float64), truth


def test_two_cones_each_figure_by_hand():
    # Distances: cone 0 = 3-4-5 triangle (5), then 0, 1, 2, 0, 0; cone 1 = 1, 0, 0, 0, 0, 6.
    found, truth = _cones([
        [(3, 4), (0, 0), (1, 0), (0, 2), (0, 0), (0, 0)],
        [(0, -1), (0, 0), (0, 0), (0, 0), (0, 0), (6, 0)],
    ])
    vis = np.full((2, 6), 2)
    r = metrics.compare(found, truth, vis, (80, 80))
    d = [5, 0, 1, 2, 0, 0, 1, 0, 0, 0, 0, 6]
    o = r.overall
    assert o.points == 12
    assert o.mse == pytest.approx((25 + 1 + 4 + 1 + 36) / 12)  # 67 / 12
    assert o.rmse == pytest.approx(math.sqrt(67 / 12))
    assert o.mean == pytest.approx(15 / 12)
    assert o.norm_me == pytest.approx(15 / 12 / 80)
    assert o.std == pytest.approx(math.sqrt(67 / 12 - (15 / 12) ** 2))
    assert o.within_3px == pytest.approx(10 / 12)
    assert o.pck == pytest.approx({"1": 9 / 12, "2": 10 / 12, "3": 10 / 12, "5": 11 / 12})
    np.testing.assert_allclose(r.distances.ravel(), d)
    f0 = r.per_keypoint["base_left"]
    assert (f0.points, f0.mse, f0.mean, f0.std) == (2, pytest.approx(13), pytest.approx(3),
                                                     pytest.approx(2))
    assert f0.pck == {"1": 0.5, "2": 0.5, "3": 0.5, "5": 1.0}


def test_oks_and_its_ap_by_hand():
    # Crop 40 x 40 (s = 40), sigma 0.025 -> kappa 0.05, s * kappa = 2 px: a point at distance d
    # scores exp(-d^2 / 8). Cone 0: one point off by 2 px (exp(-1/2)), the rest exact.
    found, truth = _cones([
        [(2, 0), (0, 0), (0, 0), (0, 0), (0, 0), (0, 0)],
        [(0, 4), (0, 4), (0, 4), (0, 4), (0, 4), (0, 4)],
    ])
    r = metrics.compare(found, truth, np.full((2, 6), 2), (40, 40))
    oks0 = (math.exp(-0.5) + 5) / 6  # 0.934
    oks1 = math.exp(-2)  # 0.135
    np.testing.assert_allclose(r.oks, [oks0, oks1])
    # Cone 0 reaches every threshold up to 0.90 (9 of 10), cone 1 none: AP = (9 / 10) / 2.
    assert r.overall.oks_ap == pytest.approx(0.45)
    # base_left alone: cone 0 scores 0.607 (thresholds 0.50..0.60: 3 of 10), cone 1 0.135.
    assert r.per_keypoint["base_left"].oks_ap == pytest.approx(0.3 / 2)
    assert r.per_keypoint["stripe_top_left"].oks_ap == pytest.approx(0.5)


def test_only_visible_points_count_and_empty_keypoints_are_null():
    found, truth = _cones([[(0, 0), (9, 0), (0, 1), (0, 0), (0, 0), (0, 0)]])
    vis = np.array([[2, 0, 1, 2, 2, 0]])  # the 9 px point is not in the crop: not counted
    r = metrics.compare(found, truth, vis, (80, 80))
    assert r.overall.points == 4
    assert r.overall.mse == pytest.approx(1 / 4)
    assert r.per_keypoint["stripe_bottom_left"].points == 0
    assert r.per_keypoint["stripe_bottom_left"].mse is None
    assert math.isnan(r.distances[0, 1])
    out = r.as_json()
    json.dumps(out, allow_nan=False)  # strict JSON: nulls, never NaN
    assert out["per_keypoint"]["base_right"]["pck"] == {"1": None, "2": None, "3": None, "5": None}


def test_a_second_labeling_leaves_out_what_it_did_not_place():
    found, truth = _cones([[(0, 0), (9, 0), (0, 0), (0, 0), (0, 0), (0, 0)]])
    r = metrics.compare(found, truth, np.full((1, 6), 2), (80, 80),
                        found_visibility=[[2, 0, 2, 2, 2, 2]])
    assert (r.overall.points, r.overall.mse) == (5, 0.0)


def test_sizes_per_cone_scale_norm_me():
    found, truth = _cones([[(2, 0)] * 6, [(2, 0)] * 6])
    r = metrics.compare(found, truth, np.full((2, 6), 2), [(20, 80), (100, 100)])
    # s = sqrt(20 * 80) = 40 and 100: NormME = mean(2/40, 2/100).
    assert r.overall.norm_me == pytest.approx((0.05 + 0.02) / 2)


def test_json_has_exactly_the_issue_keys():
    found, truth = _cones([[(1, 0)] * 6])
    out = metrics.compare(found, truth, np.full((1, 6), 2), (80, 80)).as_json()
    assert set(out) == {"overall", "per_keypoint"}
    assert list(out["per_keypoint"]) == list(KEYPOINT_NAMES)
    keys = {"mse", "rmse", "norm_me", "std", "within_3px", "pck", "oks_ap", "points"}
    assert set(out["overall"]) == keys
    assert all(set(f) == keys for f in out["per_keypoint"].values())
    assert out["overall"]["pck"] == {"1": 1.0, "2": 1.0, "3": 1.0, "5": 1.0}


def test_four_stripe_points_with_names():
    found, truth = _cones([[(0, 3)] * 4])
    names = KEYPOINT_NAMES[1:5]
    r = metrics.compare(found, truth, np.full((1, 4), 2), (80, 80), names=names)
    assert list(r.per_keypoint) == list(names)
    assert r.overall.within_3px == 1.0 and r.overall.pck["2"] == 0.0


@pytest.mark.parametrize(
    ("found", "truth", "vis", "message"),
    [
        (np.zeros((2, 6, 2)), np.zeros((2, 6, 2)), np.zeros((2, 6)), "no point with visibility"),
        (np.zeros((1, 6, 2)), np.zeros((2, 6, 2)), np.ones((2, 6)), "the same cones"),
        (np.zeros((2, 4, 2)), np.zeros((2, 6, 2)), np.ones((2, 6)), "found must have shape"),
        (np.zeros((2, 6, 2)), np.zeros((2, 6)), np.ones((2, 6)), "truth must have shape"),
    ],
)
def test_bad_input_is_a_clear_error(found, truth, vis, message):
    with pytest.raises(ValueError, match=message):
        metrics.compare(found, truth, vis, (80, 80))


def test_table_names_the_formulas():
    found, truth = _cones([[(1, 0)] * 6])
    text = metrics.table(metrics.compare(found, truth, np.full((1, 6), 2), (80, 80)))
    assert "base_left" in text and "overall" in text
    assert "MSE = mean d^2" in text and "NormME = mean d / sqrt(W*H)" in text

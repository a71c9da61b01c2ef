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
    # Per coordinate (torch's nn.MSELoss on the (x, y) pairs): half the squared distance.
    import torch

    per_axis = float(torch.nn.MSELoss()(torch.tensor(found), torch.tensor(truth)))
    assert o.mse_per_axis == pytest.approx(per_axis) == pytest.approx(67 / 24)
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
    # Cone 0 reaches every threshold up to 0.90 (9 of 10), cone 1 none: AR = (9 / 10) / 2.
    assert r.overall.oks_ar == pytest.approx(0.45)
    # base_left alone: cone 0 scores 0.607 (thresholds 0.50..0.60: 3 of 10), cone 1 0.135.
    assert r.per_keypoint["base_left"].oks_ar == pytest.approx(0.3 / 2)
    assert r.per_keypoint["stripe_top_left"].oks_ar == pytest.approx(0.5)
    assert r.overall.oks_ap is None  # no confidences, nothing to rank by
    # Ranked with the good cone first, precision is 1 up to recall 0.5 at the 9 thresholds it
    # reaches (51 of 101 recall levels), then 1/2 at most: AP = 0.9 * 51 / 101.
    good_first = metrics.compare(found, truth, np.full((2, 6), 2), (40, 40),
                                 confidence=[[0.9] * 6, [0.1] * 6])
    assert good_first.overall.oks_ap == pytest.approx(0.9 * 51 / 101)
    # The bad cone ranked first: precision 1/2 at recall 1/2 and nothing beyond: AP = AR's
    # upper bound is missed, 0.9 * 0.5 * 51 / 101.
    bad_first = metrics.compare(found, truth, np.full((2, 6), 2), (40, 40),
                                confidence=[[0.1] * 6, [0.9] * 6])
    assert bad_first.overall.oks_ap == pytest.approx(0.9 * 0.5 * 51 / 101)
    assert bad_first.overall.oks_ar == good_first.overall.oks_ar == pytest.approx(0.45)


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
    keys = {"mse", "mse_per_axis", "rmse", "norm_me", "std", "mean", "within_3px", "pck",
            "oks_ap", "oks_ar", "points"}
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


def test_the_table_and_the_json_hold_the_same_figures():
    found, truth = _cones([[(1, 0), (0, 2), (3, 4), (0, 0), (1, 1), (2, 0)]])
    r = metrics.compare(found, truth, np.full((1, 6), 2), (80, 80), confidence=np.full((1, 6), .5))
    out = r.as_json()["overall"]
    last = metrics.table(r).splitlines()[-2].split()  # the overall row
    assert last[0] == "overall" and int(last[1]) == out["points"]
    for (_, _, digits, key), printed in zip(metrics.COLUMNS, last[2:], strict=True):
        value = out["pck"][key[4:]] if key.startswith("pck.") else out[key]
        assert printed == f"{value:.{digits}f}", key
    assert "mean" in out and out["mean"] == pytest.approx(np.mean([1, 2, 5, 0, 2 ** 0.5, 2]))


def _coco_eval(found, truth, vis, size, conf, sigmas):  # noqa: ANN001, ANN202
    """pycocotools' COCOeval keypoint AP and AR on one cone (image) per crop."""
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    n, k = vis.shape
    gt = COCO()
    images, anns, dts = [], [], []
    for i in range(n):
        w, h = size[i]
        images.append({"id": i + 1, "width": w, "height": h})
        kp = np.column_stack([truth[i], vis[i]]).ravel().tolist()
        anns.append({"id": i + 1, "image_id": i + 1, "category_id": 1, "iscrowd": 0,
                     "bbox": [0, 0, w, h], "area": float(w * h), "keypoints": kp,
                     "num_keypoints": int((vis[i] > 0).sum())})
        dts.append({"image_id": i + 1, "category_id": 1, "score": float(conf[i].mean()),
                    "keypoints": np.column_stack([found[i], np.ones(k)]).ravel().tolist()})
    gt.dataset = {"images": images, "annotations": anns,
                  "categories": [{"id": 1, "name": "cone", "keypoints": [str(j) for j in range(k)]}]}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dts), "keypoints")
        ev.params.kpt_oks_sigmas = np.asarray(sigmas, dtype=np.float64)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats[0], ev.stats[5]


@pytest.mark.parametrize("sigmas", [[0.025] * 6, [0.02, 0.03, 0.025, 0.025, 0.03, 0.02]])
def test_oks_ap_and_ar_match_pycocotools_cocoeval(sigmas):
    rng = np.random.default_rng(7)
    n = 120
    truth = rng.uniform(5, 75, (n, 6, 2))
    # Errors from sharp to lost; the confidence follows the error only loosely, with ties.
    scale = rng.choice([0.3, 1, 2, 4, 8], n)[:, None, None]
    found = truth + rng.normal(0, 1, (n, 6, 2)) * scale
    conf = np.clip(1 / scale[:, :, 0] + rng.normal(0, 0.3, (n, 6)), 0, 1).round(1)
    vis = np.where(rng.random((n, 6)) < 0.1, 0, 2)
    size = rng.choice([40, 80, 120], (n, 2))
    r = metrics.compare(found, truth, vis, size, sigmas=sigmas, confidence=conf)
    ap, ar = _coco_eval(found, truth, vis, size, conf, sigmas)
    assert r.overall.oks_ap == pytest.approx(ap, abs=1e-3)
    assert r.overall.oks_ar == pytest.approx(ar, abs=1e-3)
    assert r.overall.oks_ap < r.overall.oks_ar  # an imperfect ranking costs precision

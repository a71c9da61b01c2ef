"""conedata.localize's geometry against hand-computed cases: disparity, point, covariance, flags,
the matcher and the baselines on a drawn pair."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from conedata.calib import ZED2_HD
from conedata.localize import baselines, estimate
from conedata.localize.estimate import Disparity, Extrinsic
from conedata.localize.match import disparity_range, match_box

CAM = ZED2_HD  # fx 530, cx 640, cy 360, T 0.12 m: fx·T = 63.6 px·m


def _views(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return CAM.project(points)


def test_the_papers_estimate_by_hand() -> None:
    # A point 10 m ahead, 0.5 m left, 0.3 m below the camera: D = 63.6 / 10 = 6.36 px,
    # x = 640 - 530 * 0.5 / 10 = 613.5, y = 360 + 530 * 0.3 / 10 = 375.9.
    left = np.tile([613.5, 375.9], (6, 1)) + np.array([[-3, 4], [-2, 1], [-1, -2], [1, -2],
                                                       [2, 1], [3, 4]], float)
    right = left - [6.36, 0.0]
    s = np.full(6, 0.25)
    d = estimate.paper_disparity(left, right, s, s)
    assert d.value == pytest.approx(6.36) and d.xy == pytest.approx((613.5, 376.9))
    # σ_D of a six-point mean in two views: √(12 · 0.25²) / 6 = 0.1443 px (the spread is 0).
    assert d.sigma == pytest.approx(math.sqrt(12 * 0.0625) / 6)
    pos = estimate.locate(CAM, Disparity(6.36, 0.1, (613.5, 375.9), 0.0))
    assert pos is not None
    np.testing.assert_allclose(pos.point, [10.0, 0.5, -0.3], atol=1e-9)
    assert pos.range == pytest.approx(math.hypot(10, 0.5))
    assert pos.bearing == pytest.approx(math.atan2(0.5, 10))
    # σ_Z = Z² / (fx·T) · σ_D = 100 / 63.6 · 0.1 = 0.1572 m, and every coordinate scales with Z
    # (plus the floor's variance on the diagonal).
    floor = estimate.SIGMA_FLOOR_M ** 2
    assert math.sqrt(pos.cov[0, 0] - floor) == pytest.approx(100 / 63.6 * 0.1)
    assert pos.cov[1, 1] - floor == pytest.approx((pos.cov[0, 0] - floor) * 0.05 ** 2)
    assert pos.cov[0, 1] == pytest.approx((pos.cov[0, 0] - floor) * 0.05)  # along the ray
    assert pos.sigma_range == pytest.approx(math.sqrt(pos.cov[0, 0]), rel=2e-3)
    assert np.allclose(pos.cov, pos.cov.T) and (np.linalg.eigvalsh(pos.cov) >= -1e-12).all()


def test_true_keypoints_give_centimetres_at_5_m() -> None:
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(50):
        x, y = rng.uniform(3, 6), rng.uniform(-2, 2)
        # Six points on a cone's silhouette (radius 0.1 m to 0.05 m), 0.05 to 0.2 m up.
        pts = np.array([[x, y + 0.1, 0.05], [x, y + 0.08, 0.1], [x, y + 0.05, 0.2],
                        [x, y - 0.05, 0.2], [x, y - 0.08, 0.1], [x, y - 0.1, 0.05]])
        left, right = _views(pts)
        for fn in (estimate.paper_disparity, estimate.robust_disparity):
            d = fn(left, right, np.full(6, 0.3), np.full(6, 0.3))
            pos = estimate.locate(CAM, d)
            assert pos is not None
            errors.append(np.hypot(pos.point[0] - x, pos.point[1] - y))
    assert max(errors) < 0.01  # centimetre accuracy with exact points


def test_the_robust_estimate_leaves_out_an_outlier() -> None:
    left = np.array([[600.0 + i, 400.0] for i in range(6)])
    right = left - [6.0, 0.0]
    right[2, 0] -= 5.0  # one point 5 px off
    s = np.full(6, 0.3)
    assert estimate.paper_disparity(left, right, s, s).value == pytest.approx(6 + 5 / 6)
    rob = estimate.robust_disparity(left, right, s, s)
    assert rob.value == pytest.approx(6.0) and rob.used == 5
    # Lower confidence means a wider σ and less weight.
    sig = estimate.keypoint_sigma(np.array([1.0, 0.0]), 2.0)
    assert sig[0] == pytest.approx(2 * estimate.KP_SIGMA_A) and sig[1] > sig[0]


def test_flags_and_an_extrinsic() -> None:
    d = Disparity(0.5, 0.1, (5.0, 300.0), 0.5)
    flags = estimate.flags_of(d, (0.0, 280.0, 30.0, 320.0), CAM, 0.2)
    assert set(flags) == {"border", "min_disparity", "low_confidence"}
    assert estimate.flags_of(Disparity(8, 0.1, (600, 400), 0.5), (590, 380, 610, 420), CAM, 0.9) == []
    assert estimate.locate(CAM, Disparity(0.0, 0.1, (600, 400), 0.5)) is None
    # The camera 1.5 m ahead of the rear axle, 1 m up, turned 90° left: x forward becomes y.
    ext = Extrinsic.parse("1.5,0,1,0,0,90")
    pos = estimate.locate(CAM, Disparity(6.36, 0.1, (640.0, 360.0), 0.0), ext)
    assert pos is not None
    np.testing.assert_allclose(pos.point, [1.5, 10.0, 1.0], atol=1e-9)
    floor = estimate.SIGMA_FLOOR_M ** 2
    assert pos.cov[1, 1] == pytest.approx((100 / 63.6 * 0.1) ** 2 + floor)
    assert pos.cov[0, 0] == pytest.approx(floor)
    with pytest.raises(ValueError, match="x,y,z"):
        Extrinsic.parse("1,2")


def _textured_pair(disparity: float) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """A noise texture and its copy moved `disparity` px left (sub-pixel, by an affine warp)."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (CAM.height, CAM.width), np.uint8), (0, 0), 1.5)
    shift = np.float32([[1, 0, -disparity], [0, 1, 0]])
    right = cv2.warpAffine(tex, shift, (CAM.width, CAM.height), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    return tex, right, (600.0, 300.0, 660.0, 380.0)


@pytest.mark.parametrize("d", [3.3, 12.75, 40.4])
def test_the_matcher_finds_a_sub_pixel_shift(d: float) -> None:
    left, right, box = _textured_pair(d)
    lo, hi = disparity_range(CAM)
    assert (lo, hi) == (0, 64)
    m = match_box(left, right, box, lo, hi)
    assert m is not None and m.score > 0.9
    assert m.whole == round(d) and abs(m.disparity - d) < 0.15
    assert baselines.box_disparity(box, m).value == round(d)
    sift = baselines.sift_disparity(left, right, box, lo, hi)
    assert sift is not None and abs(sift.value - d) < 0.3 and sift.used >= baselines.MIN_MATCHES
    # A flat grey box has nothing to match: SIFT fails.
    flat = np.full_like(left, 128)
    assert baselines.sift_disparity(flat, flat, box, lo, hi) is None
    assert match_box(left, right, (10.0, 10.0, 12.0, 12.0), lo, hi) is None


def test_the_robust_estimate_fuses_an_agreeing_match_and_flags_a_disagreeing_one() -> None:
    left = np.array([[600.0 + i, 400.0] for i in range(6)])
    right = left - [6.0, 0.0]
    s = np.full(6, 0.3)
    alone = estimate.robust_disparity(left, right, s, s)
    near = estimate.robust_disparity(left, right, s, s, match=6.1)
    # Inverse-variance weights: σ_kp = √(2·0.3²/6) = 0.173 px against MATCH_SIGMA 0.06 px.
    w_kp, w_m = 1 / alone.sigma ** 2, 1 / estimate.MATCH_SIGMA ** 2
    assert near.value == pytest.approx((6.0 * w_kp + 6.1 * w_m) / (w_kp + w_m))
    assert near.sigma < min(alone.sigma, estimate.MATCH_SIGMA) and "lr_disagree" not in near.flags
    far = estimate.robust_disparity(left, right, s, s, match=9.0)
    assert far.value == pytest.approx(6.0) and "lr_disagree" in far.flags
    assert far.sigma >= 3.0  # σ covers both estimates
    # The calibration step scales σ_D by c·(Z/10)^g: at D = 6.36 px, Z = 10 m, just c.
    d = estimate.calibrated(Disparity(6.36, 0.1, (640, 360)), "robust", CAM)
    assert d.sigma == pytest.approx(0.1 * estimate.SIGMA_FIT["robust"][0])

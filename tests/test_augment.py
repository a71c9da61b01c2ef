"""Image and keypoints move together, to the sub-pixel, in the continuous convention."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conedata import augment
from conedata.schema import FLIP_IDX

sizes = st.integers(min_value=3, max_value=40)
angles = st.sampled_from(augment.ROTATIONS)


def marked(width: int, height: int, col: int, row: int) -> np.ndarray:
    img = np.zeros((height, width, 3), np.uint8)
    img[row, col] = (255, 128, 7)
    return img


def the_marked_pixel(img: np.ndarray) -> tuple[int, int]:
    rows, cols = np.nonzero(img[..., 0])
    assert len(rows) == 1
    return int(cols[0]), int(rows[0])


def blob(width: int, height: int, x: float, y: float, sigma: float) -> np.ndarray:
    """A Gaussian drawn at (x, y) in continuous coordinates: pixel centres at j + 0.5."""
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.exp(-((jj - x) ** 2 + (ii - y) ** 2) / (2 * sigma**2)).astype(np.float32)


def centroid(img: np.ndarray) -> tuple[float, float]:
    h, w = img.shape[:2]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    total = img.sum()
    return float((img * jj).sum() / total), float((img * ii).sum() / total)


@st.composite
def image_and_pixel(draw):  # type: ignore[no-untyped-def]
    w, h = draw(sizes), draw(sizes)
    return w, h, draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1))


@settings(max_examples=200, deadline=None)
@given(image_and_pixel(), angles)
def test_pixel_centre_stays_on_its_pixel_after_rotation(case, angle) -> None:
    w, h, col, row = case
    img = marked(w, h, col, row)
    out, pts = augment.rotate(img, np.array([[col + 0.5, row + 0.5]]), angle)
    assert out.shape[:2] == ((h, w) if angle in (0, 180) else (w, h))
    c, r = the_marked_pixel(out)
    assert pts[0].tolist() == [c + 0.5, r + 0.5]


def test_rotation_formulas_on_a_non_square_image() -> None:
    # A 7 wide x 5 tall image, the pixel at column 1, row 0.
    img = marked(7, 5, 1, 0)
    expected = {90: (4, 1), 180: (5, 4), 270: (0, 5)}
    for angle, pixel in expected.items():
        out, pts = augment.rotate(img, np.array([[1.5, 0.5]]), angle)
        assert the_marked_pixel(out) == pixel
        assert tuple(pts[0] - 0.5) == pixel


@settings(max_examples=100, deadline=None)
@given(
    st.integers(24, 60),
    st.integers(24, 60),
    st.floats(0.3, 0.7),
    st.floats(0.3, 0.7),
    st.floats(1.0, 2.0),
    angles,
)
def test_blob_centroid_follows_the_rotated_point(w, h, fx, fy, sigma, angle) -> None:
    x, y = fx * w, fy * h
    img = blob(w, h, x, y, sigma)
    out, pts = augment.rotate(img, np.array([[x, y]]), angle)
    cx, cy = centroid(out)
    assert abs(cx - pts[0, 0]) < 0.01 and abs(cy - pts[0, 1]) < 0.01


@settings(max_examples=100, deadline=None)
@given(
    sizes,
    sizes,
    st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=6),
)
def test_four_rotations_are_the_identity_and_borders_stay_in_bounds(w, h, rel) -> None:
    pts = np.array([(fx * w, fy * h) for fx, fy in rel] + [(0, 0), (w, h), (w, 0), (0, h)])
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    cur_img, cur = img, pts
    for _ in range(4):
        cur_img, cur = augment.rotate(cur_img, cur, 90)
        ch, cw = cur_img.shape[:2]
        assert (cur >= 0).all() and (cur[:, 0] <= cw).all() and (cur[:, 1] <= ch).all()
    assert np.array_equal(cur_img, img)
    np.testing.assert_allclose(cur, pts, atol=1e-9)
    for angle in augment.ROTATIONS:
        out, moved = augment.rotate(img, pts, angle)
        h2, w2 = out.shape[:2]
        assert (moved >= 0).all() and (moved[:, 0] <= w2).all() and (moved[:, 1] <= h2).all()


@settings(max_examples=100, deadline=None)
@given(st.integers(8, 40), st.integers(8, 40), st.integers(1, 4), angles)
def test_rotations_compose(w, h, steps, angle) -> None:
    img = np.random.default_rng(1).integers(0, 255, (h, w, 3), dtype=np.uint8)
    pts = np.array([[1.25, 2.5], [w - 0.1, h * 0.5]])
    a, pa = augment.rotate(img, pts, angle)
    b, pb = augment.rotate(a, pa, 90)
    c, pc = augment.rotate(img, pts, (angle + 90) % 360)
    assert np.array_equal(b, c)
    np.testing.assert_allclose(pb, pc, atol=1e-9)


def test_rotated_copies_keep_point_identity() -> None:
    # Six points, each on its own marked pixel with its own colour: after any rotation the
    # point at index k still sits on the pixel of colour k (same physical point, same index).
    w, h = 9, 13
    img = np.zeros((h, w, 3), np.uint8)
    pixels = [(0, 12), (1, 8), (2, 3), (6, 3), (7, 8), (8, 12)]
    for k, (c, r) in enumerate(pixels):
        img[r, c] = (10 + 40 * k, 200, 1)
    pts = np.array([(c + 0.5, r + 0.5) for c, r in pixels])
    for angle in augment.ROTATIONS:
        out, moved = augment.rotate(img, pts, angle)
        for k, (x, y) in enumerate(moved):
            assert out[int(y), int(x), 0] == 10 + 40 * k, (angle, k)


@settings(max_examples=150, deadline=None)
@given(image_and_pixel())
def test_mirror_keeps_pixel_centres_and_permutes_by_flip_idx(case) -> None:
    w, h, col, row = case
    img = marked(w, h, col, row)
    pts = np.array([[col + 0.5, row + 0.5]] * 6)
    pts[:, 1] += np.arange(6) * 0  # same pixel for all six; identity checked below
    out, moved, vis = augment.mirror(img, pts, [2, 2, 1, 0, 2, 1])
    c, r = the_marked_pixel(out)
    assert moved[0].tolist() == [c + 0.5, r + 0.5]
    assert vis == [1, 2, 0, 1, 2, 2]  # visibility travels with its point


def test_mirror_renames_left_and_right() -> None:
    pts = np.array([[float(k), 10.0 + k] for k in range(6)])
    _, moved, _ = augment.mirror(np.zeros((20, 10, 3), np.uint8), pts, [2] * 6)
    for k in range(6):
        src = FLIP_IDX[k]
        assert moved[k].tolist() == [10 - pts[src, 0], pts[src, 1]]
    # twice is the identity
    _, back, _ = augment.mirror(np.zeros((20, 10, 3), np.uint8), moved, [2] * 6)
    np.testing.assert_allclose(back, pts)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(20, 300),
    st.integers(20, 300),
    st.floats(0.35, 0.65),
    st.floats(0.35, 0.65),
    st.sampled_from([40, 64, 80, 96, 120]),
)
def test_blob_centroid_follows_the_resized_point(w, h, fx, fy, size) -> None:
    x, y = fx * w, fy * h
    # A blob wide enough to be well sampled at both resolutions.
    sigma = 2.5 * max(w / size, size / w, h / size, size / h)
    img = blob(w, h, x, y, sigma)
    # Compare with the source blob's own centroid (the border clips a wide blob a little).
    # The resampling filter itself moves a blob by up to ~0.02 px; a wrong convention
    # (x' = (x + 0.5) * s - 0.5) would be off by 0.5 * |1 - s|, up to 1.5 px here.
    out, pts = augment.resize(img, np.array([centroid(img)]), size, size)
    cx, cy = centroid(out)
    assert abs(cx - pts[0, 0]) < 0.025 and abs(cy - pts[0, 1]) < 0.025


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 8), st.integers(1, 8), st.integers(1, 6), st.integers(1, 6))
def test_integer_resize_keeps_pixel_centres(w, h, sx, sy) -> None:
    # Upscaling by an integer: the centre of source pixel (c, r) is the centre of the block it
    # becomes, i.e. x * s lands on the middle of that block.
    img = np.zeros((h, w, 3), np.uint8)
    img[h - 1, w - 1] = 255
    pts = np.array([[w - 0.5, h - 0.5], [0, 0], [w, h]])
    out, moved = augment.resize(img, pts, w * sx, h * sy)
    assert moved[0].tolist() == [(w - 0.5) * sx, (h - 0.5) * sy]
    assert moved[2].tolist() == [w * sx, h * sy]  # the far corner stays the far corner
    assert out[int(moved[0, 1]), int(moved[0, 0])].max() > 0


@settings(max_examples=200, deadline=None)
@given(
    st.integers(10, 120),
    st.integers(10, 120),
    st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=6, max_size=6),
    st.lists(st.sampled_from([0, 1, 2]), min_size=6, max_size=6),
    st.floats(0, 0.5),
    st.integers(0, 2**32),
)
def test_jitter_never_cuts_a_keypoint_and_keeps_pixels(w, h, rel, vis, fraction, seed) -> None:
    pts = np.array([(fx * w, fy * h) for fx, fy in rel])
    img = np.random.default_rng(2).integers(0, 255, (h, w, 3), dtype=np.uint8)
    box = augment.jitter_box(pts, vis, w, h, fraction, random.Random(seed))
    x0, y0, x1, y1 = box
    assert x1 - x0 >= min(10, w) and y1 - y0 >= min(10, h)
    assert x0 <= fraction * w and w - x1 <= fraction * w
    out, moved = augment.crop(img, pts, box)
    assert out.shape[:2] == (y1 - y0, x1 - x0)
    for (x, y), v, (ox, oy) in zip(moved, vis, pts, strict=True):
        if v:
            assert 0 <= x <= x1 - x0 and 0 <= y <= y1 - y0
        # the pixel under an inside point is the same pixel of the source
        if v and x < x1 - x0 and y < y1 - y0:
            assert (out[int(y), int(x)] == img[int(oy), int(ox)]).all()


def test_jitter_is_reproducible_and_actually_jitters() -> None:
    pts = np.array([[20.0, 50.0], [22, 40], [25, 25], [35, 25], [38, 40], [40, 50]])
    boxes = {augment.jitter_box(pts, [2] * 6, 60, 60, 0.2, random.Random(s)) for s in range(20)}
    assert len(boxes) > 5
    again = {augment.jitter_box(pts, [2] * 6, 60, 60, 0.2, random.Random(s)) for s in range(20)}
    assert boxes == again


def test_crop_outside_the_image_is_refused() -> None:
    with pytest.raises(ValueError, match="not inside"):
        augment.crop(np.zeros((5, 5, 3), np.uint8), np.zeros((6, 2)), (0, 0, 6, 5))


@settings(max_examples=100, deadline=None)
@given(image_and_pixel(), angles, st.booleans())
def test_full_pipeline_marker(case, angle, mirrored) -> None:
    # crop (whole image), mirror, rotate and an integer upscale, all at once
    w, h, col, row = case
    img = marked(w, h, col, row)
    out, pts, _ = augment.apply(
        img, np.array([[col + 0.5, row + 0.5]] * 6), [2] * 6,
        rotation=angle, mirrored=mirrored, box=(0, 0, w, h),
    )
    c, r = the_marked_pixel(out)
    assert pts[0].tolist() == [c + 0.5, r + 0.5]
    big, bpts = augment.resize(out, pts, out.shape[1] * 3, out.shape[0] * 3)
    assert big[int(bpts[0, 1]), int(bpts[0, 0])].max() == 255


@settings(max_examples=200, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-50, 400), st.floats(-50, 400)), min_size=1, max_size=8),
       angle=st.sampled_from([0, 90, 180, 270]), w=st.integers(1, 300), h=st.integers(1, 300))
def test_rotate_xy_matches_rotate_points_exactly(pts, angle, w, h) -> None:
    ref = augment.rotate_points(np.array(pts, dtype=np.float64), angle, w, h).tolist()
    assert [list(p) for p in augment.rotate_xy(pts, angle, w, h)] == ref


@given(
    st.integers(10, 200), st.integers(10, 200),
    st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=6, max_size=6),
    st.sampled_from([0, 40, 80]), st.booleans(), st.booleans(), st.integers(0, 2**32 - 1),
)
@settings(max_examples=150, deadline=None)
def test_apply_xy_is_apply_on_plain_floats(w, h, rel, size, mirrored, jitter, seed) -> None:
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    pts = [(x * w, y * h) for x, y in rel]
    vis = [2, 1, 2, 0, 2, 2]
    box = augment.jitter_box(augment.as_points(pts), vis, w, h, 0.2, random.Random(seed)) \
        if jitter else None
    want_img, want_pts, want_vis = augment.apply(img, augment.as_points(pts), vis, box=box,
                                                 size=size, mirrored=mirrored)
    got_img, got_pts, got_vis = augment.apply_xy(img, pts, vis, box=box, size=size,
                                                 mirrored=mirrored)
    assert got_pts == [tuple(p) for p in want_pts.tolist()]  # bit for bit
    assert got_vis == want_vis
    np.testing.assert_array_equal(got_img, want_img)


# ---- training-time jitter (issue 26 item 9): shift, scale, truncating crop, colour ------------


@settings(max_examples=60, deadline=None)
@given(st.floats(0.3, 0.7), st.floats(0.3, 0.7), st.floats(-8, 8), st.floats(-8, 8),
       st.floats(0.85, 1.15))
def test_blob_follows_the_shifted_and_scaled_point(fx, fy, dx, dy, zoom) -> None:
    # A wrong convention (OpenCV's index coordinates taken for ours) is off by 0.5 * |1 - s|
    # px under scaling, and a sign slip by 2 * dx: both far past the tolerance.
    img = blob(80, 80, fx * 80, fy * 80, 3.0)
    m = augment.shift_scale_matrix((80, 80), dx, dy, zoom)
    out = augment.affine_image(img, m, 80, 80, border=0)  # a zero border: the centroid is the blob's
    want = augment.affine_points(np.array([centroid(img)]), m)[0]
    cx, cy = centroid(out)
    assert abs(cx - want[0]) < 0.03 and abs(cy - want[1]) < 0.03


def test_a_marked_pixel_moves_by_an_integer_shift_exactly() -> None:
    img = marked(20, 16, 5, 9)
    m = augment.shift_scale_matrix((20, 16), 3.0, -4.0, 1.0)
    out = augment.affine_image(img, m, 20, 16, border=0)
    col, row = the_marked_pixel(out)
    x, y = augment.affine_points(np.array([[5.5, 9.5]]), m)[0]
    assert (col + 0.5, row + 0.5) == (x, y) == (8.5, 5.5)


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_truncate_moves_points_with_the_pixels_and_hides_what_it_cuts(side) -> None:
    # Two blobs: one well inside, one in the part the cut removes.
    keep = {"left": (60.0, 40.0), "right": (20.0, 40.0), "top": (40.0, 60.0),
            "bottom": (40.0, 20.0)}[side]
    cut = {"left": (6.0, 40.0), "right": (74.0, 40.0), "top": (40.0, 6.0),
           "bottom": (40.0, 74.0)}[side]
    img = blob(80, 80, *keep, 2.0)
    pts = np.array([keep, cut])
    out, moved, vis = augment.truncate(img, pts, [2, 1], side, 0.25)
    assert out.shape == img.shape
    assert vis == [2, 0]  # the cut point is no longer in the crop: v = 0
    # ... and it sits on the border it left through (the datacard's rule).
    axis, edge = {"left": (0, 0.0), "right": (0, 80.0), "top": (1, 0.0), "bottom": (1, 80.0)}[side]
    assert moved[1, axis] == edge
    cx, cy = centroid(out)
    assert abs(cx - moved[0, 0]) < 0.03 and abs(cy - moved[0, 1]) < 0.03
    # The kept point moved by the crop and the resize's formulas, not merely somewhere.
    s = 80 / 60
    x, y = keep
    want = {"left": ((x - 20) * s, y), "right": (x * s, y), "top": (x, (y - 20) * s),
            "bottom": (x, y * s)}[side]
    assert np.allclose(moved[0], want)


def test_leave_crop_hides_points_outside_and_keeps_the_rest() -> None:
    pts = np.array([[-0.1, 5.0], [3.0, 10.5], [0.0, 10.0], [4.0, 4.0]])
    placed, vis = augment.leave_crop(pts, [2, 2, 1, 0], 8, 10)
    assert vis == [0, 0, 1, 0]
    assert placed.tolist() == [[0.0, 5.0], [3.0, 10.0], [0.0, 10.0], [4.0, 4.0]]

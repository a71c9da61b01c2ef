"""Geometry checks: ground truth passes, swaps and misplaced points are flagged."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conedata import geometry, synth
from conedata.schema import FLIP_IDX, NOT_IN_CROP

# A hand-made upright 48x64 crop (the example in docs/design.md).
GOOD = [(9.5, 55.0), (12.2, 40.1), (15.0, 22.8), (32.6, 22.5), (35.1, 39.7), (38.4, 54.6)]


@pytest.fixture(scope="module")
def truth() -> list[synth.SynthCrop]:
    return list(synth.generate(300, seed=21))


@pytest.fixture(scope="module")
def whole(truth: list[synth.SynthCrop]) -> list[synth.SynthCrop]:
    """Crops with the whole cone inside."""
    return [c for c in truth if NOT_IN_CROP not in c.visibility][:120]


def _codes(warnings: list[geometry.GeometryWarning]) -> set[str]:
    return {w.code for w in warnings}


def test_good_example_passes() -> None:
    assert geometry.check(GOOD, width=48, height=64) == []
    assert geometry.score(GOOD, width=48, height=64) == 1.0
    assert geometry.report(GOOD, width=48, height=64) == {"ok": True, "score": 1.0, "warnings": []}


def test_ground_truth_passes(truth: list[synth.SynthCrop]) -> None:
    for c in truth:
        warnings = geometry.check(c.keypoints, c.visibility, c.width, c.height, c.color)
        assert warnings == [], (c.name, c.height, warnings)


@pytest.mark.parametrize("seed", range(4))
def test_ground_truth_passes_more_seeds(seed: int) -> None:
    for c in synth.generate(100, seed=1000 + seed):
        assert geometry.check(c.keypoints, c.visibility, c.width, c.height, c.color) == [], c.name


def test_full_swap_flagged(whole: list[synth.SynthCrop]) -> None:
    for c in whole:
        swapped = [c.keypoints[FLIP_IDX[i]] for i in range(6)]
        warnings = geometry.check(swapped, c.visibility, c.width, c.height, c.color)
        swap = [w for w in warnings if w.code == "left_right_swap"]
        assert swap and swap[0].points == (0, 1, 2, 3, 4, 5), c.name
        assert "not_widening" not in _codes(warnings)  # one clear message, not two


@pytest.mark.parametrize("pair", [(0, 5), (1, 4), (2, 3)])
def test_single_pair_swap_flagged(whole: list[synth.SynthCrop], pair: tuple[int, int]) -> None:
    i, j = pair
    for c in whole[:60]:
        pts = list(c.keypoints)
        pts[i], pts[j] = pts[j], pts[i]
        warnings = geometry.check(pts, c.visibility, c.width, c.height, c.color)
        assert any(w.code == "left_right_swap" and set(pair) <= set(w.points) for w in warnings)


DIRECTIONS = [k * math.pi / 4 for k in range(8)]


@pytest.mark.parametrize("point", range(6))
@pytest.mark.parametrize("angle", DIRECTIONS, ids=[f"{k * 45}deg" for k in range(8)])
def test_misplaced_point_flagged(whole: list[synth.SynthCrop], point: int, angle: float) -> None:
    for c in whole[:60]:
        pts = np.array(c.keypoints)
        pts[point] += 0.4 * c.height * np.array([math.cos(angle), math.sin(angle)])
        warnings = geometry.check(pts, c.visibility, c.width, c.height, c.color)
        assert any(point in w.points for w in warnings), (c.name, warnings)
        assert geometry.score(pts, c.visibility, c.width, c.height, c.color) < 1.0


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    point=st.integers(0, 5),
    angle=st.floats(0, 2 * math.pi),
    size=st.floats(0.4, 1.0),
)
def test_misplaced_point_flagged_anywhere(seed: int, point: int, angle: float, size: float) -> None:
    c = synth.make_crop(seed, 0, 0, 0)
    if NOT_IN_CROP in c.visibility:
        return
    pts = np.array(c.keypoints)
    pts[point] += size * c.height * np.array([math.cos(angle), math.sin(angle)])
    warnings = geometry.check(pts, c.visibility, c.width, c.height, c.color)
    assert any(point in w.points for w in warnings)


def test_vertical_order() -> None:
    pts = list(GOOD)
    pts[1], pts[2] = pts[2], pts[1]  # stripe bottom clicked above stripe top on the left
    warnings = geometry.check(pts)
    assert [w.points for w in warnings if w.code == "vertical_order"] == [(1, 2)]


def test_not_widening() -> None:
    pts = list(GOOD)
    pts[0], pts[5] = (14.0, 55.0), (34.0, 54.6)  # base narrower than the stripe bottom
    assert "not_widening" in _codes(geometry.check(pts))


def test_side_not_straight() -> None:
    pts = list(GOOD)
    pts[4] = (44.0, 39.7)
    warnings = [w for w in geometry.check(pts) if w.code == "side_not_straight"]
    assert [w.points for w in warnings] == [(5, 4, 3)]


@pytest.mark.parametrize(
    ("point", "xy", "code"),
    [
        (5, (60.0, 54.6), "outside_crop"),
        (0, (9.5, -3.0), "outside_crop"),
        (3, (15.2, 22.9), "points_too_close"),
    ],
    ids=["right_of_crop", "above_crop", "double_click"],
)
def test_point_checks(point: int, xy: tuple[float, float], code: str) -> None:
    pts = list(GOOD)
    pts[point] = xy
    warnings = [w for w in geometry.check(pts, width=48, height=64) if w.code == code]
    assert warnings and point in warnings[0].points


def test_outside_point_ignored_when_not_in_crop() -> None:
    pts = list(GOOD)
    pts[0] = (-5.0, 55.0)
    assert "outside_crop" in _codes(geometry.check(pts, width=48, height=64))
    vis = [0, 2, 2, 2, 2, 2]
    assert geometry.check(pts, vis, width=48, height=64) == []


def test_stripe_height_needs_height_and_knows_large_cones() -> None:
    low = [(x, y + 12.0) for x, y in GOOD]  # every point 19 % of the crop too low
    assert "stripe_height" in _codes(geometry.check(low, width=48, height=64))
    assert "stripe_height" not in _codes(geometry.check(low))
    # The large cone's lower stripe sits lower than a small cone's stripe.
    assert "stripe_height" in _codes(
        geometry.check(GOOD, width=48, height=64, color="large_orange_cone")
    )


def test_report_is_json_shaped() -> None:
    pts = [GOOD[FLIP_IDX[i]] for i in range(6)]
    rep = geometry.report(pts, width=48, height=64)
    assert rep["ok"] is False and 0.0 <= rep["score"] < 1.0
    assert rep["warnings"][0] == {
        "code": "left_right_swap",
        "message": rep["warnings"][0]["message"],
        "points": [0, 1, 2, 3, 4, 5],
    }


def test_wrong_point_count() -> None:
    with pytest.raises(ValueError, match="expected 6"):
        geometry.check(GOOD[:5])


def test_geometry_does_not_import_flask() -> None:
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(geometry))
    names = {
        a.name
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom)
        for a in n.names
    }
    modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any("flask" in str(m) for m in names | modules)


_coord = st.floats(-5, 90) | st.just(math.nan)
_near = st.sampled_from([0.0, 1e-12, -1e-12, 1e-6, 0.5, 1.0, 1.5])


@settings(max_examples=400, deadline=None)
@given(
    base=st.sampled_from([0, 1, 2, 3]),
    jitter=st.lists(st.tuples(_coord, _coord) | st.tuples(_near, _near), min_size=6, max_size=6),
    scale=st.sampled_from([0.0, 0.01, 0.3, 1.0, 5.0]),
    visibility=st.lists(st.sampled_from([0, 1, 2]), min_size=6, max_size=6) | st.none(),
    size=st.sampled_from([None, (20, 30), (48, 64), (80, 80)]),
    color=st.sampled_from([None, "blue_cone", "large_orange_cone"]),
)
def test_fast_path_never_hides_a_warning(whole: list[synth.SynthCrop], base: int, jitter: list,
                                         scale: float, visibility: list[int] | None,
                                         size: tuple[int, int] | None, color: str | None) -> None:
    """The plain-float fast path answers "plausible" only where the numpy checks find nothing."""
    crop = whole[base]
    pts = [(x + scale * dx, y + scale * dy) for (x, y), (dx, dy) in
           zip(crop.keypoints, jitter, strict=True)]
    w, h = size or (None, None)
    if geometry._surely_plausible(pts, visibility, w, h, color):
        assert geometry._check(pts, visibility, w, h, color) == []


def test_fast_path_takes_good_labels(truth: list[synth.SynthCrop]) -> None:
    """Good labels (the common case) do not fall through to the numpy checks."""
    taken = sum(geometry._surely_plausible(c.keypoints, c.visibility, c.width, c.height, c.color)
                for c in truth)
    assert taken == len(truth)

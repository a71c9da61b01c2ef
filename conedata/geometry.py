"""Plausibility checks of the six keypoints of an upright cone crop, and a score."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from conedata import augment
from conedata.schema import (
    BOUNDS_TOLERANCE,
    FLIP_IDX,
    LARGE_CONE_HEIGHTS,
    NOT_IN_CROP,
    NUM_KEYPOINTS,
    SMALL_CONE_HEIGHTS,
    VISIBLE,
    point_name,
)

# Detector boxes jitter by a few percent and labelers click to a pixel or two on 30 px crops;
# 0.12 of the crop height still separates the base from the stripe bottom (0.27 apart).
STRIPE_HEIGHT_TOLERANCE = 0.12
# Point 2 may sit off the line 1-3 by this share of that line's length (the silhouette is a
# straight line; a third of the stripe width is already a mis-click) ...
SIDE_STRAIGHT_TOLERANCE = 0.1
# ... or by this many pixels, whichever is larger: on a 20 px crop one pixel is 10 %.
SIDE_STRAIGHT_MIN_PX = 1.5
# Two distinct points never coincide on a real cone: the closest pair (stripe edges of a tiny
# crop) is still ~15 % of the crop apart, so 3 % means a double click on one spot.
TOO_CLOSE_FRACTION = 0.03
TOO_CLOSE_MIN_PX = 1.0

SEVERITY = {
    # How much each kind of warning costs in score(): a swap or a point outside the crop makes
    # the label unusable; a stripe edge somewhat off the template height may still be right.
    "left_right_swap": 1.0,
    "outside_crop": 1.0,
    "vertical_order": 0.8,
    "not_widening": 0.6,
    "side_not_straight": 0.5,
    "points_too_close": 0.8,
    "stripe_height": 0.3,
}

LEFT_SIDE = (0, 1, 2)  # bottom to top
RIGHT_SIDE = (5, 4, 3)  # bottom to top
_NAMES = ("base", "stripe bottom", "stripe top")


@dataclass(frozen=True)
class GeometryWarning:
    """One failed check, naming the keypoint indices the UI should highlight."""

    code: str
    message: str
    points: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:
        """The JSON shape the web API returns."""
        return {"code": self.code, "message": self.message, "points": list(self.points)}


def _as_arrays(
    keypoints: Sequence[Sequence[float]] | np.ndarray, visibility: Sequence[int] | None
) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    if pts.shape != (NUM_KEYPOINTS, 2):
        raise ValueError(f"expected {NUM_KEYPOINTS} [x, y] points, got shape {pts.shape}")
    vis = np.full(NUM_KEYPOINTS, VISIBLE) if visibility is None else np.asarray(visibility)
    return pts, vis != NOT_IN_CROP


def check(
    keypoints: Sequence[Sequence[float]] | np.ndarray,
    visibility: Sequence[int] | None = None,
    width: int | None = None,
    height: int | None = None,
    color: str | None = None,
    rotation: int = 0,
) -> list[GeometryWarning]:
    """Every plausibility warning for six points on an upright crop; empty when plausible.

    Points with visibility 0 are ignored. Checks that need the crop size (outside_crop,
    stripe_height, the relative points_too_close distance) run only when it is given.
    `rotation`: the crop is an upright one turned that many degrees clockwise (a release's
    rotated copy), so its points are checked turned back upright.
    """
    if rotation:
        keypoints, width, height = upright(keypoints, rotation, width, height)
    if _surely_plausible(keypoints, visibility, width, height, color):
        return []
    return _check(keypoints, visibility, width, height, color)


def upright(keypoints: Sequence[Sequence[float]] | np.ndarray, rotation: int, width: int | None,
            height: int | None) -> tuple[list[tuple[float, float]], int | None, int | None]:
    """The points, width and height of the upright crop that, turned `rotation` degrees
    clockwise, gave this one (the size only matters where it is known: for the shift)."""
    w, h = width or 0, height or 0
    back = augment.rotate_xy([(float(p[0]), float(p[1])) for p in keypoints],
                             (360 - rotation) % 360, w, h)
    return list(back), *((height, width) if rotation in (90, 270) else (width, height))


def _check(
    keypoints: Sequence[Sequence[float]] | np.ndarray,
    visibility: Sequence[int] | None,
    width: int | None,
    height: int | None,
    color: str | None,
) -> list[GeometryWarning]:
    pts, seen = _as_arrays(keypoints, visibility)
    out: list[GeometryWarning] = []
    if width is not None and height is not None:
        out += _outside_crop(pts, seen, width, height)
    swapped = _left_right_swap(pts, seen)
    out += swapped
    out += _vertical_order(pts, seen)
    out += _side_not_straight(pts, seen)
    if not swapped:  # a swapped label has negative widths; one warning says it better
        out += _not_widening(pts, seen)
    out += _points_too_close(pts, seen, width, height)
    if height is not None and seen.all():
        # A cut-off cone's crop is not the cone's box, so template heights do not apply.
        out += _stripe_height(pts, height, color)
    return out


# Where the fast path below uses math.hypot and the checks np.hypot (which may differ in the
# last bit), a distance this close to its limit is left to the checks.
_MARGIN = 1e-9


def _surely_plausible(
    keypoints: Any, visibility: Any, width: int | None, height: int | None, color: str | None
) -> bool:
    """True only if `check` would find nothing: the same tests on plain floats, for the common
    case of a good label (numpy's overhead dwarfs the maths on six points). Anything
    unusual (arrays, wrong shapes, NaN, a value near a limit) answers False and is left to them.
    """
    if isinstance(keypoints, np.ndarray) or len(keypoints) != NUM_KEYPOINTS:
        return False
    try:
        xs = [float(p[0]) for p in keypoints]
        ys = [float(p[1]) for p in keypoints]
        if any(len(p) != 2 for p in keypoints):
            return False
        if visibility is None:
            seen = [True] * NUM_KEYPOINTS
        else:
            if isinstance(visibility, np.ndarray) or len(visibility) != NUM_KEYPOINTS:
                return False
            seen = [int(v) != NOT_IN_CROP for v in visibility]
            if any(not isinstance(v, int | np.integer) for v in visibility):
                return False
    except (TypeError, ValueError, IndexError):
        return False
    if width is not None and height is not None:
        tol = BOUNDS_TOLERANCE
        hi_x, hi_y = width + tol, height + tol
        for x, y, s in zip(xs, ys, seen, strict=True):
            if s and not (-tol <= x <= hi_x and -tol <= y <= hi_y):
                return False
    for i in LEFT_SIDE:  # left_right_swap
        j = FLIP_IDX[i]
        if seen[i] and seen[j] and not xs[i] < xs[j]:
            return False
    for side in (LEFT_SIDE, RIGHT_SIDE):  # vertical_order, side_not_straight
        ids = [i for i in side if seen[i]]
        for lower, upper in zip(ids, ids[1:], strict=False):
            if not ys[upper] < ys[lower]:
                return False
        if len(ids) == 3:
            a, mid, b = side
            dx, dy = xs[b] - xs[a], ys[b] - ys[a]
            length = math.hypot(dx, dy)
            if length == 0.0:
                return False
            off = abs(dx * (ys[mid] - ys[a]) - dy * (xs[mid] - xs[a])) / length
            if not off < max(SIDE_STRAIGHT_MIN_PX, SIDE_STRAIGHT_TOLERANCE * length) * (1 - _MARGIN):
                return False
    for k in range(2):  # not_widening
        l0, r0, l1, r1 = LEFT_SIDE[k], RIGHT_SIDE[k], LEFT_SIDE[k + 1], RIGHT_SIDE[k + 1]
        if seen[l0] and seen[r0] and seen[l1] and seen[r1] and not (
            xs[r1] - xs[l1] < xs[r0] - xs[l0]
        ):
            return False
    limit = TOO_CLOSE_MIN_PX  # points_too_close
    if width is not None and height is not None:
        limit = max(limit, TOO_CLOSE_FRACTION * min(width, height))
    limit *= 1 + _MARGIN
    ids = [i for i in range(NUM_KEYPOINTS) if seen[i]]
    for n, i in enumerate(ids):
        for j in ids[n + 1 :]:
            if not math.hypot(xs[i] - xs[j], ys[i] - ys[j]) >= limit:
                return False
    if height is not None and all(seen):  # stripe_height
        ref = LARGE_CONE_HEIGHTS if color == "large_orange_cone" else SMALL_CONE_HEIGHTS
        h = float(height)
        for side in (LEFT_SIDE, RIGHT_SIDE):
            for k, i in enumerate(side):
                if not abs((h - ys[i]) / h - ref[k]) <= STRIPE_HEIGHT_TOLERANCE:
                    return False
    return True


def score(
    keypoints: Sequence[Sequence[float]] | np.ndarray,
    visibility: Sequence[int] | None = None,
    width: int | None = None,
    height: int | None = None,
    color: str | None = None,
) -> float:
    """Plausibility in [0, 1]: 1 means no warning; each warning multiplies in 1 - its severity."""
    return score_warnings(check(keypoints, visibility, width, height, color))


def score_warnings(warnings: Sequence[GeometryWarning]) -> float:
    """The score of an already computed warning list."""
    value = 1.0
    for w in warnings:
        value *= 1.0 - SEVERITY.get(w.code, 0.5)
    return round(value, 6)


def report(
    keypoints: Sequence[Sequence[float]] | np.ndarray,
    visibility: Sequence[int] | None = None,
    width: int | None = None,
    height: int | None = None,
    color: str | None = None,
) -> dict[str, Any]:
    """`{"ok", "score", "warnings": [{"code", "message", "points"}]}` for the API and reports."""
    warnings = check(keypoints, visibility, width, height, color)
    return {
        "ok": not warnings,
        "score": score_warnings(warnings),
        "warnings": [w.to_dict() for w in warnings],
    }


def _outside_crop(
    pts: np.ndarray, seen: np.ndarray, width: int, height: int
) -> list[GeometryWarning]:
    tol = BOUNDS_TOLERANCE
    bad = seen & (
        (pts[:, 0] < -tol)
        | (pts[:, 0] > width + tol)
        | (pts[:, 1] < -tol)
        | (pts[:, 1] > height + tol)
    )
    idx = tuple(int(i) for i in np.flatnonzero(bad))
    if not idx:
        return []
    msg = f"point(s) {_fmt(idx)} lie outside the {width}x{height} crop; mark them not-in-crop"
    return [GeometryWarning("outside_crop", msg, idx)]


def _left_right_swap(pts: np.ndarray, seen: np.ndarray) -> list[GeometryWarning]:
    # Each point against its mirror partner: a right-side point left of its left-side partner.
    pairs = [(i, FLIP_IDX[i]) for i in LEFT_SIDE if seen[i] and seen[FLIP_IDX[i]]]
    crossed = [(i, j) for i, j in pairs if pts[i, 0] >= pts[j, 0]]
    if not crossed:
        return []
    if len(crossed) == len(pairs) and len(pairs) >= 2:
        msg = "right-side points are left of the left-side points: start at the LEFT base"
        return [GeometryWarning("left_right_swap", msg, tuple(range(NUM_KEYPOINTS)))]
    idx = tuple(sorted(p for pair in crossed for p in pair))
    msg = f"point(s) {_fmt(idx)} cross over: a left point is right of its right partner"
    return [GeometryWarning("left_right_swap", msg, idx)]


def _vertical_order(pts: np.ndarray, seen: np.ndarray) -> list[GeometryWarning]:
    out = []
    for side, label in ((LEFT_SIDE, "left"), (RIGHT_SIDE, "right")):
        ids = [i for i in side if seen[i]]
        for lower, upper in zip(ids, ids[1:], strict=False):
            # Image y grows downward: a point higher up the cone needs a smaller y.
            if pts[upper, 1] >= pts[lower, 1]:
                msg = (f"{label} side: point {point_name(upper)} is not above point "
                       f"{point_name(lower)}")
                out.append(GeometryWarning("vertical_order", msg, (lower, upper)))
    return out


def _side_not_straight(pts: np.ndarray, seen: np.ndarray) -> list[GeometryWarning]:
    out = []
    for (a, mid, b), label in ((LEFT_SIDE, "left"), (RIGHT_SIDE, "right")):
        if not (seen[a] and seen[mid] and seen[b]):
            continue
        d = pts[b] - pts[a]
        length = float(np.hypot(*d))
        if length == 0.0:
            continue  # points_too_close reports it
        off = (
            abs(float(d[0] * (pts[mid, 1] - pts[a, 1]) - d[1] * (pts[mid, 0] - pts[a, 0]))) / length
        )
        if off > max(SIDE_STRAIGHT_MIN_PX, SIDE_STRAIGHT_TOLERANCE * length):
            msg = (f"{label} side: point {point_name(mid)} is {off:.1f} px off the line through "
                   f"{point_name(a)} and {point_name(b)}")
            out.append(GeometryWarning("side_not_straight", msg, (a, mid, b)))
    return out


def _not_widening(pts: np.ndarray, seen: np.ndarray) -> list[GeometryWarning]:
    out = []
    rows = [(LEFT_SIDE[k], RIGHT_SIDE[k]) for k in range(3)]  # base, stripe bottom, stripe top
    for k in range(2):
        (l0, r0), (l1, r1) = rows[k], rows[k + 1]
        if not (seen[l0] and seen[r0] and seen[l1] and seen[r1]):
            continue
        lower, upper = pts[r0, 0] - pts[l0, 0], pts[r1, 0] - pts[l1, 0]
        if upper >= lower:
            msg = (
                f"the cone is not wider at the {_NAMES[k]} ({lower:.1f} px) "
                f"than at the {_NAMES[k + 1]} ({upper:.1f} px)"
            )
            out.append(GeometryWarning("not_widening", msg, (l0, l1, r1, r0)))
    return out


def _points_too_close(
    pts: np.ndarray, seen: np.ndarray, width: int | None, height: int | None
) -> list[GeometryWarning]:
    limit = TOO_CLOSE_MIN_PX
    if width is not None and height is not None:
        limit = max(limit, TOO_CLOSE_FRACTION * min(width, height))
    out = []
    ids = [i for i in range(NUM_KEYPOINTS) if seen[i]]
    for n, i in enumerate(ids):
        for j in ids[n + 1 :]:
            dist = float(np.hypot(*(pts[i] - pts[j])))
            if dist < limit:
                msg = f"points {point_name(i)} and {point_name(j)} are only {dist:.1f} px apart"
                out.append(GeometryWarning("points_too_close", msg, (i, j)))
    return out


def _stripe_height(pts: np.ndarray, height: int, color: str | None) -> list[GeometryWarning]:
    ref = LARGE_CONE_HEIGHTS if color == "large_orange_cone" else SMALL_CONE_HEIGHTS
    frac = (height - pts[:, 1]) / height
    bad = []
    for side in (LEFT_SIDE, RIGHT_SIDE):
        for k, i in enumerate(side):
            if abs(frac[i] - ref[k]) > STRIPE_HEIGHT_TOLERANCE:
                bad.append(i)
    if not bad:
        return []
    idx = tuple(sorted(bad))
    got = ", ".join(f"{point_name(i)}: {frac[i]:.2f}" for i in idx)
    msg = (
        f"point height(s) far from the cone template ({got} of the crop height; expected "
        f"base {ref[0]:.2f}, stripe {ref[1]:.2f}-{ref[2]:.2f})"
    )
    return [GeometryWarning("stripe_height", msg, idx)]


def _fmt(idx: Sequence[int]) -> str:
    return ", ".join(point_name(i) for i in idx)

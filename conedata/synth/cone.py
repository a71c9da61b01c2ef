"""A cone in its own frame, and the affine map that fits it into a crop.

A cone is built in units of cone height, y up from the bottom of the base plate, x from the
body axis, as polygons: the base plate (a square prism seen from a little above), the body (a
truncated cone: two straight silhouette lines, a front base arc and a rounded top) and the
stripe band(s). The keypoints are polygon vertices: the base points where the silhouette meets
the plate, the stripe corners where a stripe's edge meets the silhouette. One affine map (roll,
shear, fit into the crop) moves polygons and keypoints alike.

Large orange cones (two white stripes) are labelled on their LOWER stripe: points 1/4 are the
lower stripe's bottom corners and 2/3 its top corners.

Hard cases (`conedata.synth.crops` draws them at TRUNCATE_P and CROWD_P): a crop cut at any
edge, as a detector box at the frame's border cuts its cone, and a crop with a second cone
partly in the box, behind the labelled one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from conedata.schema import LARGE_CONE_HEIGHTS, LARGE_CONE_UPPER_STRIPE, SMALL_CONE_HEIGHTS

MIN_SIZE, MAX_SIZE = 20, 300  # crop height in pixels, log-uniform between
_ARC_STEPS = 12
# The paper's real failures are about 3 % of its cases; a few per cent each here, so a demo's
# test split holds enough of either to measure.
TRUNCATE_P, CROWD_P = 0.08, 0.06
# Which edge cuts the cone: the frame's sides most often, its bottom (near cones), its top least.
CUT_SIDES = {"left": 0.3, "right": 0.3, "bottom": 0.25, "top": 0.15}
# The fraction cut off: of the box's width at a side; at the top or bottom, of the cone's height
# past its highest or lowest labelled points (the stripe's top corners, the base points), so a
# top or bottom cut always takes those two: one that left them would leave a crop whose
# stripe looks too tall for it (geometry's stripe_height), wrongly, as ground truth.
CUT_RANGE = {"left": (0.15, 0.45), "right": (0.15, 0.45), "bottom": (0.06, 0.22),
             "top": (0.06, 0.25)}


def _parabola(x0: float, x1: float, y: float, bulge: float) -> np.ndarray:
    """Points from (x0, y) to (x1, y) along a parabola that sags by `bulge` in the middle."""
    t = np.linspace(0.0, 1.0, _ARC_STEPS + 1)
    # A parabola, not an ellipse: it meets the silhouette at an angle, so the corner is sharp.
    return np.stack([x0 + (x1 - x0) * t, y - bulge * 4.0 * t * (1.0 - t)], axis=1)


@dataclass(frozen=True)
class Cone:
    """A cone in its own frame: polygons and keypoints in units of cone height, y up."""

    polygons: dict[str, list[np.ndarray]]
    keypoints: np.ndarray
    half_width: tuple[float, float, float, float]  # r0, rt, hb, ht: body radius r(h) is linear


def build_cone(rng: np.random.Generator, color: str) -> Cone:
    large = color == "large_orange_cone"
    ref = LARGE_CONE_HEIGHTS if large else SMALL_CONE_HEIGHTS
    hb, sb, st = (h + rng.uniform(-0.015, 0.015) for h in ref)
    stripes = [(sb, st)]
    if large:
        lo, hi = (h + rng.uniform(-0.012, 0.012) for h in LARGE_CONE_UPPER_STRIPE)
        stripes.append((lo, hi))
    r0 = rng.uniform(0.14, 0.16) if large else rng.uniform(0.18, 0.21)
    rt = rng.uniform(0.025, 0.035) if large else rng.uniform(0.035, 0.05)
    # How flat ground circles look: the sine of the camera's elevation over the cone.
    fore = rng.uniform(0.06, 0.2)

    # The square plate, turned by phi on the ground, its top face centred on the body's base.
    half = rng.uniform(0.26, 0.3) if large else rng.uniform(0.3, 0.35)
    phi = rng.uniform(0.0, math.pi / 4)
    spread = abs(math.cos(phi)) + abs(math.sin(phi))
    half = min(half, (0.36 if large else 0.45) / spread)
    ang = phi + np.arange(4) * math.pi / 2 + math.pi / 4
    gx, gz = half * math.sqrt(2) * np.cos(ang), half * math.sqrt(2) * np.sin(ang)
    # The body's base (hb) is the plate's top centre; keep the plate at least 5 % thick.
    fore = min(fore, (hb - 0.05) / -gz.min())
    ht = 1.0 - rt * fore
    top = np.stack([gx, hb + gz * fore], axis=1)
    thick = hb - (-gz.min()) * fore  # the plate's front bottom corner sits on y = 0
    bottom = top - [0.0, thick]
    corners = np.concatenate([top, bottom]).astype(np.float32)
    hull = cv2.convexHull(corners)[:, 0, :].astype(np.float64)

    def r(h: float) -> float:
        return r0 + (rt - r0) * (h - hb) / (ht - hb)

    body = np.concatenate(
        [
            [[-r0, hb]],
            _parabola(-rt, rt, ht, -rt * fore),  # the rounded top: the back rim bulges up
            _parabola(r0, -r0, hb, r0 * fore),  # the front of the base circle sags down
        ]
    )
    bands = []
    for lo, hi in stripes:
        bands.append(
            np.concatenate(
                [
                    _parabola(-r(hi), r(hi), hi, r(hi) * fore),
                    _parabola(r(lo), -r(lo), lo, r(lo) * fore),
                ]
            )
        )
    kps = np.array([[-r0, hb], [-r(sb), sb], [-r(st), st], [r(st), st], [r(sb), sb], [r0, hb]])
    polys = {"plate_side": [hull], "plate_top": [top], "body": [body], "stripe": bands}
    return Cone(polys, kps, (r0, rt, hb, ht))


def fit_to_crop(cone: Cone, rng: np.random.Generator, height: int,
                cut: tuple[str, float] | None = None) -> tuple[np.ndarray, int, int, str | None]:
    """The 2x3 affine from cone frame to crop pixels, the crop size and the side it is cut at.

    `cut` (side, fraction) cuts the cone as a detector box at the frame's border does: a left or
    right cut takes `fraction` of the box's width off, a top or bottom one the cone's height
    above its stripe's top corners or below its base points and `fraction` more (the crop keeps
    `height`: the cone is fitted to a taller box, then cut)."""
    roll = math.radians(rng.uniform(-3.0, 3.0))
    shear = rng.uniform(-0.06, 0.06)  # off-axis view: one silhouette steeper than the other
    c, s = math.cos(roll), math.sin(roll)
    # Cone frame (y up) -> image orientation (y down), then shear and roll about the origin.
    lin = np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0]]) @ np.diag([1.0, -1.0])
    pts = np.concatenate([p for polys in cone.polygons.values() for p in polys]) @ lin.T
    (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
    # The detector box hugs the cone to within a few percent, on each side independently.
    fy0, fy1 = rng.uniform(-0.01, 0.04, 2)
    side = cut[0] if cut else None
    box_h = height
    if side in ("top", "bottom"):
        assert cut is not None
        ys = cone.keypoints[:, 1]
        share = (1.0 - ys.max() if side == "top" else ys.min()) + cut[1]
        box_h = math.ceil(height / (1.0 - share * (1.0 - fy0 - fy1)))
    my0, my1 = fy0 * box_h, fy1 * box_h
    scale = (box_h - my0 - my1) / (y1 - y0)
    box_w = (x1 - x0) * scale * rng.uniform(0.96, 1.04)
    mx0, mx1 = rng.uniform(-0.01, 0.05, 2) * box_w
    width = max(8, round(box_w + mx0 + mx1))
    sx = (width - mx0 - mx1) / (x1 - x0)
    affine = np.array([[sx, 0.0, mx0 - x0 * sx], [0.0, scale, my0 - y0 * scale]]) @ np.vstack(
        [np.hstack([lin, [[0.0], [0.0]]]), [0.0, 0.0, 1.0]]
    )
    if cut is None:
        return affine, width, height, None
    if side == "top":
        affine[1, 2] -= box_h - height
    elif side in ("left", "right"):
        drop = min(round(cut[1] * width), width - 8)
        if drop < 1:
            return affine, width, height, None
        if side == "left":
            affine[0, 2] -= drop
        width -= drop
    return affine, width, height, side


def neighbour_fit(affine: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The 2x3 affine of a second cone a little behind the crop's cone, beside it and partly in
    the box: smaller (farther), its base higher, its axis beside the first cone's body."""
    k = rng.uniform(0.55, 0.95)
    dx = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 0.5)
    dy = rng.uniform(0.03, 0.2)
    return affine @ np.array([[k, 0.0, dx], [0.0, k, dy], [0.0, 0.0, 1.0]])


def to_crop(affine: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ affine[:, :2].T + affine[:, 2]

"""Synthetic stereo frames of a track, rendered from 3D geometry, with exact ground truth.

A scene is a stretch of Formula Student track seen from a stereo camera (`conedata.calib`'s
`StereoCamera`, default `ZED2_HD`: 1280x720, fx = fy = 530, baseline 0.12 m) mounted 0.9-1.2 m
above the ground, pitched 0-2 degrees down: blue cones on the left edge, yellow on the right, small
orange cones before the start line and two large orange cones each side of it (in 60 % of the
frames), and in half the frames another section of the track beside this one. Cones are kept from
3 to 25 m range and within +-40 degrees of bearing, plus those further out that are still in the
frame (out to its edge at +-50 degrees), some cut by the border.

Cone geometry (Formula Student rules, FSAE DD.1.3.2 / FS DS 1.3): small cones 228 x 228 x 325 mm,
large orange 285 x 285 x 505 mm; a square base plate turned at random on the ground, a round
body (a truncated cone) on it. The heights come from `conedata.schema`: the plate's top (the base
keypoints) and the stripe edges at SMALL_CONE_HEIGHTS / LARGE_CONE_HEIGHTS (+ the large cone's
LARGE_CONE_UPPER_STRIPE) times the cone height. Those fractions are the median labelled keypoint
heights of a public evaluator's ~88k small / ~4.8k large real cones (small 0.178 / 0.451 / 0.703;
large stripes 0.266 / 0.428 and 0.581 / 0.742; the large base 0.13 is scaled from the small plate).
The body radius follows the FS simulator's small cone (77 mm at 3.5 cm tapering to 27 mm at 30 cm on
a 31 cm body), scaled to 325 mm: 73.2 mm at the plate top, 25.1 mm at the top; the large cone's is
1.25x that (the plates' ratio; our inference, no measured large cone was found).

Keypoints are exact per view: the stripe corners and base points are where the body's silhouette
seen from THAT view's optical centre (the two generators whose tangent planes hold the centre)
meets the stripe edges / the plate top, projected with `StereoCamera.project`. The body is drawn as
flat-shaded planar facets between generators that include those silhouette generators, so each
keypoint is a polygon vertex on the drawn colour edge. Polygons are filled at 4x with sub-pixel
vertices and area-averaged down, one cone at a time in painter's order (far to near), so
occlusion is real; a keypoint inside a nearer cone's drawn silhouette gets visibility 1, one
outside the frame 0. A view's box is the tight box (to 1/4 px) of the cone's visible pixels.

The ground is world-fixed texture (asphalt on the track, grass beside it, with a 1 cm grain) warped
into each view through the ground-plane homography, with cast shadows, so both views see the same
ground; far away it fades into haze, and above the horizon there is a treeline and sky (at
infinity: the same in both views). Then a little optical blur, per-view gain, Gaussian sensor
noise, and JPEG on writing.

Detector boxes (YOLO txt of the left frames, `detector_boxes`): each edge moves by Gaussian
noise of 2.5 % of the box's size; a cone is missed with probability 2 % out to 10 m rising
linearly to 10 % at 20 m and beyond, 50 % when under 40 % of it is visible, always when its box
is under 5 px tall; false positives are Poisson with a mean of 0.3 per frame, boxes the size of a
cone on bare ground between 4 and 20 m.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from conedata.calib import ZED2_HD, StereoCamera
from conedata.schema import (
    CONE_COLORS,
    LARGE_CONE_HEIGHTS,
    LARGE_CONE_UPPER_STRIPE,
    NOT_IN_CROP,
    NUM_KEYPOINTS,
    OCCLUDED,
    SMALL_CONE_HEIGHTS,
    VISIBLE,
    ConeColor,
)

from .paint import _PAINT

SUPERSAMPLE = 4
_SHIFT = 8  # fractional bits of the vertices handed to cv2.fillPoly
_FACETS = 16  # flat facets across the visible part of a body (its silhouette lines are two of their edges)
NOISE_SIGMA = 2.4  # grey levels: adding one half and subtracting another gives sd 0.83x, 2.0
_NOISE_MARGIN = 64
MIN_RANGE, MAX_RANGE, MAX_BEARING = 3.0, 25.0, math.radians(40.0)
START_P = 0.6  # the share of frames that show the start line
NEIGHBOUR_P = 0.5  # the share that show another section of the track beside this one
BORDER_P = 0.6  # the share with a cone astride a side border of the frame

# Detector model (see the module docstring).
BOX_JITTER = 0.025
MISS_NEAR, MISS_FAR, MISS_NEAR_M, MISS_FAR_M = 0.02, 0.10, 10.0, 20.0
MISS_OCCLUDED, OCCLUDED_SHARE = 0.5, 0.4
MIN_BOX_PX = 5.0
FALSE_POSITIVES = 0.3


@dataclass(frozen=True)
class ConeShape:
    """A cone's dimensions in metres (the body radius is linear from r0 at `plate` to rt at top)."""

    height: float
    half_base: float
    plate: float  # the plate's top: the base keypoints' height
    r0: float
    rt: float
    stripes: tuple[tuple[float, float], ...]  # (bottom, top); the first holds the keypoints

    def radius(self, h: float) -> float:
        return self.r0 + (self.rt - self.r0) * (h - self.plate) / (self.height - self.plate)

    @property
    def slope(self) -> float:
        """k: how fast the radius shrinks per metre up (the surface normal is (cos, sin, k))."""
        return (self.r0 - self.rt) / (self.height - self.plate)

    @property
    def apex(self) -> float:
        """The height where the body's lines meet (above the top)."""
        return self.plate + self.r0 / self.slope


def _sim_radius(h: float) -> float:
    """The FS simulator's small cone body radius (m) at height h (m) of its 0.31 m body."""
    return 0.077 - 0.050 * (h - 0.035) / 0.265


# The measured heights are fractions of the cone's image BOX, whose bottom is the plate's near
# corner: in the image it sits below the plate's bottom under the body's silhouette by about this
# share of the cone's height (the plate reaches towards the camera). Fitted so the FS simulator's
# small cone (plate 3.5 cm, stripe 12.8-21.1 cm of 31 cm: 0.113 / 0.413 / 0.681) reproduces the
# evaluator's medians 0.178 / 0.451 / 0.703 (each of the three points gives 0.065-0.079).
BOX_DROP_SMALL = 0.074


def _on_cone(fraction: float, drop: float) -> float:
    """A fraction of the box height (from its bottom) -> a fraction of the cone's height."""
    return fraction * (1.0 + drop) - drop


def _shape(large: bool) -> ConeShape:
    height = 0.505 if large else 0.325
    # The large cone's plate reaches out 285/228 as far, on a body 505/325 as tall.
    drop = BOX_DROP_SMALL * (0.1425 / 0.114) * (0.325 / 0.505) if large else BOX_DROP_SMALL
    base, lo, hi = (
        _on_cone(f, drop) for f in (LARGE_CONE_HEIGHTS if large else SMALL_CONE_HEIGHTS)
    )
    plate = base * height
    scale = 1.25 if large else 1.0
    # The simulator's profile at the same fraction of its body's height.
    r0 = scale * _sim_radius(base * 0.31)
    rt = scale * _sim_radius(0.31)
    stripes = [(lo * height, hi * height)]
    if large:
        up_lo, up_hi = (_on_cone(f, drop) for f in LARGE_CONE_UPPER_STRIPE)
        stripes.append((up_lo * height, up_hi * height))
    return ConeShape(height, 0.1425 if large else 0.114, plate, r0, rt, tuple(stripes))


SMALL_CONE, LARGE_CONE = _shape(False), _shape(True)


def cone_shape(color: str) -> ConeShape:
    return LARGE_CONE if color == "large_orange_cone" else SMALL_CONE


# ---- ground truth on disk --------------------------------------------------------------------


class ViewTruth(BaseModel):
    """A cone in one view: the tight box of its visible pixels (None: not visible in this view),
    the six keypoints (full-frame continuous pixels, exact projections) and their visibility
    (2 visible, 1 hidden by a nearer cone, 0 outside the frame)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    box: tuple[float, float, float, float] | None
    keypoints: list[tuple[float, float]] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    visibility: list[int] = Field(min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS)
    truncated: bool = False  # the frame's border cuts the cone
    visible_share: float = 1.0  # of its silhouette not hidden by nearer cones


class ConeTruth(BaseModel):
    """A cone: `position` is the centre of its base on the ground in the paper's body frame of
    the left camera (x forward = depth, y left, z up; m). `detection` is its line in
    boxes/<frame>.txt (None: the detector missed it)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    id: int
    color: ConeColor
    position: tuple[float, float, float]
    left: ViewTruth
    right: ViewTruth
    detection: int | None = None


class FrameTruth(BaseModel):
    """One line of truth.jsonl."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    frame: str
    cones: list[ConeTruth]


def read_truth(path: str | Path) -> list[FrameTruth]:
    """The frames of a truth.jsonl; ValueError (one line) naming the first bad line."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read {p}: {e}") from None
    frames = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            frames.append(FrameTruth.model_validate_json(line))
        except ValidationError as e:
            err = e.errors()[0]
            where = ".".join(str(x) for x in err["loc"])
            raise ValueError(f"{p.name} line {n}: {where}: {err['msg']}") from None
    return frames


# ---- the scene -------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlacedCone:
    """A cone on the ground: world position (X forward, Y left, m) and the plate's yaw."""

    id: int
    color: str
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Scene:
    """What both views of a frame share: the camera's pose, the cones, light and ground."""

    cones: tuple[PlacedCone, ...]
    axes: np.ndarray  # 3x3: the left camera's body axes (columns) in world coordinates
    centre: np.ndarray  # the left camera's centre in the world (the ground is z = 0)
    sun: np.ndarray  # unit vector towards the sun
    ambient: float
    exposure: float
    track: np.ndarray  # (N, 2) world centre line
    track_width: float
    neighbour: tuple[np.ndarray, float] | None  # another section's centre line and width
    asphalt: float  # grey level
    grass: tuple[float, float, float]
    sky: tuple[tuple[float, float, float], tuple[float, float, float]]  # horizon, zenith RGB
    trees: tuple[float, float, float]
    paint: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # BGR per cone

    def to_body(self, world: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> the left camera's body frame."""
        return (np.asarray(world, np.float64) - self.centre) @ self.axes

    def view_centre(self, camera: StereoCamera, view: str) -> np.ndarray:
        return self.centre + self.axes @ camera.centre(view)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _centre_line(rng: np.random.Generator) -> np.ndarray:
    """A track centre line from 6 m behind the camera to 45 m ahead, 0.25 m steps."""
    step = 0.25
    s = np.arange(-6.0, 45.0, step)
    k0 = rng.uniform(-1 / 12, 1 / 12) if rng.random() < 0.7 else rng.uniform(-0.01, 0.01)
    k1 = rng.uniform(-1 / 12, 1 / 12)
    s_turn = rng.uniform(5, 30)
    kappa = np.where(s < s_turn, k0, k1)
    kappa = np.convolve(kappa, np.ones(16) / 16, mode="same")  # no kinks
    heading = np.cumsum(kappa) * step
    heading -= heading[np.searchsorted(s, 0.0)]
    heading += rng.uniform(-0.08, 0.08)  # the car is not quite aligned with the track
    xy = np.stack([np.cumsum(np.cos(heading)), np.cumsum(np.sin(heading))], axis=1) * step
    xy -= xy[np.searchsorted(s, 0.0)]
    xy[:, 1] += rng.uniform(-0.6, 0.6)  # nor on its centre line
    return xy


def make_scene(rng: np.random.Generator, camera: StereoCamera = ZED2_HD) -> Scene:
    """A random stretch of track, the camera's pose on it, light and ground."""
    height = rng.uniform(0.9, 1.2)
    axes = _rot_y(math.radians(rng.uniform(0.0, 2.0))) @ _rot_x(
        math.radians(rng.uniform(-0.5, 0.5))
    )
    centre = np.array([0.0, 0.0, height])
    line = _centre_line(rng)
    width = rng.uniform(3.0, 4.0)
    d = np.gradient(line, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    seg -= seg[np.argmin(np.linalg.norm(line, axis=1))]
    start = rng.uniform(5.0, 20.0) if rng.random() < START_P else None

    def at(s: float, side: float, offset: float = 0.0) -> tuple[float, float]:
        """A cone `side` half-widths (+ `offset` m) left of the centre line at arc length s."""
        i = int(np.clip(np.searchsorted(seg, s), 0, len(seg) - 1))
        lateral = side * width / 2 + offset
        p = line[i] + lateral * normal[i] + rng.normal(0.0, 0.04, 2)
        return float(p[0]), float(p[1])

    placed: list[tuple[str, float, float]] = []
    for side, color in ((1.0, "blue_cone"), (-1.0, "yellow_cone")):
        s = rng.uniform(-4.0, 0.0)
        while s < 40.0:
            kind = color
            if start is not None and start - 10.0 <= s < start - 0.8:
                kind = "orange_cone"  # the start area
            if start is None or abs(s - start) >= 0.8:
                placed.append((kind, *at(s, side)))
            s += rng.uniform(3.0, 5.0)
        if start is not None:
            for ds in (-0.35, 0.35):
                placed.append(("large_orange_cone", *at(start + ds, side * 1.15)))
    neighbour = None
    if rng.random() < NEIGHBOUR_P:
        # A section of the track coming back beside this one (autocross tracks wind): its
        # near edge has this side's colour (it runs the other way), its far edge the other.
        side = float(rng.choice([-1.0, 1.0]))
        gap, width2 = rng.uniform(2.0, 3.5), rng.uniform(3.0, 4.0)
        near, far = ("blue_cone", "yellow_cone") if side > 0 else ("yellow_cone", "blue_cone")
        for offset, kind in ((gap, near), (gap + width2, far)):
            s = rng.uniform(-4.0, 0.0)
            while s < 40.0:
                placed.append((kind, *at(s, side, side * offset)))
                s += rng.uniform(3.0, 5.0)
        neighbour = line + normal * side * (width / 2 + gap + width2 / 2), float(width2)
    if rng.random() < BORDER_P:
        # An edge cone astride a side of the frame (the camera has no yaw: body and world
        # bearings agree): blue on the left, yellow on the right.
        side = float(rng.choice([-1.0, 1.0]))
        r = rng.uniform(MIN_RANGE + 0.2, 9.0)
        edge = math.atan((camera.cx if side > 0 else camera.width - camera.cx) / camera.fx)
        bearing = edge + rng.uniform(-0.8, 0.8) * SMALL_CONE.half_base / r
        x, y = r * math.cos(bearing), side * r * math.sin(bearing)
        if all(math.hypot(x - px, y - py) > 0.5 for _, px, py in placed):
            placed.append(("blue_cone" if side > 0 else "yellow_cone", x, y))
    cones: list[PlacedCone] = []
    for color, x, y in placed:
        rng_yaw = float(rng.uniform(0, math.pi / 2))
        cones.append(PlacedCone(len(cones), color, x, y, rng_yaw))
    sun_az, sun_el = rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(25, 65))
    sun = np.array(
        [math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)]
    )
    g = rng.uniform(90, 130)
    grass = (float(g * rng.uniform(0.55, 0.8)), float(g), float(g * rng.uniform(0.35, 0.55)))
    hr, hg, hb = (float(v) for v in rng.uniform(175, 215, 3))
    zenith = (
        float(rng.uniform(90, 130)),
        float(rng.uniform(130, 160)),
        float(rng.uniform(190, 230)),
    )
    scene = Scene(
        cones=(),
        axes=axes,
        centre=centre,
        sun=sun,
        ambient=float(rng.uniform(0.55, 0.7)),
        exposure=float(rng.uniform(0.8, 1.1)),
        track=line,
        track_width=width,
        neighbour=neighbour,
        asphalt=float(rng.uniform(70, 120)),
        grass=grass,
        sky=((hr, hg, hb), zenith),
        trees=(float(rng.uniform(35, 60)), float(rng.uniform(55, 85)), float(rng.uniform(30, 50))),
    )
    kept = [c for c in cones if _keep(scene, camera, c)]
    paint = {}
    for c in kept:
        body, stripe = _PAINT[c.color]
        paint[c.id] = (  # BGR, as the frames are drawn
            np.array(body[::-1], np.float64) * rng.uniform(0.93, 1.07, 3),
            np.array(stripe[::-1], np.float64) * rng.uniform(0.95, 1.05, 3),
        )
    return replace(scene, cones=tuple(kept), paint=paint)


def _keep(scene: Scene, camera: StereoCamera, cone: PlacedCone) -> bool:
    """In range and within MAX_BEARING, or further out but still (partly) in either frame: the
    track's edge cones out to the border, some cut by it."""
    b = scene.to_body(np.array([[cone.x, cone.y, 0.0]]))[0]
    if not MIN_RANGE <= math.hypot(b[0], b[1]) <= MAX_RANGE or b[0] <= 0.5:
        return False
    bearing = abs(math.atan2(b[1], b[0]))
    if bearing <= MAX_BEARING:
        return True
    if bearing > math.radians(70.0):
        return False
    shape = cone_shape(cone.color)
    for view in ("left", "right"):
        pts = camera.project_view(scene.to_body(_plate_corners(cone, shape)), view)
        if pts[:, 0].max() > 0 and pts[:, 0].min() < camera.width:
            return True
    return False


# ---- one cone seen from one centre -----------------------------------------------------------


def _plate_corners(cone: PlacedCone, shape: ConeShape) -> np.ndarray:
    """The plate's 8 corners: bottom 0-3 then top 4-7, counter-clockwise seen from above."""
    ang = cone.yaw + math.pi / 4 + np.arange(4) * math.pi / 2
    r = shape.half_base * math.sqrt(2)
    xy = np.stack([cone.x + r * np.cos(ang), cone.y + r * np.sin(ang)], axis=1)
    return np.concatenate([np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, shape.plate)]])


def silhouette_angles(
    cone: PlacedCone, shape: ConeShape, centre: np.ndarray
) -> tuple[float, float]:
    """The azimuths (about the cone's axis, world) of the two body generators whose tangent
    planes pass through `centre`: the body's silhouette lines seen from there."""
    dx, dy = centre[0] - cone.x, centre[1] - cone.y
    rho = math.hypot(dx, dy)
    beta = math.atan2(dy, dx)
    # Tangent plane along generator theta: (C - apex) . (cos, sin, k) = 0.
    c = shape.slope * (shape.apex - centre[2]) / rho
    a = math.acos(max(-1.0, min(1.0, c)))
    return beta - a, beta + a


def surface_point(cone: PlacedCone, shape: ConeShape, theta: float, h: float) -> np.ndarray:
    r = shape.radius(h)
    return np.array([cone.x + r * math.cos(theta), cone.y + r * math.sin(theta), h])


def keypoints_3d(
    cone: PlacedCone,
    shape: ConeShape,
    centre: np.ndarray,
    image_x: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """The six keypoints (world, (6, 3)) as seen from `centre`; `image_x` tells which silhouette
    line is on the image's left."""
    t1, t2 = silhouette_angles(cone, shape, centre)
    lo, hi = shape.stripes[0]
    a = np.array([surface_point(cone, shape, t1, h) for h in (shape.plate, lo, hi)])
    b = np.array([surface_point(cone, shape, t2, h) for h in (shape.plate, lo, hi)])
    if image_x(a[:1])[0] > image_x(b[:1])[0]:
        a, b = b, a
    return np.concatenate([a, b[::-1]])


def _shade(scene: Scene, normals: np.ndarray) -> np.ndarray:
    """Brightness of surfaces with these normals ((N, 3), any length): sky light and sun."""
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    sun = np.maximum(0.0, n @ scene.sun)
    sky = 0.5 * (1.0 + n[..., 2])
    return scene.ambient * (0.9 + 0.3 * sky) + (1.0 - scene.ambient) * 0.9 * sun


_UP = np.array([[0.0, 0.0, 1.0]])


def _cone_polygons(
    scene: Scene, cone: PlacedCone, centre: np.ndarray
) -> tuple[np.ndarray, list[tuple[int, int, list[float]]]]:
    """All vertices (world, (M, 3)) and the polygons as (start, count, BGR) in drawing order:
    plate sides, plate top, body facets, stripe facets, the top; only the faces that look
    towards `centre`."""
    shape = cone_shape(cone.color)
    body, stripe = scene.paint[cone.id]
    plate = body * 0.78
    parts: list[np.ndarray] = []
    polys: list[tuple[int, int, list[float]]] = []
    at = 0

    def add(pts: np.ndarray, colours: np.ndarray) -> None:
        """pts (P, n, 3): P polygons of n vertices; colours (P, 3)."""
        nonlocal at
        parts.append(pts.reshape(-1, 3))
        n = pts.shape[1]
        polys.extend(
            zip(range(at, at + n * len(pts), n), [n] * len(pts), colours.tolist(), strict=True)
        )
        at += len(pts) * n

    corners = _plate_corners(cone, shape)
    j = np.arange(4)
    k = (j + 1) % 4
    mid = (corners[j] + corners[k]) / 2
    out = np.c_[mid[:, 0] - cone.x, mid[:, 1] - cone.y, np.zeros(4)]
    facing = np.einsum("ij,ij->i", out, centre - mid) > 0
    quads = np.stack([corners[j], corners[k], corners[k + 4], corners[j + 4]], axis=1)[facing]
    add(quads, plate * _shade(scene, out[facing])[:, None])
    add(corners[None, 4:], plate * _shade(scene, _UP)[:, None])
    t1, t2 = silhouette_angles(cone, shape, centre)
    thetas = np.linspace(t1, t2, _FACETS + 1)
    cos, sin = np.cos(thetas), np.sin(thetas)
    mids = 0.5 * (thetas[1:] + thetas[:-1])
    normals = np.c_[np.cos(mids), np.sin(mids), np.full(_FACETS, shape.slope)]
    shade = _shade(scene, normals)[:, None]

    def ring(h: float) -> np.ndarray:
        r = shape.radius(h)
        return np.stack([cone.x + r * cos, cone.y + r * sin, np.full_like(cos, h)], axis=1)

    def band(lo: float, hi: float) -> np.ndarray:
        b, t = ring(lo), ring(hi)
        return np.stack([b[:-1], b[1:], t[1:], t[:-1]], axis=1)

    add(band(shape.plate, shape.height), body * shade)
    for lo, hi in shape.stripes:
        # Retro-reflective tape: brighter and flatter than the paint around it.
        add(band(lo, hi), stripe * (0.8 + 0.3 * shade))
    ang = np.linspace(0, 2 * math.pi, 25)[:-1]
    cap = np.stack(
        [
            cone.x + shape.rt * np.cos(ang),
            cone.y + shape.rt * np.sin(ang),
            np.full(24, shape.height),
        ],
        axis=1,
    )
    add(cap[None], body * _shade(scene, _UP)[:, None])
    return np.concatenate(parts), polys


# ---- rendering -------------------------------------------------------------------------------


@dataclass
class ConeView:
    """One cone in one view, as drawn."""

    keypoints3d: np.ndarray  # (6, 3) world
    keypoints: np.ndarray  # (6, 2) pixels
    visibility: list[int]
    box: tuple[float, float, float, float] | None
    truncated: bool
    visible_share: float
    roi: tuple[int, int, int, int] | None = None  # x0, y0, x1, y1 of the mask
    mask: np.ndarray | None = None  # SUPERSAMPLE x the roi, bool


@dataclass
class StereoFrame:
    """A rendered pair (BGR uint8), its scene and each kept cone's views."""

    left: np.ndarray
    right: np.ndarray
    scene: Scene
    views: dict[int, dict[str, ConeView]]

    def truth(self, name: str, detections: dict[int, int] | None = None) -> FrameTruth:
        """The frame's truth record; cones visible in neither view are left out."""
        cones = []
        for cone in self.scene.cones:
            v = self.views[cone.id]
            if v["left"].box is None and v["right"].box is None:
                continue
            pos = self.scene.to_body(np.array([[cone.x, cone.y, 0.0]]))[0]
            views = {
                side: ViewTruth(
                    box=v[side].box,
                    keypoints=[(float(x), float(y)) for x, y in v[side].keypoints],
                    visibility=v[side].visibility,
                    truncated=v[side].truncated,
                    visible_share=round(v[side].visible_share, 4),
                )
                for side in ("left", "right")
            }
            cones.append(
                ConeTruth(
                    id=cone.id,
                    color=cone.color,  # type: ignore[arg-type]
                    position=(float(pos[0]), float(pos[1]), float(pos[2])),
                    left=views["left"],
                    right=views["right"],
                    detection=None if detections is None else detections.get(cone.id),
                )
            )
        return FrameTruth(frame=name, cones=cones)


def _blur_tiled(img: np.ndarray, sigma: float) -> np.ndarray:
    """A Gaussian blur of a tile that stays seamless (OpenCV's blur has no wrap border)."""
    pad = int(4 * sigma) + 1
    big = cv2.GaussianBlur(np.pad(img, pad, mode="wrap"), (0, 0), sigma)
    return np.ascontiguousarray(big[pad:-pad, pad:-pad])


def _lowfreq(
    rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]
) -> np.ndarray:
    """Smooth noise in about [-1, 1] with `cells` blobs along each axis."""
    grid = rng.uniform(-1.0, 1.0, cells).astype(np.float32)
    return cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


_X0, _Y0, _RES, _N = -2.0, 40.0, 0.2, 400  # the colour map: 80 x 80 m at 20 cm
_GRAIN_RES, _GRAIN_N = 0.01, 512  # the grain: a 5.12 m tile at 1 cm


@dataclass(frozen=True)
class _Frame:
    """What both views of a frame share: textures, sky and the per-pixel ray geometry (the
    views differ only by a sideways shift, so a pixel's ray meets the ground at the same
    distance in both)."""

    colour: np.ndarray  # (n, n, 3) float32 BGR ground colour map
    grain: np.ndarray  # (g, g, 2) float32: the fine grain and its blurred copy, tiled
    to_grain: np.ndarray  # 2x3: world (X, Y, 1) -> grain pixel
    top: int  # first row with any ground
    full: int  # first row with only ground
    weight: np.ndarray  # rows top..H: the grain's near share, the light left after haze
    haze: np.ndarray  # rows top..H, (., W, 1): the haze colour times its share
    sky: np.ndarray  # rows 0..full: sky and treeline (BGR float32)
    seen: np.ndarray  # rows top..full: ground seen (bool, (., W, 1))


@functools.cache
def _grain_tile() -> np.ndarray:
    """The ground's grain (1 cm, with 6 cm blotches) and its blurred copy for far ground: one
    seamless tile per process, each frame reading it at another offset."""
    rng = np.random.default_rng(2929)
    g = _GRAIN_N
    grain = _blur_tiled(rng.standard_normal((g, g), dtype=np.float32), 0.7)
    grain += 0.5 * _blur_tiled(rng.standard_normal((g, g), dtype=np.float32), 6.0) * 6.0
    grain /= grain.std()
    far = _blur_tiled(grain, 3.0)
    far /= max(float(far.std()), 1e-6) * 2.0
    return np.dstack([grain, far]).astype(np.float32)


@functools.cache
def _noise_bank(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian sensor noise (sigma NOISE_SIGMA) as its positive and negative parts in uint8,
    a margin larger than a frame: each view adds a window at a random offset (saturating uint8
    adds are several times cheaper than drawing float noise per frame)."""
    rng = np.random.default_rng(2930)
    n = rng.standard_normal((height + _NOISE_MARGIN, width + _NOISE_MARGIN, 3), dtype=np.float32)
    n *= NOISE_SIGMA
    return (
        np.clip(np.round(n), 0, 255).astype(np.uint8),
        np.clip(np.round(-n), 0, 255).astype(np.uint8),
    )


def _frame_textures(scene: Scene, camera: StereoCamera, rng: np.random.Generator) -> _Frame:
    n = _N
    track = np.zeros((n, n), np.uint8)
    lines = [(scene.track, scene.track_width)] + ([scene.neighbour] if scene.neighbour else [])
    for line, width in lines:
        # World (X, Y) -> colour-map pixel centre (col = (Y0 - Y)/res - .5, row = (X - X0)/res - .5).
        pts = np.stack([(_Y0 - line[:, 1]) / _RES, (line[:, 0] - _X0) / _RES], axis=1) - 0.5
        thick = int(round((width + 1.5) / _RES))
        cv2.polylines(
            track, [np.round(pts * 16).astype(np.int32)], False, 255, thick, cv2.LINE_AA, 4
        )
    t = cv2.GaussianBlur(track.astype(np.float32) / 255.0, (0, 0), 1.5)[..., None]
    asphalt = np.float32(scene.asphalt) * np.array([1.04, 1.0, 1.0], np.float32)  # BGR
    asphalt = asphalt * (1.0 + 0.07 * _lowfreq(rng, (n, n), (20, 20)))[..., None]
    grass = np.array(scene.grass[::-1], np.float32)
    grass = grass * (1.0 + 0.18 * _lowfreq(rng, (n, n), (40, 40)))[..., None]
    colour = (asphalt * t + grass * (1.0 - t)).astype(np.float32)
    grains = _grain_tile()
    shift = rng.uniform(0, _GRAIN_N, 2)  # a different patch of the tile each frame

    # Per pixel (at 1/4 resolution: it only weighs textures and haze): the ray's world z, for
    # the body ray (1, -u, -v) through the pixel centre, and the ground's distance along it.
    w, h = camera.width, camera.height
    m = scene.axes.astype(np.float32)

    def rays(step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = (np.arange(0, w, step, dtype=np.float32) + step / 2 - camera.cx) / camera.fx
        v = (np.arange(0, h, step, dtype=np.float32) + step / 2 - camera.cy) / camera.fy
        dz = m[2, 0] - m[2, 1] * u[None, :] - m[2, 2] * v[:, None]
        return dz, np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2), u

    dz_full = (
        m[2, 0]
        - m[2, 1] * ((np.array([0.5, w - 0.5], np.float32) - camera.cx) / camera.fx)[None, :]
        - m[2, 2] * ((np.arange(h, dtype=np.float32) + 0.5 - camera.cy) / camera.fy)[:, None]
    )
    below = dz_full < -1e-4  # the extreme columns bound every row (dz is linear in u)
    top = int(np.argmax(below.any(axis=1))) if below.any() else h
    full = int(np.argmax(below.all(axis=1))) if below.all(axis=1).any() else h
    dz, norm, _ = rays(4)
    finite = dz < -1e-4
    d = np.where(finite, -np.float32(scene.centre[2]) / np.minimum(dz, -1e-4) * norm, 0.0)
    # The fine grain would alias beyond ~8 m: its blurred copy takes over by 12 m.
    near = np.clip((12.0 - d) / 6.0, 0.0, 1.0)
    haze = np.where(finite, 1.0 - np.exp(-d / 220.0), 1.0)
    low = np.dstack([near, 1.0 - haze]).astype(np.float32)
    weight = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)[top:]
    haze_rgb = np.array(scene.sky[0][::-1], np.float32) * 0.92
    hazed = cv2.resize(
        (haze[..., None] * haze_rgb).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR
    )[top:]

    # Sky and a treeline at infinity, for the rows that show any: the sky's colour by row (the
    # roll is too small to matter for a gradient), the treeline by the ray's elevation.
    horizon, zenith = (np.array(c[::-1], np.float32) for c in scene.sky)
    rows_v = (np.arange(full, dtype=np.float32) + 0.5 - camera.cy) / camera.fy
    e_row = np.clip(np.arcsin(np.clip(m[2, 0] - m[2, 2] * rows_v, -1, 1)) / 0.6, 0.0, 1.0)
    sky = np.repeat(
        (horizon * (1.0 - e_row[:, None]) + zenith * e_row[:, None])[:, None, :], w, axis=1
    )
    u = (np.arange(w, dtype=np.float32) + 0.5 - camera.cx) / camera.fx
    az = np.arctan(-u)
    prof = np.interp(az, np.linspace(-1.0, 1.0, 90), rng.uniform(0.006, 0.04, 90))
    prof = np.convolve(prof, np.ones(9) / 9, mode="same").astype(np.float32)
    dz_rows = m[2, 0] - m[2, 1] * u[None, :] - m[2, 2] * rows_v[:, None]
    band = np.flatnonzero((dz_rows < 0.05).any(axis=1))
    if len(band):
        r0 = int(band[0])
        el = np.arcsin(
            np.clip(dz_rows[r0:] / np.sqrt(1.0 + u[None, :] ** 2 + rows_v[r0:, None] ** 2), -1, 1)
        )
        trees = (
            np.array(scene.trees[::-1], np.float32)
            * (1.0 + 0.25 * _lowfreq(rng, el.shape, (8, 160)))[..., None]
        )
        a = np.clip((prof[None, :] - el) * camera.fy, 0.0, 1.0)[..., None]  # a 1 px soft edge
        sky[r0:] = sky[r0:] * (1.0 - a) + trees * a
    seen = (dz_rows[top:] < -1e-4)[..., None]
    to_grain = _TO_GRAIN + np.c_[np.zeros((2, 2)), shift]
    return _Frame(colour, grains, to_grain, top, full, weight, hazed, sky.astype(np.float32), seen)


def _ground_homography(
    scene: Scene, camera: StereoCamera, view: str, to_tex: np.ndarray, top: int
) -> np.ndarray:
    """Image (OpenCV pixel, rows from `top`) -> texture pixel, for ground points; from 4 exact
    pairs."""
    world = np.array([[4.0, -6.0, 0.0], [4.0, 6.0, 0.0], [60.0, -30.0, 0.0], [60.0, 30.0, 0.0]])
    img = camera.project_view(scene.to_body(world), view) - [0.5, 0.5 + top]
    tex = world[:, :2] @ to_tex[:, :2].T + to_tex[:, 2]
    return cv2.getPerspectiveTransform(img.astype(np.float32), tex.astype(np.float32))


# Texture pixel centres from world (X, Y, 1): col = (Y0 - Y)/res - .5, row = (X - X0)/res - .5.
_TO_COLOUR = np.array([[0.0, -1 / _RES, _Y0 / _RES - 0.5], [1 / _RES, 0.0, -_X0 / _RES - 0.5]])
_TO_GRAIN = np.array([[0.0, -1 / _GRAIN_RES, 0.0], [1 / _GRAIN_RES, 0.0, 0.0]])


def _render_ground(scene: Scene, camera: StereoCamera, view: str, fr: _Frame) -> np.ndarray:
    """The view's ground, haze and sky (BGR float32)."""
    w, h = camera.width, camera.height
    img = np.empty((h, w, 3), np.float32)
    img[: fr.top] = fr.sky[: fr.top]
    rows = h - fr.top
    if rows <= 0:
        return img
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    ground = img[fr.top :]
    hc = _ground_homography(scene, camera, view, _TO_COLOUR, fr.top)
    cv2.warpPerspective(
        fr.colour, hc, (w, rows), dst=ground, flags=flags, borderMode=cv2.BORDER_REPLICATE
    )
    hg = _ground_homography(scene, camera, view, fr.to_grain, fr.top)
    grain = cv2.warpPerspective(fr.grain, hg, (w, rows), flags=flags, borderMode=cv2.BORDER_WRAP)
    fine, far = grain[..., 0], grain[..., 1]
    mod = fine - far
    mod *= fr.weight[..., 0]
    mod += far
    mod *= 0.12
    mod += 1.0
    mod *= _shadows(scene, camera, view, fr.top)
    mod *= fr.weight[..., 1]
    ground *= mod[..., None]
    ground += fr.haze
    mix = fr.full - fr.top
    if mix > 0:
        ground[:mix] = np.where(fr.seen, ground[:mix], fr.sky[fr.top : fr.full])
    return img


def _shadows(scene: Scene, camera: StereoCamera, view: str, top: int) -> np.ndarray:
    """The ground's light (1 lit, less in the cones' cast shadows), rows from `top`."""
    mask = np.zeros((camera.height - top, camera.width), np.uint8)
    s = scene.sun
    ang = np.linspace(0, 2 * math.pi, 17)[:-1]
    for cone in scene.cones:
        shape = cone_shape(cone.color)
        pts = [_plate_corners(cone, shape)]
        for hh in (shape.plate, shape.height):
            r = shape.radius(hh)
            pts.append(
                np.stack([cone.x + r * np.cos(ang), cone.y + r * np.sin(ang), np.full(16, hh)], 1)
            )
        p = np.concatenate(pts)
        ground = p[:, :2] - p[:, 2:3] / s[2] * s[:2]  # along the sun onto z = 0
        hull = cv2.convexHull(ground.astype(np.float32))[:, 0, :].astype(np.float64)
        img = camera.project_view(scene.to_body(np.c_[hull, np.zeros(len(hull))]), view)
        pix = np.round((img - [0.5, 0.5 + top]) * 16).astype(np.int32)
        cv2.fillPoly(mask, [pix], 255, cv2.LINE_AA, 4)
    dark = (1.0 - scene.ambient) * 0.85 / 255.0
    return 1.0 - cv2.GaussianBlur(mask, (0, 0), 1.2).astype(np.float32) * np.float32(dark)


def _draw_cone(
    img: np.ndarray, scene: Scene, camera: StereoCamera, view: str, cone: PlacedCone
) -> tuple[tuple[int, int, int, int] | None, np.ndarray | None, bool]:
    """Composite one cone over `img` (BGR float32, in place); its roi and 4x silhouette mask."""
    centre = scene.view_centre(camera, view)
    world, polys = _cone_polygons(scene, cone, centre)
    px = camera.project_view(scene.to_body(world), view)
    (fx0, fy0), (fx1, fy1) = px.min(axis=0), px.max(axis=0)
    truncated = bool(fx0 < 0 or fy0 < 0 or fx1 > camera.width or fy1 > camera.height)
    x0, y0 = max(0, math.floor(fx0) - 1), max(0, math.floor(fy0) - 1)
    x1, y1 = min(camera.width, math.ceil(fx1) + 1), min(camera.height, math.ceil(fy1) + 1)
    if x1 <= x0 or y1 <= y0:
        return None, None, truncated
    ss = SUPERSAMPLE
    h4, w4 = (y1 - y0) * ss, (x1 - x0) * ss
    canvas = np.zeros((h4, w4, 3), np.float32)
    mask = np.zeros((h4, w4), np.uint8)
    # OpenCV puts integer coordinates at sub-pixel centres: corner-origin x maps to x*ss - 0.5.
    q = np.round(((px - [x0, y0]) * ss - 0.5) * (1 << _SHIFT)).astype(np.int32)
    for start, count, bgr in polys:
        # One call per polygon: a list of overlapping polygons would be filled even-odd.
        cv2.fillPoly(canvas, [q[start : start + count]], bgr, cv2.LINE_8, _SHIFT)
        cv2.fillPoly(mask, [q[start : start + count]], 255, cv2.LINE_8, _SHIFT)
    small = cv2.resize(canvas, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(mask, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
    roi = img[y0:y1, x0:x1]
    roi *= 1.0 - alpha[..., None] / 255.0
    roi += small
    return (x0, y0, x1, y1), mask > 0, truncated


def _in_mask(view: ConeView, xy: np.ndarray) -> bool:
    if view.roi is None or view.mask is None:
        return False
    x0, y0, _, _ = view.roi
    c, r = math.floor((xy[0] - x0) * SUPERSAMPLE), math.floor((xy[1] - y0) * SUPERSAMPLE)
    return 0 <= r < view.mask.shape[0] and 0 <= c < view.mask.shape[1] and bool(view.mask[r, c])


def _finish_views(order: list[int], views: dict[int, ConeView], camera: StereoCamera) -> None:
    """Visibility flags, visible share and box of each cone, given the painter's order."""
    ss = SUPERSAMPLE
    for k, i in enumerate(order):
        v = views[i]
        nearer = [views[j] for j in order[k + 1 :]]
        vis = []
        for xy in v.keypoints:
            if not (0 <= xy[0] <= camera.width and 0 <= xy[1] <= camera.height):
                vis.append(NOT_IN_CROP)
            elif any(_in_mask(n, xy) for n in nearer):
                vis.append(OCCLUDED)
            else:
                vis.append(VISIBLE)
        v.visibility = vis
        if v.roi is None or v.mask is None:
            continue
        own = v.mask.copy()
        total = int(own.sum())
        x0, y0, x1, y1 = v.roi
        for n in nearer:
            if n.roi is None or n.mask is None:
                continue
            a0, b0 = max(x0, n.roi[0]), max(y0, n.roi[1])
            a1, b1 = min(x1, n.roi[2]), min(y1, n.roi[3])
            if a1 <= a0 or b1 <= b0:
                continue
            mine = own[(b0 - y0) * ss : (b1 - y0) * ss, (a0 - x0) * ss : (a1 - x0) * ss]
            mine &= ~n.mask[
                (b0 - n.roi[1]) * ss : (b1 - n.roi[1]) * ss,
                (a0 - n.roi[0]) * ss : (a1 - n.roi[0]) * ss,
            ]
        left = int(own.sum())
        v.visible_share = left / total if total else 0.0
        if left == 0:
            continue
        rows, cols = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
        v.box = (
            x0 + cols[0] / ss,
            y0 + rows[0] / ss,
            x0 + (cols[-1] + 1) / ss,
            y0 + (rows[-1] + 1) / ss,
        )


def render_view(
    scene: Scene, camera: StereoCamera, view: str, fr: _Frame
) -> tuple[np.ndarray, dict[int, ConeView]]:
    """One view: BGR float32 before the sensor, and each cone's view."""
    img = _render_ground(scene, camera, view, fr)
    centre = scene.view_centre(camera, view)

    def image_x(world: np.ndarray) -> np.ndarray:
        return camera.project_view(scene.to_body(world), view)[:, 0]

    order = sorted(scene.cones, key=lambda c: -math.hypot(c.x - centre[0], c.y - centre[1]))
    views: dict[int, ConeView] = {}
    for cone in order:
        kp3 = keypoints_3d(cone, cone_shape(cone.color), centre, image_x)
        kp = camera.project_view(scene.to_body(kp3), view)
        roi, mask, truncated = _draw_cone(img, scene, camera, view, cone)
        views[cone.id] = ConeView(kp3, kp, [], None, truncated, 0.0, roi, mask)
    _finish_views([c.id for c in order], views, camera)
    return img, views


def _sensor(img: np.ndarray, rng: np.random.Generator, exposure: float) -> np.ndarray:
    """Gain, optics blur, Gaussian noise: BGR float32 -> uint8 (in few full-frame passes)."""
    out = cv2.convertScaleAbs(img, alpha=exposure * float(rng.uniform(0.985, 1.015)))
    out = cv2.GaussianBlur(out, (0, 0), 0.55)
    pos, neg = _noise_bank(img.shape[0], img.shape[1])
    dy, dx = (int(v) for v in rng.integers(0, _NOISE_MARGIN, 2))
    h, w = img.shape[:2]
    cv2.add(out, pos[dy : dy + h, dx : dx + w], dst=out)
    dy, dx = (int(v) for v in rng.integers(0, _NOISE_MARGIN, 2))
    cv2.subtract(out, neg[dy : dy + h, dx : dx + w], dst=out)
    return out


def render_frame(
    rng: np.random.Generator,
    camera: StereoCamera = ZED2_HD,
    *,
    clean: bool = False,
    scene: Scene | None = None,
) -> StereoFrame:
    """A random stereo frame (BGR uint8 pair) and its cones; `clean`: no blur, noise or gain."""
    if scene is None:
        scene = make_scene(rng, camera)
    fr = _frame_textures(scene, camera, rng)
    images, per_view = [], {}
    for view in ("left", "right"):
        img, views = render_view(scene, camera, view, fr)
        images.append(
            np.clip(np.round(img), 0, 255).astype(np.uint8)
            if clean
            else _sensor(img, rng, scene.exposure)
        )
        per_view[view] = views
    for views in per_view.values():
        for v in views.values():
            v.mask = None  # only needed while drawing
    joined = {
        c.id: {"left": per_view["left"][c.id], "right": per_view["right"][c.id]}
        for c in scene.cones
    }
    return StereoFrame(images[0], images[1], scene, joined)


# ---- the detector ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Detection:
    """A detector box in the left frame: the cone it found (None: a false positive)."""

    box: tuple[float, float, float, float]
    color: str
    cone: int | None


def miss_rate(distance: float) -> float:
    """The detector's miss probability at this range (m)."""
    t = min(1.0, max(0.0, (distance - MISS_NEAR_M) / (MISS_FAR_M - MISS_NEAR_M)))
    return MISS_NEAR + (MISS_FAR - MISS_NEAR) * t


def detector_boxes(
    frame: StereoFrame, rng: np.random.Generator, camera: StereoCamera = ZED2_HD
) -> list[Detection]:
    """A detector's boxes for the left frame (see the module docstring for the rates)."""
    out: list[Detection] = []
    truth_boxes = []
    for cone in frame.scene.cones:
        v = frame.views[cone.id]["left"]
        if v.box is None:
            continue
        truth_boxes.append(v.box)
        pos = frame.scene.to_body(np.array([[cone.x, cone.y, 0.0]]))[0]
        x0, y0, x1, y1 = v.box
        w, h = x1 - x0, y1 - y0
        p = miss_rate(math.hypot(pos[0], pos[1]))
        if v.visible_share < OCCLUDED_SHARE:
            p = max(p, MISS_OCCLUDED)
        if rng.random() < p or h < MIN_BOX_PX:
            continue
        j = rng.normal(0.0, BOX_JITTER, 4) * np.array([w, h, w, h])
        box = _clip((x0 + j[0], y0 + j[1], x1 + j[2], y1 + j[3]), camera)
        if box is not None:
            out.append(Detection(box, cone.color, cone.id))
    for _ in range(int(rng.poisson(FALSE_POSITIVES))):
        fp = _false_positive(frame, rng, camera, truth_boxes)
        if fp is not None:
            out.append(fp)
    return out


def _clip(
    box: tuple[float, float, float, float], camera: StereoCamera
) -> tuple[float, float, float, float] | None:
    x0, y0 = max(0.0, box[0]), max(0.0, box[1])
    x1, y1 = min(float(camera.width), box[2]), min(float(camera.height), box[3])
    return (x0, y0, x1, y1) if x1 - x0 >= 2 and y1 - y0 >= 2 else None


def _false_positive(
    frame: StereoFrame,
    rng: np.random.Generator,
    camera: StereoCamera,
    truth: list[tuple[float, float, float, float]],
) -> Detection | None:
    """A cone-sized box on bare ground 4-20 m ahead, overlapping no true cone."""
    for _ in range(10):
        d, bearing = rng.uniform(4.0, 20.0), rng.uniform(-0.6, 0.6)
        foot = np.array([[d * math.cos(bearing), d * math.sin(bearing), 0.0]])
        top = foot + [0.0, 0.0, SMALL_CONE.height]
        (u, v0), (_, v1) = (
            camera.project_view(frame.scene.to_body(p), "left")[0] for p in (foot, top)
        )
        h = v0 - v1
        box = _clip((u - 0.35 * h, v1, u + 0.35 * h, v0), camera)
        if box is None or any(
            box[0] < t[2] and t[0] < box[2] and box[1] < t[3] and t[1] < box[3] for t in truth
        ):
            continue
        return Detection(box, str(rng.choice(["blue_cone", "yellow_cone"])), None)
    return None


def yolo_text(detections: list[Detection], camera: StereoCamera = ZED2_HD) -> str:
    """The detections as YOLO txt (`class cx cy w h`, normalised; FSOCO class order)."""
    lines = []
    for d in detections:
        x0, y0, x1, y1 = d.box
        lines.append(
            f"{CONE_COLORS.index(d.color)} {(x0 + x1) / 2 / camera.width:.6f} "
            f"{(y0 + y1) / 2 / camera.height:.6f} {(x1 - x0) / camera.width:.6f} "
            f"{(y1 - y0) / camera.height:.6f}"
        )
    return "".join(line + "\n" for line in lines)


def frames(count: int, seed: int, camera: StereoCamera = ZED2_HD) -> Iterator[StereoFrame]:
    """Frame i of a seed depends only on (seed, i)."""
    for i in range(count):
        yield render_frame(np.random.default_rng([seed, 29, i]), camera)


def truth_line(truth: FrameTruth) -> str:
    return json.dumps(truth.model_dump(mode="json"), separators=(",", ":"))

"""Synthetic cone crops with exact keypoints: demo data, tests and benchmarks.

A cone is built in its own frame (units of cone height, y up from the bottom of the base
plate, x from the body axis) as polygons: the base plate (a square prism seen from a little
above), the body (a truncated cone: two straight silhouette lines, a front base arc and a
rounded top) and the stripe band(s). The keypoints are polygon vertices: the base points where
the silhouette meets the plate, the stripe corners where a stripe's edge meets the silhouette.
One affine map (roll, shear, fit into the crop) moves polygons and keypoints alike, and the
polygons are filled at 4x with sub-pixel vertices and area-averaged down, so a vertex at
continuous (x, y) lies on the colour edge in the corner-origin convention of docs/design.md.

Large orange cones (two white stripes) are labelled on their LOWER stripe: points 1/4 are the
lower stripe's bottom corners and 2/3 its top corners.

Truncated crops (a few percent) cut the cone at the left, right or bottom edge, as a detector
box at the image border does. Points cut off keep their true position outside the crop and
get visibility 0 (COCO's "not in crop"), so augmentations that shift the crop can still use
them and every point with visibility > 0 lies inside [0, W] x [0, H].
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Generator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Protocol

import cv2
import numpy as np
from tqdm import tqdm

from conedata.layout import annotation_key, image_key
from conedata.schema import (
    LARGE_CONE_HEIGHTS,
    LARGE_CONE_UPPER_STRIPE,
    NOT_IN_CROP,
    REJECT_REASONS,
    SMALL_CONE_HEIGHTS,
    VISIBLE,
    Annotation,
)
from conedata.storage import PreconditionFailed

MIN_SIZE, MAX_SIZE = 20, 300  # crop height in pixels, log-uniform between
SUPERSAMPLE = 4  # 4x4 sub-pixels per pixel: edges land within 1/8 px of the vertex
_SHIFT = 8  # fractional bits of the vertex coordinates handed to cv2.fillPoly
_ARC_STEPS = 12

# Colour weights of FSOCO-like data: track sides are blue/yellow, orange marks start/finish.
COLOR_WEIGHTS = {
    "blue_cone": 0.34,
    "yellow_cone": 0.34,
    "orange_cone": 0.18,
    "large_orange_cone": 0.14,
}
# RGB of body and stripe under neutral light, before per-cone jitter.
_PAINT = {
    "blue_cone": ((18, 62, 168), (236, 236, 232)),
    "yellow_cone": ((238, 196, 22), (32, 32, 34)),
    "orange_cone": ((246, 100, 22), (236, 236, 232)),
    "large_orange_cone": ((246, 100, 22), (236, 236, 232)),
}
_PLATE_SIDE, _PLATE_TOP = (28, 28, 30), (48, 48, 50)
# Layers of the coverage image, drawn in this order (later ones hide earlier ones).
LAYERS = ("plate_side", "plate_top", "body", "stripe")

# What shows above a horizon near the top of a crop: overcast sky, trees, a grey building.
_FAR = ((175, 185, 195), (140, 165, 200), (50, 75, 45), (95, 100, 100))

TRUNCATE_P = 0.06
JPEG_P = 0.8
LABELED_SHARE, REJECTED_SHARE = 0.5, 0.05


@dataclass(frozen=True)
class SynthCrop:
    """One encoded crop with its ground truth."""

    name: str
    data: bytes
    width: int
    height: int
    keypoints: list[tuple[float, float]]
    visibility: list[int]
    color: str
    source: str


@dataclass(frozen=True)
class Rendered:
    """A rendered crop before encoding: BGR pixels, ground truth and the flat palette (RGB)."""

    image: np.ndarray
    keypoints: list[tuple[float, float]]
    visibility: list[int]
    color: str
    palette: dict[str, tuple[int, int, int]] = field(default_factory=dict)


class PutStore(Protocol):
    """The part of conedata.storage.Store that write_demo_store needs."""

    def put(
        self, key: str, data: bytes, *, if_match: str | None = None, if_none_match: bool = False
    ) -> str: ...


@dataclass(frozen=True)
class _Scene:
    """What crops of one camera frame share: ground, light, exposure."""

    ground: str
    light: float
    exposure: float
    tint: tuple[float, ...]


def _scene(rng: np.random.Generator) -> _Scene:
    ground = str(rng.choice(["asphalt", "grass", "noise"], p=[0.55, 0.33, 0.12]))
    tint = tuple(float(t) for t in rng.uniform(0.92, 1.08, 3))
    return _Scene(ground, float(rng.uniform(-1.0, 1.0)), float(rng.uniform(0.65, 1.15)), tint)


def _parabola(x0: float, x1: float, y: float, bulge: float) -> np.ndarray:
    """Points from (x0, y) to (x1, y) along a parabola that sags by `bulge` in the middle."""
    t = np.linspace(0.0, 1.0, _ARC_STEPS + 1)
    # A parabola, not an ellipse: it meets the silhouette at an angle, so the corner is sharp.
    return np.stack([x0 + (x1 - x0) * t, y - bulge * 4.0 * t * (1.0 - t)], axis=1)


@dataclass(frozen=True)
class _Cone:
    """A cone in its own frame: polygons and keypoints in units of cone height, y up."""

    polygons: dict[str, list[np.ndarray]]
    keypoints: np.ndarray
    half_width: tuple[float, float, float, float]  # r0, rt, hb, ht: body radius r(h) is linear


def _build_cone(rng: np.random.Generator, color: str) -> _Cone:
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
    return _Cone(polys, kps, (r0, rt, hb, ht))


def _fit(cone: _Cone, rng: np.random.Generator, height: int) -> tuple[np.ndarray, int, int, bool]:
    """The 2x3 affine from cone frame to crop pixels, the crop size and whether it is cut."""
    roll = math.radians(rng.uniform(-3.0, 3.0))
    shear = rng.uniform(-0.06, 0.06)  # off-axis view: one silhouette steeper than the other
    c, s = math.cos(roll), math.sin(roll)
    # Cone frame (y up) -> image orientation (y down), then shear and roll about the origin.
    lin = np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0]]) @ np.diag([1.0, -1.0])
    pts = np.concatenate([p for polys in cone.polygons.values() for p in polys]) @ lin.T
    (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
    # The detector box hugs the cone to within a few percent, on each side independently.
    my0, my1 = rng.uniform(-0.01, 0.04, 2) * height
    scale = (height - my0 - my1) / (y1 - y0)
    box_w = (x1 - x0) * scale * rng.uniform(0.96, 1.04)
    mx0, mx1 = rng.uniform(-0.01, 0.05, 2) * box_w
    width = max(8, round(box_w + mx0 + mx1))
    sx = (width - mx0 - mx1) / (x1 - x0)
    affine = np.array([[sx, 0.0, mx0 - x0 * sx], [0.0, scale, my0 - y0 * scale]]) @ np.vstack(
        [np.hstack([lin, [[0.0], [0.0]]]), [0.0, 0.0, 1.0]]
    )
    cut = rng.random() < TRUNCATE_P
    if cut:
        side = rng.choice(["left", "right", "bottom"])
        if side == "bottom":
            hb = cone.half_width[2]
            # Always past the base points, so a cut-off bottom never leaves them in the crop.
            drop = round(rng.uniform(hb + 0.03, 0.32) * (y1 - y0) * scale)
            cut = height - drop >= MIN_SIZE
            height -= drop if cut else 0
        else:
            drop = round(rng.uniform(0.12, 0.3) * width)
            cut = width - drop >= 8
            if cut and side == "left":
                affine[0, 2] -= drop
            width -= drop if cut else 0
    return affine, width, height, cut


def _apply(affine: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ affine[:, :2].T + affine[:, 2]


def _coverage(cone: _Cone, affine: np.ndarray, width: int, height: int) -> np.ndarray:
    """Visible share of each layer per pixel, shape (H, W, 4), float32 in [0, 1]."""
    ss = SUPERSAMPLE
    canvas = np.zeros((height * ss, width * ss, len(LAYERS)), np.uint8)
    for k, layer in enumerate(LAYERS):
        ink = [0] * len(LAYERS)
        ink[k] = 255
        for poly in cone.polygons[layer]:
            # OpenCV puts integer coordinates at sub-pixel centres: corner-origin x maps to x*ss - 0.5.
            p = (_apply(affine, poly) * ss - 0.5) * (1 << _SHIFT)
            cv2.fillPoly(canvas, [np.round(p).astype(np.int32)], ink, cv2.LINE_8, _SHIFT)
    small = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA)
    return small.astype(np.float32) / 255.0


def _lowfreq(rng: np.random.Generator, height: int, width: int, cells: int) -> np.ndarray:
    """Smooth noise in [-1, 1] with about `cells` blobs across the longer side."""
    gh, gw = (
        max(2, cells * height // max(height, width)),
        max(2, cells * width // max(height, width)),
    )
    grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)


def _background(rng: np.random.Generator, scene: _Scene, height: int, width: int) -> np.ndarray:
    """Ground texture, RGB float32 0-255."""
    fine = rng.normal(0.0, 1.0, (height, width, 1)).astype(np.float32)
    if scene.ground == "asphalt":
        base = np.array([1.0, 1.0, 1.04]) * rng.uniform(65, 135)
        img = base + fine * rng.uniform(7, 16) + _lowfreq(rng, height, width, 6)[..., None] * 10
        img = img + (rng.random((height, width, 1)) < 0.01) * rng.uniform(20, 50)  # grit
    elif scene.ground == "grass":
        green = rng.uniform(95, 135)
        base = np.array([green * rng.uniform(0.55, 0.85), green, green * rng.uniform(0.4, 0.6)])
        # Blades: noise smeared vertically, mostly in the green channel.
        blades = cv2.blur(rng.normal(0, 1, (height, width)).astype(np.float32), (1, 5))[..., None]
        img = base * (1.0 + 0.22 * blades + 0.12 * _lowfreq(rng, height, width, 5)[..., None])
    else:
        # Anything else: muted random colour blobs and noise (gravel, people, tyre walls).
        base = rng.uniform(50, 170) + rng.uniform(-25, 25, 3)
        blobs = np.stack([_lowfreq(rng, height, width, 4) for _ in range(3)], axis=2)
        img = base + blobs * rng.uniform(10, 35) + fine * rng.uniform(8, 25)
    if rng.random() < 0.3:
        # A far background (trees, fences, sky) behind a horizon near the top of the crop.
        horizon = rng.uniform(0.05, 0.4) * height
        far_rgb = _FAR[int(rng.integers(len(_FAR)))]
        far = _jitter(far_rgb, rng, 0.12) + _lowfreq(rng, height, width, 8)[..., None] * 20
        rows = np.arange(height, dtype=np.float32)[:, None, None]
        ramp = np.clip((rows - horizon) / 2.0 + 0.5, 0, 1)
        img = img * ramp + far * (1 - ramp)
    return np.asarray(img, np.float32)


def _shading(cone: _Cone, affine: np.ndarray, width: int, height: int, light: float) -> np.ndarray:
    """Brightness of a painted cylinder-ish body lit from the side, per pixel (H, W, 1)."""
    inv = cv2.invertAffineTransform(affine)
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    cx = inv[0, 0] * xs + inv[0, 1] * ys + inv[0, 2]
    cy = inv[1, 0] * xs + inv[1, 1] * ys + inv[1, 2]
    # Undo the shear so the body axis is x = 0 again before measuring across the body.
    r0, rt, hb, ht = cone.half_width
    radius = np.maximum(r0 + (rt - r0) * (cy - hb) / (ht - hb), 1e-3)
    u = np.clip(cx / radius, -1.0, 1.0)
    shade = 0.5 + 0.55 * np.clip(np.cos(np.arcsin(u) - light), 0.0, None)
    shade *= 1.0 - 0.15 * np.clip(1.0 - (cy - hb) / 0.15, 0.0, 1.0)  # dim where it meets the plate
    return shade.astype(np.float32)[..., None]


def _jitter(rgb: tuple[int, int, int], rng: np.random.Generator, amount: float) -> np.ndarray:
    return np.clip(np.array(rgb, np.float32) * rng.uniform(1 - amount, 1 + amount, 3), 0, 255)


def render_cone(
    rng: np.random.Generator,
    *,
    scene_rng: np.random.Generator | None = None,
    clean: bool = False,
    color: str | None = None,
    height: int | None = None,
) -> Rendered:
    """Draw one cone crop; `clean` gives flat colours, a flat ground and no blur or noise."""
    scene = _scene(scene_rng if scene_rng is not None else rng)
    if color is None:
        names = list(COLOR_WEIGHTS)
        color = names[int(rng.choice(len(names), p=list(COLOR_WEIGHTS.values())))]
    if height is None:
        height = int(round(math.exp(rng.uniform(math.log(MIN_SIZE), math.log(MAX_SIZE)))))
    cone = _build_cone(rng, color)
    affine, width, height, _ = _fit(cone, rng, height)
    cover = _coverage(cone, affine, width, height)
    kps = _apply(affine, cone.keypoints)
    inside = (kps[:, 0] >= 0) & (kps[:, 0] <= width) & (kps[:, 1] >= 0) & (kps[:, 1] <= height)
    vis = [VISIBLE if ok else NOT_IN_CROP for ok in inside]

    body_rgb, stripe_rgb = _PAINT[color]
    if clean:
        palette = {
            "background": (128, 128, 128),
            "plate_side": _PLATE_SIDE,
            "plate_top": _PLATE_TOP,
            "body": body_rgb,
            "stripe": stripe_rgb,
        }
        colors = [np.array(palette[k], np.float32) for k in LAYERS]
        img = np.array(palette["background"], np.float32) * (1.0 - cover.sum(axis=2, keepdims=True))
        for k, col in enumerate(colors):
            img = img + cover[..., k : k + 1] * col
    else:
        palette = {}
        img = _paint(rng, scene, cone, affine, cover, body_rgb, stripe_rgb, width, height)
    bgr = np.ascontiguousarray(np.clip(np.round(img), 0, 255).astype(np.uint8)[..., ::-1])
    points = [(float(x), float(y)) for x, y in kps]
    return Rendered(bgr, points, vis, color, palette)


def _paint(
    rng: np.random.Generator,
    scene: _Scene,
    cone: _Cone,
    affine: np.ndarray,
    cover: np.ndarray,
    body_rgb: tuple[int, int, int],
    stripe_rgb: tuple[int, int, int],
    width: int,
    height: int,
) -> np.ndarray:
    """Composite textured ground, lit plate/body/stripe, shadow, blur and sensor noise (RGB)."""
    ground = _background(rng, scene, height, width)
    # Contact shadow: the cone darkens the ground around its plate.
    foot = _apply(affine, np.array([[0.0, cone.half_width[2] * 0.6]]))[0]
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rx, ry = 0.55 * width, 0.18 * height
    shadow = np.exp(-(((xs - foot[0]) / rx) ** 2 + ((ys - foot[1]) / ry) ** 2))
    ground *= (1.0 - rng.uniform(0.15, 0.4) * shadow)[..., None].astype(np.float32)

    shade = _shading(cone, affine, width, height, scene.light)
    dirt = 1.0 + 0.05 * _lowfreq(rng, height, width, 7)[..., None]
    body = _jitter(body_rgb, rng, 0.08) * shade * dirt
    # Retro-reflective tape: brighter and flatter than the paint around it.
    stripe = _jitter(stripe_rgb, rng, 0.06) * (0.75 + 0.3 * shade) * dirt
    plate_side = _jitter(_PLATE_SIDE, rng, 0.2)
    plate_top = _jitter(_PLATE_TOP, rng, 0.2) * (
        1.0 + 0.1 * _lowfreq(rng, height, width, 5)[..., None]
    )
    layers = [plate_side, plate_top, body, stripe]
    img = ground * (1.0 - cover.sum(axis=2, keepdims=True))
    for k, col in enumerate(layers):
        img = img + cover[..., k : k + 1] * col
    img = img * scene.exposure * np.array(scene.tint, np.float32)
    if rng.random() < 0.75:
        sigma = rng.uniform(0.3, 0.6 + 0.4 * min(1.0, height / 150))
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(1.0, 5.0), img.shape).astype(np.float32)
    return img


def frame_plan(count: int, seed: int) -> list[tuple[int, int]]:
    """(frame number, index within the frame) for crops 0..count-1; 1-8 crops a frame."""
    rng = np.random.default_rng([seed, 2])
    plan: list[tuple[int, int]] = []
    frame = 0
    while len(plan) < count:
        plan += [(frame, j) for j in range(int(rng.integers(1, 9)))]
        frame += 1
    return plan[:count]


SOURCE_PREFIX = "synth_"  # the source frame of every synthetic crop: a release can tell


def is_synthetic(source: str | None) -> bool:
    """Whether a crop with this source frame was rendered by `conedata demo`."""
    return bool(source) and str(source).startswith(SOURCE_PREFIX)


def make_crop(seed: int, i: int, frame: int, j: int, *, clean: bool = False) -> SynthCrop:
    """Crop `i` of the set made from `seed`; it depends only on (seed, i, frame)."""
    rng = np.random.default_rng([seed, 0, i])
    r = render_cone(rng, scene_rng=np.random.default_rng([seed, 1, frame]), clean=clean)
    source = f"{SOURCE_PREFIX}{frame:05d}"
    if not clean and rng.random() < JPEG_P:
        quality = int(rng.integers(70, 96))
        ok, buf = cv2.imencode(".jpg", r.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        ext = "jpg"
    else:
        ok, buf = cv2.imencode(".png", r.image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        ext = "png"
    if not ok:
        raise RuntimeError("OpenCV could not encode a synthetic crop")
    h, w = r.image.shape[:2]
    return SynthCrop(
        f"{source}_{j}.{ext}", buf.tobytes(), w, h, r.keypoints, r.visibility, r.color, source
    )


def _make_chunk(args: tuple[int, list[tuple[int, int, int]], bool]) -> list[SynthCrop]:
    seed, items, clean = args
    return [make_crop(seed, i, frame, j, clean=clean) for i, frame, j in items]


def generate(
    count: int, seed: int, *, clean: bool = False, workers: int = 1
) -> Generator[SynthCrop, None, None]:
    """`count` crops, the same bytes for the same seed; `workers` > 1 renders in processes."""
    items = [(i, f, j) for i, (f, j) in enumerate(frame_plan(count, seed))]
    if workers <= 1:
        for i, f, j in items:
            yield make_crop(seed, i, f, j, clean=clean)
        return
    chunks = [(seed, items[k : k + 64], clean) for k in range(0, len(items), 64)]
    with ProcessPoolExecutor(workers) as pool:
        for crops in pool.map(_make_chunk, chunks):
            yield from crops


def demo_annotation(
    crop: SynthCrop, kind: str, rng: np.random.Generator, now: datetime
) -> Annotation | None:
    """The annotation of a demo crop: ground truth, a rejection, or None (left unlabelled)."""
    common: dict[str, Any] = {
        "image": image_key(crop.name),
        "width": crop.width,
        "height": crop.height,
        "labeler": "synth",
        "source": crop.source,
        "updated_at": now,
        "revision": 1,
    }
    if kind == "labeled":
        points = [(round(x, 3), round(y, 3)) for x, y in crop.keypoints]
        return Annotation.model_validate(
            {"status": "labeled", "keypoints": points, "visibility": crop.visibility,
             "color": crop.color, **common})
    if kind == "rejected":
        cut = NOT_IN_CROP in crop.visibility
        reason = (
            "truncated" if cut else str(rng.choice([r for r in REJECT_REASONS if r != "truncated"]))
        )
        return Annotation.model_validate({"status": "rejected", "reject_reason": reason, **common})
    return None


DEMO_TIME = datetime(2026, 1, 1, tzinfo=UTC)


def _demo_kind(u: float) -> str:
    if u < REJECTED_SHARE:
        return "rejected"
    return "labeled" if u < REJECTED_SHARE + LABELED_SHARE else "unlabeled"


def write_demo_store(
    store: PutStore, count: int, seed: int, progress: bool = True, *, workers: int = 1
) -> dict[str, int]:
    """Write `count` crops and a mix of ground-truth labels, rejections and unlabelled crops.

    Nothing already in the store is replaced (a labeler may have worked on an earlier demo
    store): those objects are counted as `kept`."""
    counts = {"images": 0, "labeled": 0, "rejected": 0, "unlabeled": 0, "kept": 0}

    def create(key: str, data: bytes) -> None:
        try:
            store.put(key, data, if_none_match=True)
        except PreconditionFailed:
            counts["kept"] += 1

    # A fixed time, not the clock: the same seed must give the same bytes.
    now = DEMO_TIME
    # Closed here even when a put fails, so the worker pool stops now, not whenever the
    # abandoned generator is collected.
    with contextlib.closing(generate(count, seed, workers=workers)) as crops:
        for i, crop in enumerate(
            tqdm(crops, total=count, disable=not progress, desc="synth", unit="crop")
        ):
            create(image_key(crop.name), crop.data)
            counts["images"] += 1
            rng = np.random.default_rng([seed, 3, i])
            kind = _demo_kind(rng.random())
            ann = demo_annotation(crop, kind, rng, now)
            if ann is not None:
                create(annotation_key(crop.name), ann.to_json())
            counts[kind] += 1
    return counts

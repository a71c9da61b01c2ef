"""Drawing a cone crop: coverage of each layer, ground, light, paint, blur and noise.

The polygons are filled at 4x with sub-pixel vertices and area-averaged down, so a vertex at
continuous (x, y) lies on the colour edge in the corner-origin convention of docs/design.md.
Points cut off by the crop's edge keep their true position outside it and get visibility 0
(COCO's "not in crop"), so every point with visibility > 0 lies inside [0, W] x [0, H].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from conedata.schema import NOT_IN_CROP, VISIBLE

from .cone import MAX_SIZE, MIN_SIZE, Cone, build_cone, fit_to_crop, neighbour_fit, to_crop

SUPERSAMPLE = 4  # 4x4 sub-pixels per pixel: edges land within 1/8 px of the vertex
_SHIFT = 8  # fractional bits of the vertex coordinates handed to cv2.fillPoly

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


@dataclass(frozen=True)
class Rendered:
    """A rendered crop before encoding: BGR pixels, ground truth and the flat palette (RGB)."""

    image: np.ndarray
    keypoints: list[tuple[float, float]]
    visibility: list[int]
    color: str
    palette: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    cut: str | None = None  # the edge that cuts the cone (left, right, top, bottom), if any
    crowded: bool = False  # a second cone is partly in the crop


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


def _coverage(cone: Cone, affine: np.ndarray, width: int, height: int) -> np.ndarray:
    """Visible share of each layer per pixel, shape (H, W, 4), float32 in [0, 1]."""
    ss = SUPERSAMPLE
    canvas = np.zeros((height * ss, width * ss, len(LAYERS)), np.uint8)
    for k, layer in enumerate(LAYERS):
        ink = [0] * len(LAYERS)
        ink[k] = 255
        for poly in cone.polygons[layer]:
            # OpenCV puts integer coordinates at sub-pixel centres: corner-origin x maps to x*ss - 0.5.
            p = (to_crop(affine, poly) * ss - 0.5) * (1 << _SHIFT)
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


def _shading(cone: Cone, affine: np.ndarray, width: int, height: int, light: float) -> np.ndarray:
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


def _pick_color(rng: np.random.Generator) -> str:
    names = list(COLOR_WEIGHTS)
    return names[int(rng.choice(len(names), p=list(COLOR_WEIGHTS.values())))]


@dataclass(frozen=True)
class _Neighbour:
    """A second cone behind the crop's own: its shape, map into the crop, coverage and paint."""

    cone: Cone
    affine: np.ndarray
    cover: np.ndarray
    color: str
    rng: np.random.Generator


def _neighbour(rng: np.random.Generator, color: str, affine: np.ndarray, width: int,
               height: int) -> _Neighbour:
    # Cones stand in lines of one colour along a track side: mostly the same colour.
    other = color if rng.random() < 0.6 else _pick_color(rng)
    cone = build_cone(rng, other)
    placed = neighbour_fit(affine, rng)
    return _Neighbour(cone, placed, _coverage(cone, placed, width, height), other, rng)


def render_cone(
    rng: np.random.Generator,
    *,
    scene_rng: np.random.Generator | None = None,
    clean: bool = False,
    color: str | None = None,
    height: int | None = None,
    cut: tuple[str, float] | None = None,
    crowd: np.random.Generator | None = None,
) -> Rendered:
    """Draw one cone crop; `clean` gives flat colours, a flat ground and no blur or noise.

    `cut` (side, fraction) cuts the cone at that edge (cone.fit_to_crop); `crowd`, a generator
    of its own (so the crop's cone is the same with or without it), puts a second cone behind
    it, partly in the crop. Either way the crop's cone keeps its exact points."""
    scene = _scene(scene_rng if scene_rng is not None else rng)
    if color is None:
        color = _pick_color(rng)
    if height is None:
        height = int(round(math.exp(rng.uniform(math.log(MIN_SIZE), math.log(MAX_SIZE)))))
    cone = build_cone(rng, color)
    affine, width, height, side = fit_to_crop(cone, rng, height, cut)
    cover = _coverage(cone, affine, width, height)
    behind = None if crowd is None else _neighbour(crowd, color, affine, width, height)
    kps = to_crop(affine, cone.keypoints)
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
        img = np.broadcast_to(np.array(palette["background"], np.float32), (height, width, 3))
        if behind is not None:
            body_n, stripe_n = _PAINT[behind.color]
            img = _over(img, behind.cover, [np.array(c, np.float32) for c in
                                            (_PLATE_SIDE, _PLATE_TOP, body_n, stripe_n)])
        img = _over(img, cover, colors)
    else:
        palette = {}
        img = _paint(rng, scene, cone, affine, cover, body_rgb, stripe_rgb, width, height, behind)
    bgr = np.ascontiguousarray(np.clip(np.round(img), 0, 255).astype(np.uint8)[..., ::-1])
    points = [(float(x), float(y)) for x, y in kps]
    return Rendered(bgr, points, vis, color, palette, side, behind is not None)


def _over(under: np.ndarray, cover: np.ndarray, layers: list[np.ndarray]) -> np.ndarray:
    """A cone's layers over `under` by their coverage (later layers already hide earlier ones)."""
    img = under * (1.0 - cover.sum(axis=2, keepdims=True))
    for k, col in enumerate(layers):
        img = img + cover[..., k : k + 1] * col
    return img


def _cone_layers(rng: np.random.Generator, cone: Cone, affine: np.ndarray, width: int,
                 height: int, light: float, body_rgb: tuple[int, int, int],
                 stripe_rgb: tuple[int, int, int]) -> list[np.ndarray]:
    """The lit colours of plate side, plate top, body and stripe per pixel (RGB)."""
    shade = _shading(cone, affine, width, height, light)
    dirt = 1.0 + 0.05 * _lowfreq(rng, height, width, 7)[..., None]
    body = _jitter(body_rgb, rng, 0.08) * shade * dirt
    # Retro-reflective tape: brighter and flatter than the paint around it.
    stripe = _jitter(stripe_rgb, rng, 0.06) * (0.75 + 0.3 * shade) * dirt
    plate_side = _jitter(_PLATE_SIDE, rng, 0.2)
    plate_top = _jitter(_PLATE_TOP, rng, 0.2) * (
        1.0 + 0.1 * _lowfreq(rng, height, width, 5)[..., None]
    )
    return [plate_side, plate_top, body, stripe]


def _paint(
    rng: np.random.Generator,
    scene: _Scene,
    cone: Cone,
    affine: np.ndarray,
    cover: np.ndarray,
    body_rgb: tuple[int, int, int],
    stripe_rgb: tuple[int, int, int],
    width: int,
    height: int,
    behind: _Neighbour | None = None,
) -> np.ndarray:
    """Composite textured ground, lit plate/body/stripe, shadow, blur and sensor noise (RGB)."""
    ground = _background(rng, scene, height, width)
    # Contact shadow: the cone darkens the ground around its plate.
    foot = to_crop(affine, np.array([[0.0, cone.half_width[2] * 0.6]]))[0]
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rx, ry = 0.55 * width, 0.18 * height
    shadow = np.exp(-(((xs - foot[0]) / rx) ** 2 + ((ys - foot[1]) / ry) ** 2))
    ground *= (1.0 - rng.uniform(0.15, 0.4) * shadow)[..., None].astype(np.float32)

    layers = _cone_layers(rng, cone, affine, width, height, scene.light, body_rgb, stripe_rgb)
    if behind is not None:
        # Drawn from its own generator: the crop's cone is the same pixels with or without it.
        body_n, stripe_n = _PAINT[behind.color]
        ground = _over(ground, behind.cover, _cone_layers(
            behind.rng, behind.cone, behind.affine, width, height, scene.light, body_n, stripe_n))
    img = _over(ground, cover, layers)
    img = img * scene.exposure * np.array(scene.tint, np.float32)
    if rng.random() < 0.75:
        sigma = rng.uniform(0.3, 0.6 + 0.4 * min(1.0, height / 150))
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0.0, rng.uniform(1.0, 5.0), img.shape).astype(np.float32)
    return img

"""Geometric transforms of an image and its keypoints together; the only coordinate maths.

Coordinates are continuous with the origin at the top-left corner of the top-left pixel: pixel
(row i, col j) covers [j, j+1) x [i, i+1) and its centre is (j + 0.5, i + 0.5). Every transform
here moves the image with OpenCV or numpy slicing and moves the points with the exact formula of
that convention, so a point on the centre of a pixel stays on the centre of the same pixel:

    rotate 90 clockwise   x' = H - y,  y' = x        (image becomes H wide, W tall)
    rotate 180            x' = W - x,  y' = H - y
    rotate 270 clockwise  x' = y,      y' = W - x
    mirror (left-right)   x' = W - x,  then points re-indexed by flip_idx
    resize to W2 x H2     x' = x * W2 / W,  y' = y * H2 / H
    crop to [x0, x1) x [y0, y1)   x' = x - x0,  y' = y - y0
    affine [A | t]        x' = A x + t  (OpenCV's warp, in pixel indices: t - h + A h, h = 1/2)

A point a transform moves out of [0, W] x [0, H] becomes v = 0 and is placed on the nearest
border point (leave_crop), as the release does for a point not in the crop.

Rotations keep point identity: index k of a rotated copy is the same physical point of the cone
as index k of the original (a rotated "base_left" is still the left base corner of the cone, even
though it may now sit on the right of the picture). Mirroring is different: the mirrored cone is
a new upright-looking cone whose left side was the old right side, so points are permuted by
flip_idx and index k keeps its *name* (base_left stays the left base).

albumentations and torchvision mix the pixel-index (W - 1 - x) and continuous (x * s) formulas
in their keypoint transforms; we never delegate the points to them.
"""

from __future__ import annotations

import random
from collections.abc import Sequence

import cv2
import numpy as np

from conedata.schema import FLIP_IDX, NOT_IN_CROP

ROTATIONS = (0, 90, 180, 270)
_CV2_ROTATE = {
    90: cv2.ROTATE_90_CLOCKWISE,
    180: cv2.ROTATE_180,
    270: cv2.ROTATE_90_COUNTERCLOCKWISE,
}


def as_points(keypoints: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Keypoints as a float64 (K, 2) array (a copy)."""
    pts = np.array(keypoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"keypoints must have shape (K, 2), got {pts.shape}")
    return pts


def rotate_points(points: np.ndarray, angle: int, width: int, height: int) -> np.ndarray:
    """Points of a W x H image after rotating the image `angle` degrees clockwise."""
    x, y = points[:, 0], points[:, 1]
    out = np.empty_like(points, dtype=np.float64)
    if angle == 0:
        out[:] = points
    elif angle == 90:
        out[:, 0], out[:, 1] = height - y, x
    elif angle == 180:
        out[:, 0], out[:, 1] = width - x, height - y
    elif angle == 270:
        out[:, 0], out[:, 1] = y, width - x
    else:
        raise ValueError(f"rotation must be one of {ROTATIONS}, got {angle}")
    return out


def rotate_xy(
    points: Sequence[tuple[float, float]], angle: int, width: int, height: int
) -> tuple[tuple[float, float], ...]:
    """`rotate_points` on plain floats (the same formulas, the same IEEE results): for the
    build's per-output loop, where numpy's call overhead on six points cost more than the maths."""
    if angle == 0:
        return tuple((x, y) for x, y in points)
    if angle == 90:
        return tuple((height - y, x) for x, y in points)
    if angle == 180:
        return tuple((width - x, height - y) for x, y in points)
    if angle == 270:
        return tuple((y, width - x) for x, y in points)
    raise ValueError(f"rotation must be one of {ROTATIONS}, got {angle}")


def clamp_hidden(
    points: Sequence[tuple[float, float]], visibility: Sequence[int], width: int, height: int
) -> list[tuple[float, float]]:
    """Points not in the crop (v = 0) moved onto the nearest point of [0, W] x [0, H]; the
    others as they are. Loaders that ignore visibility then never see a point off the image,
    and clamping commutes with the 90-degree rotations."""
    return [(min(max(x, 0.0), width), min(max(y, 0.0), height)) if not v else (x, y)
            for (x, y), v in zip(points, visibility, strict=True)]


def rotate_image(image: np.ndarray, angle: int) -> np.ndarray:
    """The image rotated by 0/90/180/270 degrees clockwise (0 returns it unchanged)."""
    if angle == 0:
        return image
    if angle not in _CV2_ROTATE:
        raise ValueError(f"rotation must be one of {ROTATIONS}, got {angle}")
    return cv2.rotate(image, _CV2_ROTATE[angle])


def rotate(image: np.ndarray, points: np.ndarray, angle: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotate image and points by 0/90/180/270 degrees clockwise."""
    height, width = image.shape[:2]
    pts = rotate_points(points, angle, width, height)
    out = image if angle == 0 else cv2.rotate(image, _CV2_ROTATE[angle])
    return out, pts


def resize_points(points: np.ndarray, width: int, height: int, new_w: int, new_h: int) -> np.ndarray:
    """Points after scaling a W x H image to new_w x new_h."""
    return points * np.array([new_w / width, new_h / height])


def resize_xy(
    points: Sequence[tuple[float, float]], width: int, height: int, new_w: int, new_h: int
) -> list[tuple[float, float]]:
    """`resize_points` on plain floats (the same formula, the same IEEE results)."""
    sx, sy = new_w / width, new_h / height
    return [(x * sx, y * sy) for x, y in points]


def normalize_xy(
    points: Sequence[tuple[float, float]], width: int, height: int
) -> list[tuple[float, float]]:
    """Points as fractions of the image, x / W and y / H (YOLO's labels, the mean shape)."""
    return [(x / width, y / height) for x, y in points]


def resize_image(image: np.ndarray, new_w: int, new_h: int) -> np.ndarray:
    """The image scaled to new_w x new_h (aspect not kept); area filter for a 2x+ shrink."""
    height, width = image.shape[:2]
    if (width, height) == (new_w, new_h):
        return image
    # Both filters are half-pixel aligned (pixel centres map to pixel centres), which is what
    # makes x * W2 / W exact for the continuous convention. OpenCV's area filter moves a blob's
    # centroid by up to 0.37 px when the scale is below 2 on an axis or enlarges one axis;
    # bilinear stays within 0.02 px, so area is used only for a 2x+ shrink.
    shrink = width >= 2 * new_w and height >= 2 * new_h
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (new_w, new_h), interpolation=interp)


def resize(
    image: np.ndarray, points: np.ndarray, new_w: int, new_h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Resize image and points (aspect not kept, as the paper's 80 x 80 input)."""
    height, width = image.shape[:2]
    return resize_image(image, new_w, new_h), resize_points(points, width, height, new_w, new_h)


def mirror_points(
    points: np.ndarray, visibility: Sequence[int], width: int, flip_idx: Sequence[int] = FLIP_IDX
) -> tuple[np.ndarray, list[int]]:
    """Points and visibility of a left-right mirrored image, re-indexed by flip_idx."""
    flipped = points.copy()
    flipped[:, 0] = width - flipped[:, 0]
    order = list(flip_idx)
    return flipped[order], [int(visibility[i]) for i in order]


def mirror(
    image: np.ndarray,
    points: np.ndarray,
    visibility: Sequence[int],
    flip_idx: Sequence[int] = FLIP_IDX,
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Mirror image left-right; points move to W - x and swap names by flip_idx."""
    pts, vis = mirror_points(points, visibility, image.shape[1], flip_idx)
    return cv2.flip(image, 1), pts, vis


def crop(
    image: np.ndarray, points: np.ndarray, box: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Cut the integer box (x0, y0, x1, y1) out of the image; points shift by (x0, y0)."""
    x0, y0, x1, y1 = box
    height, width = image.shape[:2]
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(f"crop box {box} is not inside the {width}x{height} image")
    return image[y0:y1, x0:x1], points - np.array([x0, y0], dtype=np.float64)


def jitter_box(
    points: np.ndarray,
    visibility: Sequence[int],
    width: int,
    height: int,
    fraction: float,
    rng: random.Random,
    min_size: int = 10,
) -> tuple[int, int, int, int]:
    """A random integer box with margins up to `fraction` of each side taken off, never
    cutting a keypoint in the crop (visibility 1 or 2).

    Randomised boundary cropping as in the paper: each side independently loses a margin drawn
    uniformly from [0, fraction * size], capped so every visible or occluded point stays inside
    the box (a point exactly on the new border is still inside, [0, W] being valid) and the box
    keeps at least `min_size` pixels a side where the image has them.
    """
    inside = points[[v != NOT_IN_CROP for v in visibility]]
    if len(inside):
        min_x, min_y = inside.min(axis=0)
        max_x, max_y = inside.max(axis=0)
    else:
        min_x, min_y, max_x, max_y = width, height, 0.0, 0.0
    limits = (
        (max(0, int(np.floor(min_x))), width),  # left: x0 <= min_x
        (max(0, int(np.floor(min_y))), height),  # top
        (max(0, int(np.floor(width - max_x))), width),  # right: x1 >= max_x
        (max(0, int(np.floor(height - max_y))), height),  # bottom
    )
    draws = [rng.random() for _ in range(4)]  # always four draws: the stream never desyncs
    margins = [
        min(cap, int(d * fraction * size)) for d, (cap, size) in zip(draws, limits, strict=True)
    ]
    left, top, right, bottom = margins
    # Keep a usable crop: give margin back, right/bottom first, if the box got too small.
    while width - left - right < min(min_size, width) and (left or right):
        if right:
            right -= 1
        else:
            left -= 1
    while height - top - bottom < min(min_size, height) and (top or bottom):
        if bottom:
            bottom -= 1
        else:
            top -= 1
    return left, top, width - right, height - bottom


def apply(
    image: np.ndarray,
    points: np.ndarray,
    visibility: Sequence[int],
    *,
    rotation: int = 0,
    mirrored: bool = False,
    box: tuple[int, int, int, int] | None = None,
    size: int = 0,
    flip_idx: Sequence[int] = FLIP_IDX,
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """One output of the release: crop, resize to size x size (0 keeps the native size),
    mirror, rotate.

    Resizing to a square before the exact pixel permutations gives the same picture as
    resizing last (the filters are separable and symmetric) but resizes once per crop, not
    once per rotation.
    """
    vis = [int(v) for v in visibility]
    if box is not None:
        image, points = crop(image, points, box)
    if size:
        image, points = resize(image, points, size, size)
    if mirrored:
        image, points, vis = mirror(image, points, vis, flip_idx)
    if rotation:
        image, points = rotate(image, points, rotation)
    elif box is None and not size and not mirrored:
        points = np.array(points, dtype=np.float64)  # always a new array, as the steps make
    return image, points, vis


def apply_xy(
    image: np.ndarray,
    points: Sequence[tuple[float, float]],
    visibility: Sequence[int],
    *,
    box: tuple[int, int, int, int] | None = None,
    size: int = 0,
    mirrored: bool = False,
) -> tuple[np.ndarray, list[tuple[float, float]], list[int]]:
    """`apply` without rotation, with points as plain floats: the build's per-crop step. The
    common case (no boundary crop, no mirror) skips numpy, whose overhead on six points costs
    more than the maths; the result is the same either way."""
    if box is None and not mirrored:
        height, width = image.shape[:2]
        if not size:
            return image, [(float(x), float(y)) for x, y in points], [int(v) for v in visibility]
        return (resize_image(image, size, size), resize_xy(points, width, height, size, size),
                [int(v) for v in visibility])
    img, pts, vis = apply(image, as_points(points), visibility, box=box, size=size,
                          mirrored=mirrored)
    return img, [(x, y) for x, y in pts.tolist()], vis



# ---- training-time jitter: a general affine, points that leave the crop -----------------------


def affine_points(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Points after the 2x3 affine `matrix` of continuous coordinates: x' = A x + t."""
    return points @ matrix[:, :2].T + matrix[:, 2]


def affine_image(image: np.ndarray, matrix: np.ndarray, width: int, height: int,
                 border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """The image moved by the 2x3 affine `matrix` of continuous coordinates onto width x height.

    OpenCV's warp works in pixel indices, whose centre (j, i) is our (j + 0.5, i + 0.5): with
    h = (0.5, 0.5), x' = A x + t is x'_idx = A x_idx + (A h + t - h) there. Bilinear, so a
    blob's centre lands where affine_points puts it."""
    lin, half = matrix[:, :2], np.array([0.5, 0.5])
    cv = np.hstack([lin, (lin @ half + matrix[:, 2] - half)[:, None]])
    return cv2.warpAffine(image, cv, (width, height), flags=cv2.INTER_LINEAR, borderMode=border)


def shift_scale_matrix(size: tuple[int, int], dx: float, dy: float, scale: float) -> np.ndarray:
    """The 2x3 affine that scales a W x H image by `scale` about its centre, then shifts it."""
    w, h = size
    cx, cy = w / 2, h / 2
    return np.array([[scale, 0.0, cx - scale * cx + dx], [0.0, scale, cy - scale * cy + dy]])


def leave_crop(points: np.ndarray, visibility: Sequence[int], width: int, height: int
               ) -> tuple[np.ndarray, list[int]]:
    """Points a transform moved out of [0, W] x [0, H] become v = 0 and, with every other v = 0
    point, sit on the nearest border point: the datacard's rule for a point not in the crop."""
    x, y = points[:, 0], points[:, 1]
    inside = (x >= 0) & (x <= width) & (y >= 0) & (y <= height)
    vis = [int(v) if ok else NOT_IN_CROP for v, ok in zip(visibility, inside, strict=True)]
    placed = np.array(clamp_hidden([(float(a), float(b)) for a, b in points], vis, width, height),
                      dtype=np.float64).reshape(points.shape)
    return placed, vis


def cut_box(width: int, height: int, side: str, fraction: float) -> tuple[int, int, int, int]:
    """The integer box (x0, y0, x1, y1) that cuts `fraction` of the image off at `side` (left,
    right, top, bottom), as a detector box at the frame's border cuts its cone; 1 px is kept."""
    if side in ("left", "right"):
        drop = min(width - 1, int(round(fraction * width)))
        return (drop, 0, width, height) if side == "left" else (0, 0, width - drop, height)
    if side in ("top", "bottom"):
        drop = min(height - 1, int(round(fraction * height)))
        return (0, drop, width, height) if side == "top" else (0, 0, width, height - drop)
    raise ValueError(f"side must be left, right, top or bottom, got {side!r}")


def truncate(image: np.ndarray, points: np.ndarray, visibility: Sequence[int], side: str,
             fraction: float) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A truncating crop: cut `fraction` off at `side`, resize back to the image's size (the
    model's input is fixed, as a real cut box is resized), points that left become v = 0."""
    height, width = image.shape[:2]
    box = cut_box(width, height, side, fraction)
    img, pts = crop(image, points, box)
    img, pts = resize(img, pts, width, height)
    return img, *leave_crop(pts, visibility, width, height)

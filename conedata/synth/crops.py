"""Synthetic crops: which frame each crop comes from, its encoded bytes, and many at once."""

from __future__ import annotations

from collections.abc import Generator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .paint import render_cone

JPEG_P = 0.8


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

"""Synthetic crops: which frame each crop comes from, its encoded bytes, and many at once.

The paper's failure cases are drawn per crop from a generator of their own, so every other
crop of a seed keeps its pixels: a crop is cut at one edge with probability TRUNCATE_P (8 %;
left 30 %, right 30 %, bottom 25 %, top 15 % of those) and has a second cone partly in its box
with probability CROWD_P (6 %), independently (0.5 % are both)."""

from __future__ import annotations

from collections.abc import Generator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .cone import CROWD_P, CUT_RANGE, CUT_SIDES, TRUNCATE_P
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
    cut: str | None = None  # the edge that cuts the cone, if the box cuts it
    crowded: bool = False  # a second cone is partly in the box

    @property
    def truncated(self) -> bool:
        return self.cut is not None


def hard_case(seed: int, i: int) -> tuple[tuple[str, float] | None, np.random.Generator | None]:
    """Crop `i`'s cut (side, fraction) and its neighbour's generator, each None if it has none."""
    rng = np.random.default_rng([seed, 4, i])
    u_cut, u_crowd = rng.random(2)
    cut = None
    if u_cut < TRUNCATE_P:
        side = str(rng.choice(list(CUT_SIDES), p=list(CUT_SIDES.values())))
        cut = (side, float(rng.uniform(*CUT_RANGE[side])))
    return cut, (rng if u_crowd < CROWD_P else None)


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
    cut, crowd = hard_case(seed, i)
    r = render_cone(rng, scene_rng=np.random.default_rng([seed, 1, frame]), clean=clean,
                    cut=cut, crowd=crowd)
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
        f"{source}_{j}.{ext}", buf.tobytes(), w, h, r.keypoints, r.visibility, r.color, source,
        r.cut, r.crowded)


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

"""The public PyTorch `Dataset` over a release split, for trainers who bring their own model.

    from torch.utils.data import DataLoader
    from conedata.train_data import ReleaseDataset
    for batch in DataLoader(ReleaseDataset("release/", "train"), batch_size=32, shuffle=True):
        images, points = batch["image"], batch["keypoints"]  # (B, 3, S, S) in 0..1, (B, K, 2) px
        ...

Points are continuous pixels of the S x S image (corner origin, the release's convention).

`Augment` is the training-time jitter for the paper's failure cases, each step with its own
probability (`conedata train --aug-truncate P --aug-shift P --aug-scale P --aug-colour P`; all 0
by default, and then it draws nothing, so a run without it is the run it was):

    truncate  cut 10-40 % off one edge (left, right, top, bottom alike) and resize back to S x S,
              as a detector box at the frame's border cuts its cone (augment.truncate)
    shift     move the crop up to 10 % of S on each axis            } one affine warp
    scale     zoom about the centre by 0.85-1.15                     } (augment.affine_image)
    colour    brightness and contrast x0.75-1.25, saturation x0.7-1.3, hue +-8 degrees

Points move with the pixels through augment.py's one convention; a point that leaves the crop
becomes v = 0 on the nearest border point (augment.leave_crop), the datacard's rule, so the
loss (points with v > 0) leaves it out. Pixels a warp brings in repeat the border's.

Measured on a 5000-crop demo (`--split 60,15,25`; test: 510 whole, 54 truncated, 40 crowded
crops), the default UNet, 8 epochs, mean error in px: without jitter whole 0.775, truncated 1.496
(1.93x), crowded 1.147; `--aug-truncate 0.5 --aug-shift 0.3` whole 0.831, truncated 1.200
(1.44x), crowded 0.998; all four at 0.3: 0.850, 1.329 (1.56x), 1.079.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from conedata import augment, dataset
from conedata.schema import CONE_COLORS

CUT_SIDES = ("left", "right", "top", "bottom")
CUT_FRACTION = (0.1, 0.4)
SHIFT_FRACTION = 0.1
SCALE_RANGE = (0.85, 1.15)
BRIGHTNESS, CONTRAST, SATURATION, HUE_DEGREES = 0.25, 0.25, 0.3, 8.0


def colour_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An RGB uint8 image with brightness, contrast, saturation and hue jittered (points stay)."""
    img = image.astype(np.float32)
    img = img * rng.uniform(1 - BRIGHTNESS, 1 + BRIGHTNESS)
    mean = img.mean()
    img = (img - mean) * rng.uniform(1 - CONTRAST, 1 + CONTRAST) + mean
    grey = img.mean(axis=2, keepdims=True)
    img = (img - grey) * rng.uniform(1 - SATURATION, 1 + SATURATION) + grey
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)  # hue in 0..179, two degrees a step
    shift = int(round(rng.uniform(-HUE_DEGREES, HUE_DEGREES) / 2))
    hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


@dataclass(frozen=True)
class Augment:
    """The probability of each jitter step (0: never, and no draw for it)."""

    truncate: float = 0.0
    shift: float = 0.0
    scale: float = 0.0
    colour: float = 0.0

    @classmethod
    def of(cls, cfg: Any) -> Augment:
        """The steps a TrainConfig asks for (its aug_* fields)."""
        return cls(*(float(getattr(cfg, f"aug_{k}", 0.0)) for k in
                     ("truncate", "shift", "scale", "colour")))

    @property
    def active(self) -> bool:
        return any((self.truncate, self.shift, self.scale, self.colour))

    def item(self, image: np.ndarray, points: np.ndarray, visibility: list[int],
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """One S x S RGB image, its (K, 2) points and visibility, jittered."""
        if self.truncate and rng.random() < self.truncate:
            side = CUT_SIDES[int(rng.integers(len(CUT_SIDES)))]
            image, points, visibility = augment.truncate(
                image, points, visibility, side, float(rng.uniform(*CUT_FRACTION)))
        dx = dy = 0.0
        zoom = 1.0
        if self.shift and rng.random() < self.shift:
            h, w = image.shape[:2]
            dx, dy = rng.uniform(-SHIFT_FRACTION, SHIFT_FRACTION, 2) * (w, h)
        if self.scale and rng.random() < self.scale:
            zoom = float(rng.uniform(*SCALE_RANGE))
        if dx or dy or zoom != 1.0:
            h, w = image.shape[:2]
            m = augment.shift_scale_matrix((w, h), float(dx), float(dy), zoom)
            image = augment.affine_image(image, m, w, h)
            points, visibility = augment.leave_crop(augment.affine_points(points, m), visibility,
                                                    w, h)
        if self.colour and rng.random() < self.colour:
            image = colour_jitter(image, rng)
        return image, points, visibility

    def batch(self, images: np.ndarray, points: np.ndarray, visibility: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A batch (N, S, S, 3) uint8, (N, K, 2), (N, K) jittered item by item (as given when
        no step is on: no draw, no copy)."""
        if not self.active:
            return images, points, visibility
        images, points, visibility = images.copy(), points.astype(np.float64), visibility.copy()
        for j in range(len(images)):
            img, pts, vis = self.item(images[j], points[j], visibility[j].tolist(), rng)
            images[j], points[j], visibility[j] = img, pts, vis
        return images, points, visibility


class ReleaseDataset(Dataset):
    """Items of one split: `image` float32 (3, S, S) RGB in 0..1, `keypoints` float32 (K, 2) px,
    `visibility` int64 (K,), `color` (index into schema.CONE_COLORS), `rotation` (degrees), `id`.

    `mirror=True` mirrors each item left-right with probability 1/2 (points by flip_idx, the
    project's augment.mirror_points), drawn from torch's generator so a seeded run repeats;
    `augment` jitters it after that (`Augment`), from a generator seeded by torch's too.
    """

    def __init__(self, release: str | Path, split: str = "train", keypoints: int | None = None,
                 mirror: bool = False, augment: Augment | None = None) -> None:
        self.data = dataset.load_split(release, split, keypoints)
        self.mirror = mirror
        self.augment = augment or Augment()
        self.names = self.data.names
        self.flip_idx = self.data.flip_idx

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i: int) -> dict[str, Any]:
        d = self.data
        image, pts = d.images[i], d.keypoints[i].astype(np.float64)
        vis = d.visibility[i].tolist()
        if self.mirror and bool(torch.rand(()) < 0.5):
            image = image[:, ::-1]
            pts, vis = augment.mirror_points(pts, vis, d.size, d.flip_idx)
        if self.augment.active:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ())))
            image, pts, vis = self.augment.item(np.ascontiguousarray(image), pts, vis, rng)
        color = d.colors[i]
        return {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255,
            "keypoints": torch.from_numpy(pts.astype(np.float32)),
            "visibility": torch.tensor(vis, dtype=torch.int64),
            "color": CONE_COLORS.index(color) if color in CONE_COLORS else len(CONE_COLORS) - 1,
            "rotation": d.rotations[i],
            "id": d.ids[i],
        }

"""The public PyTorch `Dataset` over a release split, for trainers who bring their own model.

    from torch.utils.data import DataLoader
    from conedata.train_data import ReleaseDataset
    for batch in DataLoader(ReleaseDataset("release/", "train"), batch_size=32, shuffle=True):
        images, points = batch["image"], batch["keypoints"]  # (B, 3, S, S) in 0..1, (B, K, 2) px
        ...

Points are continuous pixels of the S x S image (corner origin, the release's convention).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from conedata import augment, dataset
from conedata.schema import CONE_COLORS


class ReleaseDataset(Dataset):
    """Items of one split: `image` float32 (3, S, S) RGB in 0..1, `keypoints` float32 (K, 2) px,
    `visibility` int64 (K,), `color` (index into schema.CONE_COLORS), `rotation` (degrees), `id`.

    `mirror=True` mirrors each item left-right with probability 1/2 (points by flip_idx, the
    project's augment.mirror_points), drawn from torch's generator so a seeded run repeats.
    """

    def __init__(self, release: str | Path, split: str = "train", keypoints: int | None = None,
                 mirror: bool = False) -> None:
        self.data = dataset.load_split(release, split, keypoints)
        self.mirror = mirror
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
        color = d.colors[i]
        return {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255,
            "keypoints": torch.from_numpy(pts.astype(np.float32)),
            "visibility": torch.tensor(vis, dtype=torch.int64),
            "color": CONE_COLORS.index(color) if color in CONE_COLORS else len(CONE_COLORS) - 1,
            "rotation": d.rotations[i],
            "id": d.ids[i],
        }

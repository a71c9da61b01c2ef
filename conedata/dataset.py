"""A release split as numpy arrays: what `train` fits and `evaluate` scores, read from the release only.

The npz holds the pixels the build resized, before JPEG encoding (native/ holds the same pixels
JPEG-compressed); both are read the same way, npz first when the release has it. Colour and
rotation come from native/<split>/labels.jsonl; a release without native/ reads them from the ids
(`_r090`) and leaves the colour unknown.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from conedata import export
from conedata.schema import KEYPOINT_NAMES
from conedata.split import SPLITS

_ROTATION_ID = re.compile(r"_r(\d{3})(?:_|$)")


class ReleaseError(ValueError):
    """A release that cannot be read for training or evaluation (one line, for the CLI)."""


@dataclass(frozen=True)
class Split:
    """One split of a release: images (N, S, S, 3) uint8 RGB, points (N, K, 2) px, and the rest."""

    images: np.ndarray
    keypoints: np.ndarray  # float32, in pixels of the S x S image
    visibility: np.ndarray  # uint8 (N, K)
    ids: list[str]
    colors: list[str]
    rotations: list[int]
    names: tuple[str, ...]
    flip_idx: tuple[int, ...]
    # Each item's crop in the store (native/ rows name it; () when the release has no native/):
    # what hard_cases reads the crops/ records of.
    crops: tuple[str, ...] = ()

    @property
    def size(self) -> int:
        return int(self.images.shape[1])

    def __len__(self) -> int:
        return len(self.ids)


def manifest(release: str | Path) -> dict:
    """The release's manifest.json, with `sha256` of its bytes added (the release's identity)."""
    path = Path(release) / "manifest.json"
    try:
        data = path.read_bytes()
    except OSError:
        raise ReleaseError(f"{release} is not a release: no manifest.json") from None
    meta = json.loads(data)
    meta["sha256"] = hashlib.sha256(data).hexdigest()
    return meta


def rows(release: str | Path, split: str) -> dict[str, dict]:
    """native/<split>/labels.jsonl by output id ({} for a release without native/)."""
    path = Path(release) / "native" / split / "labels.jsonl"
    if not path.exists():
        return {}
    rows = (json.loads(line) for line in path.read_text().splitlines() if line.strip())
    return {r["id"]: r for r in rows}


def inputs(release: str | Path) -> list[dict[str, str]]:
    """The rows of inputs.csv: every crop in the release, its group, split and size."""
    with open(Path(release) / "inputs.csv", newline="") as f:
        return list(csv.DictReader(f))


def validation(release: str | Path) -> dict:
    """validation.json: the store's problems when it was built, every crop left out among them."""
    return json.loads((Path(release) / "validation.json").read_bytes())


def _rotation_of(ident: str) -> int:
    m = _ROTATION_ID.search(ident)
    return int(m.group(1)) if m else 0


def load_split(release: str | Path, split: str, keypoints: int | None = None) -> Split:
    """Read `split` of the release; `keypoints=4` keeps the four stripe points of a 6-point one."""
    root = Path(release)
    if split not in SPLITS:
        raise ReleaseError(f"unknown split {split!r}: use one of {', '.join(SPLITS)}")
    names = tuple(manifest(root).get("keypoints") or KEYPOINT_NAMES)
    labels = rows(root, split)
    npz = root / "npz" / f"{split}.npz"
    if npz.exists():
        with np.load(npz, allow_pickle=False) as d:
            images, pts = d["images"], d["keypoints"].astype(np.float32)
            vis, ids = d["visibility"].astype(np.uint8), [str(i) for i in d["ids"]]
    elif labels:
        ids = list(labels)
        imgs = []
        for ident in ids:
            path = root / "native" / split / labels[ident]["image"]
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise ReleaseError(f"{path} is not a readable image")
            imgs.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        sizes = {im.shape for im in imgs}
        if len(sizes) > 1:
            raise ReleaseError(f"{root} holds crops of several sizes: build it with --size")
        images = np.stack(imgs) if imgs else np.zeros((0, 0, 0, 3), np.uint8)
        pts = np.array([labels[i]["keypoints"] for i in ids], np.float32).reshape(len(ids), -1, 2)
        vis = np.array([labels[i]["visibility"] for i in ids], np.uint8).reshape(len(ids), -1)
    else:
        raise ReleaseError(f"{root} has neither npz/{split}.npz nor native/{split}/labels.jsonl")
    if len(ids) == 0:
        raise ReleaseError(f"the {split} split of {root} is empty")
    mode = "all" if pts.shape[1] == len(KEYPOINT_NAMES) else "stripe"
    _, _, flip, _ = export.keypoint_layout(mode)
    if keypoints is not None and keypoints != pts.shape[1]:
        if (keypoints, pts.shape[1]) != (4, 6):
            raise ReleaseError(f"the release has {pts.shape[1]} keypoints, cannot train on {keypoints}")
        keep, names, flip, _ = export.keypoint_layout("stripe")
        pts, vis = pts[:, list(keep)], vis[:, list(keep)]
    return Split(
        images=images,
        keypoints=pts,
        visibility=vis,
        ids=ids,
        colors=[labels.get(i, {}).get("color", "unknown_cone") for i in ids],
        rotations=[int(labels[i]["rotation"]) if i in labels else _rotation_of(i) for i in ids],
        names=tuple(names),
        flip_idx=tuple(flip),
        crops=tuple(labels.get(i, {}).get("crop", "") for i in ids) if labels else (),
    )

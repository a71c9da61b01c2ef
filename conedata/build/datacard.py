"""The release's datacard (README.md, and its short form for Kaggle) and its keypoint picture."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from conedata import __version__, export
from conedata.build.config import BuildConfig
from conedata.build.summary import Summary
from conedata.schema import KEYPOINT_COLORS, TEMPLATE
from conedata.split import SPLITS


class MeanShape:
    """Mean normalised point positions of the unrotated outputs (for the datacard picture)."""

    def __init__(self, k: int) -> None:
        # Plain floats, summed in the same order as numpy would: the same IEEE sums, far
        # cheaper than twelve numpy scalar updates per crop.
        self.sx, self.sy, self.count = [0.0] * k, [0.0] * k, [0] * k

    def add(self, shape: tuple[float, ...]) -> None:
        """Add one crop's points: x, y, v of each in turn, as in `Done.shape`."""
        sx, sy, count = self.sx, self.sy, self.count
        for i in range(len(shape) // 3):
            x, y, v = shape[3 * i:3 * i + 3]
            if v:
                sx[i] += x
                sy[i] += y
                count[i] += 1

    @property
    def sum(self) -> np.ndarray:
        return np.array([self.sx, self.sy], dtype=np.float64).T

    @property
    def n(self) -> np.ndarray:
        return np.array(self.count, dtype=np.float64)

    def picture(self, names: Sequence[str]) -> bytes:
        size, pad = 360, 20
        img = np.full((size, size + 215, 3), 255, np.uint8)
        mean = np.where(self.n[:, None] > 0, self.sum / np.maximum(self.n, 1)[:, None], 0.5)
        pts = [(int(pad + x * (size - 2 * pad)), int(pad + y * (size - 2 * pad))) for x, y in mean]
        cv2.rectangle(img, (pad, pad), (size - pad, size - pad), (200, 200, 200), 1)
        _, _, _, skeleton = export.keypoint_layout("all" if len(names) == 6 else "stripe")
        for a, b in skeleton:
            cv2.line(img, pts[a], pts[b], (120, 120, 120), 2, cv2.LINE_AA)
        colors = [KEYPOINT_COLORS[i] for i in export.keypoint_layout(
            "all" if len(names) == 6 else "stripe")[0]]
        for i, ((x, y), name, hexc) in enumerate(zip(pts, names, colors, strict=True)):
            bgr = tuple(int(hexc[j:j + 2], 16) for j in (5, 3, 1))
            cv2.circle(img, (x, y), 7, bgr, -1, cv2.LINE_AA)
            cv2.putText(img, str(i), (x + 9, y - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 2,
                        cv2.LINE_AA)
            cv2.circle(img, (size + 6, 35 + 26 * i), 6, bgr, -1, cv2.LINE_AA)
            cv2.putText(img, f"{i} {name}", (size + 18, 40 + 26 * i), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (40, 40, 40), 1, cv2.LINE_AA)
        return cv2.imencode(".png", img)[1].tobytes()


def _loading(cfg: BuildConfig) -> str:
    if "npz" in cfg.formats:
        return ('Load a split in one line:\n\n```python\nimport numpy as np\n'
                'd = np.load("npz/train.npz")  # images (N, S, S, 3), keypoints (N, K, 2), '
                'visibility, ids\n```\n\n')
    if "native" in cfg.formats:
        return ('Load a split:\n\n```python\nimport pandas as pd\n'
                'df = pd.read_csv("native/train/labels.csv")  # image paths relative to '
                'native/train/\n```\n\n')
    return ""


def reviews(cfg: BuildConfig, summary: Summary) -> str:
    """The review states of the released labels, and what review held back."""
    r, crops = summary.reviews, sum(summary.crops.values())
    text = (f"Review: of the {crops} crops released, {r.get('accepted', 0)} were accepted by a "
            f"reviewer, {r.get('none', 0)} not reviewed")
    if r.get("returned"):
        text += f", {r['returned']} returned by a reviewer and released unfixed (--include-returned)"
    held = summary.excluded.get("returned", 0)
    text += (f"; {held} labels a reviewer (or `conedata clean`) returned are left out until they "
             "are fixed" if held else "; no returned label was left out")
    if cfg.reviewed_only:
        text += (f"; built with --reviewed-only: {summary.excluded.get('not_reviewed', 0)} labels "
                 "no reviewer accepted are left out")
    return text + "."


def readme(cfg: BuildConfig, summary: Summary, names: Sequence[str], short: bool = False) -> str:
    r = summary.realised()
    rows = "\n".join(f"| {s} | {summary.crops[s]} | {summary.groups[s]} | {summary.outputs[s]} | "
                     f"{r[s]:.1%} |" for s in SPLITS)
    table = ("| split | crops | source frames | images | share of crops |\n|---|---|---|---|---|\n"
             + rows)
    order = "\n".join(f"| {i} | `{n}` |" for i, n in enumerate(names))
    _, _, flip, skeleton = export.keypoint_layout(cfg.keypoints)
    size = f"{cfg.size} x {cfg.size} px" if cfg.size else "their native size"
    crops = sum(summary.crops.values())
    if crops and summary.synthetic == crops:
        origin = "Synthetic cone crops (rendered by `conedata demo`, not camera frames)"
    elif summary.synthetic:
        origin = (f"Cone crops from Formula Student camera frames ({summary.synthetic} of the "
                  f"{crops} synthetic, rendered by `conedata demo`)")
    else:
        origin = "Cone crops from Formula Student camera frames"
    # "by source frame" only as far as it is true: a crop whose frame is unknown is its own group.
    unframed = (f" ({summary.unframed} of the {crops} crops, whose frame is unknown, each on "
                "its own)" if summary.unframed else "")
    intro = (f"{origin}, each with {len(names)} keypoints, "
             f"resized to {size}, split {cfg.split[0]}/{cfg.split[1]}/{cfg.split[2]} by source "
             f"frame{unframed}. Built by conedata {__version__}.")
    if short:
        return intro + "\n\n" + table + "\n\nSee README.md for the conventions.\n"
    formats = {
        "native": "`native/<split>/images/*.jpg`, `native/<split>/labels.csv` and `labels.jsonl` "
                  "(one row per image; columns below)",
        "coco": "`coco/annotations/<split>.json` (COCO keypoints: flat x, y, v triples; v = 0 "
                "points are 0, 0, 0; bbox = the whole crop) with images in `coco/images/<split>/`",
        "yolo": "`yolo/data.yaml` (`kpt_shape: [K, 3]`, `flip_idx`, class = cone colour), "
                "`yolo/images/<split>/`, `yolo/labels/<split>/*.txt` normalised to [0, 1]",
        "legacy": "`legacy/cone_img/`, `legacy/annotations/<image>.json` (`keypoints`, "
                  "`status`), `legacy/splits/<split>.txt`: loads in the authors' `ConeDataset`",
        "npz": "`npz/<split>.npz`: `images` (N, S, S, 3) uint8 RGB, `keypoints` (N, K, 2) "
               "float32 px, `visibility` (N, K) uint8, `ids` (N,). The images are the pixels "
               "before JPEG encoding (the same resize and rotation as the JPEGs, without the "
               f"JPEG's loss at quality {cfg.quality}): decoding the JPEGs gives pixels a grey "
               "level or two away from them",
    }
    fmt = "\n".join(f"- **{f}**: {formats[f]}" for f in export.FORMATS if f in cfg.formats)
    aug = ", ".join(cfg.augment_splits) or "no split"
    columns = ""
    if "native" in cfg.formats:
        columns = ("Columns of `labels.csv` (`labels.jsonl` has the same fields, points as "
                   "lists):\n\n| column | type | meaning |\n|---|---|---|\n" + "\n".join(
                       f"| `{f['name']}` | {f['type']} | {f['description']} |"
                       for f in export.csv_schema(len(names), names)) + "\n\n")
    return f"""# {cfg.title}

{intro}

{table}

Crops left out: {sum(summary.dropped.values())} with errors, {sum(summary.excluded.values())} rejected,
unlabelled or held back by review (`validation.json` lists every one with its reason).

{reviews(cfg, summary)}

## Keypoints

![keypoint order: mean position of each point](keypoints.png)

| index | name |
|---|---|
{order}

Mirror permutation `flip_idx = {flip}`; skeleton (0-based) `{skeleton}`.
Visibility follows COCO: 2 visible, 1 occluded (position estimated), 0 not in the crop.
A point not in the crop (v = 0) is placed on the nearest point of the image's border in
native CSV/JSONL, legacy and npz, so every point lies in [0, W] x [0, H]; COCO and YOLO write
such a point as 0, 0, 0, as their formats say. Use the visibility to leave those points out.

## Coordinates

Points are in pixels of their image, {TEMPLATE.convention}. A rotation by 90 degrees clockwise
maps (x, y) to (H - y, x); resizing maps x to x * W2 / W; normalising is x / W. (Detectron2
assumes COCO keypoints are pixel indices and adds 0.5 on load; these are not pixel indices.)

{export.ROTATION_NOTE}

## Files

{fmt}

{_loading(cfg)}{columns}Always: `manifest.json` (sha256 of every file, the config, tool and library versions),
`inputs.csv` (every crop used, its split bucket and the sha256 of its image and annotation),
`validation.json`, `dataset-metadata.json` (for Kaggle).

To publish on Kaggle, build with `--kaggle-id OWNER/SLUG` (the slug 6-50 characters of a-z, 0-9
and '-'), then upload the release folder: `kaggle datasets create -p <release> --dir-mode zip`.

## How it was built

Splits are assigned per source frame with `sha256("{cfg.salt}:" + frame) % 100` before any
augmentation, so all copies of a crop and all crops of one frame share a split, and adding crops
never moves an old one. Augmented splits: {aug}; rotations {list(cfg.rotations)}; boundary-crop
jitter {cfg.crop_jitter} x {cfg.crop_variants} variants; mirror {cfg.mirror}; JPEG quality
{cfg.quality}; keypoints `{cfg.keypoints}`; dropped: {cfg.drop}. Rebuild with:

```
{cfg.command()}
```

The build is deterministic: the same store contents and command give byte-identical files.
"""


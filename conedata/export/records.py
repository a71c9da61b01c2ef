"""What one crop adds to a release: its output records, label files and where its images go.

`crop_records` is pure, so worker processes build the records and the main process only
appends bytes (`writer.Writer`).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from conedata import augment, layout
from conedata.schema import CONE_COLORS, FLIP_IDX, KEYPOINT_NAMES, SKELETON, STRIPE_IDX

from .text import cell, json_str, num, number_texts

FORMATS = ("native", "coco", "yolo", "legacy", "npz")
NPZ_STAGE = ".stage/npz-"  # the npz arrays' raw bytes, staged per split and array until the end
ROTATION_NOTE = (
    "Rotated copies keep point identity: index k of a copy rotated by 90/180/270 degrees "
    "clockwise is the same physical point of the cone as index k of the original, wherever it "
    "now appears in the picture. Mirrored copies (if any) are re-indexed by flip_idx, so index k "
    "keeps its name (base_left stays the left base of the mirrored cone)."
)


def keypoint_layout(mode: str) -> tuple[tuple[int, ...], tuple[str, ...], list[int], list[list[int]]]:
    """(indices kept, names, flip_idx, 0-based skeleton) for `all` or `stripe` points."""
    keep = tuple(range(len(KEYPOINT_NAMES))) if mode == "all" else STRIPE_IDX
    pos = {k: i for i, k in enumerate(keep)}
    flip = [pos[FLIP_IDX[k]] for k in keep]
    skeleton = [[pos[a], pos[b]] for a, b in SKELETON if a in pos and b in pos]
    return keep, tuple(KEYPOINT_NAMES[k] for k in keep), flip, skeleton


@dataclass(slots=True)
class Output:
    """One image of the release and its points (already in the output image's pixels)."""

    id: str
    file: str
    split: str
    crop: str
    source: str
    color: str
    labeler: str
    rotation: int
    variant: int
    mirrored: bool
    width: int
    height: int
    keypoints: tuple[tuple[float, float], ...]
    visibility: tuple[int, ...]


def image_paths(formats: Sequence[str], split: str, file: str) -> list[str]:
    """Where each format keeps this image (relative to the release root)."""
    where = {
        "native": f"native/{split}/images/{file}",
        "coco": f"coco/images/{split}/{file}",
        "yolo": f"yolo/images/{split}/{file}",
        "legacy": f"legacy/{layout.image_key(file)}",
    }
    return [where[f] for f in FORMATS if f in formats and f in where]


def label_files(out: Output, formats: Sequence[str]) -> dict[str, bytes]:
    """The per-image label files (YOLO txt, legacy JSON) of one output."""
    files: dict[str, bytes] = {}
    if "yolo" in formats:
        cls = CONE_COLORS.index(out.color) if out.color in CONE_COLORS else CONE_COLORS.index("unknown_cone")
        parts = [str(cls), "0.5", "0.5", "1", "1"]
        unit = augment.normalize_xy(out.keypoints, out.width, out.height)
        for (x, y), v in zip(unit, out.visibility, strict=True):
            if v:
                parts += [f"{x:.6f}", f"{y:.6f}", str(v)]
            else:
                parts += ["0", "0", "0"]
        files[f"yolo/labels/{out.split}/{out.id}.txt"] = (" ".join(parts) + "\n").encode()
    if "legacy" in formats:
        # Only fields of the annotation schema: the legacy folder is a store conedata reads
        # back (the crop, rotation and split of each image are in the native labels).
        ann = {
            "keypoints": [[float(num(x)), float(num(y))] for x, y in out.keypoints],
            "status": "labeled",
            "visibility": list(out.visibility),
            "width": out.width,
            "height": out.height,
            "color": out.color,
            "source": out.source,
        }
        files[f"legacy/{layout.annotation_key(out.file)}"] = (json.dumps(ann) + "\n").encode()
    return files


def csv_columns(num_points: int) -> list[str]:
    cols = ["id", "image", "split", "source", "color", "rotation", "width", "height"]
    cols += [f"kp{k}_{a}" for k in range(num_points) for a in "xy"]
    cols += [f"v{k}" for k in range(num_points)]
    return cols + ["crop", "variant", "mirrored", "labeler"]


@dataclass(frozen=True, slots=True)
class _CropText:
    csv_source: str
    csv_crop: str
    csv_labeler: str
    json_middle: str


@functools.lru_cache(maxsize=64)
def _crop_text(source: str, crop: str, color: str, labeler: str) -> _CropText:
    """The escaped text every output of one crop shares (computed once, not per rotation)."""
    return _CropText(
        cell(source), cell(crop), cell(labeler),
        f'"source": {json.dumps(source)}, "crop": {json.dumps(crop)}, "color": "{color}", '
        f'"labeler": {json.dumps(labeler)}')


def crop_records(outs: Sequence[Output], formats: Sequence[str],
                 rgbs: Sequence[np.ndarray | None] | None = None) -> dict[str, bytes]:
    """The lines the outputs of one crop add to the aggregate files: stream -> bytes.

    Pure, so worker processes build them and the main process only appends bytes. COCO lines
    are staged without their ids: the writer numbers them in release order when assembling.
    Text is written by hand, numbers once per crop: this runs for every output image, where
    the json/csv machinery was a large part of the per-crop cost.
    """
    texts = number_texts([v for out in outs for p in out.keypoints for v in p])
    lines: dict[str, list[str]] = {}
    binary: dict[str, list[bytes]] = {}
    native, coco, legacy = "native" in formats, "coco" in formats, "legacy" in formats
    npz = "npz" in formats and rgbs is not None
    for i, out in enumerate(outs):
        s = out.split
        xy = [(texts[x], texts[y]) for x, y in out.keypoints]
        vis = [str(v) for v in out.visibility]
        mirrored = "true" if out.mirrored else "false"
        if native:
            c = _crop_text(out.source, out.crop, out.color, out.labeler)
            nums = ",".join([t for p in xy for t in p])
            lines.setdefault(f"native/{s}/labels.csv", []).append(
                f"{cell(out.id)},{cell('images/' + out.file)},{s},{c.csv_source},{out.color},"
                f"{out.rotation},{out.width},{out.height},{nums},{','.join(vis)},{c.csv_crop},"
                f"{out.variant},{mirrored},{c.csv_labeler}\n")
            pts = ", ".join([f"[{x}, {y}]" for x, y in xy])
            lines.setdefault(f"native/{s}/labels.jsonl", []).append(
                f'{{"id": {json_str(out.id)}, "image": {json_str("images/" + out.file)}, '
                f'"split": "{s}", {c.json_middle}, "rotation": {out.rotation}, '
                f'"variant": {out.variant}, "mirrored": {mirrored}, '
                f'"width": {out.width}, "height": {out.height}, "keypoints": [{pts}], '
                f'"visibility": [{", ".join(vis)}]}}\n')
        if coco:
            flat = ", ".join([f"{x}, {y}, {v}" if v != "0" else "0, 0, 0"
                              for (x, y), v in zip(xy, vis, strict=True)])
            lines.setdefault(f".stage/coco-{s}-images", []).append(
                f'{{"file_name": {json_str(out.file)}, "width": {out.width}, '
                f'"height": {out.height}}}\n')
            lines.setdefault(f".stage/coco-{s}-annotations", []).append(
                f'{{"category_id": 1, "keypoints": [{flat}], '
                f'"num_keypoints": {sum(1 for v in out.visibility if v)}, '
                f'"bbox": [0, 0, {out.width}, {out.height}], "area": {out.width * out.height}, '
                f'"iscrowd": 0, "attributes": {{"color": "{out.color}", '
                f'"source": {json_str(out.source)}, "rotation": {out.rotation}}}}}\n')
        if legacy:
            lines.setdefault(f"legacy/splits/{s}.txt", []).append(out.file + "\n")
        rgb = rgbs[i] if npz and rgbs is not None else None
        if rgb is not None:
            for name, data in (
                    ("images", np.ascontiguousarray(rgb, np.uint8).tobytes()),
                    ("keypoints", np.asarray(out.keypoints, "<f4").tobytes()),
                    ("visibility", np.asarray(out.visibility, "u1").tobytes()),
                    ("ids", (out.id + "\n").encode())):
                binary.setdefault(f"{NPZ_STAGE}{s}-{name}", []).append(data)
    recs = {k: "".join(v).encode() for k, v in lines.items()}
    recs.update((k, b"".join(v)) for k, v in binary.items())
    return recs

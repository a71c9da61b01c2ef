"""Release writers: native CSV/JSONL, COCO keypoints, YOLO pose, legacy, npz, Kaggle files.

Every writer streams: per-output records arrive in release order and go straight to open files
(COCO's two arrays are staged as JSON lines and joined at the end, npz arrays as raw bytes), so
memory does not grow with the number of crops. Nothing here reads the clock or the store URL:
the same records give the same bytes.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import json
import re
import shutil
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from conedata import augment, layout
from conedata.schema import CONE_COLORS, FLIP_IDX, KEYPOINT_NAMES, SKELETON, STRIPE_IDX, TEMPLATE
from conedata.split import SPLITS

FORMATS = ("native", "coco", "yolo", "legacy", "npz")
DECIMALS = 4  # 1/10000 px: far below labelling precision, and short, stable text
ZIP_DATE = (1980, 1, 1, 0, 0, 0)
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
            "keypoints": [[float(_num(x)), float(_num(y))] for x, y in out.keypoints],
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


def csv_schema(num_points: int, names: Sequence[str]) -> list[dict[str, str]]:
    """Frictionless field list of labels.csv, for Kaggle's dataset-metadata.json."""
    desc = {
        "id": ("string", "output image id (crop stem + rotation/variant/mirror suffix)"),
        "image": ("string", "image path relative to the split folder"),
        "split": ("string", "train, val or test"),
        "source": ("string", "camera frame the crop was cut from (the split group)"),
        "color": ("string", "FSOCO cone class"),
        "rotation": ("integer", "degrees clockwise the original crop was rotated"),
        "width": ("integer", "image width in px"),
        "height": ("integer", "image height in px"),
        "crop": ("string", "original crop file name in the store"),
        "variant": ("integer", "0 = original box, k > 0 = k-th random boundary crop"),
        "mirrored": ("boolean", "left-right mirrored (points re-indexed by flip_idx)"),
        "labeler": ("string", "who labelled the crop"),
    }
    fields = []
    for col in csv_columns(num_points):
        if col.startswith("kp"):
            k, axis = int(col[2:].split("_")[0]), col[-1]
            kind, text = "numeric", f"{names[k]} {axis} in px, continuous corner-origin coordinates"
        elif col[0] == "v" and col[1:].isdigit():
            kind, text = "integer", f"{names[int(col[1:])]} visibility: 2 visible, 1 occluded, 0 not in crop"
        else:
            kind, text = desc[col]
        fields.append({"name": col, "description": text, "type": kind})
    return fields


def _csv_row(values: Sequence[Any]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(values)
    return buf.getvalue()


_NEEDS_QUOTES = re.compile(r'[,"\r\n]')


def _cell(v: str) -> str:
    """A CSV field, quoted only when it must be (as the csv module's minimal quoting)."""
    return '"' + v.replace('"', '""') + '"' if _NEEDS_QUOTES.search(v) else v


_JSON_PLAIN = re.compile(r'[ !#-\[\]-~]*')


def json_str(v: str) -> str:
    """`json.dumps(v)` for a str, without its call overhead when nothing needs escaping."""
    return f'"{v}"' if _JSON_PLAIN.fullmatch(v) else json.dumps(v)


_FIXED = f"%.{DECIMALS}f"


def _number_texts(values: Iterable[float]) -> dict[float, str]:
    """`_num` of each distinct value: the rotations of a crop share their values (x, y, W - x,
    H - y). One % formats them all, cheaper than one % per value."""
    uniq = list(dict.fromkeys(values))
    texts = dict(zip(uniq, [t.rstrip("0").rstrip(".")
                            for t in ((_FIXED + " ") * len(uniq) % tuple(uniq)).split()], strict=True))
    if "-0" in texts.values() or "" in texts.values():  # -0.00001 gives "-0", 0.0 gives ""
        texts = {v: "0" if t in ("-0", "") else t for v, t in texts.items()}
    return texts


def _num(v: float) -> str:
    """A coordinate as text: at most DECIMALS places, no trailing zeros, never -0."""
    return _number_texts((v,))[v]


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
        _cell(source), _cell(crop), _cell(labeler),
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
    texts = _number_texts([v for out in outs for p in out.keypoints for v in p])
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
                f"{_cell(out.id)},{_cell('images/' + out.file)},{s},{c.csv_source},{out.color},"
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
                binary.setdefault(f".stage/npz-{s}-{name}", []).append(data)
    recs = {k: "".join(v).encode() for k, v in lines.items()}
    recs.update((k, b"".join(v)) for k, v in binary.items())
    return recs


class Writer:
    """The aggregate files of a release, streamed split by split as outputs arrive."""

    def __init__(self, root: Path, formats: Sequence[str], names: Sequence[str], size: int,
                 license_name: str) -> None:
        self.root, self.formats, self.names, self.size = root, tuple(formats), tuple(names), size
        self.license = license_name
        self.counts: dict[str, int] = {}  # output images per split, given to finish()
        self._files: dict[str, BinaryIO] = {}

    def stream(self, rel: str) -> BinaryIO:
        """The open file `rel` (opened, with its header, on first use)."""
        f = self._files.get(rel)
        if f is None:
            path = self.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            f = self._files[rel] = open(path, "wb")  # noqa: SIM115 - closed in finish()
            if rel.endswith("labels.csv"):
                f.write(_csv_row(csv_columns(len(self.names))).encode())
        return f

    def write(self, streams: Mapping[str, bytes | memoryview]) -> None:
        """Append bytes to files: a chunk's records, in release order."""
        for rel, data in streams.items():
            self.stream(rel).write(data)

    def finish(self, outputs: dict[str, int]) -> None:
        """Close the streams and assemble COCO JSON, npz and YOLO's data.yaml, given how many
        output images each split got."""
        self.counts = dict(outputs)
        for f in self._files.values():
            f.close()
        for s in SPLITS:
            if "coco" in self.formats:
                self._coco(s)
            if "npz" in self.formats and self.size:
                self._npz(s)
            if "native" in self.formats and not self.counts[s]:
                # An empty split still gets its (header-only) files, so loaders need no special case.
                (self.root / f"native/{s}/images").mkdir(parents=True, exist_ok=True)
                with open(self.root / f"native/{s}/labels.csv", "w", newline="") as header:
                    csv.writer(header, lineterminator="\n").writerow(csv_columns(len(self.names)))
                (self.root / f"native/{s}/labels.jsonl").write_bytes(b"")
            if "legacy" in self.formats and not self.counts[s]:
                (self.root / f"legacy/splits/{s}.txt").parent.mkdir(parents=True, exist_ok=True)
                (self.root / f"legacy/splits/{s}.txt").write_bytes(b"")
        if "yolo" in self.formats:
            self._data_yaml()
        shutil.rmtree(self.root / ".stage", ignore_errors=True)

    def _coco(self, s: str) -> None:
        _, _, _, skeleton = keypoint_layout("all" if len(self.names) == 6 else "stripe")
        head = {"info": {"description": f"conedata cone keypoints, {s} split",
                         "version": "1", "convention": TEMPLATE.convention},
                "licenses": [{"id": 1, "name": self.license}]}
        categories = [{"id": 1, "name": "cone", "supercategory": "cone",
                       "keypoints": list(self.names),
                       "skeleton": [[a + 1, b + 1] for a, b in skeleton]}]
        path = self.root / f"coco/annotations/{s}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        (self.root / f"coco/images/{s}").mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            f.write(json.dumps(head)[:-1].encode())
            for part in ("images", "annotations"):
                f.write(f', "{part}": ['.encode())
                stage = self.root / f".stage/coco-{s}-{part}"
                if stage.exists():
                    with open(stage, "rb") as src:
                        for i, line in enumerate(src):
                            ids = b'{"id": %d, ' % (i + 1)
                            if part == "annotations":
                                ids += b'"image_id": %d, ' % (i + 1)
                            f.write((b",\n" if i else b"\n") + ids + line[1:].rstrip(b"\n"))
                f.write(b"]")
            f.write(b', "categories": ' + json.dumps(categories).encode() + b"}\n")

    def _npz(self, s: str) -> None:
        n, k, size = self.counts[s], len(self.names), self.size
        stage = self.root / ".stage"
        ids_path = stage / f"npz-{s}-ids"
        ids = ids_path.read_text().split("\n")[:-1] if ids_path.exists() else []
        arrays: list[tuple[str, tuple[int, ...], np.dtype[Any], Path]] = [
            ("images", (n, size, size, 3), np.dtype("u1"), stage / f"npz-{s}-images"),
            ("keypoints", (n, k, 2), np.dtype("<f4"), stage / f"npz-{s}-keypoints"),
            ("visibility", (n, k), np.dtype("u1"), stage / f"npz-{s}-visibility"),
        ]
        path = self.root / f"npz/{s}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
            for name, shape, dtype, raw in arrays:
                with zf.open(_zipinfo(f"{name}.npy", zipfile.ZIP_STORED), "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_1_0(
                        f, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                            "shape": shape})
                    if raw.exists():
                        with open(raw, "rb") as src:
                            shutil.copyfileobj(src, f, 1 << 20)
            ids_arr = np.array(ids, dtype=f"<U{max([len(i) for i in ids] + [1])}")
            buf = io.BytesIO()
            np.lib.format.write_array(buf, ids_arr, allow_pickle=False)
            zf.writestr(_zipinfo("ids.npy", zipfile.ZIP_STORED), buf.getvalue())

    def _data_yaml(self) -> None:
        _, _, flip, _ = keypoint_layout("all" if len(self.names) == 6 else "stripe")
        lines = [
            "# Ultralytics YOLO pose dataset written by conedata; paths are relative to this file.",
            "# One object per image: the crop is the cone's box (0.5 0.5 1 1).",
            f"# Keypoints: {', '.join(f'{i} {n}' for i, n in enumerate(self.names))}",
            "train: images/train",
            "val: images/val",
            "test: images/test",
            f"kpt_shape: [{len(self.names)}, 3]",
            f"flip_idx: [{', '.join(str(i) for i in flip)}]",
            "names:",
            *[f"  {i}: {c}" for i, c in enumerate(CONE_COLORS)],
            "kpt_names:  # per class, as Ultralytics reads them: every class has the same points",
            *[f"  {i}: [{', '.join(self.names)}]" for i in range(len(CONE_COLORS))],
        ]
        (self.root / "yolo").mkdir(parents=True, exist_ok=True)
        (self.root / "yolo/data.yaml").write_text("\n".join(lines) + "\n")
        for s in SPLITS:
            (self.root / f"yolo/images/{s}").mkdir(parents=True, exist_ok=True)
            (self.root / f"yolo/labels/{s}").mkdir(parents=True, exist_ok=True)


def _zipinfo(name: str, compress: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, ZIP_DATE)
    info.compress_type = compress
    info.external_attr = 0o644 << 16
    info.create_system = 3
    return info


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


INPUT_COLUMNS = ("crop", "group", "bucket", "split", "width", "height", "image_sha256",
                 "annotation_sha256")


def inputs_schema() -> list[dict[str, str]]:
    """Frictionless field list of inputs.csv, for Kaggle's dataset-metadata.json."""
    desc = {
        "crop": ("string", "crop file name in the store"),
        "group": ("string", "split group: the camera frame the crop was cut from"),
        "bucket": ("integer", "the group's split bucket, 0-99 (see manifest.json split.rule)"),
        "split": ("string", "train, val or test"),
        "width": ("integer", "crop width in px, as stored"),
        "height": ("integer", "crop height in px, as stored"),
        "image_sha256": ("string", "sha256 of the stored image"),
        "annotation_sha256": ("string", "sha256 of the stored annotation JSON"),
    }
    return [{"name": c, "description": desc[c][1], "type": desc[c][0]} for c in INPUT_COLUMNS]


# Kaggle's client (kaggle 2.2.5, `upload_files`) matches a resource to what it uploads by the
# top-level name only, and refuses a resource that is not a file: folders go up as archives
# (`--dir-mode zip`) that no resource can describe. So only top-level files are listed.
TOP_FILES = {
    "inputs.csv": "every crop in the release: its split group, bucket and the sha256 of its "
                  "image and annotation",
    "manifest.json": "sha256 and size of every file, the build settings, tool and library "
                     "versions",
    "validation.json": "every crop left out, with its reason",
    "README.md": "the datacard: splits, keypoint order, coordinates, formats",
    "keypoints.png": "the mean position of each keypoint, with its index and name",
}


def kaggle_metadata(*, title: str, kaggle_id: str, license_name: str, subtitle: str,
                    description: str) -> dict[str, Any]:
    """dataset-metadata.json for `kaggle datasets create -p DIR --dir-mode zip`."""
    resources: list[dict[str, Any]] = []
    for path, text in TOP_FILES.items():
        resources.append({"path": path, "description": text})
        if path == "inputs.csv":
            resources[-1]["schema"] = {"fields": inputs_schema()}
    return {
        "title": title,
        "subtitle": subtitle,
        "description": description,
        "id": kaggle_id,
        "licenses": [{"name": license_name}],
        "keywords": ["image", "computer vision", "automobiles and vehicles"],
        "resources": resources,
    }


def write_zip(root: Path, target: Path, files: Sequence[str]) -> None:
    """A deterministic zip: sorted names, fixed dates and modes; images stored, text deflated.
    Written in place: the build writes it under a temporary name and renames it."""
    with zipfile.ZipFile(target, "w") as zf:
        for rel in sorted(files):
            stored = rel.endswith((".jpg", ".png", ".npz"))
            info = _zipinfo(rel, zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED)
            with open(root / rel, "rb") as src, zf.open(info, "w", force_zip64=True) as dst:
                shutil.copyfileobj(src, dst, 1 << 20)

"""The aggregate files of a release: streams opened on first use, then COCO JSON, npz arrays and
YOLO's data.yaml assembled at the end from what was staged."""

from __future__ import annotations

import csv
import io
import json
import shutil
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from conedata.schema import CONE_COLORS, TEMPLATE
from conedata.split import SPLITS

from .archive import zipinfo
from .records import csv_columns, keypoint_layout
from .text import csv_row


class Writer:
    """The aggregate files of a release, streamed split by split as outputs arrive."""

    def __init__(self, root: Path, formats: Sequence[str], names: Sequence[str], size: int,
                 license_name: str, *, compress: bool = False) -> None:
        self.root, self.formats, self.names, self.size = root, tuple(formats), tuple(names), size
        self.license = license_name
        # npz/ deflated as np.savez_compressed writes it (np.load reads either). Level 1: the
        # demo's pixels shrink to 0.70 of their size (zlib's default 6: 0.68) in 57 % of the time.
        self.npz_method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        self.npz_level: int | None = 1 if compress else None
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
                f.write(csv_row(csv_columns(len(self.names))).encode())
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
        with zipfile.ZipFile(path, "w") as zf:
            for name, shape, dtype, raw in arrays:
                info = zipinfo(f"{name}.npy", self.npz_method, self.npz_level)
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_1_0(
                        f, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                            "shape": shape})
                    if raw.exists():
                        with open(raw, "rb") as src:
                            shutil.copyfileobj(src, f, 1 << 20)
            ids_arr = np.array(ids, dtype=f"<U{max([len(i) for i in ids] + [1])}")
            buf = io.BytesIO()
            np.lib.format.write_array(buf, ids_arr, allow_pickle=False)
            zf.writestr(zipinfo("ids.npy", self.npz_method, self.npz_level), buf.getvalue())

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

"""Cut cone crops out of full camera frames, from YOLO txt boxes or FSOCO's Supervisely JSON.

Each box grows by `pad` of its size on every side (the crop must hold the whole base plate, as
FSOCO's boxes do), is clipped to the frame and rounded outwards to whole pixels. Crops are named
`<frame stem>_<i>.<ext>` with i the box's index in its label file, so re-running is stable. A
crop's frame and colour go into `crops/<name>.json` beside the image: `conedata build` reads them
for crops whose annotation carries no `source`/`color`, so crops of one frame share a split.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from conedata.layout import crop_info_key, image_key
from conedata.schema import CONE_COLORS, CropInfo
from conedata.storage import PreconditionFailed, Store

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
PAD = 0.1  # of the box on each side: the default crop (`conedata crop --pad`)
# FSOCO's class titles; YOLO exports number them in this order unless told otherwise.
FSOCO_CLASSES = CONE_COLORS


@dataclass(frozen=True)
class Box:
    """A box in frame pixels (continuous coordinates) and its FSOCO class."""

    x0: float
    y0: float
    x1: float
    y1: float
    color: str
    truncated: bool = False


@dataclass
class CropStats:
    """Counts of a crop run."""

    frames: int = 0
    crops: int = 0
    clipped: int = 0
    empty: int = 0
    unlabelled_frames: int = 0
    unknown_class: int = 0
    unchanged: int = 0  # already in the store with the same bytes (a re-run)
    kept: int = 0  # in the store with other bytes: never replaced
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        text = (f"{self.frames} frames -> {self.crops} crops; {self.clipped} boxes clipped to the "
                f"frame, {self.empty} empty boxes skipped, {self.unlabelled_frames} frames "
                f"without labels, {self.unknown_class} boxes of unknown class (unknown_cone)")
        if self.unchanged or self.kept:
            text += (f"; {self.unchanged} crops already in the store, {self.kept} in the store "
                     "with other pixels and left as they were")
        if self.problems:
            text += "\n" + "\n".join(f"  {p}" for p in self.problems[:20])
        return text


def read_yolo(text: str, width: int, height: int, classes: Sequence[str] = FSOCO_CLASSES
              ) -> Iterator[Box | str]:
    """Boxes of a YOLO txt (`cls cx cy w h`, normalised), or a message per bad line."""
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            cls, cx, cy, w, h = int(parts[0]), *(float(p) for p in parts[1:5])
        except (ValueError, IndexError):
            yield f"line {n}: not `class cx cy w h`: {line.strip()[:60]!r}"
            continue
        color = classes[cls] if 0 <= cls < len(classes) else "unknown_cone"
        yield Box((cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width,
                  (cy + h / 2) * height, color if color in CONE_COLORS else "unknown_cone")


def read_supervisely(data: dict) -> tuple[int | None, int | None, list[Box]]:
    """(width, height, rectangle boxes) of a Supervisely annotation; bitmaps are skipped."""
    size = data.get("size") or {}
    boxes = []
    for obj in data.get("objects", []):
        if obj.get("geometryType") != "rectangle":
            continue
        (x0, y0), (x1, y1) = obj["points"]["exterior"][:2]
        title = str(obj.get("classTitle", ""))
        tags = {t.get("name") for t in obj.get("tags", []) if isinstance(t, dict)}
        boxes.append(Box(min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1),
                         title if title in CONE_COLORS else "unknown_cone", "truncated" in tags))
    return size.get("width"), size.get("height"), boxes


def crop_box(box: Box, width: int, height: int, pad: float) -> tuple[tuple[int, int, int, int], bool]:
    """The integer crop (x0, y0, x1, y1) of a padded box clipped to the frame, and whether the
    clip cut it."""
    px, py = (box.x1 - box.x0) * pad, (box.y1 - box.y0) * pad
    want = (box.x0 - px, box.y0 - py, box.x1 + px, box.y1 + py)
    # Normalised YOLO boxes come back as 116.00000000001: round outwards, but not past a hair.
    eps = 1e-6
    x0, y0 = max(0, math.floor(want[0] + eps)), max(0, math.floor(want[1] + eps))
    x1, y1 = min(width, math.ceil(want[2] - eps)), min(height, math.ceil(want[3] - eps))
    clipped = want[0] < 0 or want[1] < 0 or want[2] > width or want[3] > height
    return (x0, y0, x1, y1), clipped


def _frames(root: Path, labels: str) -> Iterator[tuple[Path, Path | None]]:
    """(frame, label file or None) pairs in name order."""
    if labels == "supervisely":
        img_dirs = sorted(p for p in root.rglob("img") if p.is_dir()) or [root]
        for d in img_dirs:
            for f in sorted(d.iterdir()):
                if f.suffix.lower() in IMAGE_EXTS:
                    ann = d.parent / "ann" / f"{f.name}.json"
                    yield f, ann if ann.exists() else None
        return
    for f in sorted(root.rglob("*")):
        if f.suffix.lower() not in IMAGE_EXTS or not f.is_file():
            continue
        candidates = [f.with_suffix(".txt")]
        parts = f.parts
        if "images" in parts:  # Ultralytics layout: .../images/x.jpg -> .../labels/x.txt
            i = len(parts) - 1 - parts[::-1].index("images")
            candidates.append(Path(*parts[:i], "labels", *parts[i + 1:]).with_suffix(".txt"))
        candidates.append(root.parent / "labels" / f"{f.stem}.txt")
        yield f, next((c for c in candidates if c.exists()), None)


def crop_frames(root: str | Path, labels: str, store: Store, *, pad: float = PAD,
                classes: Sequence[str] = FSOCO_CLASSES, quality: int = 95,
                progress: bool = False) -> CropStats:
    """Cut every labelled box of every frame under `root` into `store`."""
    from tqdm import tqdm

    if labels not in ("yolo", "supervisely"):
        raise ValueError(f"--labels is yolo or supervisely, got {labels!r}")
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root} is not a folder of frames")
    stats = CropStats()
    for frame, label in tqdm(list(_frames(root, labels)), desc="frames", unit="frame",
                             disable=not progress):
        stats.frames += 1
        if label is None:
            stats.unlabelled_frames += 1
            continue
        img = cv2.imdecode(np.fromfile(frame, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            stats.problems.append(f"{frame}: not a decodable image")
            continue
        height, width = img.shape[:2]
        if labels == "yolo":
            boxes: list[Box | str] = list(read_yolo(label.read_text(), width, height, classes))
        else:
            try:
                _, _, sly = read_supervisely(json.loads(label.read_text()))
                boxes = list(sly)
            except (ValueError, KeyError, TypeError) as e:
                stats.problems.append(f"{label}: not a Supervisely annotation ({e})")
                continue
        ext = frame.suffix.lower()
        params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext in (".jpg", ".jpeg") else []
        for i, box in enumerate(boxes):
            if isinstance(box, str):
                stats.problems.append(f"{label}: {box}")
                continue
            (x0, y0, x1, y1), clipped = crop_box(box, width, height, pad)
            if x1 <= x0 or y1 <= y0:
                stats.empty += 1
                continue
            stats.clipped += clipped
            stats.unknown_class += box.color == "unknown_cone"
            name = f"{frame.stem}_{i}{ext}"
            ok, enc = cv2.imencode(ext, img[y0:y1, x0:x1], params)
            if not ok:
                stats.problems.append(f"{frame}: cannot encode crop {i}")
                continue
            data = enc.tobytes()
            try:
                # Never over a crop already there: its annotation was made on its pixels.
                store.put(image_key(name), data, if_none_match=True)
                stats.crops += 1
            except PreconditionFailed:
                if store.read(image_key(name)) != data:
                    stats.kept += 1
                    stats.problems.append(
                        f"{image_key(name)} is already in the store with other pixels (another "
                        f"--pad, frame or box order?): left as it was; delete it to crop it again")
                    continue
                stats.unchanged += 1
            info = CropInfo.model_validate(
                {"source": frame.stem, "color": box.color, "frame": frame.name,
                 "box": (x0, y0, x1, y1), "frame_size": (width, height),
                 "truncated": box.truncated or bool(clipped)})
            store.put(crop_info_key(name), info.to_json())
    return stats

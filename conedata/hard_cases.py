"""The paper's failure cases scored apart: whole, truncated and crowded crops of a release split.

A crop is *truncated* when the detector's box cuts its cone, *crowded* when a second cone is
partly in its box: the two failures the paper names (about 3 % of its real cases). Each crop's
tags come from, in this order:

- the store's `crops/<name>.json` when `evaluate` is given the store: `truncated` (`conedata
  crop` sets it for a box clipped at the frame or tagged truncated, `demo` for a cut cone) and
  `crowded` (`demo` sets it; CropTags reads it);
- for crops no one tagged crowded: another detector box of the same frame (the records' `frame`
  and `box`) with at least CROWD_OVERLAP of its area inside this crop;
- always, and alone without a store: a point with v = 0 (not in the crop) makes the crop
  truncated, the datacard's rule for a point the box cut off. Without a store crowded is
  unknown. A cut that leaves every point in the crop (only the tip, or the plate's side) is
  then counted whole: on the demo the record says so where the points cannot.

A crop both truncated and crowded counts in both groups; `whole` is neither. The figures are
conedata.metrics' (compare), each group's own.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from conedata import crop, dataset, layout, metrics
from conedata.pool import bounded_map
from conedata.schema import NOT_IN_CROP, CropInfo, parse_crop_info
from conedata.storage import NotFound, Store, StoreError

GROUPS = ("whole", "truncated", "crowded")
CROWD_OVERLAP = 0.25  # of the other cone's (unpadded) box inside this crop: a second cone in it
RECORD_MAX = 64 * 1024
_THREADS = 8


class CropTags(CropInfo):
    """`crops/<name>.json` with the hard cases: CropInfo's fields and `crowded` (demo's tag)."""

    crowded: bool = False


@dataclass(frozen=True)
class Tags:
    """Per crop of a split: truncated, crowded (None: not known) and where they came from."""

    truncated: np.ndarray
    crowded: np.ndarray | None
    source: str


def truncated_by_points(visibility: np.ndarray) -> np.ndarray:
    """The rule that needs no tag: a crop with a point not in it (v = 0) is truncated."""
    return (np.asarray(visibility) == NOT_IN_CROP).any(axis=1)


def _record(store: Store, name: str) -> CropTags | None:
    try:
        data = store.read(layout.crop_info_key(name), limit=RECORD_MAX)
    except (NotFound, StoreError):
        return None
    info = parse_crop_info(data)  # None for an unreadable record, as every reader of crops/
    return None if info is None else CropTags.model_validate_json(data)


def _unpadded(box: tuple[int, int, int, int]) -> tuple[float, float, float, float]:
    """The detector's box inside a crop's rectangle, which `crop` grew by crop.PAD a side."""
    x0, y0, x1, y1 = box
    mx, my = (x1 - x0) * crop.PAD / (1 + 2 * crop.PAD), (y1 - y0) * crop.PAD / (1 + 2 * crop.PAD)
    return x0 + mx, y0 + my, x1 - mx, y1 - my


def crowded_by_boxes(records: list[CropTags | None]) -> np.ndarray:
    """Crops whose rectangle holds CROWD_OVERLAP or more of another box of the same frame."""
    frames: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(records):
        if r is not None and r.frame and r.box:
            frames[r.frame].append(i)
    out = np.zeros(len(records), bool)
    for members in frames.values():
        for i in members:
            a = records[i].box  # type: ignore[union-attr]
            for j in members:
                if i == j:
                    continue
                b = _unpadded(records[j].box)  # type: ignore[union-attr, arg-type]
                w = min(a[2], b[2]) - max(a[0], b[0])  # type: ignore[index]
                h = min(a[3], b[3]) - max(a[1], b[1])  # type: ignore[index]
                area = (b[2] - b[0]) * (b[3] - b[1])
                if w > 0 and h > 0 and area > 0 and w * h >= CROWD_OVERLAP * area:
                    out[i] = True
                    break
    return out


def tags(split: dataset.Split, store: Store | None = None) -> Tags:
    """The split's hard-case tags: from the store's records where it is given, else the points."""
    by_points = truncated_by_points(split.visibility)
    if store is None or not split.crops:
        return Tags(by_points, None, "points (v = 0) only; crowded not known without the store")
    records = list(bounded_map(lambda n: _record(store, n), split.crops, _THREADS))
    cut = np.array([bool(r and r.truncated) for r in records]) | by_points
    crowd = np.array([bool(r and r.crowded) for r in records]) | crowded_by_boxes(records)
    found = sum(r is not None for r in records)
    return Tags(cut, crowd, f"crop records in {store.url} ({found} of {len(records)} "
                            "crops have one) and v = 0 points")


def groups(t: Tags) -> dict[str, np.ndarray]:
    """Each group's mask: whole (neither), truncated, crowded (left out when not known)."""
    crowd = t.crowded if t.crowded is not None else np.zeros_like(t.truncated)
    out = {"whole": ~t.truncated & ~crowd, "truncated": t.truncated}
    if t.crowded is not None:
        out["crowded"] = t.crowded
    return out


def report(split: dataset.Split, found: np.ndarray, confidence: np.ndarray | None = None,
           store: Store | None = None) -> tuple[dict[str, Any], str]:
    """(JSON {"tags": source, "whole": {"crops", "overall", ...}, ...}, the printed table)."""
    t = tags(split, store)
    size = (split.size, split.size)
    out: dict[str, Any] = {"tags": t.source}
    lines = [f"hard cases (tags: {t.source}):",
             f"{'group':<10} {'crops':>6} {'mean px':>8} {'RMSE':>7} {'<=3 px':>7} {'OKS AR':>7} "
             f"{'OKS AP':>7} {'mean/whole':>10}"]
    whole_mean = None
    for name, mask in groups(t).items():
        n = int(mask.sum())
        if n == 0 or not (split.visibility[mask] > 0).any():
            out[name] = {"crops": n}
            lines.append(f"{name:<10} {n:>6}   (none)")
            continue
        conf = None if confidence is None else confidence[mask]
        res = metrics.compare(found[mask], split.keypoints[mask], split.visibility[mask], size,
                              names=split.names, confidence=conf)
        out[name] = {"crops": n, **res.as_json()}
        o = res.overall
        if name == "whole":
            whole_mean = o.mean
        ratio = (f"{o.mean / whole_mean:>9.2f}x" if whole_mean and o.mean is not None
                 else f"{'':>10}")
        ap = f"{metrics.cell(o.oks_ap, 3):>7}"
        lines.append(f"{name:<10} {n:>6} {o.mean:>8.3f} {o.rmse:>7.3f} {o.within_3px:>7.3f} "
                     f"{o.oks_ar:>7.3f} {ap} {ratio}")
    return out, "\n".join(lines)

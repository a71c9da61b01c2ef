"""What localize writes: JSON Lines shaped like eufs_msgs/ConeArrayWithCovariance, and a CSV.

One JSON line per frame: `{"frame", "method", "blue_cones", "yellow_cones", "orange_cones",
"big_orange_cones", "unknown_color_cones"}`, each list of `{"point": {"x", "y", "z"},
"covariance": [xx, xy, yx, yy]}` (m, m²; the ground-plane block, row-major, as the message's
float64[4]). Cones a method could not place are left out of it (they are in the CSV, flagged).
The CSV has one row per cone and method, every figure in it (bearing in degrees).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

from conedata.localize.run import ConeRecord
from conedata.schema import CONE_COLORS

LISTS = {"blue_cone": "blue_cones", "yellow_cone": "yellow_cones", "orange_cone": "orange_cones",
         "large_orange_cone": "big_orange_cones", "unknown_cone": "unknown_color_cones"}

CSV_COLUMNS = (
    "frame", "id", "method", "x", "y", "z", "range", "bearing", "color", "confidence_color",
    *(f"p_{c}" for c in CONE_COLORS), "disparity", "sigma_disparity", "sigma_range",
    "cov_xx", "cov_xy", "cov_yy", "cov_zz", "flags", "confidence_keypoints",
    "left_x0", "left_y0", "left_x1", "left_y1", "right_x0", "right_y0", "right_x1", "right_y1",
    "keypoints_left", "keypoints_right",
)


def _r(v: float | None, digits: int = 4) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def cone_array(frame: str, method: str, records: Iterable[ConeRecord]) -> dict[str, Any]:
    """The frame's cones of one method as a ConeArrayWithCovariance-shaped dict."""
    out: dict[str, Any] = {"frame": frame, "method": method, **{v: [] for v in LISTS.values()}}
    for r in records:
        if r.method != method or r.point is None or r.cov is None:
            continue
        g = r.cov[:2, :2]
        out[LISTS.get(r.color, "unknown_color_cones")].append({
            "point": {"x": _r(r.point[0]), "y": _r(r.point[1]), "z": _r(r.point[2])},
            "covariance": [_r(g[0, 0], 6), _r(g[0, 1], 6), _r(g[1, 0], 6), _r(g[1, 1], 6)],
            "id": r.id})
    return out


def write_jsonl_line(f: IO[str], frame: str, method: str, records: Iterable[ConeRecord]) -> None:
    f.write(json.dumps(cone_array(frame, method, records), allow_nan=False) + "\n")


def csv_row(r: ConeRecord) -> dict[str, Any]:
    p, c = r.point, r.cov
    row: dict[str, Any] = {
        "frame": r.frame, "id": r.id, "method": r.method,
        "x": _r(p[0]) if p is not None else None, "y": _r(p[1]) if p is not None else None,
        "z": _r(p[2]) if p is not None else None, "range": _r(r.range),
        "bearing": _r(math.degrees(r.bearing), 3) if r.bearing is not None else None,
        "color": r.color, "confidence_color": _r(r.probabilities.get(r.color, 0.0)),
        **{f"p_{k}": _r(r.probabilities.get(k, 0.0)) for k in CONE_COLORS},
        "disparity": _r(r.disparity), "sigma_disparity": _r(r.sigma_disparity),
        "sigma_range": _r(r.sigma_range),
        "cov_xx": _r(c[0, 0], 6) if c is not None else None,
        "cov_xy": _r(c[0, 1], 6) if c is not None else None,
        "cov_yy": _r(c[1, 1], 6) if c is not None else None,
        "cov_zz": _r(c[2, 2], 6) if c is not None else None,
        "flags": ";".join(r.flags), "confidence_keypoints": _r(r.confidence),
        "keypoints_left": json.dumps(r.keypoints_left) if r.keypoints_left else "",
        "keypoints_right": json.dumps(r.keypoints_right) if r.keypoints_right else "",
    }
    for side, box in (("left", r.box_left), ("right", r.box_right)):
        for k, v in zip(("x0", "y0", "x1", "y1"), box or (None,) * 4, strict=True):
            row[f"{side}_{k}"] = _r(v, 3)
    return row


class CsvWriter:
    """The CSV, a row per cone and method, written as frames come."""

    def __init__(self, path: str | Path) -> None:
        self._f = open(path, "w", newline="")  # noqa: SIM115 (closed by close())
        self._w = csv.DictWriter(self._f, CSV_COLUMNS)
        self._w.writeheader()

    def write(self, records: Iterable[ConeRecord]) -> None:
        for r in records:
            self._w.writerow(csv_row(r))

    def close(self) -> None:
        self._f.close()

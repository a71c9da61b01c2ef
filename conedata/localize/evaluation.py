"""Estimates against the true cones of a demo's truth.jsonl, per 5 m range bin and per method.

Each estimate belongs to a left box; the box is matched to the true cone whose left box it
overlaps most (IoU >= MIN_IOU, one box per cone), never by 3D distance, so a wrong depth is an
error and not a miss. Per bin of TRUE ground range and per method: the true cones (count), the
share placed (recall), the median and RMSE of the range error (estimated minus true ground
range), the lateral error (across the line of sight), the share of range errors within the
covariance's 1σ along the line of sight (a calibrated covariance gives about 68 %), and for the
methods with keypoints the colour: accuracy among confident calls, the unknown share, the
blue/yellow swaps. Positions compare on the ground plane (x, y): the truth is the base centre
on the ground, the estimate a point on the cone's axis.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from conedata.localize.estimate import Extrinsic
from conedata.localize.run import MODEL_METHODS, ConeRecord

BIN = 5.0
MIN_IOU = 0.3
SWAPS = {("blue_cone", "yellow_cone"), ("yellow_cone", "blue_cone")}


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass
class Pair:
    """A true cone and one method's estimate of it (None: not placed or no box)."""

    frame: str
    truth: np.ndarray  # (3,) in the output frame
    color: str
    method: str
    record: ConeRecord | None

    @property
    def true_range(self) -> float:
        return float(np.hypot(self.truth[0], self.truth[1]))

    def errors(self) -> tuple[float, float] | None:
        """(range error, lateral error) in metres, or None when not placed."""
        r = self.record
        if r is None or r.point is None:
            return None
        t = self.truth[:2]
        u = t / max(float(np.linalg.norm(t)), 1e-9)
        n = np.array([-u[1], u[0]])
        d = r.point[:2] - t
        return float(np.hypot(*r.point[:2]) - np.linalg.norm(t)), float(d @ n)


def pairs(records: Mapping[str, Sequence[ConeRecord]], truth: Mapping[str, dict],
          methods: Sequence[str], extrinsic: Extrinsic | None = None) -> list[Pair]:
    """Every true cone with a left box, once per method, with that method's estimate."""
    out = []
    for frame, rec in truth.items():
        cones = [c for c in rec["cones"] if c.get("left") and c["left"].get("box")]
        got = records.get(frame, [])
        boxes = {r.id: r.box_left for r in got}
        # Greedy by IoU: each box to at most one cone, each cone at most one box.
        cand = sorted(((iou(c["left"]["box"], b), ci, bi) for ci, c in enumerate(cones)
                       for bi, b in boxes.items()), reverse=True)
        owner: dict[int, int] = {}
        used: set[int] = set()
        for v, ci, bi in cand:
            if v < MIN_IOU:
                break
            if ci not in owner and bi not in used:
                owner[ci] = bi
                used.add(bi)
        by_key = {(r.id, r.method): r for r in got}
        for ci, c in enumerate(cones):
            p = np.asarray(c["position"], np.float64)
            if extrinsic is not None:
                p = extrinsic.rotation @ p + extrinsic.translation
            box = owner.get(ci)
            for m in methods:
                out.append(Pair(frame, p, c.get("color", "unknown_cone"), m,
                                by_key.get((box, m)) if box is not None else None))
    return out


def _figures(ps: Sequence[Pair]) -> dict[str, Any]:
    errs = [(p, e) for p in ps if (e := p.errors()) is not None]
    out: dict[str, Any] = {"count": len(ps), "placed": len(errs),
                           "recall": round(len(errs) / len(ps), 4) if ps else None}
    if errs:
        dr = np.array([e[0] for _, e in errs])
        dl = np.array([e[1] for _, e in errs])
        sig = np.array([p.record.sigma_range or 0.0 for p, _ in errs])  # type: ignore[union-attr]
        out.update(
            median_abs_range_error=round(float(np.median(np.abs(dr))), 4),
            rmse_range=round(float(np.sqrt(np.mean(dr ** 2))), 4),
            mean_range_error=round(float(np.mean(dr)), 4),
            median_abs_lateral_error=round(float(np.median(np.abs(dl))), 4),
            rmse_lateral=round(float(np.sqrt(np.mean(dl ** 2))), 4),
            within_1sigma=round(float(np.mean(np.abs(dr) <= sig)), 4),
            median_sigma_range=round(float(np.median(sig)), 4))
    # Colour comes from the keypoints: the baselines have none.
    coloured = [p for p in ps if p.record is not None and p.method in MODEL_METHODS]
    if coloured:
        calls = [(p.color, p.record.color) for p in coloured]  # type: ignore[union-attr]
        confident = [(t, c) for t, c in calls if c != "unknown_cone"]
        out["color"] = {
            "judged": len(calls),
            "accuracy_confident": round(sum(t == c for t, c in confident) / len(confident), 4)
            if confident else None,
            "unknown_share": round(1 - len(confident) / len(calls), 4),
            "swaps": sum((t, c) in SWAPS for t, c in confident),
        }
    return out


def bin_name(r: float) -> str:
    lo = int(r // BIN * BIN)
    return f"{lo}-{lo + int(BIN)}"


def evaluate(records: Mapping[str, Sequence[ConeRecord]], truth: Mapping[str, dict],
             methods: Sequence[str], extrinsic: Extrinsic | None = None) -> dict[str, Any]:
    """{"methods", "frames", "bins": {"5-10": {method: figures}}, "overall": {method: figures},
    "failure_rate": {method: share of boxes a method could not place}}."""
    ps = pairs(records, truth, methods, extrinsic)
    names = sorted({bin_name(p.true_range) for p in ps}, key=lambda s: float(s.split("-")[0]))
    out: dict[str, Any] = {"methods": list(methods), "frames": len(truth), "bins": {},
                           "overall": {}, "failure_rate": {}}
    for b in names:
        out["bins"][b] = {m: _figures([p for p in ps if p.method == m and
                                       bin_name(p.true_range) == b]) for m in methods}
    for m in methods:
        out["overall"][m] = _figures([p for p in ps if p.method == m])
        mine = [r for rs in records.values() for r in rs if r.method == m]
        out["failure_rate"][m] = round(sum(not r.ok for r in mine) / len(mine), 4) if mine else None
    return out


def _cell(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def table(result: Mapping[str, Any]) -> str:
    """The evaluation as a fixed-width table: a row per bin and method."""
    head = (f"{'bin m':>7} {'method':<10} {'cones':>5} {'recall':>6} {'med|dr|':>8} {'rmse dr':>8} "
            f"{'med|lat|':>8} {'in 1σ':>6} {'colour':>6} {'unk':>5} {'swaps':>5}")
    lines = [head]
    rows = [*((b, fig) for b, fig in result["bins"].items()), ("all", result["overall"])]
    for b, figs in rows:
        for m in result["methods"]:
            f = figs[m]
            c = f.get("color") or {}
            lines.append(
                f"{b:>7} {m:<10} {f['count']:>5} {_cell(f.get('recall'), '.3f'):>6} "
                f"{_cell(f.get('median_abs_range_error'), '.3f'):>8} "
                f"{_cell(f.get('rmse_range'), '.3f'):>8} "
                f"{_cell(f.get('median_abs_lateral_error'), '.3f'):>8} "
                f"{_cell(f.get('within_1sigma'), '.2f'):>6} "
                f"{_cell(c.get('accuracy_confident'), '.3f'):>6} "
                f"{_cell(c.get('unknown_share'), '.3f'):>5} {_cell(c.get('swaps'), 'd'):>5}")
    fr = ", ".join(f"{m} {_cell(v, '.3f')}" for m, v in result["failure_rate"].items())
    lines.append(f"failure rate (boxes not placed): {fr}")
    return "\n".join(lines)

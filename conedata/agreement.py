"""How precise each labeler is: error against gold crops and disagreement on overlap crops.

Per labeler and per keypoint, in px at the crop's own scale and normalised by the cone's height:

- gold: each labeling of a gold crop by someone other than the gold label's author (their answer
  in `gold-answers/`, their annotation, their second labeling) against the gold label;
- overlap: each crop labelled twice (`annotations/` and `second/`), the two labelings against each
  other, counted for both labelers (there is no truth: the distance is their disagreement).

Every distance comes from `conedata.metrics.compare` (points with v > 0 in both labelings). The
cone's height is estimated from the reference points with the schema's keypoint heights: the
base-to-stripe-top span over the share of the crop height it covers (for a crop cut tight around a
cone, the crop height is the cone's). `over` is the share of crops whose largest point distance
is more than `threshold` px.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import layout, metrics
from .bounded_json import load_json
from .labels import gold
from .schema import (
    KEYPOINT_NAMES,
    LARGE_CONE_HEIGHTS,
    SMALL_CONE_HEIGHTS,
    Annotation,
    SchemaError,
    parse_annotation,
)
from .storage import NotFound, Store

DEFAULT_THRESHOLD = 3.0  # px: the paper's "within 3 px"


def cone_height(ann: Annotation) -> float:
    """The cone's height in px, estimated from its base and stripe-top points (see the module)."""
    assert ann.keypoints is not None and ann.visibility is not None
    base, _, top = LARGE_CONE_HEIGHTS if ann.color == "large_orange_cone" else SMALL_CONE_HEIGHTS
    pts, vis = ann.keypoints, ann.visibility
    bottoms = [pts[i][1] for i in (0, 5) if vis[i] > 0]
    tops = [pts[i][1] for i in (2, 3) if vis[i] > 0]
    if bottoms and tops:
        span = sum(bottoms) / len(bottoms) - sum(tops) / len(tops)
        if span > 0:
            return span / (top - base)
    return float(ann.height or 1)  # no usable span: the crop's height


@dataclass(frozen=True)
class Pair:
    """One labeling of a crop (`found`, by `labeler`) against a reference (`truth`)."""

    name: str
    labeler: str
    found: Annotation
    truth: Annotation


@dataclass
class LabelerFigures:
    """One labeler's figures on one kind of comparison."""

    crops: int = 0
    mean_px: dict[str, float | None] = field(default_factory=dict)  # per keypoint, and "all"
    mean_norm: dict[str, float | None] = field(default_factory=dict)
    over: float | None = None  # share of crops with a point more than the threshold away
    over_crops: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {"crops": self.crops, "mean_px": self.mean_px, "mean_norm": self.mean_norm,
                "over": self.over, "over_crops": self.over_crops}


def _labeled(ann: Annotation | None) -> bool:
    return ann is not None and ann.status == "labeled" and ann.keypoints is not None


def figures(pairs: list[Pair], threshold: float = DEFAULT_THRESHOLD) -> LabelerFigures:
    """Mean distance per keypoint (px and / cone height) and the share of crops over `threshold`."""
    pairs = [p for p in pairs if _labeled(p.found) and _labeled(p.truth)]
    if not pairs:
        return LabelerFigures()
    try:
        got = metrics.compare(
            [p.found.keypoints for p in pairs], [p.truth.keypoints for p in pairs],
            [p.truth.visibility for p in pairs],
            [(p.truth.width or 1, p.truth.height or 1) for p in pairs],
            found_visibility=[p.found.visibility for p in pairs])
    except ValueError:  # no point placed in both labelings of any pair
        return LabelerFigures(crops=len(pairs))
    d = got.distances  # (N, K), NaN where not counted
    heights = np.array([cone_height(p.truth) for p in pairs])[:, None]
    norm = d / heights

    def mean(a: np.ndarray) -> float | None:
        a = a[~np.isnan(a)]
        return round(float(a.mean()), 4) if a.size else None

    out = LabelerFigures(crops=len(pairs))
    for j, kp in enumerate(KEYPOINT_NAMES):
        out.mean_px[kp], out.mean_norm[kp] = mean(d[:, j]), mean(norm[:, j])
    out.mean_px["all"], out.mean_norm["all"] = mean(d), mean(norm)
    worst = np.where(np.isnan(d), -math.inf, d).max(axis=1)
    over = [p.name for p, w in zip(pairs, worst, strict=True) if w > threshold]
    out.over, out.over_crops = round(len(over) / len(pairs), 4), over
    return out


def _read(store: Store, key: str) -> Annotation | None:
    try:
        return parse_annotation(store.get(key)[0])
    except (NotFound, SchemaError):
        return None


def gold_pairs(store: Store) -> list[Pair]:
    """Every labeling of a gold crop by someone other than the gold label's author."""
    out = []
    for name in gold.gold_names(store):
        truth = gold.read_gold(store, name)
        if not _labeled(truth):
            continue
        assert truth is not None
        seen: dict[str, Annotation] = dict(gold.answers(store, name))
        for key in (layout.annotation_key(name), layout.second_key(name)):
            ann = _read(store, key)
            if ann is not None and ann.labeler and ann.labeler not in seen:
                seen[ann.labeler] = ann
        for who, ann in sorted(seen.items()):
            if who != truth.labeler:
                out.append(Pair(name, who, ann, truth))
    return out


def overlap_pairs(store: Store) -> list[tuple[Pair, Pair]]:
    """Each twice-labelled crop as the pair of labelings, seen from each labeler's side."""
    out = []
    for key in store.list(layout.SECOND):
        name = layout.json_name(layout.SECOND, key)
        if name is None:
            continue
        second, first = _read(store, key), _read(store, layout.annotation_key(name))
        if not (_labeled(first) and _labeled(second)) or not first or not second:
            continue
        if not first.labeler or not second.labeler or first.labeler == second.labeler:
            continue
        out.append((Pair(name, second.labeler, second, first), Pair(name, first.labeler, first, second)))
    return out


def by_labeler(pairs: Iterable[Pair], threshold: float) -> dict[str, LabelerFigures]:
    groups: dict[str, list[Pair]] = defaultdict(list)
    for p in pairs:
        groups[p.labeler].append(p)
    return {who: figures(ps, threshold) for who, ps in sorted(groups.items())}


def max_px(found: Annotation | dict[str, Any], truth: Annotation) -> float | None:
    """The largest point distance of `found` (an annotation, or a prediction's `keypoints` and
    optional `visibility`) from `truth`, over points with v > 0 in both; None if none is."""
    if isinstance(found, dict):
        pts, vis = found.get("keypoints"), found.get("visibility") or [2] * len(KEYPOINT_NAMES)
    else:
        pts, vis = found.keypoints, found.visibility
    if pts is None or vis is None or truth.keypoints is None or truth.visibility is None:
        return None
    try:
        got = metrics.compare([pts], [truth.keypoints], [truth.visibility],
                              (truth.width or 1, truth.height or 1), found_visibility=[vis])
    except ValueError:  # nothing to compare, or a prediction of the wrong shape
        return None
    d = got.distances[0]
    return None if np.isnan(d).all() else float(np.nanmax(d))


def prediction_json(store: Store, name: str) -> dict[str, Any] | None:
    """Crop `name`'s prediction as the distance figures take it (`max_px`): any JSON object, its
    `keypoints` and optional `visibility` (a hand-made file as well as `conedata predict`'s);
    None if there is none. conedata.predict.read_prediction is the schema's reading."""
    try:
        data = load_json(store.get(layout.prediction_key(name))[0])
    except (NotFound, ValueError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) else None


def disagreements(store: Store) -> dict[str, dict[str, float]]:
    """Per crop, the largest point distance between its two labelings (`overlap`) and between
    its annotation and a model's prediction (`model`, where predictions/ has one)."""
    out: dict[str, dict[str, float]] = {"overlap": {}, "model": {}}
    for first, _ in overlap_pairs(store):
        if (d := max_px(first.found, first.truth)) is not None:
            out["overlap"][first.name] = round(d, 3)
    for key in store.list(layout.PREDICTIONS):
        name = layout.json_name(layout.PREDICTIONS, key)
        ann = _read(store, layout.annotation_key(name)) if name else None
        pred = prediction_json(store, name) if name and _labeled(ann) else None
        if name and ann is not None and pred is not None and (d := max_px(pred, ann)) is not None:
            out["model"][name] = round(d, 3)
    return out


def report(store: Store, threshold: float = DEFAULT_THRESHOLD) -> dict[str, Any]:
    """Gold error and overlap disagreement per labeler, as JSON-ready data."""
    golds = gold_pairs(store)
    overlaps = overlap_pairs(store)
    return {
        "threshold_px": threshold,
        "keypoints": list(KEYPOINT_NAMES),
        "gold": {w: f.as_json() for w, f in by_labeler(golds, threshold).items()},
        "overlap": {w: f.as_json() for w, f in
                    by_labeler([p for pair in overlaps for p in pair], threshold).items()},
        "gold_crops": len({p.name for p in golds}),
        "overlap_crops": len(overlaps),
    }


def table(rep: dict[str, Any]) -> str:
    """The report as text: one row per labeler and comparison, mean px per keypoint."""
    short = ["bL", "sbL", "stL", "stR", "sbR", "bR"]
    head = f"{'labeler':<16} {'vs':<8} {'crops':>5} " + " ".join(f"{s:>5}" for s in short) + \
        f" {'all px':>6} {'/height':>7} {'over':>6}"
    rows = [head]

    def cell(v: float | None, fmt: str = "5.2f") -> str:
        return "-".rjust(int(fmt.split(".")[0])) if v is None else format(v, fmt)

    for kind in ("gold", "overlap"):
        for who, f in rep[kind].items():
            px = f["mean_px"]
            rows.append(f"{who:<16} {kind:<8} {f['crops']:>5} "
                        + " ".join(cell(px.get(k)) for k in rep["keypoints"])
                        + f" {cell(px.get('all'), '6.2f')} {cell(f['mean_norm'].get('all'), '7.4f')}"
                        + f" {cell(None if f['over'] is None else f['over'] * 100, '5.1f')}%")
    if len(rows) == 1:
        rows.append("no gold answers or twice-labelled crops yet")
    rows.append(f"px at the crop's scale; /height = mean px over the cone's height; over = share of "
                f"crops with a point more than {rep['threshold_px']:g} px off")
    return "\n".join(rows)


def seen_by(rep: dict[str, Any], labeler: str) -> dict[str, Any]:
    """`report` as one labeler may see it: her own figures only, without the names of the crops
    (they would tell her which crops were gold or compared), the counts hers."""
    mine = {kind: {w: {**f, "over_crops": []} for w, f in rep[kind].items() if w == labeler}
            for kind in ("gold", "overlap")}
    return {**rep, **mine, "gold_crops": sum(f["crops"] for f in mine["gold"].values()),
            "overlap_crops": sum(f["crops"] for f in mine["overlap"].values())}

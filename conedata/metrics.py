"""Point-set metrics: the one comparison of two sets of keypoints (model vs human, labeler vs labeler).

Both sets are N cones x K points x (x, y) in the same pixel space (a release's crops: pixels at the
release's size; a store's annotations: the crop's own pixels). Only the points whose visibility
`v > 0` count (COCO's rule); `counted` is the set S of those (cone i, point k). With
d_ik = || found_ik - truth_ik ||_2 (Euclidean, in pixels) and s_i = sqrt(W_i * H_i) the size of
cone i's crop:

    mse          = mean over S of d_ik^2       (px^2: the squared Euclidean distance, not per axis)
    mse_per_axis = mse / 2                     (px^2: the mean over S and both coordinates of the
                                                squared coordinate error, what torch's nn.MSELoss
                                                gives on (x, y) pairs, the paper's code's figure)
    rmse         = sqrt(mse)                                    (px)
    norm_me      = mean over S of d_ik / s_i                    (unitless; at 80x80, mean px / 80)
    std          = population standard deviation of d_ik over S (px, ddof = 0)
    mean         = mean over S of d_ik                          (px)
    within_3px   = |{d_ik <= 3}| / |S|                          (the paper's "mAP")
    pck[r]       = |{d_ik <= r}| / |S|  for r in 1, 2, 3, 5 px
    oks_ar       = mean over t in T of |{OKS_i >= t}| / |cones|          (COCO's average recall)
    oks_ap       = COCO's average precision over T, the cones ranked by the model's score
    points       = |S|

T = {0.50, 0.55, ..., 0.95}. COCO's object keypoint similarity with the whole crop as the box
(area s_i^2, as the COCO export writes it) and kappa_k = 2 * sigma_k:

    OKS_i = mean over k with (i, k) in S of exp(-d_ik^2 / (2 * s_i^2 * kappa_k^2))

Each crop holds one cone and one prediction. oks_ar is the share of cones whose OKS reaches t,
averaged over T: it ignores the model's scores and is an upper bound of oks_ap, reached only when
every cone the model scores higher has the higher OKS. oks_ap is pycocotools' COCOeval on these
crops (one image, one ground truth and one detection per crop, maxDets 20, area "all"): at each
t the cones are sorted by score, high first (a stable sort: ties keep the cones' order), precision
is made monotone and read at the 101 recall levels 0, 0.01, ..., 1 (0 beyond the last reached);
oks_ap is the mean over those levels and T. A cone's score is the mean of its points'
confidences (a keypoint's own figures: that point's); without confidences (a second labeling, a
model that gives none) oks_ap is None. Cones with no counted point are left out of both (COCO
ignores a ground truth with no labelled keypoint). Per keypoint, OKS_i is the similarity of that
one point. sigma defaults to 0.025 for every point (COCO's sigma for an eye; no redundant
labelings of cones exist yet to measure it): on an 80 px crop a 4 px error then scores
exp(-1/2) = 0.61.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from conedata.schema import KEYPOINT_NAMES

PCK_RADII: tuple[int, ...] = (1, 2, 3, 5)
# COCOeval's own thresholds (np.linspace: 0.9 is 0.8999999999999999 there too) and recall levels.
OKS_THRESHOLDS: tuple[float, ...] = tuple(float(t) for t in np.linspace(0.5, 0.95, 10))
RECALL_LEVELS = np.linspace(0.0, 1.0, 101)
DEFAULT_SIGMA = 0.025
# The figures' names as scripts read them in `--json` output; each formula is in the docstring.
FIGURE_KEYS: tuple[str, ...] = (
    "mse", "mse_per_axis", "rmse", "norm_me", "std", "mean", "within_3px", "pck", "oks_ap",
    "oks_ar", "points",
)


@dataclass(frozen=True)
class Figures:
    """The named figures of one set of counted points (overall, or one keypoint's)."""

    points: int
    mse: float | None = None
    mse_per_axis: float | None = None
    rmse: float | None = None
    norm_me: float | None = None
    std: float | None = None
    within_3px: float | None = None
    pck: dict[str, float | None] = field(
        default_factory=lambda: {str(r): None for r in PCK_RADII}
    )
    oks_ap: float | None = None
    oks_ar: float | None = None
    mean: float | None = None

    def as_json(self) -> dict[str, Any]:
        """Exactly the keys of FIGURE_KEYS (a figure of no points is null)."""
        return {key: getattr(self, key) for key in FIGURE_KEYS}


@dataclass(frozen=True)
class Comparison:
    """Figures overall and per keypoint, with each counted point's distance and each cone's OKS."""

    overall: Figures
    per_keypoint: dict[str, Figures]
    distances: np.ndarray  # (N, K) px, NaN where the point is not counted
    oks: np.ndarray  # (N,), NaN for a cone with no counted point

    def as_json(self) -> dict[str, Any]:
        """`{"overall": {...}, "per_keypoint": {name: {...}}}` with FIGURE_KEYS in each."""
        return {
            "overall": self.overall.as_json(),
            "per_keypoint": {name: f.as_json() for name, f in self.per_keypoint.items()},
        }


def _as_array(name: str, value: Any, shape_tail: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = ("N",) + shape_tail
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def average_precision(similarity: np.ndarray, scores: np.ndarray) -> float:
    """COCOeval's AP of one detection per ground truth: `similarity` (M,) OKS, `scores` (M,)."""
    m = len(similarity)
    order = np.argsort(-scores, kind="mergesort")  # COCOeval's sort: ties keep their order
    ranked = similarity[order]
    per_threshold = []
    for t in OKS_THRESHOLDS:
        tp = np.cumsum(ranked >= t, dtype=np.float64)
        fp = np.arange(1, m + 1) - tp
        recall = tp / m
        precision = tp / (tp + fp + np.spacing(1))
        precision = np.maximum.accumulate(precision[::-1])[::-1]  # monotone, as COCOeval
        at = np.searchsorted(recall, RECALL_LEVELS, side="left")
        reached = at < m
        per_threshold.append(np.where(reached, precision[np.minimum(at, m - 1)], 0.0).mean())
    return float(np.mean(per_threshold))


def _figures(d: np.ndarray, scale: np.ndarray, similarity: np.ndarray,
             scores: np.ndarray | None) -> Figures:
    """Figures of counted distances `d` (px) with their crop sizes, and the cones' similarities
    with their scores (None: no AP)."""
    if d.size == 0:
        return Figures(points=0)
    sq = d * d
    mse = float(sq.mean())
    return Figures(
        points=int(d.size),
        mse=mse,
        mse_per_axis=mse / 2,
        rmse=math.sqrt(mse),
        norm_me=float((d / scale).mean()),
        std=float(d.std()),
        within_3px=float((d <= 3).mean()),
        pck={str(r): float((d <= r).mean()) for r in PCK_RADII},
        oks_ap=None if scores is None else average_precision(similarity, scores),
        oks_ar=float(np.mean([(similarity >= t).mean() for t in OKS_THRESHOLDS])),
        mean=float(d.mean()),
    )


def compare(
    found: Any,
    truth: Any,
    visibility: Any,
    size: Any,
    *,
    names: Sequence[str] | None = None,
    sigmas: Sequence[float] | float = DEFAULT_SIGMA,
    found_visibility: Any = None,
    confidence: Any = None,
) -> Comparison:
    """Compare `found` (N, K, 2) with `truth` (N, K, 2) where `visibility` (N, K) of truth is > 0.

    `size` is one (W, H) for every cone or (N, 2), in the points' pixels. `found_visibility`, when
    `found` is a second labeling, also leaves out the points it did not place (v = 0).
    `confidence` (N, K), the model's per point, ranks the cones for oks_ap (None: no oks_ap).
    `names` defaults to the schema's six keypoints. Raises ValueError when no point counts.
    """
    truth_arr = np.asarray(truth, dtype=np.float64)
    if truth_arr.ndim != 3 or truth_arr.shape[2] != 2:
        raise ValueError(f"truth must have shape (N, K, 2), got {truth_arr.shape}")
    n, k, _ = truth_arr.shape
    found_arr = _as_array("found", found, (k, 2))
    vis = _as_array("visibility", visibility, (k,))
    if found_arr.shape[0] != n or vis.shape[0] != n:
        raise ValueError(
            f"found, truth and visibility must hold the same cones, got "
            f"{found_arr.shape[0]}, {n}, {vis.shape[0]}"
        )
    names = tuple(names) if names is not None else KEYPOINT_NAMES
    if len(names) != k:
        raise ValueError(f"{k} keypoints but {len(names)} names")
    sizes = np.broadcast_to(np.asarray(size, dtype=np.float64), (n, 2))
    if (sizes <= 0).any():
        raise ValueError("every crop size must be positive")
    sig = np.broadcast_to(np.asarray(sigmas, dtype=np.float64), (k,))
    counted = vis > 0
    if found_visibility is not None:
        counted &= _as_array("found_visibility", found_visibility, (k,)) > 0
    if not counted.any():
        raise ValueError("no point with visibility > 0 to compare")
    conf = None if confidence is None else _as_array("confidence", confidence, (k,))
    if conf is not None and (conf.shape[0] != n or not np.isfinite(conf).all()):
        raise ValueError(f"confidence must be finite, one row per cone ({n}), got {conf.shape}")

    dist = np.linalg.norm(found_arr - truth_arr, axis=2)
    scale = np.sqrt(sizes[:, 0] * sizes[:, 1])  # (N,)
    kappa = 2.0 * sig
    sim = np.exp(-(dist**2) / (2.0 * scale[:, None] ** 2 * kappa[None, :] ** 2))  # (N, K)
    per_cone = counted.sum(axis=1)
    with np.errstate(invalid="ignore"):
        oks = np.where(per_cone > 0, (sim * counted).sum(axis=1) / np.maximum(per_cone, 1), np.nan)
    scale_nk = np.broadcast_to(scale[:, None], (n, k))
    has_cone = per_cone > 0
    cone_score = None if conf is None else conf.mean(axis=1)[has_cone]
    overall = _figures(dist[counted], scale_nk[counted], oks[has_cone], cone_score)
    per_keypoint = {
        name: _figures(
            dist[counted[:, j], j], scale[counted[:, j]], sim[counted[:, j], j],
            None if conf is None else conf[counted[:, j], j],
        )
        for j, name in enumerate(names)
    }
    return Comparison(
        overall=overall,
        per_keypoint=per_keypoint,
        distances=np.where(counted, dist, np.nan),
        oks=oks,
    )


def cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


# (header, width, digits, the figure): the printed table; every figure is a key of as_json too.
COLUMNS: tuple[tuple[str, int, int, str], ...] = (
    ("MSE", 8, 3, "mse"), ("MSE/axis", 8, 3, "mse_per_axis"), ("RMSE", 7, 3, "rmse"),
    ("NormME", 7, 4, "norm_me"), ("Std", 7, 3, "std"), ("mean", 7, 3, "mean"),
    ("<=3px", 6, 3, "within_3px"), ("PCK@1", 6, 3, "pck.1"), ("@2", 6, 3, "pck.2"),
    ("@5", 6, 3, "pck.5"), ("OKS AP", 6, 3, "oks_ap"), ("OKS AR", 6, 3, "oks_ar"),
)


def figure(f: Figures, key: str) -> float | None:
    """One figure of `f` by its JSON name; "pck.r" is pck[r]."""
    if key.startswith("pck."):
        return f.pck[key[4:]]
    return getattr(f, key)


def table(result: Comparison, unit: str = "px") -> str:
    """The paper's table as text, one row per keypoint and one overall, formulas named below it."""
    rows = [f"{'keypoint':<20} {'points':>6} " + " ".join(f"{h:>{w}}" for h, w, _, _ in COLUMNS)]
    for name, f in [*result.per_keypoint.items(), ("overall", result.overall)]:
        rows.append(f"{name:<20} {f.points:>6} " + " ".join(
            f"{cell(figure(f, key), digits):>{w}}" for _, w, digits, key in COLUMNS))
    rows.append(
        f"d = Euclidean distance in {unit}, points with v > 0 only; MSE = mean d^2 (the squared "
        "distance), MSE/axis = MSE / 2 (per coordinate, as torch's nn.MSELoss), RMSE = sqrt(MSE), "
        "NormME = mean d / sqrt(W*H), Std = population std of d, <=3px and PCK@r = share with "
        "d <= r; OKS with sigma "
        f"{DEFAULT_SIGMA} for every point, box = whole crop, t = 0.50:0.05:0.95: OKS AR = mean "
        "over t of the share of cones with OKS >= t, OKS AP = COCOeval's average precision with "
        "the cones ranked by mean point confidence (- without confidences)"
    )
    return "\n".join(rows)

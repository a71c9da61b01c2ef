"""Point-set metrics: the one comparison of two sets of keypoints (model vs human, labeler vs labeler).

Both sets are N cones x K points x (x, y) in the same pixel space (a release's crops: pixels at the
release's size; a store's annotations: the crop's own pixels). Only the points whose visibility
`v > 0` count (COCO's rule); `counted` is the set S of those (cone i, point k). With
d_ik = || found_ik - truth_ik ||_2 (Euclidean, in pixels) and s_i = sqrt(W_i * H_i) the size of
cone i's crop:

    mse        = mean over S of d_ik^2                       (px^2: squared distance, not per axis)
    rmse       = sqrt(mse)                                    (px)
    norm_me    = mean over S of d_ik / s_i                    (unitless; at 80x80, mean px / 80)
    std        = population standard deviation of d_ik over S (px, ddof = 0)
    within_3px = |{d_ik <= 3}| / |S|                          (the paper's "mAP")
    pck[r]     = |{d_ik <= r}| / |S|  for r in 1, 2, 3, 5 px
    oks_ap     = mean over t in {0.50, 0.55, ..., 0.95} of |{OKS >= t}| / |cones|
    points     = |S|

COCO's object keypoint similarity with the whole crop as the box (area s_i^2, as the COCO export
writes it) and kappa_k = 2 * sigma_k:

    OKS_i = mean over k with (i, k) in S of exp(-d_ik^2 / (2 * s_i^2 * kappa_k^2))

Each crop holds one cone and one prediction, so nothing is ranked: at a threshold t the precision
equals the recall, the share of cones whose OKS reaches t, and oks_ap is that share averaged over
COCO's ten thresholds. Per keypoint, OKS_i is the similarity of that one point. sigma defaults to
0.025 for every point (COCO's sigma for an eye; no redundant labelings of cones exist yet to
measure it): on an 80 px crop a 4 px error then scores exp(-1/2) = 0.61.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from conedata.schema import KEYPOINT_NAMES

PCK_RADII: tuple[int, ...] = (1, 2, 3, 5)
OKS_THRESHOLDS: tuple[float, ...] = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))
DEFAULT_SIGMA = 0.025
# The figures' names as scripts read them in `--json` output; each formula is in the docstring.
FIGURE_KEYS: tuple[str, ...] = (
    "mse", "rmse", "norm_me", "std", "within_3px", "pck", "oks_ap", "points",
)


@dataclass(frozen=True)
class Figures:
    """The named figures of one set of counted points (overall, or one keypoint's)."""

    points: int
    mse: float | None = None
    rmse: float | None = None
    norm_me: float | None = None
    std: float | None = None
    within_3px: float | None = None
    pck: dict[str, float | None] = field(
        default_factory=lambda: {str(r): None for r in PCK_RADII}
    )
    oks_ap: float | None = None
    # The mean distance in px: printed beside the table, not one of the paper's figures.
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


def _figures(d: np.ndarray, scale: np.ndarray, similarity: np.ndarray, cones: int) -> Figures:
    """Figures of counted distances `d` (px) with their crop sizes and similarities."""
    if d.size == 0:
        return Figures(points=0)
    sq = d * d
    mse = float(sq.mean())
    return Figures(
        points=int(d.size),
        mse=mse,
        rmse=math.sqrt(mse),
        norm_me=float((d / scale).mean()),
        std=float(d.std()),
        within_3px=float((d <= 3).mean()),
        pck={str(r): float((d <= r).mean()) for r in PCK_RADII},
        oks_ap=float(np.mean([(similarity >= t).sum() / cones for t in OKS_THRESHOLDS])),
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
) -> Comparison:
    """Compare `found` (N, K, 2) with `truth` (N, K, 2) where `visibility` (N, K) of truth is > 0.

    `size` is one (W, H) for every cone or (N, 2), in the points' pixels. `found_visibility`, when
    `found` is a second labeling, also leaves out the points it did not place (v = 0). `names`
    defaults to the schema's six keypoints. Raises ValueError when no point counts.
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

    dist = np.linalg.norm(found_arr - truth_arr, axis=2)
    scale = np.sqrt(sizes[:, 0] * sizes[:, 1])  # (N,)
    kappa = 2.0 * sig
    sim = np.exp(-(dist**2) / (2.0 * scale[:, None] ** 2 * kappa[None, :] ** 2))  # (N, K)
    per_cone = counted.sum(axis=1)
    with np.errstate(invalid="ignore"):
        oks = np.where(per_cone > 0, (sim * counted).sum(axis=1) / np.maximum(per_cone, 1), np.nan)
    scale_nk = np.broadcast_to(scale[:, None], (n, k))
    has_cone = per_cone > 0
    overall = _figures(dist[counted], scale_nk[counted], oks[has_cone], int(has_cone.sum()))
    per_keypoint = {
        name: _figures(
            dist[counted[:, j], j], scale[counted[:, j]], sim[counted[:, j], j],
            int(counted[:, j].sum()),
        )
        for j, name in enumerate(names)
    }
    return Comparison(
        overall=overall,
        per_keypoint=per_keypoint,
        distances=np.where(counted, dist, np.nan),
        oks=oks,
    )


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table(result: Comparison, unit: str = "px") -> str:
    """The paper's table as text, one row per keypoint and one overall, formulas named below it."""
    head = (
        f"{'keypoint':<20} {'points':>6} {'MSE':>8} {'RMSE':>7} {'NormME':>7} {'Std':>7} "
        f"{'mean':>7} {'<=3px':>6} {'PCK@1':>6} {'@2':>6} {'@5':>6} {'OKS AP':>6}"
    )
    rows = [head]
    for name, f in [*result.per_keypoint.items(), ("overall", result.overall)]:
        rows.append(
            f"{name:<20} {f.points:>6} {_cell(f.mse, 3):>8} {_cell(f.rmse, 3):>7} "
            f"{_cell(f.norm_me, 4):>7} {_cell(f.std, 3):>7} {_cell(f.mean, 3):>7} "
            f"{_cell(f.within_3px, 3):>6} {_cell(f.pck['1'], 3):>6} {_cell(f.pck['2'], 3):>6} "
            f"{_cell(f.pck['5'], 3):>6} {_cell(f.oks_ap, 3):>6}"
        )
    rows.append(
        f"d = Euclidean distance in {unit}, points with v > 0 only; MSE = mean d^2, RMSE = sqrt(MSE), "
        "NormME = mean d / sqrt(W*H), Std = population std of d, <=3px and PCK@r = share with "
        "d <= r, OKS AP = mean over t = 0.50:0.05:0.95 of the share of cones with OKS >= t "
        f"(sigma {DEFAULT_SIGMA}, box = whole crop)"
    )
    return "\n".join(rows)

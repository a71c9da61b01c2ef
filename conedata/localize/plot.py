"""The evaluation's plots (matplotlib, Agg): error against range per method, and a bird's-eye
view of one frame with the true cones, the estimates and their 1σ error ellipses."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from conedata.localize.evaluation import Pair
from conedata.localize.run import ConeRecord

COLOURS = {"blue_cone": "#1f4fd1", "yellow_cone": "#e0b000", "orange_cone": "#f07020",
           "large_orange_cone": "#c04000", "unknown_cone": "#808080"}
# Issue 29's targets for the median |range error| per 5 m bin, drawn for reference.
TARGETS = {(0, 5): 0.08, (5, 10): 0.15, (10, 15): 0.35, (15, 20): 0.7}
METHOD_STYLE = {"keypoints": ("#2a9d8f", "o"), "robust": ("#e76f51", "s"),
                "box": ("#6c757d", "^"), "sift": ("#8e44ad", "v")}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_vs_range(ps: Sequence[Pair], path: str | Path) -> Path:
    """|range error| against true range, a dot per cone and the median per 2.5 m per method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    methods = list(dict.fromkeys(p.method for p in ps))
    for m in methods:
        col, mark = METHOD_STYLE.get(m, ("k", "."))
        pts = [(p.true_range, abs(e[0])) for p in ps if p.method == m and (e := p.errors())]
        if not pts:
            continue
        r, e = np.array(pts).T
        # Clipped to the plotted range: a wild estimate shows on the top edge, not as a
        # y axis stretched to 10^5 m.
        ax.scatter(r, np.clip(e, 1e-3, 9.0), s=9, alpha=0.35, color=col, marker=mark)
        edges = np.arange(0, max(r.max(), 5) + 2.5, 2.5)
        mid, med = [], []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (r >= lo) & (r < hi)
            if sel.sum() >= 3:
                mid.append((lo + hi) / 2)
                med.append(np.median(e[sel]))
        ax.plot(mid, med, color=col, lw=2, label=f"{m} (median per 2.5 m)")
    for i, ((lo, hi), v) in enumerate(TARGETS.items()):
        ax.hlines(v, lo, hi, colors="k", linestyles="--", lw=1.2,
                  label="target median (issue 29)" if i == 0 else None)
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 10)
    ax.set_xlabel("true ground range (m)")
    ax.set_ylabel("|range error| (m, log; clipped at 1 mm and 9 m)")
    ax.set_title("Range error against range, per method")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(plt, fig, path)


def _save(plt: Any, fig: Any, path: str | Path) -> Path:
    out = Path(path)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def birds_eye(frame: str, truth: dict, records: Sequence[ConeRecord], path: str | Path,
              methods: Sequence[str] = ("robust", "keypoints"),
              matched: Sequence[Pair] = ()) -> Path:
    """One frame from above: forward up, left on the left; true cones as filled circles in
    their colour, estimates as crosses with their 1σ ellipses (ground-plane covariance) and a
    thin line to the true cone each was matched to."""
    plt = _pyplot()
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(7, 8), dpi=110)
    for c in truth["cones"]:
        x, y = c["position"][:2]
        ax.scatter([-y], [x], s=40, color=COLOURS.get(c["color"], "k"), edgecolor="k",
                   linewidth=0.5, zorder=3)
    shown = [m for m in methods if any(r.method == m for r in records)][:1] or \
        list(dict.fromkeys(r.method for r in records))[:1]
    matched = [p for p in matched if p.method in (*shown, "box")]
    for p in matched:
        if p.record is not None and p.record.point is not None:
            col, _ = METHOD_STYLE.get(p.method, ("k", "."))
            ax.plot([-p.truth[1], -p.record.point[1]], [p.truth[0], p.record.point[0]],
                    color=col, lw=0.6, alpha=0.7)
    for m in ["box", *shown]:  # the baseline first, the shown method drawn over it
        col, _ = METHOD_STYLE.get(m, ("k", "."))
        top = 5 if m != "box" else 4
        for r in records:
            if r.method != m or r.point is None or r.cov is None:
                continue
            x, y = r.point[:2]
            ax.scatter([-y], [x], marker="x", s=30, color=col, zorder=top,
                       label=m if r is next(q for q in records if q.method == m and q.point
                                            is not None) else None)
            # The ground block in plot axes (-y, x): swap and flip the covariance to match.
            g = r.cov[:2, :2]
            c2 = np.array([[g[1, 1], -g[0, 1]], [-g[0, 1], g[0, 0]]])
            vals, vecs = np.linalg.eigh(c2)
            vals = np.maximum(vals, 0)
            ang = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            ax.add_patch(Ellipse((-y, x), 2 * np.sqrt(vals[1]), 2 * np.sqrt(vals[0]), angle=ang,
                                 fill=False, color=col, lw=1.4 if m != "box" else 0.8,
                                 alpha=0.9, zorder=top))
    ax.scatter([0], [0], marker="^", s=80, color="k", label="left camera")
    ax.set_xlabel("right of the left camera (m)  [= −y]")
    ax.set_ylabel("forward (m)  [= x]")
    ax.set_title(f"Frame {frame}: true cones (dots), estimates (x) with 1σ ellipses")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(plt, fig, path)


FILES = ("error_vs_range.png", "birds_eye.png")  # what `draw` writes into its folder


def draw(ps: Sequence[Pair], truth: Mapping[str, dict],
         records: Mapping[str, Sequence[ConeRecord]], folder: str | Path) -> list[Path]:
    """Both plots into `folder`: error_vs_range.png, birds_eye.png (the frame with most cones)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    out = [error_vs_range(ps, d / FILES[0])]
    if truth:
        frame = max(truth, key=lambda f: (len(truth[f]["cones"]), f))
        out.append(birds_eye(frame, truth[frame], records.get(frame, []), d / FILES[1],
                             matched=[p for p in ps if p.frame == frame]))
    return out

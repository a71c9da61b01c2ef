"""`conedata report`: one self-contained HTML page about a store or a release.

Counts by split, status, reject reason, colour and labeler; the crop size histogram; the mean
cone shape with each point's spread; a contact sheet of random crops per split with their points
and skeleton; and a gallery of the worst geometry scores. Plots are matplotlib PNGs and crops are
JPEGs, all embedded as base64, so the file can be mailed or attached to a pull request.
"""

from __future__ import annotations

import base64
import functools
import io
import json
import random
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import jinja2
import numpy as np

from conedata import dataset, geometry, layout, pool, validate
from conedata.schema import (
    CONE_COLORS,
    KEYPOINT_COLORS,
    KEYPOINT_NAMES,
    SKELETON,
    STRIPE_IDX,
    point_name,
)
from conedata.split import DEFAULT_SALT, SPLITS, assign, group_of
from conedata.storage import Store, StoreError

SHEET = 16  # crops per split on the contact sheet
WORST = 12
TILE = 120
CONE_RGB = {"blue_cone": "#2f6fd6", "yellow_cone": "#e8c31a", "orange_cone": "#f07f1a",
            "large_orange_cone": "#c4500c", "unknown_cone": "#8a8a8a"}


@dataclass
class Entry:
    """One crop (or release image) as the report sees it."""

    name: str
    split: str
    status: str  # labeled, rejected, unlabelled
    reason: str | None = None
    color: str | None = None
    labeler: str | None = None
    width: int | None = None
    height: int | None = None
    points: list[tuple[float, float]] | None = None  # in the pixels of this image
    visibility: list[int] | None = None
    rotation: int = 0
    load: Callable[[], bytes] | None = None
    score: float | None = None
    warnings: list[str] = field(default_factory=list)


@dataclass
class Data:
    title: str
    subtitle: str
    entries: list[Entry]  # one per crop (unrotated)
    images: list[Entry]  # what the contact sheet samples from (all outputs for a release)
    sizes: list[tuple[int, int]]  # original crop sizes
    notes: list[str] = field(default_factory=list)
    agreement: dict[str, Any] | None = None  # conedata.agreement.report of a store


def from_store(store: Store, *, salt: str = DEFAULT_SALT, ratios: Sequence[int] = (70, 20, 10),
               threads: int = pool.THREADS) -> Data:
    """Every crop of a store as a build would see it: a labelled crop that the build leaves out
    (undecodable image, wrong size, duplicate...) is counted as dropped, with its reason, so
    this runs validate's full check (every image is read)."""
    lst = validate.listing(store)
    dropped = build_errors(validate.validate(store, threads=threads))
    keys = [layout.annotation_key(n) for n in lst.annotated]
    entries = []

    def loader(name: str) -> Callable[[], bytes]:
        return lambda: store.get(layout.image_key(name))[0]

    def read(key: str) -> bytes | Exception:
        try:
            return store.get(key)[0]
        except StoreError as e:  # shown as a problem, the report still renders
            return e

    datas = pool.bounded_map(read, keys, threads)
    for name, data in zip(lst.annotated, datas, strict=True):
        ann = validate.parse(layout.annotation_key(name), data) if isinstance(data, bytes) else None
        if ann is None or isinstance(ann, validate.Problem):
            entries.append(Entry(name, "-", "invalid", reason=getattr(ann, "reason", "unreadable")))
            continue
        split = assign(group_of(name, ann.source), salt, ratios)
        status: str = ann.status
        reason: str | None = ann.reject_reason
        if status == "labeled" and name in dropped:
            status, reason = "dropped", dropped[name]
        e = Entry(name, split, status, reason=reason, color=ann.color,
                  labeler=ann.labeler, width=ann.width, height=ann.height,
                  load=loader(name) if name in lst.images else None)
        if status == "labeled" and ann.keypoints:
            e.points, e.visibility = list(ann.keypoints), list(ann.visibility or [])
        entries.append(e)
    for name in lst.unlabelled:
        entries.append(Entry(name, assign(name, salt, ratios), "unlabelled", load=loader(name)))
    sizes = [(e.width, e.height) for e in entries if e.width and e.height]
    return Data(title=f"Store {store.url}", subtitle=f"{len(lst.images)} images, "
                f"{len(lst.annotated)} annotations; splits as a build with salt {salt!r} would "
                "assign them", entries=entries,
                images=[e for e in entries if e.status == "labeled" and e.load], sizes=sizes,
                notes=[f"{p.reason}: {p.key}" for p in lst.problems if p.reason == "stray_file"])


def build_errors(rep: dict[str, Any]) -> dict[str, str]:
    """Crop name -> the first error reason that keeps it out of a release, from validate's report."""
    out: dict[str, str] = {}
    for p in rep["problems"]:
        if p["severity"] != "error":
            continue
        name = layout.annotation_name(p["key"])
        if name is None and p["key"].startswith(layout.IMAGES):
            name = layout.image_name(p["key"])
        if name is not None:
            out.setdefault(name, p["reason"])
    return out


def from_release(root: str | Path) -> Data:
    """A release as `conedata.dataset` reads it: the native labels, inputs.csv, the manifest
    and the validation report."""
    root = Path(root)
    manifest = dataset.manifest(root)
    cfg = manifest["config"]
    if "native" not in cfg["formats"]:
        raise ValueError(f"{root} has no native format; rebuild with --formats native,...")
    images, entries = [], []
    for split in SPLITS:
        for r in dataset.rows(root, split).values():
            e = Entry(r["id"], split, "labeled", color=r["color"], labeler=r["labeler"] or None,
                      width=r["width"], height=r["height"],
                      points=[(float(x), float(y)) for x, y in r["keypoints"]],
                      visibility=list(r["visibility"]), rotation=r["rotation"],
                      load=(root / "native" / split / r["image"]).read_bytes)
            images.append(e)
            if r["rotation"] == 0 and r["variant"] == 0 and not r["mirrored"]:
                entries.append(e)
    for p in dataset.validation(root)["problems"]:
        if p["reason"].startswith("rejected:"):
            entries.append(Entry(p["key"], "-", "rejected", reason=p["reason"].split(":", 1)[1]))
        elif p["reason"] == "unlabelled":
            entries.append(Entry(p["key"], "-", "unlabelled"))
        elif p["severity"] == "error":
            entries.append(Entry(p["key"], "-", "dropped", reason=p["reason"]))
    sizes = [(int(r["width"]), int(r["height"])) for r in dataset.inputs(root)
             if r.get("width") and r.get("height")]
    # The folder's full path: the title of a folder named "release" read "Release release".
    return Data(title=f"Release {root.resolve()}", subtitle=f"{manifest['tool']}: size "
                f"{cfg['size']}, rotations {cfg['rotations']} on {', '.join(cfg['augment_splits'])}"
                f", split {cfg['split']} (salt {cfg['salt']!r})", entries=entries, images=images,
                sizes=sizes)


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _bars(ax: Any, counts: Counter[str], title: str, colors: dict[str, str] | None = None,
          order: Sequence[str] | None = None) -> None:
    keys = [k for k in (order or []) if k in counts] + sorted(k for k in counts if k not in (order or []))
    vals = [counts[k] for k in keys]
    ax.barh(keys[::-1], vals[::-1], color=[(colors or {}).get(k, "#5b7db1") for k in keys[::-1]])
    for i, v in enumerate(vals[::-1]):
        ax.text(v, i, f" {v}", va="center", fontsize=9)
    ax.set_title(title, fontsize=11, loc="left")
    ax.spines[["top", "right"]].set_visible(False)
    ax.set_xlim(0, max(vals + [1]) * 1.18)
    ax.tick_params(labelsize=9)


def counts_plot(data: Data) -> str:
    import matplotlib.pyplot as plt

    crops = data.entries
    labeled = [e for e in crops if e.status == "labeled"]
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.4))
    _bars(axes[0, 0], Counter(e.split for e in labeled), "labelled crops by split",
          {"train": "#4c72b0", "val": "#dd8452", "test": "#55a868"}, SPLITS)
    _bars(axes[0, 1], Counter(e.status for e in crops), "crops by status",
          {"labeled": "#55a868", "rejected": "#c44e52", "unlabelled": "#8c8c8c",
           "dropped": "#8172b3", "invalid": "#8172b3"},
          ("labeled", "rejected", "unlabelled", "dropped", "invalid"))
    left_out = Counter(f"{e.reason or '?'}" + ("" if e.status == "rejected" else " (error)")
                       for e in crops if e.status in ("rejected", "dropped", "invalid"))
    _bars(axes[0, 2], Counter(dict(left_out.most_common(14))), "left out: rejected by reason, "
          "or error", {k: "#8172b3" for k in left_out if k.endswith("(error)")})
    _bars(axes[1, 0], Counter(e.color or "none" for e in labeled), "labelled crops by colour",
          CONE_RGB, CONE_COLORS)
    by_labeler = Counter(e.labeler for e in crops if e.labeler and e.status in ("labeled", "rejected"))
    top = Counter(dict(by_labeler.most_common(12)))
    _bars(axes[1, 1], top, "crops labelled or rejected, by labeler (top 12)")
    ax = axes[1, 2]
    if data.sizes:
        sides = [max(w, h) for w, h in data.sizes]
        ax.hist(sides, bins=30, color="#4c72b0")
        ax.axvline(10, color="#c44e52", ls="--", lw=1, label="10 px: smaller crops are dropped")
        ax.legend(fontsize=8, frameon=False)
        ax.set_title("crop size (longer side, px)", fontsize=11, loc="left")
        ax.spines[["top", "right"]].set_visible(False)
    else:
        ax.axis("off")
    fig.tight_layout()
    return _png(fig)


def shape_plot(data: Data) -> str | None:
    """Every unrotated labelled point normalised to its crop, the means, the skeleton."""
    import matplotlib.pyplot as plt

    pts = [(np.array(e.points) / [e.width, e.height], e.visibility) for e in data.entries
           if e.points and e.width and e.height and e.rotation == 0]
    if not pts:
        return None
    k = len(pts[0][0])
    which = range(len(KEYPOINT_NAMES)) if k == len(KEYPOINT_NAMES) else STRIPE_IDX
    colors = [KEYPOINT_COLORS[j] for j in which]
    fig, ax = plt.subplots(figsize=(5.2, 6))
    means = []
    for i in range(k):
        p = np.array([q[i] for q, v in pts if v and v[i]])
        if not len(p):
            means.append((np.nan, np.nan))
            continue
        ax.scatter(p[:, 0], p[:, 1], s=4, alpha=0.15, color=colors[i], lw=0)
        m, sd = p.mean(axis=0), p.std(axis=0)
        means.append(tuple(m))
        ax.add_patch(plt.matplotlib.patches.Ellipse(m, 2 * sd[0], 2 * sd[1], fill=False,
                                                    color=colors[i], lw=1.5))
        ax.scatter([m[0]], [m[1]], s=60, color=colors[i], edgecolor="black", zorder=3,
                   label=f"{point_name(which[i])}  (sd {sd[0]:.3f}, {sd[1]:.3f})")
    idx = {kk: j for j, kk in enumerate(which)}
    for a, b in SKELETON:
        if a in idx and b in idx:
            (x0, y0), (x1, y1) = means[idx[a]], means[idx[b]]
            ax.plot([x0, x1], [y0, y1], color="#444", lw=1.2, zorder=2)
    ax.set_xlim(0, 1)
    ax.set_ylim(1, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("x / crop width")
    ax.set_ylabel("y / crop height")
    ax.set_title(f"mean cone shape over {len(pts)} crops (ellipses: 1 sd)", fontsize=11, loc="left")
    ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, -0.42), ncol=1, frameon=False)
    return _png(fig)


def draw(e: Entry, tile: int = TILE) -> str | None:
    """The crop scaled to a tile, with its points and skeleton, as a base64 JPEG."""
    if e.load is None:
        return None
    try:
        img = validate.decode(e.name, e.load())
    except Exception:
        return None
    if isinstance(img, validate.Problem):
        return None
    h, w = img.shape[:2]
    s = tile / max(w, h)
    big = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_LINEAR)
    if e.points:
        k = len(e.points)
        colors = KEYPOINT_COLORS if k == 6 else KEYPOINT_COLORS[1:5]
        pts = [(int(round(x * s * 4)), int(round(y * s * 4))) for x, y in e.points]  # 2 bits subpixel
        idx = {kk: j for j, kk in enumerate(range(6) if k == 6 else (1, 2, 3, 4))}
        for a, b in SKELETON:
            if a in idx and b in idx:
                cv2.line(big, pts[idx[a]], pts[idx[b]], (255, 255, 255), 1, cv2.LINE_AA, shift=2)
        for (px, py), c, v in zip(pts, colors, e.visibility or [2] * k, strict=True):
            if not v:
                continue
            bgr = tuple(int(c[j:j + 2], 16) for j in (5, 3, 1))
            cv2.circle(big, (px, py), 12, (0, 0, 0), -1, cv2.LINE_AA, shift=2)
            cv2.circle(big, (px, py), 9, bgr, -1 if v == 2 else 1, cv2.LINE_AA, shift=2)
    canvas = np.full((tile, tile, 3), 40, np.uint8)
    y0, x0 = (tile - big.shape[0]) // 2, (tile - big.shape[1]) // 2
    canvas[y0:y0 + big.shape[0], x0:x0 + big.shape[1]] = big
    return base64.b64encode(cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()).decode()


def _tile(e: Entry, caption: str) -> dict[str, str] | None:
    """A crop's tile for the page's sheets (None for one that does not decode)."""
    jpeg = draw(e)
    return None if jpeg is None else {"jpeg": jpeg, "name": e.name, "caption": caption}


def _tiles(pairs: Sequence[tuple[Entry, str]]) -> list[dict[str, str]]:
    return [t for t in (_tile(e, caption) for e, caption in pairs) if t is not None]


def worst(data: Data, n: int = WORST) -> list[Entry]:
    scored = []
    for e in data.entries:
        if e.points and e.width and e.height and e.rotation == 0 and len(e.points) == 6:
            rep = geometry.report(e.points, e.visibility, e.width, e.height, e.color)
            if rep["warnings"]:
                e.score = rep["score"]
                e.warnings = [w["code"] for w in rep["warnings"]]
                scored.append(e)
    scored.sort(key=lambda e: (e.score, e.name))
    return scored[:n]


@functools.cache
def _pages() -> jinja2.Environment:
    """The report's templates, shipped in the package (conedata/templates/report/)."""
    return jinja2.Environment(loader=jinja2.PackageLoader("conedata", "templates/report"),
                              autoescape=True, trim_blocks=True, lstrip_blocks=True,
                              undefined=jinja2.StrictUndefined)


def render(data: Data, *, seed: int = 0) -> str:
    """The HTML page."""
    labeled = [e for e in data.entries if e.status == "labeled"]
    status = Counter(e.status for e in data.entries)
    cards = [("labelled crops", len(labeled)), ("rejected", status.get("rejected", 0)),
             ("unlabelled", status.get("unlabelled", 0))]
    cards += [(f"{s} crops", sum(1 for e in labeled if e.split == s)) for s in SPLITS]
    if len(data.images) != len(labeled):
        cards.append(("release images", len(data.images)))
    if status.get("dropped") or status.get("invalid"):
        cards.append(("dropped / invalid", status.get("dropped", 0) + status.get("invalid", 0)))
    rng = random.Random(seed)
    sheets = []
    for s in SPLITS:
        pool = [e for e in data.images if e.split == s]
        if not pool:
            continue
        sample = sorted(rng.sample(pool, min(SHEET, len(pool))), key=lambda e: e.name)
        sheets.append({"split": s, "of": len(pool),
                       "tiles": _tiles([(e, f"{e.name} · {e.color or '?'}") for e in sample])})
    bad = _tiles([(e, f"{e.score:.2f} · {', '.join(e.warnings)} · {e.name}") for e in worst(data)])
    agreement = None
    if data.agreement is not None:
        from conedata.agreement import table

        agreement = table(data.agreement)
    return _pages().get_template("dataset.html").render(
        title=data.title, subtitle=data.subtitle, cards=cards, counts=counts_plot(data),
        shape=shape_plot(data), sheets=sheets, worst=bad, tile=TILE, agreement=agreement,
        notes=data.notes[:50])


def write(data: Data, out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out)
    out.write_text(render(data))
    return out


def localization(metrics: str | Path, out: str | Path) -> tuple[Path, str]:
    """(the page, the table) of a `conedata localize --truth --json` run: the per-bin table of
    every method side by side and the run's plots (named in the JSON), embedded."""
    from conedata.localize.evaluation import table

    path = Path(metrics)
    try:
        result = json.loads(path.read_text())
        text = table(result)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a localize --json evaluation ({type(e).__name__})") from None
    run = result.get("run", {})
    plots = [(png.stem.replace("_", " "), base64.b64encode(png.read_bytes()).decode())
             for png in (path.parent / name for name in result.get("plots", [])) if png.is_file()]
    page = _pages().get_template("localization.html").render(
        title=f"Localization: {path.name}", table=text, plots=plots,
        subtitle=f"{run.get('frames', '?')} frames, {run.get('frames_per_second', '?')} frames/s "
        "(all methods); range error = estimated minus true ground range, lateral across the "
        "line of sight, in metres")
    target = Path(out)
    target.write_text(page)
    return target, text

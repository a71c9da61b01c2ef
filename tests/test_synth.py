"""Synthetic crops: determinism, size spread, frames, exact ground truth, the demo store."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from conedata import synth
from conedata.hard_cases import CropTags
from conedata.schema import CONE_COLORS, NOT_IN_CROP, parse_annotation, parse_crop_info
from conedata.storage import LocalStore, PreconditionFailed
from conedata.synth.demo import DemoError


class DictStore:
    """The smallest store write_demo_store needs."""

    url = "memory://demo"

    def __init__(self) -> None:
        self.data: dict[str, bytes] = {}

    def list(self, prefix: str = "", *, start_after: str | None = None) -> Iterator[str]:
        return iter(sorted(k for k in self.data if k.startswith(prefix)))

    def put(
        self, key: str, data: bytes, *, if_match: str | None = None, if_none_match: bool = False
    ) -> str:
        if if_none_match and key in self.data:
            raise PreconditionFailed(key)
        self.data[key] = data
        return str(len(self.data))


@pytest.fixture(scope="module")
def crops() -> list[synth.SynthCrop]:
    return list(synth.generate(300, seed=7))


def test_same_seed_same_bytes() -> None:
    a = list(synth.generate(25, seed=3))
    b = list(synth.generate(25, seed=3))
    assert a == b


def test_different_seed_different_bytes() -> None:
    a = [c.data for c in synth.generate(10, seed=3)]
    b = [c.data for c in synth.generate(10, seed=4)]
    assert all(x != y for x, y in zip(a, b, strict=True))


def test_crop_does_not_depend_on_earlier_crops() -> None:
    short = list(synth.generate(5, seed=11))
    long = list(synth.generate(40, seed=11))
    assert long[:5] == short


def test_processes_give_the_same_crops() -> None:
    assert list(synth.generate(70, seed=2, workers=2)) == list(synth.generate(70, seed=2))


def test_sizes_log_uniform(crops: list[synth.SynthCrop]) -> None:
    heights = np.array([c.height for c in crops])
    assert heights.min() >= synth.MIN_SIZE and heights.max() <= synth.MAX_SIZE
    # Log-uniform: half the crops below the geometric mean of the range, a few at each end.
    assert 0.38 < np.mean(heights < math.sqrt(synth.MIN_SIZE * synth.MAX_SIZE)) < 0.62
    assert (heights < 30).sum() >= 10 and (heights > 200).sum() >= 10
    aspect = np.array([c.width / c.height for c in crops if not c.truncated])
    assert aspect.min() > 0.45 and aspect.max() < 1.05


def test_crops_decode_to_their_size(crops: list[synth.SynthCrop]) -> None:
    for c in crops[:50]:
        img = cv2.imdecode(np.frombuffer(c.data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (c.height, c.width, 3)
        assert c.name.endswith(".jpg") == c.data.startswith(b"\xff\xd8")
    assert {c.name.rsplit(".", 1)[1] for c in crops} == {"jpg", "png"}


def test_frames_share_sources(crops: list[synth.SynthCrop]) -> None:
    per_source = Counter(c.source for c in crops)
    assert len({c.name for c in crops}) == len(crops)
    assert max(per_source.values()) >= 4 and len(per_source) < len(crops) / 2
    assert all(1 <= n <= 8 for n in per_source.values())
    assert all(c.name.startswith(c.source + "_") for c in crops)


def test_colors_all_appear(crops: list[synth.SynthCrop]) -> None:
    assert set(Counter(c.color for c in crops)) == set(synth.COLOR_WEIGHTS)


def test_visibility_follows_the_crop(crops: list[synth.SynthCrop]) -> None:
    cut = 0
    for c in crops:
        for (x, y), v in zip(c.keypoints, c.visibility, strict=True):
            inside = 0 <= x <= c.width and 0 <= y <= c.height
            assert (v > 0) == inside, (c.name, x, y, v)
        cut += NOT_IN_CROP in c.visibility
    assert 3 <= cut <= 40  # truncation is rare but present


def _pixel_class(rendered: synth.Rendered, x: float, y: float) -> str:
    """The palette entry nearest the pixel covering continuous point (x, y)."""
    rgb = rendered.image[int(math.floor(y)), int(math.floor(x))][::-1].astype(float)
    return min(rendered.palette, key=lambda k: float(np.sum((rgb - rendered.palette[k]) ** 2)))


def _whole_cone(seed: int, color: str, height: int) -> synth.Rendered:
    """A clean render of a cone that is not cut off by the crop edge."""
    for attempt in range(20):
        rng = np.random.default_rng([seed, height, attempt])
        r = synth.render_cone(rng, clean=True, color=color, height=height)
        if NOT_IN_CROP not in r.visibility:
            return r
    raise AssertionError("every render was truncated")


CLEAN_CASES = [
    (h, color, seed) for h in (40, 90, 300) for color in synth.COLOR_WEIGHTS for seed in range(3)
]


@pytest.mark.parametrize(("height", "color", "seed"), CLEAN_CASES)
def test_keypoints_sit_on_colour_edges(height: int, color: str, seed: int) -> None:
    _check_on_edges(_whole_cone(seed, color, height))


def _check_on_edges(r: synth.Rendered) -> int:
    """Every point in the crop (v > 0) on its colour edge; how many were checked."""
    # A step of 1.5 px inward clears the slanted silhouette's anti-aliased pixel, 2 px
    # vertically clears the stripe edge's sag; anything further off than that fails.
    dx, dy = 1.5, 2.0
    h, w = r.image.shape[:2]
    checked = 0
    for k, (x, y) in enumerate(r.keypoints):
        if not r.visibility[k] or not (dx + 1 <= x <= w - dx - 1 and dy + 1 <= y <= h - dy - 1):
            continue  # not in the crop, or too near its edge to step around it
        checked += 1
        inward = 1.0 if k in (0, 1, 2) else -1.0
        if k in (0, 5):
            assert _pixel_class(r, x + inward * dx, y - dy) == "body", k
            assert _pixel_class(r, x - inward * dx, y - dy) != "body", k
            continue
        up = -1.0 if k in (1, 4) else 1.0  # stripe bottom corners have the stripe above them
        assert _pixel_class(r, x + inward * dx, y + up * dy) == "stripe", k
        assert _pixel_class(r, x + inward * dx, y - up * dy) == "body", k
        assert _pixel_class(r, x - inward * dx, y) not in ("body", "stripe"), k
    return checked


def test_hard_cases_at_their_stated_rates(crops: list[synth.SynthCrop]) -> None:
    # 300 crops: 8 % truncated and 6 % crowded are 24 and 18, within three sigmas here.
    sides = Counter(c.cut for c in crops if c.cut)
    assert 10 <= sum(sides.values()) <= 40 and set(sides) == {"left", "right", "top", "bottom"}
    assert 6 <= sum(c.crowded for c in crops) <= 32
    # A cut crop has the size drawn for it like any other (a top or bottom cut keeps the height).
    assert all(synth.MIN_SIZE <= c.height <= synth.MAX_SIZE for c in crops)


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_side_cut_is_the_whole_crop_less_its_columns(side: str) -> None:
    """Clean renders of one cone, whole and cut: the same pixels, the points moved exactly."""
    whole = synth.render_cone(np.random.default_rng(21), clean=True, color="blue_cone", height=120)
    cut = synth.render_cone(np.random.default_rng(21), clean=True, color="blue_cone", height=120,
                            cut=(side, 0.4))
    w, cw = whole.image.shape[1], cut.image.shape[1]
    drop = w - cw
    assert cut.cut == side and whole.cut is None and drop == round(0.4 * w)
    x0 = drop if side == "left" else 0
    # The same pixels, up to a sub-pixel or two of 16 along an edge (fillPoly clips the polygons
    # the cut leaves half outside a little differently): 1/8 px, the renderer's own accuracy.
    diff = np.abs(cut.image.astype(int) - whole.image[:, x0:x0 + cw]).max(axis=2)
    assert diff.max() <= 255 // 8 and (diff > 0).mean() < 0.03
    assert np.allclose(np.array(cut.keypoints), np.array(whole.keypoints) - [x0, 0], atol=1e-9)
    # A 40 % cut takes that side's base point with it: not in the crop, v = 0.
    k = 0 if side == "left" else 5
    assert cut.visibility[k] == NOT_IN_CROP and whole.visibility[k] == 2


@pytest.mark.parametrize(("side", "gone"), [("top", (2, 3)), ("bottom", (0, 5))])
def test_a_top_or_bottom_cut_keeps_exact_points(side: str, gone: tuple[int, int]) -> None:
    for seed in range(3):
        r = synth.render_cone(np.random.default_rng([seed, 5]), clean=True, color="yellow_cone",
                              height=150, cut=(side, 0.1))
        assert r.cut == side and r.image.shape[0] == 150
        # A top cut always takes the stripe's top corners, a bottom one the base points, and
        # here 10 % of the cone more; the others stay, on their colour edges.
        assert [r.visibility[k] for k in gone] == [NOT_IN_CROP] * 2
        assert _check_on_edges(r) >= 3


def test_a_second_cone_in_the_box_leaves_the_labelled_one_as_it_was() -> None:
    alone = synth.render_cone(np.random.default_rng(8), clean=True, color="orange_cone",
                              height=140)
    crowded = synth.render_cone(np.random.default_rng(8), clean=True, color="orange_cone",
                                height=140, crowd=np.random.default_rng(3))
    assert crowded.crowded and not alone.crowded
    assert crowded.keypoints == alone.keypoints and crowded.visibility == alone.visibility
    background = np.array(alone.palette["background"][::-1])
    bg = (alone.image == background).all(axis=2)
    # Where the labelled cone covers a pixel, it is the same pixel; some of the background
    # now shows the other cone.
    inner = ~bg & (alone.image == crowded.image).all(axis=2)
    assert inner.sum() > 0.9 * (~bg).sum()
    assert ((crowded.image != alone.image).any(axis=2) & bg).sum() > 100
    assert _check_on_edges(crowded) >= 4


@pytest.mark.parametrize("seed", range(5))
def test_stripe_edge_is_subpixel_exact(seed: int) -> None:
    """On a 300 px cone, the stripe's colour step in the column of a corner is at the corner's y."""
    r = synth.render_cone(
        np.random.default_rng([seed, 99]), clean=True, color="blue_cone", height=300
    )
    body, stripe = (np.array(r.palette[k], float) for k in ("body", "stripe"))
    for k in (1, 2, 3, 4):
        x, y = r.keypoints[k]
        # A column fully inside the silhouette, close to the corner.
        col = int(math.floor(x + (3 if k < 3 else -4)))
        rgb = r.image[:, col, ::-1].astype(float)
        share = np.clip((rgb - body) @ (stripe - body) / np.sum((stripe - body) ** 2), 0, 1)
        rows = slice(int(y) - 6, int(y) + 7)
        # Sum of the stripe share over rows: the edge position is where the share steps.
        step = float(share[rows].sum()) if k in (2, 3) else 13.0 - float(share[rows].sum())
        edge = int(y) - 6 + (13.0 - step)
        # The parabolic edge sags by < 1.6 px over the 2-4 px we step inward; roll tilts it.
        assert -0.4 < edge - y < 2.0, (k, edge, y)


def test_clean_generation_is_png(crops: list[synth.SynthCrop]) -> None:
    clean = list(synth.generate(5, seed=7, clean=True))
    assert all(c.name.endswith(".png") for c in clean)


@pytest.mark.parametrize("kind", ["labeled", "rejected"])
def test_demo_annotations_validate(crops: list[synth.SynthCrop], kind: str) -> None:
    from datetime import UTC, datetime

    now = datetime(2026, 1, 1, tzinfo=UTC)
    for i, c in enumerate(crops):
        ann = synth.demo_annotation(c, kind, np.random.default_rng(i), now)
        assert ann is not None
        back = parse_annotation(ann.to_json())
        assert back == ann and back.name == c.name and back.source == c.source
        if kind == "labeled":
            assert back.keypoints is not None and back.visibility == c.visibility
            # A point not in the crop is stored on its nearest border point (schema, README).
            want = [(x, y) if v else (min(max(x, 0), c.width), min(max(y, 0), c.height))
                    for (x, y), v in zip(c.keypoints, c.visibility, strict=True)]
            assert np.allclose(back.keypoints, want, atol=1e-3)
        else:
            assert back.keypoints is None and back.reject_reason is not None


def _check_demo_store(data: dict[str, bytes], counts: dict[str, int], count: int) -> None:
    images = {k for k in data if k.startswith("cone_img/")}
    anns = {k: parse_annotation(v) for k, v in data.items() if k.startswith("annotations/")}
    assert counts["images"] == len(images) == count
    assert counts["labeled"] + counts["rejected"] + counts["unlabeled"] == count
    assert counts["labeled"] + counts["rejected"] == len(anns)
    assert 0.35 * count < counts["labeled"] < 0.65 * count
    assert 1 <= counts["rejected"] < 0.12 * count
    for key, ann in anns.items():
        assert ann.image in images and key == f"annotations/{ann.name}.json"
        assert ann.labeler == "synth" and ann.revision == 1
        assert (ann.status == "rejected") == (ann.keypoints is None)


def test_write_demo_store_mix() -> None:
    store = DictStore()
    counts = synth.write_demo_store(store, 200, seed=1, progress=False)
    _check_demo_store(store.data, counts, 200)


def test_write_demo_store_local(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    counts = synth.write_demo_store(store, 60, seed=2, progress=False)
    data = {k: store.get(k)[0] for k in store.list("")}
    _check_demo_store(data, counts, 60)
    assert counts["kept"] == 0


def test_a_demo_store_is_never_written_beside_another_one(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    synth.write_demo_store(store, 30, seed=2, progress=False)
    mine = b'{"not": "the demo label"}'
    key = sorted(store.list("annotations/"))[0]
    store.put(key, mine)
    before = {k: store.get(k)[0] for k in store.list("")}
    with pytest.raises(DemoError, match="is not empty"):
        synth.write_demo_store(store, 40, seed=5, progress=False)
    assert {k: store.get(k)[0] for k in store.list("")} == before


def test_every_demo_crop_has_its_crop_record() -> None:
    store = DictStore()
    synth.write_demo_store(store, 50, seed=4, progress=False)
    images = sorted(k for k in store.data if k.startswith("cone_img/"))
    made = {c.name: c for c in synth.generate(50, seed=4)}
    for key in images:
        name = key.removeprefix("cone_img/")
        info = parse_crop_info(store.data[f"crops/{name}.json"])
        tags = CropTags.model_validate_json(store.data[f"crops/{name}.json"])
        assert (tags.truncated, tags.crowded) == (made[name].truncated, made[name].crowded)
        assert info is not None and info.source == name.rsplit("_", 1)[0]
        assert info.source is not None and synth.is_synthetic(info.source)
        assert info.color in CONE_COLORS and info.box is None  # rendered: no camera frame
    assert len([k for k in store.data if k.startswith("crops/")]) == len(images) == 50

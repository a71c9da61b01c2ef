"""A release's legacy/ folder read back as a store: its rotated copies are checked upright, as
its native rows say they were turned, and a bad label still warns."""

from __future__ import annotations

from pathlib import Path

import pytest
from pipeline_data import good_store

from conedata import augment, geometry, synth
from conedata.build import BuildConfig, build
from conedata.storage import LocalStore
from conedata.validate import validate


@pytest.mark.parametrize("rotation", [90, 180, 270])
def test_a_turned_label_is_checked_upright(rotation: int) -> None:
    crop = next(c for c in synth.generate(8, seed=1) if all(c.visibility))
    pts, W, H, color = [tuple(p) for p in crop.keypoints], crop.width, crop.height, crop.color
    turned = augment.rotate_xy(pts, rotation, W, H)
    w, h = (H, W) if rotation in (90, 270) else (W, H)
    assert geometry.check(pts, None, W, H, color) == []
    assert geometry.check(turned, None, w, h, color)  # upright checks refuse it
    assert geometry.check(turned, None, w, h, color, rotation) == []
    # A left/right swap still shows through the turn.
    swapped = augment.rotate_xy(pts[::-1], rotation, W, H)
    codes = {x.code for x in geometry.check(swapped, None, w, h, color, rotation)}
    assert "left_right_swap" in codes


def test_the_legacy_folder_reads_back_without_geometry_warnings(tmp_path: Path) -> None:
    good_store(LocalStore(tmp_path / "store"), 16, seed=7)
    build(LocalStore(tmp_path / "store"), tmp_path / "rel",
          BuildConfig(size=48, formats=("native", "legacy")), workers=1)
    rep = validate(LocalStore(tmp_path / "rel/legacy"))
    assert rep["counts"]["usable"] == rep["counts"]["labeled"] > 16  # the turned copies too
    assert not [p for p in rep["problems"] if p["reason"].startswith("geometry:")]
    # The same files outside a release have no rows to say how they were turned.
    (tmp_path / "rel/manifest.json").rename(tmp_path / "rel/manifest.moved")
    rep = validate(LocalStore(tmp_path / "rel/legacy"))
    assert [p for p in rep["problems"] if p["reason"] == "geometry:vertical_order"]

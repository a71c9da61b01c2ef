"""`conedata crop`: boxes from YOLO txt or Supervisely JSON become named, padded, clipped crops."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cli import main
from conedata.build import BuildConfig, build
from conedata.crop import Box, crop_box, crop_frames
from conedata.storage import LocalStore


def frame(path: Path, w: int = 320, h: int = 200, seed: int = 0) -> np.ndarray:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return img


def yolo_line(cls: int, x0: float, y0: float, x1: float, y1: float, w: int = 320, h: int = 200) -> str:
    return f"{cls} {(x0 + x1) / 2 / w} {(y0 + y1) / 2 / h} {(x1 - x0) / w} {(y1 - y0) / h}"


def test_yolo_frames_become_padded_clipped_crops(tmp_path) -> None:
    img = frame(tmp_path / "frames/amz_001.png")
    (tmp_path / "frames/amz_001.txt").write_text("\n".join([
        yolo_line(1, 100, 50, 140, 110),  # inside
        yolo_line(0, 300, 150, 340, 230),  # crosses the right and bottom edges
        yolo_line(2, 400, 10, 420, 40),  # wholly outside the frame
        yolo_line(7, 10, 10, 30, 40),  # a class FSOCO does not have
    ]) + "\n")
    frame(tmp_path / "frames/amz_002.png", seed=1)  # no labels
    store = LocalStore(tmp_path / "store")
    stats = crop_frames(tmp_path / "frames", "yolo", store, pad=0.1)
    assert (stats.frames, stats.crops, stats.clipped, stats.empty) == (2, 3, 1, 1)
    assert stats.unlabelled_frames == 1 and stats.unknown_class == 1
    assert sorted(store.list("cone_img/")) == [f"cone_img/amz_001_{i}.png" for i in (0, 1, 3)]
    crop0 = cv2.imdecode(np.frombuffer(store.get("cone_img/amz_001_0.png")[0], np.uint8), 1)
    assert np.array_equal(crop0, img[44:116, 96:144])  # 10 % of 40 x 60 on each side
    crop1 = cv2.imdecode(np.frombuffer(store.get("cone_img/amz_001_1.png")[0], np.uint8), 1)
    assert crop1.shape[:2] == (200 - 142, 320 - 296)
    meta = json.loads(store.get("crops/amz_001_0.png.json")[0])
    assert meta == {"source": "amz_001", "color": "yellow_cone", "frame": "amz_001.png",
                    "box": [96, 44, 144, 116], "frame_size": [320, 200], "truncated": False}
    assert json.loads(store.get("crops/amz_001_1.png.json")[0])["truncated"] is True
    assert json.loads(store.get("crops/amz_001_3.png.json")[0])["color"] == "unknown_cone"


def test_a_rerun_never_replaces_a_crop_with_other_pixels(store, tmp_path) -> None:
    frame(tmp_path / "frames/amz_001.png")
    (tmp_path / "frames/amz_001.txt").write_text(
        yolo_line(1, 100, 50, 140, 110) + "\n" + yolo_line(0, 200, 60, 230, 120) + "\n")
    first = crop_frames(tmp_path / "frames", "yolo", store, pad=0.1)
    assert first.crops == 2 and first.unchanged == first.kept == 0
    before = {k: store.get(k)[0] for k in store.list("")}
    again = crop_frames(tmp_path / "frames", "yolo", store, pad=0.1)  # resumed or repeated
    assert (again.crops, again.unchanged, again.kept, again.problems) == (0, 2, 0, [])
    wider = crop_frames(tmp_path / "frames", "yolo", store, pad=0.3)  # labelled on the old ones
    assert (wider.crops, wider.unchanged, wider.kept) == (0, 0, 2)
    assert "cone_img/amz_001_0.png is already in the store with other pixels" in wider.problems[0]
    assert "left as they were" in wider.summary()
    assert {k: store.get(k)[0] for k in store.list("")} == before


def test_ultralytics_layout_finds_labels_under_labels(tmp_path) -> None:
    frame(tmp_path / "ds/images/train/f1.jpg")
    (tmp_path / "ds/labels/train").mkdir(parents=True)
    (tmp_path / "ds/labels/train/f1.txt").write_text(yolo_line(4, 10, 10, 50, 80) + "\nbad line\n")
    store = LocalStore(tmp_path / "s")
    stats = crop_frames(tmp_path / "ds/images", "yolo", store)
    assert stats.crops == 1 and len(stats.problems) == 1 and "line 2" in stats.problems[0]
    assert list(store.list("cone_img/")) == ["cone_img/f1_0.jpg"]


def sly(path: Path, objects: list[dict]) -> None:  # type: ignore[type-arg]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"description": "", "tags": [], "size": {"height": 200, "width": 320},
                                "objects": objects}))


def rect(cls: str, x0: int, y0: int, x1: int, y1: int, tags: list[str] = ()) -> dict:  # type: ignore[assignment,type-arg]
    return {"description": "", "geometryType": "rectangle", "classTitle": cls,
            "tags": [{"name": t, "value": None} for t in tags],
            "points": {"exterior": [[x0, y0], [x1, y1]], "interior": []}}


def test_supervisely_fsoco_layout(tmp_path) -> None:
    for team in ("ampera", "ugr"):
        frame(tmp_path / f"fsoco/{team}/img/{team}_0001.jpg")
        sly(tmp_path / f"fsoco/{team}/ann/{team}_0001.jpg.json", [
            rect("blue_cone", 20, 30, 60, 100),
            rect("large_orange_cone", 200, 20, 180, 120, ["truncated"]),  # corners swapped
            {"geometryType": "bitmap", "classTitle": "seg_blue_cone", "bitmap": {}},
            rect("orange_cone", 330, 0, 340, 10),  # outside
        ])
    store = LocalStore(tmp_path / "s")
    res = CliRunner().invoke(main, ["crop", str(tmp_path / "fsoco"), "--labels", "supervisely",
                                    "--store", str(tmp_path / "s"), "--pad", "0"])
    assert res.exit_code == 0, res.output
    assert "2 frames -> 4 crops" in res.output and "2 empty" in res.output
    names = sorted(store.list("cone_img/"))
    assert names == ["cone_img/ampera_0001_0.jpg", "cone_img/ampera_0001_1.jpg",
                     "cone_img/ugr_0001_0.jpg", "cone_img/ugr_0001_1.jpg"]
    meta = json.loads(store.get("crops/ugr_0001_1.jpg.json")[0])
    assert meta["color"] == "large_orange_cone" and meta["truncated"] is True
    assert meta["box"] == [180, 20, 200, 120]


@pytest.mark.parametrize(
    ("pad", "want", "clip"),
    [(0.0, (10, 20, 30, 60), False), (0.5, (0, 1, 40, 79), False), (1.0, (0, 0, 50, 98), True)],
)
def test_crop_box_pads_clips_and_rounds_outwards(pad, want, clip) -> None:
    box, clipped = crop_box(Box(10.2, 20.7, 29.9, 59.1, "blue_cone"), 200, 200, pad)
    assert box == want and clipped == clip


def test_build_groups_crops_of_one_frame_by_the_crop_record(tmp_path) -> None:
    """Labels saved without source/colour still split by frame, thanks to crops/<name>.json."""
    for k in range(12):
        frame(tmp_path / f"frames/f{k:02d}.png", seed=k)
        (tmp_path / f"frames/f{k:02d}.txt").write_text(
            "\n".join(yolo_line(1, 20 + 60 * i, 40, 60 + 60 * i, 120) for i in range(3)) + "\n")
    store = LocalStore(tmp_path / "s")
    crop_frames(tmp_path / "frames", "yolo", store, pad=0.0)
    for key in store.list("cone_img/"):
        name = key.split("/", 1)[1]
        pts = [[5, 75], [10, 50], [15, 25], [25, 25], [30, 50], [35, 75]]
        store.put(f"annotations/{name}.json", json.dumps({"keypoints": pts}).encode())
    build(store, tmp_path / "r", BuildConfig(size=32, formats=("native",), rotations=(0,)))
    rows = []
    for s in ("train", "val", "test"):
        with open(tmp_path / f"r/native/{s}/labels.csv") as f:
            rows += list(csv.DictReader(f))
    assert len(rows) == 36
    by_frame: dict[str, set[str]] = {}
    for r in rows:
        assert r["color"] == "yellow_cone" and r["source"] == r["crop"].rsplit("_", 1)[0]
        by_frame.setdefault(r["source"], set()).add(r["split"])
    assert len(by_frame) == 12 and all(len(s) == 1 for s in by_frame.values())

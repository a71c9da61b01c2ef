"""`conedata localize` end to end on rendered stereo frames against their ground truth, its
one-line errors, `evaluate --calib` and `report --localization`."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from pipeline_data import good_store

import cli
from conedata import train
from conedata.build import BuildConfig, build
from conedata.calib import ZED2_HD, write_zed_conf
from conedata.localize import estimate
from conedata.localize.output import CSV_COLUMNS
from conedata.storage import LocalStore
from conedata.synth import stereo

FRAMES = 2


@pytest.fixture(scope="session")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two rendered ZED2 frames (left/, right/, boxes/, calib.conf, truth.jsonl) and a tiny
    model (model/, trained one epoch on 24 synthetic crops; release/ beside it)."""
    root = tmp_path_factory.mktemp("localize")
    for side in ("left", "right", "boxes"):
        (root / side).mkdir()
    write_zed_conf(ZED2_HD, root / "calib.conf")
    with open(root / "truth.jsonl", "w") as f:
        for i, frame in enumerate(stereo.frames(FRAMES, seed=3)):
            name = f"f{i}"
            for side in ("left", "right"):
                cv2.imwrite(str(root / side / f"{name}.jpg"), getattr(frame, side))
            dets = stereo.detector_boxes(frame, np.random.default_rng(i))
            (root / "boxes" / f"{name}.txt").write_text(stereo.yolo_text(dets))
            f.write(stereo.truth_line(frame.truth(name)) + "\n")
    store = LocalStore(root / "store")
    good_store(store, count=24, seed=2)
    build(store, root / "release", BuildConfig(size=32, formats=("npz",), split=(50, 25, 25)),
          workers=1)
    train.run(root / "release", root / "model", train.TrainConfig(width=4, epochs=1, batch=16),
              progress=False, echo=lambda s: None)
    return root


def _run(*args: str) -> tuple[int, str]:
    got = CliRunner().invoke(cli.main, list(args))
    return got.exit_code, got.output


def test_localize_with_truth_writes_cones_csv_bins_and_plots(scene: Path, tmp_path: Path) -> None:
    args = ["localize", "--frames", str(scene), "--calib", str(scene / "calib.conf"),
            "--model", str(scene / "model"), "--truth", str(scene / "truth.jsonl"),
            "--out", str(tmp_path / "c.jsonl"), "--csv", str(tmp_path / "c.csv"),
            "--json", str(tmp_path / "m.json"), "--plot", str(tmp_path / "plots")]
    code, out = _run(*args)
    assert code == 0, out
    # A second run keeps the first one's outputs unless told to replace them.
    before = (tmp_path / "c.jsonl").read_bytes()
    code, again = _run(*args)
    assert code == 2 and "--overwrite" in again and len(again.strip().splitlines()) == 1
    assert (tmp_path / "c.jsonl").read_bytes() == before
    lines = [json.loads(x) for x in (tmp_path / "c.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines] == [f"f{i}" for i in range(FRAMES)]
    lists = ("blue_cones", "yellow_cones", "orange_cones", "big_orange_cones",
             "unknown_color_cones")
    for line in lines:
        assert line["method"] == "robust" and set(lists) <= set(line)
        for cone in (c for k in lists for c in line[k]):
            assert set(cone["point"]) == {"x", "y", "z"} and len(cone["covariance"]) == 4
            xx, xy, yx, yy = cone["covariance"]
            assert xy == yx and xx > 0 and yy > 0 and xx * yy >= xy * xy - 1e-12
    with open(tmp_path / "c.csv") as f:
        rows = list(csv.DictReader(f))
    required = ["frame", "id", "method", "x", "y", "z", "range", "bearing", "color",
                "confidence_color", "disparity", "sigma_disparity", "cov_xx", "cov_xy", "cov_yy",
                "flags"]
    assert set(required) <= set(rows[0]) and tuple(rows[0]) == CSV_COLUMNS
    assert {r["method"] for r in rows} == {"keypoints", "robust", "box", "sift"}
    truth = [json.loads(x) for x in (scene / "truth.jsonl").read_text().splitlines()]
    boxes = sum(1 for t in truth for c in t["cones"] if c["left"]["box"])
    assert len(rows) == 4 * boxes  # a row per true box and method
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["methods"] == ["keypoints", "robust", "box", "sift"] and m["bins"]
    for name, figs in m["bins"].items():
        lo, hi = (int(v) for v in name.split("-"))
        assert hi - lo == 5 and lo % 5 == 0 and set(figs) == set(m["methods"])
    assert sum(m["bins"][b]["box"]["count"] for b in m["bins"]) == boxes
    # The box-centre baseline needs no model: the whole-pixel match is within a metre to 10 m.
    near = [m["bins"][b]["box"] for b in ("0-5", "5-10") if b in m["bins"]]
    assert near and all(f["recall"] == 1 and f["median_abs_range_error"] < 1.0 for f in near)
    assert "bin m" in out and "5-10" in out  # the printed table
    for png in ("error_vs_range.png", "birds_eye.png"):
        assert (tmp_path / "plots" / png).read_bytes()[:4] == b"\x89PNG"
    code, out = _run("report", "--localization", str(tmp_path / "m.json"), "--out",
                     str(tmp_path / "r.html"))
    page = (tmp_path / "r.html").read_text()
    assert code == 0 and "5-10" in out and page.count("data:image/png;base64,") == 2


def test_true_keypoints_place_cones_to_the_centimetre(scene: Path) -> None:
    """The estimators on the renderer's exact keypoints of both views: what the geometry gives."""
    errors = []
    for rec in stereo.read_truth(scene / "truth.jsonl"):
        for c in rec.cones:
            vis = (np.array(c.left.visibility) == 2) & (np.array(c.right.visibility) == 2)
            true = np.array(c.position[:2])
            if vis.sum() < 6 or np.linalg.norm(true) > 6:
                continue
            left, right = np.array(c.left.keypoints), np.array(c.right.keypoints)
            for fn in (estimate.paper_disparity, estimate.robust_disparity):
                pos = estimate.locate(ZED2_HD, fn(left, right, np.full(6, .1), np.full(6, .1)))
                assert pos is not None
                errors.append(float(np.linalg.norm(pos.point[:2] - true)))
    assert errors and max(errors) < 0.03, errors


def test_one_line_errors(scene: Path, tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    shutil.copytree(scene / "left", frames / "left")
    shutil.copytree(scene / "right", frames / "right")
    base = ["localize", "--frames", str(frames), "--calib", str(scene / "calib.conf"),
            "--model", str(scene / "model"), "--boxes", str(scene / "boxes"), "--out",
            str(tmp_path / "o.jsonl")]
    shutil.copy(frames / "left" / "f0.jpg", frames / "left" / "extra.jpg")
    code, out = _run(*base)
    assert code == 2 and "extra" in out and "left/ only" in out and len(out.strip().splitlines()) == 1
    (frames / "left" / "extra.jpg").unlink()
    code, out = _run(*base[:-6], "--model", str(tmp_path / "nowhere"), *base[-4:])
    assert code == 2 and "model.onnx" in out and "Traceback" not in out
    small = cv2.resize(cv2.imread(str(frames / "right" / "f1.jpg")), (640, 360))
    cv2.imwrite(str(frames / "right" / "f1.jpg"), small)
    code, out = _run(*base)
    assert code == 2 and "640 x 360" in out and "1280 x 720" in out, out
    assert len(out.strip().splitlines()) == 1
    code, out = _run(*base[:4], "--calib", str(tmp_path / "none.conf"), *base[6:])
    assert code == 2 and "Traceback" not in out


def test_evaluate_calib_prices_a_pixel_in_metres(scene: Path, tmp_path: Path) -> None:
    code, out = _run("evaluate", "--release", str(scene / "release"), "--model",
                     str(scene / "model"), "--calib", str(scene / "calib.conf"), "--json",
                     str(tmp_path / "e.json"))
    assert code == 0, out
    got = json.loads((tmp_path / "e.json").read_text())["depth_cost"]
    rmse = json.loads((tmp_path / "e.json").read_text())["overall"]["rmse"]
    assert list(got["depths"]) == ["5", "10", "15", "20"]
    for z, row in got["depths"].items():
        # σ_x = RMSE/√2 model px, times the crop's frame px per model px, times √(1/3) for the
        # six-point means of two views, times Z²/(fx·T).
        crop = 1.2 * 530 * 0.228 / float(z)
        want = rmse / np.sqrt(2) * crop / 32 * np.sqrt(1 / 3) * float(z) ** 2 / (530 * 0.12)
        assert row["depth_error_m"] == pytest.approx(want, rel=1e-3)
    assert "depth error implied" in out
    code, out = _run("evaluate", "--release", str(scene / "release"), "--model",
                     str(scene / "model"), "--calib", str(scene / "calib.conf"),
                     "--calib-size", "99x99")
    assert code == 2 and "Traceback" not in out

"""`conedata validate`: every broken thing under its named reason; table, JSON, --strict."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from pipeline_data import broken_store, good_store, put_crop

from cli import main
from conedata import images, validate
from conedata.storage import LocalStore


def test_broken_store_reports_every_problem_by_reason(store) -> None:
    crops, expected = broken_store(store)
    rep = validate.validate(store)
    found = {(p["key"], p["reason"]) for p in rep["problems"]}
    for key, reason in expected.items():
        assert (key, reason) in found, (key, reason, [p for p in rep["problems"] if p["key"] == key])
    bad_keys = {p["key"] for p in rep["problems"] if p["severity"] == "error"}
    assert not any(c.name in k for k in bad_keys for c in crops[1:])  # good crops are clean
    assert rep["counts"]["usable"] == len(crops)
    assert rep["counts"]["rejected"] == 1 and rep["counts"]["unlabelled"] == 1
    for reason, info in rep["reasons"].items():
        assert info["count"] == sum(p["reason"] == reason for p in rep["problems"])
        assert info["examples"]
    assert rep["errors"] == sum(p["severity"] == "error" for p in rep["problems"]) >= 12


def test_geometry_warnings_are_reported_not_errors(local_store) -> None:
    crops = good_store(local_store, 3)
    c = crops[0]
    swapped = [list(p) for p in reversed(c.keypoints)]  # left and right exchanged
    put_crop(local_store, c, keypoints=swapped, visibility=list(reversed(c.visibility)))
    rep = validate.validate(local_store)
    warned = [p for p in rep["problems"] if p["key"].endswith(c.name + ".json")]
    assert warned and all(p["severity"] == "warning" for p in warned)
    assert any(p["reason"] == "geometry:left_right_swap" for p in warned)
    assert rep["errors"] == 0 and rep["counts"]["usable_with_warnings"] == 1


def test_legacy_annotation_is_checked_against_the_real_image(local_store) -> None:
    crops = good_store(local_store, 2)
    c = crops[0]
    pts = [list(p) for p in c.keypoints]
    pts[0] = [c.width + 3.0, 1.0]
    local_store.put(f"annotations/{c.name}.json", json.dumps({"keypoints": pts}).encode())
    rep = validate.validate(local_store)
    assert [p["reason"] for p in rep["problems"]] == ["keypoint_outside_image"]


def test_cli_table_json_and_strict(tmp_path) -> None:
    store = LocalStore(tmp_path / "s")
    _, expected = broken_store(store)
    runner = CliRunner()
    out = tmp_path / "report.json"
    res = runner.invoke(main, ["validate", "--store", str(tmp_path / "s"), "--json", str(out)])
    assert res.exit_code == 0, res.output
    for reason in set(expected.values()):
        assert reason in res.output
    rep = json.loads(out.read_text())
    assert {p["reason"] for p in rep["problems"]} >= set(expected.values())
    res = runner.invoke(main, ["validate", "--store", str(tmp_path / "s"), "--strict"])
    assert res.exit_code == 1
    assert "errors" in res.output


def test_cli_strict_passes_on_a_clean_store(tmp_path) -> None:
    good_store(LocalStore(tmp_path / "s"), 4)
    res = CliRunner().invoke(main, ["validate", "--store", str(tmp_path / "s"), "--strict"])
    assert res.exit_code == 0, res.output
    assert "no problems found" in res.output


@pytest.mark.parametrize(
    ("data", "size"),
    [(b"\xff\xd8\xff\xc0\x00\x11\x08\x00\x20\x00\x30", (48, 32)), (b"GIF89a", None)],
)
def test_image_size_from_the_header(data, size) -> None:
    assert images.image_size(data + b"\x00" * 16) == size


def test_a_big_folder_is_checked_on_every_core_with_the_same_report(local_store, monkeypatch) -> None:
    import cv2
    import numpy as np

    crops, _ = broken_store(local_store)  # truncated, not an image, duplicates, ...
    rng = np.random.default_rng(0)
    for i in range(1100):  # past the size where images are checked in worker processes
        img = rng.integers(0, 255, (24, 24, 3), dtype=np.uint8)
        local_store.put(f"cone_img/z{i:04d}.png", cv2.imencode(".png", img)[1].tobytes())
    local_store.put("cone_img/z9999.png", local_store.read("cone_img/z0000.png"))  # same bytes
    pools = []
    monkeypatch.setattr("os.cpu_count", lambda: 2)  # whatever this machine has
    real = validate.ProcessPoolExecutor
    monkeypatch.setattr(validate, "ProcessPoolExecutor",
                        lambda *a, **k: pools.append(1) or real(*a, **k))
    pooled = validate.validate(local_store)
    assert pools == [1]
    monkeypatch.setattr("os.cpu_count", lambda: 1)  # threads only, as for a small store
    threaded = validate.validate(local_store)
    assert json.dumps(pooled) == json.dumps(threaded)
    assert {"cone_img/z9999.png"} == {p["key"] for p in pooled["problems"]
                                      if p["reason"] == "duplicate_image" and "z9" in p["key"]}
    assert pooled["counts"]["unlabelled"] >= 1100

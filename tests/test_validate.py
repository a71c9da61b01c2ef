"""`conedata validate`: every broken thing under its named reason; table, JSON, --strict; and its
steps one by one: parse, read_crop, image headers, decode, checks, duplicates, the report."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from pipeline_data import annotation, broken_store, good_store, put_crop

from cli import main
from conedata import images, pool, synth, validate
from conedata import problems as problem_report
from conedata.storage import LocalStore, NotFound
from conedata.validate import Crop, Duplicates, Problem


def _jpeg(w: int, h: int) -> bytes:
    img = np.full((h, w, 3), 128, np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _png(w: int, h: int) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()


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


@pytest.mark.parametrize(("data", "size"), [
    (_jpeg(37, 21), (37, 21)),
    (_png(5, 300), (5, 300)),
    (b"\xff\xd8\xff", None),  # a JPEG that stops before its size
    (b"GIF89a" + b"\0" * 20, None),
    (b"", None),
    (b"\xff\xd8\xff\xc0\x00\x11\x08\x00\x20\x00\x30" + b"\x00" * 16, (48, 32)),
    (b"GIF89a" + b"\x00" * 16, None),
])
def test_image_size_from_the_header(data: bytes, size: tuple[int, int] | None) -> None:
    assert images.image_size(data) == size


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


# --- the reading and checking steps, one by one ------------------------------------------

@pytest.fixture(scope="module")
def crop() -> synth.SynthCrop:
    return next(iter(synth.generate(1, seed=5)))


@pytest.mark.parametrize(("data", "reason"), [
    (b"{not json", "invalid_json"),
    (b"\xff\xfe\x00", "invalid_json"),
    (b"[1, 2]", "invalid_json"),
    (json.dumps({"schema_version": 1, "status": "labeled", "keypoints": [[1, 1]] * 7,
                 "visibility": [2] * 7}).encode(), "keypoint_count"),
    (b'{"schema_version": 1, "status": "labeled", "keypoints": [[NaN, 1], [1, 1], [1, 1], '
     b'[1, 1], [1, 1], [1, 1]], "visibility": [2, 2, 2, 2, 2, 2]}', "keypoint_not_finite"),
    (json.dumps({"schema_version": 1, "status": "labeled", "keypoints": [[1, 1]] * 6,
                 "visibility": [2, 2, 2, 2, 2, 3]}).encode(), "bad_visibility"),
])
def test_parse_names_the_reason(data: bytes, reason: str) -> None:
    got = validate.parse("annotations/x.jpg.json", data)
    assert isinstance(got, Problem) and got.reason == reason, got
    assert got.key == "annotations/x.jpg.json" and got.message
    assert got.severity == "error"


def test_read_crop_of_a_good_annotation(crop: synth.SynthCrop) -> None:
    data = json.dumps(annotation(crop)).encode()
    status, got = validate.read_crop(crop.name, data, {crop.name}, {})
    assert status == "labeled" and isinstance(got, Crop)
    assert got.image_key == f"cone_img/{crop.name}" and got.source == crop.source
    assert len(got.keypoints) == 6 and all(isinstance(x, float) for p in got.keypoints for x in p)


@pytest.mark.parametrize(("has_image", "collides", "reason"), [
    (False, False, "missing_image"),
    (True, True, "name_collision"),
])
def test_read_crop_refuses_what_cannot_be_released(crop: synth.SynthCrop, has_image: bool,
                                                   collides: bool, reason: str) -> None:
    images = {crop.name} if has_image else set()
    collisions = {crop.name: "other.png"} if collides else {}
    status, got = validate.read_crop(crop.name, json.dumps(annotation(crop)).encode(), images,
                                    collisions)
    assert status == "labeled" and isinstance(got, Problem) and got.reason == reason


def test_read_crop_of_a_reject_and_of_an_unreadable_object(crop: synth.SynthCrop) -> None:
    rejected = json.dumps({"schema_version": 1, "status": "rejected",
                           "reject_reason": "blurry"}).encode()
    status, got = validate.read_crop(crop.name, rejected, {crop.name}, {})
    assert status == "rejected" and isinstance(got, Problem)
    assert got.reason == "rejected:blurry" and got.severity == "info"
    status, got = validate.read_crop(crop.name, NotFound("gone"), {crop.name}, {})
    assert status is None and isinstance(got, Problem) and got.reason == "unreadable"


def test_decode_refuses_broken_and_oversized_images() -> None:
    good = _jpeg(40, 30)
    img = validate.decode("cone_img/a.jpg", good)
    assert isinstance(img, np.ndarray) and img.shape == (30, 40, 3)
    cases = {
        "truncated": (good[: len(good) // 2], "undecodable_image"),
        "text named .jpg": (b"this is not an image", "undecodable_image"),
        "huge header": (_png(5000, 10), "image_too_large"),
        "too many bytes": (b"\xff\xd8" + b"\0" * (images.MAX_BYTES + 1), "image_too_large"),
    }
    for label, (data, reason) in cases.items():
        got = validate.decode("cone_img/a.jpg", data)
        assert isinstance(got, Problem) and got.reason == reason, label


def _crop(**changes: object) -> Crop:
    base = dict(name="a.jpg", source="f", color="blue_cone", labeler="t",
                keypoints=((2.0, 18.0), (4.0, 12.0), (6.0, 6.0), (14.0, 6.0), (16.0, 12.0),
                           (18.0, 18.0)),
                visibility=(2,) * 6, width=20, height=20, annotation_sha256="0" * 64)
    base.update(changes)
    return Crop(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(("crop_", "size", "reason"), [
    (_crop(), (9, 20), "too_small"),
    (_crop(), (21, 20), "size_mismatch"),
    (_crop(keypoints=((2.0, 18.0), (4.0, 12.0), (6.0, 6.0), (14.0, 6.0), (16.0, 12.0),
                      (20.6, 18.0))), (20, 20), "keypoint_outside_image"),
])
def test_check_crop_errors(crop_: Crop, size: tuple[int, int], reason: str) -> None:
    errors, warnings = validate.check_crop(crop_, *size)
    assert [e.reason for e in errors] == [reason] and warnings == []


def test_check_crop_tolerates_half_a_pixel_and_ignores_points_not_in_crop() -> None:
    on_edge = _crop(keypoints=((2.0, 18.0), (4.0, 12.0), (6.0, 6.0), (14.0, 6.0), (16.0, 12.0),
                               (20.5, 18.0)))
    assert validate.check_crop(on_edge, 20, 20)[0] == []
    hidden = _crop(keypoints=((2.0, 18.0), (4.0, 12.0), (6.0, 6.0), (14.0, 6.0), (16.0, 12.0),
                              (99.0, 99.0)), visibility=(2, 2, 2, 2, 2, 0))
    assert validate.check_crop(hidden, 20, 20)[0] == []


def test_check_crop_warns_on_swapped_sides() -> None:
    kp = ((18.0, 18.0), (16.0, 12.0), (14.0, 6.0), (6.0, 6.0), (4.0, 12.0), (2.0, 18.0))
    errors, warnings = validate.check_crop(_crop(keypoints=kp), 20, 20)
    assert errors == [] and "geometry:left_right_swap" in [w.reason for w in warnings]
    assert all(w.severity == "warning" for w in warnings)


def test_duplicates_keep_the_first_name() -> None:
    dups = Duplicates()
    assert dups.see("a.jpg", b"d1") is None
    assert dups.see("b.jpg", b"d2") is None
    again = dups.see("c.jpg", b"d1")
    assert again is not None and again.reason == "duplicate_image"
    assert again.key == "cone_img/c.jpg" and "cone_img/a.jpg" in again.message
    assert dups.see("a.jpg", b"d1") is None  # the first name seeing itself is no duplicate


def test_listing_names_stray_files_collisions_and_unlabelled(tmp_path: Path) -> None:
    store = LocalStore(tmp_path)
    for name in ("a.jpg", "a.png", "b.jpg", "c.jpg"):
        store.put(f"cone_img/{name}", b"x")
    for name in ("a.jpg", "a.png", "b.jpg"):
        store.put(f"annotations/{name}.json", b"{}")
    store.put("annotations/notes.txt", b"stray")
    lst = validate.listing(store)
    assert lst.annotated == ["a.jpg", "a.png", "b.jpg"]
    assert lst.collisions == {"a.png": "a.jpg"}
    assert lst.images == {"a.jpg": 1, "a.png": 1, "b.jpg": 1, "c.jpg": 1}
    assert sorted((p.reason, p.key) for p in lst.problems) == [
        ("stray_file", "annotations/notes.txt"), ("unlabelled", "cone_img/c.jpg")]


def test_bounded_map_keeps_order_and_reads_ahead_at_most_a_window() -> None:
    pulled = 0

    def items() -> Iterator[int]:
        nonlocal pulled
        for i in range(200):
            pulled += 1
            yield i

    got = pool.bounded_map(lambda i: i * i, items(), threads=4, window=8)
    assert next(got) == 0 and pulled <= 8
    assert list(got) == [i * i for i in range(1, 200)]


@pytest.mark.parametrize("problems", [
    [],
    [Problem("unlabelled", "cone_img/b.jpg", "no annotation")],
    [Problem("invalid_json", "annotations/a.jpg.json", 'not "valid" JSON: \u00e9\n'),
     Problem("unlabelled", "cone_img/z.jpg", "no annotation"),
     Problem("geometry:left_right_swap", "annotations/a.jpg.json", "left and right swapped")],
])
def test_the_streamed_report_is_the_report(problems: list[Problem]) -> None:
    import io

    counts = {"images": 3}
    ordered = sorted(problems, key=lambda p: (p.key, p.reason))
    out = io.StringIO()
    problem_report.write_report(out, problem_report.summary("s", ordered, counts), ordered)
    assert out.getvalue() == json.dumps(problem_report.report("s", problems, counts), indent=1)

"""`conedata build`: deterministic, grouped, streaming, robust to broken input, on every store."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pipeline_data import broken_store, good_store, put_crop

from cli import main
from conedata import images, synth
from conedata.build import CHUNK, BuildConfig, BuildError, build, staging
from conedata.layout import annotation_key, image_key
from conedata.schema import Annotation
from conedata.storage import LocalStore

FAST = BuildConfig(formats=("native", "coco", "yolo", "legacy", "npz"), size=48)


def digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def rows(root: Path, split: str) -> list[dict[str, str]]:
    with open(root / f"native/{split}/labels.csv", newline="") as f:
        return list(csv.DictReader(f))


def all_rows(root: Path) -> list[dict[str, str]]:
    return [r for s in ("train", "val", "test") for r in rows(root, s)]


def test_broken_store_builds_the_good_crops_and_reports_every_bad_one(store, tmp_path) -> None:
    crops, expected = broken_store(store)
    summary = build(store, tmp_path / "rel", FAST, workers=2)
    rel = tmp_path / "rel"
    got = {r["crop"] for r in all_rows(rel)}
    assert got == {c.name for c in crops}  # every good crop, nothing else
    rep = json.loads((rel / "validation.json").read_text())
    found = {(p["key"], p["reason"]) for p in rep["problems"]}
    missing = [(key, reason) for key, reason in expected.items() if (key, reason) not in found]
    assert not missing  # every broken thing, under its reason
    errors = [r for r in expected.values() if r != "unlabelled" and not r.startswith("rejected")]
    assert summary.dropped == dict(sorted({r: errors.count(r) for r in errors}.items()))
    assert summary.excluded == {"rejected": 1, "unlabelled": 1}


def test_an_image_over_the_byte_limit_is_reported_not_read(store, tmp_path, monkeypatch) -> None:
    """The build lists images by name only; each read refuses an image over the limit."""
    crops = good_store(store, 8)
    limit = sorted(len(c.data) for c in crops)[-3]  # the two largest are over it
    big = {c.name for c in crops if len(c.data) > limit}
    monkeypatch.setattr(images, "MAX_BYTES", limit)  # forked workers see it too
    summary = build(store, tmp_path / "rel", FAST, workers=2)
    assert {r["crop"] for r in all_rows(tmp_path / "rel")} == {c.name for c in crops} - big
    rep = json.loads((tmp_path / "rel/validation.json").read_text())
    assert {p["key"] for p in rep["problems"] if p["reason"] == "image_too_large"} == {
        f"cone_img/{n}" for n in big}
    assert summary.dropped == {"image_too_large": len(big)}


@pytest.mark.parametrize("workers", [1, 2])
def test_duplicates_leave_no_trace_in_any_file_within_or_across_chunks(local_store, tmp_path,
                                                                       workers) -> None:
    crops = good_store(local_store, CHUNK + 10)
    first, later = crops[0], crops[CHUNK + 5]
    # aa_dup sorts first, into the first chunk beside its original, and so keeps the bytes;
    # the zz_ copies sort into the last chunk.
    for name, crop in (("aa_dup.jpg", first), ("zz_dup.jpg", first), ("zz_dup2.jpg", later)):
        local_store.put(image_key(name), crop.data)
        local_store.put(annotation_key(name), Annotation.model_validate(
            {**json.loads(local_store.read(annotation_key(crop.name))), "image": image_key(name)}
        ).to_json())
    cfg = BuildConfig(size=32, formats=("native", "coco", "yolo", "legacy"))
    summary = build(local_store, tmp_path / "r", cfg, workers=workers)
    rel = tmp_path / "r"
    assert summary.dropped == {"duplicate_image": 3}
    kept = {c.name for c in crops} - {first.name} | {"aa_dup.jpg"}
    assert {r["crop"] for r in all_rows(rel)} == kept
    jsonl = [json.loads(line) for s in ("train", "val", "test")
             for line in (rel / f"native/{s}/labels.jsonl").read_text().splitlines()]
    assert {r["crop"] for r in jsonl} == kept and len(jsonl) == len(all_rows(rel))
    with open(rel / "inputs.csv", newline="") as f:
        assert sorted(r["crop"] for r in csv.DictReader(f)) == sorted(kept)
    listed = set(json.loads((rel / "manifest.json").read_text())["files"])
    on_disk = {str(p.relative_to(rel)) for p in rel.rglob("*") if p.is_file()} - {"manifest.json"}
    assert listed == on_disk
    gone = (first.name.rsplit(".", 1)[0], "zz_dup")
    assert not [p for p in on_disk if any(g in p for g in gone)]
    coco = sum(len(json.loads((rel / f"coco/annotations/{s}.json").read_text())["annotations"])
               for s in ("train", "val", "test"))
    assert coco == len(jsonl)


def test_two_builds_are_byte_identical_across_worker_counts(local_store, tmp_path) -> None:
    broken_store(local_store)
    cfg = BuildConfig(size=40, crop_jitter=0.15, crop_variants=2, mirror=True, archive="zip",
                      kaggle_id="tester/cone-keypoints")
    build(local_store, tmp_path / "a", cfg, workers=1)
    build(local_store, tmp_path / "b", cfg, workers=2)
    a, b = digests(tmp_path / "a"), digests(tmp_path / "b")
    assert a == b and len(a) > 100
    assert (tmp_path / "a.zip").read_bytes() == (tmp_path / "b.zip").read_bytes()


def test_the_chunk_size_does_not_change_a_byte(local_store, tmp_path, monkeypatch) -> None:
    # Chunks of 3 make a dozen chunks of other lengths (broken crops add no bytes) on 2
    # workers, with duplicates and a broken crop among them.
    crops, _ = broken_store(local_store)
    local_store.put(image_key("zz_copy.jpg"), crops[0].data)
    local_store.put(annotation_key("zz_copy.jpg"), Annotation.model_validate(
        {**json.loads(local_store.read(annotation_key(crops[0].name))),
         "image": image_key("zz_copy.jpg")}).to_json())
    cfg = BuildConfig(size=40, mirror=True, formats=("native", "coco", "yolo", "legacy", "npz"))
    whole = build(local_store, tmp_path / "a", cfg, workers=1)
    monkeypatch.setattr("conedata.build.pipeline.CHUNK", 3)
    chunked = build(local_store, tmp_path / "b", cfg, workers=2)
    assert digests(tmp_path / "a") == digests(tmp_path / "b")
    assert chunked.dropped == whole.dropped
    assert whole.dropped["duplicate_image"] == 2  # broken_store's and this one


@pytest.mark.parametrize("kind", ["moto", "seaweed"])
def test_s3_release_is_byte_identical_to_the_local_one(kind, request, tmp_path) -> None:
    s3 = request.getfixturevalue(f"{kind}_store")
    local = LocalStore(tmp_path / "local")
    broken_store(s3)
    broken_store(local)
    build(local, tmp_path / "from-local", FAST, workers=2)
    build(s3, tmp_path / "from-s3", FAST, workers=2)
    assert digests(tmp_path / "from-local") == digests(tmp_path / "from-s3")


def test_groups_and_copies_never_straddle_splits(local_store, tmp_path) -> None:
    good_store(local_store, 40)
    cfg = BuildConfig(size=32, formats=("native",), augment_splits=("train", "val", "test"))
    summary = build(local_store, tmp_path / "r", cfg)
    split_of: dict[str, set[str]] = {}
    for r in all_rows(tmp_path / "r"):
        split_of.setdefault(r["source"], set()).add(r["split"])
        split_of.setdefault(r["crop"], set()).add(r["split"])
    assert all(len(s) == 1 for s in split_of.values())
    assert sum(summary.outputs.values()) == 4 * sum(summary.crops.values())
    man = json.loads((tmp_path / "r/manifest.json").read_text())
    assert man["split"]["realised"] == summary.realised()
    assert set(man["split"]["crops"]) == {"train", "val", "test"}


def test_adding_ten_percent_moves_no_old_crop(local_store, tmp_path) -> None:
    good_store(local_store, 30)
    cfg = BuildConfig(size=32, formats=("native",))
    build(local_store, tmp_path / "v1", cfg)
    for crop in synth.generate(4, seed=7):
        put_crop(local_store, crop.__class__(**{**crop.__dict__, "name": "new_" + crop.name,
                                                 "source": "new_" + crop.source}))
    build(local_store, tmp_path / "v2", cfg)

    def splits(root: Path) -> dict[str, str]:
        with open(root / "inputs.csv", newline="") as f:
            return {r["crop"]: r["split"] for r in csv.DictReader(f)}

    old, new = splits(tmp_path / "v1"), splits(tmp_path / "v2")
    assert len(new) == len(old) + 4
    assert all(new[c] == s for c, s in old.items())


def test_drop_warnings_drops_implausible_geometry(local_store, tmp_path) -> None:
    crops = good_store(local_store, 6)
    c = crops[0]
    put_crop(local_store, c, keypoints=[list(p) for p in reversed(c.keypoints)])
    keep = build(local_store, tmp_path / "keep", BuildConfig(size=32, formats=("native",)))
    drop = build(local_store, tmp_path / "drop",
                 BuildConfig(size=32, formats=("native",), drop="warnings"))
    assert sum(keep.crops.values()) == 6 and sum(drop.crops.values()) == 5
    assert "geometry:left_right_swap" in keep.warnings
    assert "geometry:left_right_swap" in drop.dropped
    assert c.name not in {r["crop"] for r in all_rows(tmp_path / "drop")}


def test_checks_go_by_the_decoded_size_of_an_exif_rotated_jpeg(local_store, tmp_path) -> None:
    """A JPEG with EXIF orientation 6 has width and height swapped in its header; the decoder
    turns it upright, and the checks (done early by the header's size) go by the decoded one."""
    import io

    import cv2
    import numpy as np
    from PIL import Image

    from conedata.images import image_size

    crops = good_store(local_store, 6)
    c = next(c for c in crops if c.width != c.height)
    upright = cv2.imdecode(np.frombuffer(c.data, np.uint8), cv2.IMREAD_COLOR)
    stored = cv2.cvtColor(cv2.rotate(upright, cv2.ROTATE_90_COUNTERCLOCKWISE), cv2.COLOR_BGR2RGB)
    exif = Image.Exif()
    exif[0x0112] = 6  # shown rotated 90 degrees clockwise: upright again
    buf = io.BytesIO()
    Image.fromarray(stored).save(buf, "JPEG", quality=95, exif=exif.tobytes())
    assert image_size(buf.getvalue()) == (c.height, c.width)
    local_store.put(image_key(c.name), buf.getvalue())
    summary = build(local_store, tmp_path / "r", BuildConfig(size=32, formats=("native",)))
    assert sum(summary.crops.values()) == 6 and not summary.dropped
    assert c.name in {r["crop"] for r in all_rows(tmp_path / "r")}


def test_jitter_mirror_and_rotations_multiply_outputs(local_store, tmp_path) -> None:
    good_store(local_store, 12)
    cfg = BuildConfig(size=0, formats=("native",), crop_jitter=0.2, crop_variants=2, mirror=True,
                      augment_splits=("train", "val", "test"))
    summary = build(local_store, tmp_path / "r", cfg)
    assert sum(summary.outputs.values()) == 12 * 3 * 2 * 4
    for r in all_rows(tmp_path / "r"):
        w, h = int(r["width"]), int(r["height"])
        for k in range(6):
            if r[f"v{k}"] != "0":
                assert 0 <= float(r[f"kp{k}_x"]) <= w and 0 <= float(r[f"kp{k}_y"]) <= h


def test_existing_release_is_not_overwritten_by_accident(local_store, tmp_path) -> None:
    good_store(local_store, 3)
    (tmp_path / "r").mkdir()
    (tmp_path / "r/keep.txt").write_text("mine")
    with pytest.raises(BuildError, match="not empty"):
        build(local_store, tmp_path / "r", FAST)
    # --overwrite replaces a release, never a folder of something else
    with pytest.raises(BuildError, match="not a conedata release"):
        build(local_store, tmp_path / "r", FAST, overwrite=True)
    assert (tmp_path / "r/keep.txt").read_text() == "mine"
    assert not (tmp_path / "r.partial").exists()


def test_overwrite_replaces_an_earlier_release_and_nothing_it_links_to(local_store,
                                                                      tmp_path) -> None:
    good_store(local_store, 3)
    build(local_store, tmp_path / "r", FAST)
    outside = tmp_path / "outside"
    (outside / "sub").mkdir(parents=True)
    (outside / "sub/precious.txt").write_text("keep")
    (tmp_path / "r/native/link").symlink_to(outside)  # a folder symlink inside the old release
    (tmp_path / "r/native/file-link").symlink_to(outside / "sub/precious.txt")
    (tmp_path / "r/stale.txt").write_text("from the old release")
    summary = build(local_store, tmp_path / "r", FAST, overwrite=True)
    assert (outside / "sub/precious.txt").read_text() == "keep"
    assert not (tmp_path / "r/stale.txt").exists() and (tmp_path / "r/manifest.json").exists()
    assert not (tmp_path / "r/native/link").exists()
    assert summary.leftover is None
    (tmp_path / "r.partial").symlink_to(outside, target_is_directory=True)
    (outside / ".conedata-stage").touch()  # a link where the build stages, to a marked folder
    build(local_store, tmp_path / "r", FAST, overwrite=True)
    assert (outside / "sub/precious.txt").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["outside", "r", "store"]


def test_a_folder_where_the_build_stages_is_deleted_only_if_a_build_left_it(local_store,
                                                                            tmp_path) -> None:
    good_store(local_store, 3)
    (tmp_path / "r.partial").mkdir()
    (tmp_path / "r.partial/mine.txt").write_text("not a build's")
    with pytest.raises(BuildError, match="in the way"):
        build(local_store, tmp_path / "r", FAST)
    assert (tmp_path / "r.partial/mine.txt").read_text() == "not a build's"
    (tmp_path / "r.partial/mine.txt").unlink()
    (tmp_path / "r.partial/.conedata-stage").touch()  # as an interrupted build leaves it
    (tmp_path / "r.partial/half.jpg").write_bytes(b"x")
    build(local_store, tmp_path / "r", FAST)
    files = {str(p.relative_to(tmp_path / "r")) for p in (tmp_path / "r").rglob("*")}
    assert "half.jpg" not in files and ".conedata-stage" not in files
    assert ".conedata-stage" not in (tmp_path / "r/manifest.json").read_text()
    assert not (tmp_path / "r.partial").exists()


def test_a_failure_while_swapping_puts_the_earlier_release_back(local_store, tmp_path,
                                                                monkeypatch) -> None:
    good_store(local_store, 3)
    build(local_store, tmp_path / "r", FAST)
    before = (tmp_path / "r/manifest.json").read_bytes()

    def exchange(a: Path, b: Path) -> None:  # the swap fails, say the disk is gone
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(staging, "_exchange", exchange)
    with pytest.raises(OSError, match="Input/output"):
        build(local_store, tmp_path / "r", FAST, overwrite=True)
    assert (tmp_path / "r/manifest.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r", "store"]


def test_a_replaced_release_that_cannot_be_deleted_is_reported(local_store, tmp_path,
                                                                monkeypatch) -> None:
    good_store(local_store, 3)
    build(local_store, tmp_path / "r", FAST)
    (tmp_path / "r/stuck.txt").write_text("x")
    real_unlink = os.unlink

    def unlink(path: str, *args: object, **kwargs: object) -> None:
        if str(path).endswith("stuck.txt"):
            raise PermissionError(13, "Permission denied", path)
        real_unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", unlink)
    summary = build(local_store, tmp_path / "r", FAST, overwrite=True)
    assert (tmp_path / "r/manifest.json").exists() and not (tmp_path / "r/stuck.txt").exists()
    assert summary.leftover and "Permission denied" in summary.leftover
    left = Path(summary.leftover.split(" (")[0])
    assert (left / "stuck.txt").exists() and left.parent == tmp_path
    assert "could not be deleted" in summary.table()


@pytest.mark.parametrize("where", ["file", "store", "store parent"])
def test_an_output_that_would_lose_data_is_refused(local_store, tmp_path, where) -> None:
    good_store(local_store, 3)
    root = Path(local_store.root)
    out = {"file": tmp_path / "f", "store": root, "store parent": root.parent}[where]
    if where == "file":
        out.write_text("not a folder")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(BuildError, match="is a file|holds the store"):
        build(local_store, out, FAST, overwrite=True)
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--rotations", "45"], "rotations"),
        (["--split", "50,50"], "split"),
        (["--formats", "tfrecord"], "formats"),
        (["--size", "0"], "npz needs"),
        (["--keypoints", "stripe"], "legacy needs"),
        (["--crop-variants", "2"], "crop-jitter"),
        (["--kaggle-id", "noslash"], "OWNER/SLUG"),
        (["--kaggle-id", "me/abc"], "6-50 characters"),
        (["--license", "WTFPL"], "license"),
        (["--rotations", "90,90"], "--rotations names 90 more than once"),
        (["--formats", "native,coco,native"], "--formats names native more than once"),
        (["--augment-splits", "train,val,train"], "--augment-splits names train more than once"),
        (["--split", "a,b,c"], "--split[0]: Input should be a valid integer"),
        (["--size", "1"], "--size must be 0 (native) or a side of 16-4096 px"),
        (["--size", "15", "--formats", "native"], "16-4096"),
        (["--size", "eighty"], "eighty"),
        (["--archive", "zip"], "give --kaggle-id"),
    ],
)
def test_cli_refuses_bad_settings_with_a_message(flags, message, tmp_path) -> None:
    good_store(LocalStore(tmp_path / "s"), 2)
    res = CliRunner().invoke(main, ["build", "--store", str(tmp_path / "s"), "--out",
                                    str(tmp_path / "r"), *flags])
    assert res.exit_code == 2 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    assert "Traceback" not in res.output and not (tmp_path / "r").exists()
    assert not list(tmp_path.glob(".r.*"))  # nor the ledger the store was listed into


@pytest.mark.parametrize(("name", "text", "message"), [
    ("c.toml", 'size = "eighty"\n', "--size: Input should be a valid integer"),
    ("c.json", '{"size": [80]}', "--size: Input should be a valid integer"),
    ("c.json", '{"mirror": "perhaps"}', "--mirror: Input should be a valid boolean"),
    ("c.json", '{"rotations": [0, "ninety"]}', "--rotations[1]: Input should be a valid integer"),
    ("c.json", '{"rotations": [90, 90]}', "--rotations names 90 more than once"),
    ("c.json", '{"salt": 7}', "--salt: Input should be a valid string"),
    ("c.json", '[1, 2]', "must hold a table of settings"),
    ("c.json", '{"size": 80', "is not valid JSON"),
    ("c.toml", 'size = = 80', "is not valid TOML"),
])
def test_a_config_file_is_checked_by_the_model_of_the_flags(tmp_path, name, text,
                                                             message) -> None:
    good_store(LocalStore(tmp_path / "s"), 2)
    (tmp_path / name).write_text(text)
    res = CliRunner().invoke(main, ["build", "--store", str(tmp_path / "s"), "--out",
                                    str(tmp_path / "r"), "--config", str(tmp_path / name)])
    assert res.exit_code == 2 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"size": 1}, "--size must be 0 (native) or a side of 16-4096 px, got 1"),
    ({"rotations": (90, 90)}, "--rotations names 90 more than once"),
    ({"size": 0}, "npz needs one image size"),
    ({"archive": "zip"}, "give --kaggle-id OWNER/SLUG"),
])
def test_a_config_made_in_code_is_checked_by_the_same_validators(kwargs, message) -> None:
    """No bad BuildConfig exists: the constructor and `replace` run the flags' validators."""
    with pytest.raises(ValueError, match=re.escape(message)):
        BuildConfig(**kwargs)
    with pytest.raises(ValueError, match=re.escape(message)):
        replace(FAST, **kwargs)
    with pytest.raises(BuildError, match=re.escape(message)):
        BuildConfig.load(None, **kwargs)


def test_a_config_number_given_as_text_is_read_as_the_number(tmp_path) -> None:
    (tmp_path / "c.json").write_text('{"size": "48", "split": "60,30,10"}')
    cfg = BuildConfig.load(tmp_path / "c.json")
    assert cfg.size == 48 and cfg.split == (60, 30, 10)


def test_the_summary_says_when_the_kaggle_id_is_the_placeholder(tmp_path) -> None:
    good_store(LocalStore(tmp_path / "s"), 3)
    args = ["build", "--store", str(tmp_path / "s"), "--size", "32", "--formats", "native"]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert "placeholder id your-kaggle-user/cone-keypoints" in res.output
    assert "--kaggle-id OWNER/SLUG" in res.output
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "b"), "--kaggle-id",
                                    "team/cone-keypoints"])
    assert res.exit_code == 0 and "placeholder" not in res.output, res.output
    meta = json.loads((tmp_path / "b/dataset-metadata.json").read_text())
    assert meta["id"] == "team/cone-keypoints"


def test_a_stale_archive_goes_when_the_release_is_rebuilt_without_one(local_store,
                                                                       tmp_path) -> None:
    good_store(local_store, 4)
    out = tmp_path / "r"
    cfg = BuildConfig(size=32, formats=("native",), kaggle_id="team/cone-keypoints")
    build(local_store, out, replace(cfg, archive="zip"))
    assert (tmp_path / "r.zip").is_file()
    summary = build(local_store, out, cfg, overwrite=True)
    assert not (tmp_path / "r.zip").exists() and summary.stale_zip == str(tmp_path / "r.zip")
    assert "deleted" in summary.table() and "r.zip" in summary.table()
    (tmp_path / "r.zip").write_bytes(b"someone's own file")  # not ours: left, and said so
    with pytest.raises(BuildError, match="r.zip is in the way"):
        build(local_store, out, cfg, overwrite=True)
    assert (tmp_path / "r.zip").read_bytes() == b"someone's own file"


def _labels(root: Path) -> dict[str, tuple[str, ...]]:
    """Each output's labels by its image's stem: split, source, colour, points, visibility."""
    got = {}
    for r in all_rows(root):
        pts = tuple(r[f"kp{k}_{a}"] for k in range(6) for a in "xy")
        vis = tuple(r[f"v{k}"] for k in range(6))
        got[r["image"].rsplit("/", 1)[-1].rsplit(".", 1)[0]] = (
            r["split"], r["source"], r["color"], *pts, *vis)
    return got


def test_the_legacy_export_is_a_store_conedata_reads_back(local_store, tmp_path) -> None:
    good_store(local_store, 24)
    first = tmp_path / "first"
    build(local_store, first, BuildConfig(size=0, formats=("native", "legacy")), workers=2)
    res = CliRunner().invoke(main, ["validate", "--store", str(first / "legacy"), "--strict"])
    assert res.exit_code == 0, res.output
    assert "schema" not in res.output, res.output
    again = tmp_path / "again"
    cfg = BuildConfig(size=0, rotations=(0,), formats=("native", "legacy"))
    build(LocalStore(first / "legacy"), again, cfg, workers=2)
    before = _labels(first)
    after = {stem.removesuffix("_r000"): v for stem, v in _labels(again).items()}
    assert len(before) > 24 and after == before  # every rotated copy, with the same labels


def test_points_not_in_the_crop_are_clamped_to_the_border_in_every_format(local_store,
                                                                          tmp_path) -> None:
    crops = good_store(local_store, 6)
    crop = crops[0]
    points = [list(p) for p in crop.keypoints]
    points[0] = [-7.25, crop.height + 11.5]  # beyond the crop, as labelers place cut points
    points[5] = [crop.width + 3.0, 4.0]
    vis = [0, *crop.visibility[1:5], 0]
    put_crop(local_store, crop, keypoints=points, visibility=vis)
    build(local_store, tmp_path / "r", FAST, workers=1)
    rel = tmp_path / "r"
    rows_ = [r for r in all_rows(rel) if r["crop"] == crop.name]
    assert len(rows_) in (1, 4)
    for r in rows_:
        w, h = int(r["width"]), int(r["height"])
        for k in (0, 5):
            assert r[f"v{k}"] == "0"
            x, y = float(r[f"kp{k}_x"]), float(r[f"kp{k}_y"])
            assert 0 <= x <= w and 0 <= y <= h and (x in (0, w) or y in (0, h)), (r["id"], k, x, y)
        by_id = {r["id"]: r for r in rows_}
    for s in ("train", "val", "test"):
        for line in (rel / f"native/{s}/labels.jsonl").read_text().splitlines():
            j = json.loads(line)
            if j["crop"] == crop.name:
                r = by_id[j["id"]]
                assert j["keypoints"][0] == [float(r["kp0_x"]), float(r["kp0_y"])]
                assert j["keypoints"][5] == [float(r["kp5_x"]), float(r["kp5_y"])]
        d = np.load(rel / f"npz/{s}.npz")
        for i, oid in enumerate(d["ids"]):
            if str(oid) in by_id:
                r = by_id[str(oid)]
                assert d["keypoints"][i][0].tolist() == [float(r["kp0_x"]), float(r["kp0_y"])]
                assert d["visibility"][i][0] == 0
    for oid, r in by_id.items():
        legacy = json.loads((rel / f"legacy/annotations/{oid}.jpg.json").read_text())
        assert legacy["keypoints"][0] == [float(r["kp0_x"]), float(r["kp0_y"])]
        yolo = (rel / f"yolo/labels/{r['split']}/{oid}.txt").read_text().split()
        assert yolo[5:8] == ["0", "0", "0"]
    readme = " ".join((rel / "README.md").read_text().split())
    assert "nearest point of the image's border" in readme


def test_a_demo_store_release_says_its_crops_are_synthetic(tmp_path) -> None:
    store = LocalStore(tmp_path / "s")
    synth.write_demo_store(store, 40, 0, progress=False)
    build(store, tmp_path / "r", BuildConfig(size=32, formats=("native",)), workers=1)
    readme = (tmp_path / "r/README.md").read_text()
    assert readme.splitlines()[2].startswith("Synthetic cone crops")
    assert "camera frames)" in readme and "Cone crops from Formula Student" not in readme
    meta = json.loads((tmp_path / "r/dataset-metadata.json").read_text())
    assert meta["description"].startswith("Synthetic cone crops")


def test_cli_build_with_a_config_file_and_flags(tmp_path) -> None:
    good_store(LocalStore(tmp_path / "s"), 10)
    conf = tmp_path / "release.toml"
    conf.write_text('size = 24\nformats = "native,yolo"\nrotations = [0, 180]\nsalt = "x"\n')
    res = CliRunner().invoke(main, ["build", "--store", str(tmp_path / "s"), "--out",
                                    str(tmp_path / "r"), "--config", str(conf), "--size", "32",
                                    "--workers", "2"])
    assert res.exit_code == 0, res.output
    assert "train" in res.output and "outputs" in res.output
    man = json.loads((tmp_path / "r/manifest.json").read_text())
    assert man["config"]["size"] == 32 and man["config"]["rotations"] == [0, 180]
    assert man["config"]["formats"] == ["native", "yolo"] and man["split"]["salt"] == "x"
    assert not (tmp_path / "r/coco").exists()
    assert "--size 32" in man["command"] and "--salt x" in man["command"]


def test_the_cli_builds_the_release_the_api_builds(local_store, tmp_path) -> None:
    _, expected = broken_store(local_store)
    build(local_store, tmp_path / "api", FAST, workers=2)
    res = CliRunner().invoke(main, ["build", "--store", str(local_store.root), "--out",
                                    str(tmp_path / "cli"), "--size", "48", "--workers", "2"])
    assert res.exit_code == 0, res.output
    assert digests(tmp_path / "cli") == digests(tmp_path / "api")
    rep = json.loads((tmp_path / "cli/validation.json").read_text())
    assert set(expected.items()) <= {(p["key"], p["reason"]) for p in rep["problems"]}
    assert not list(tmp_path.glob(".cli.*"))


def test_gets_read_what_boto3_reads(seaweed_store) -> None:
    from conedata.storage import NotFound
    from conedata.validate import fetch as _fetch

    for key in ["cone_img/plain.jpg", 'cone_img/odd name, "q" ü+1~(x).jpg']:
        seaweed_store.put(key, b"bytes of " + key.encode())
        got = seaweed_store.client.get_object(Bucket=seaweed_store.bucket, Key=f"ds/{key}")
        assert _fetch(seaweed_store, key) == got["Body"].read()
    assert isinstance(_fetch(seaweed_store, "cone_img/missing.jpg"), NotFound)


def test_reader_threads_keep_their_s3_connections_across_chunks(seaweed_store, tmp_path,
                                                                 monkeypatch) -> None:
    import http.client

    good_store(seaweed_store, 2 * CHUNK + 1)  # three chunks
    connects = []
    real = http.client.HTTPConnection.connect
    monkeypatch.setattr(http.client.HTTPConnection, "connect",
                        lambda self: (connects.append(1), real(self))[1])
    summary = build(seaweed_store, tmp_path / "r", BuildConfig(size=32, formats=("native",)),
                    workers=1)
    assert sum(summary.crops.values()) == 2 * CHUNK + 1
    assert 0 < len(connects) <= 16  # one per reader thread, not one per thread per chunk

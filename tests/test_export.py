"""Every release format loads the way its consumers load it, and says the same thing."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image
from pipeline_data import good_store

from conedata import augment, export
from conedata.build import BuildConfig, BuildError, build
from conedata.export import text as export_text
from conedata.schema import CONE_COLORS, KEYPOINT_NAMES, SKELETON
from conedata.storage import LocalStore

SPLITS = ("train", "val", "test")


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export")
    store = LocalStore(root / "store")
    good_store(store, 30)
    build(store, root / "rel", BuildConfig(size=64, archive="zip", kaggle_id="tester/cone-keypoints"),
          workers=2)
    return root / "rel"


def csv_rows(rel: Path, split: str) -> list[dict[str, str]]:
    with open(rel / f"native/{split}/labels.csv", newline="") as f:
        return list(csv.DictReader(f))


def points(row: dict[str, str], k: int = 6) -> np.ndarray:
    return np.array([[float(row[f"kp{i}_x"]), float(row[f"kp{i}_y"])] for i in range(k)])


def test_native_csv_jsonl_and_images_agree(release) -> None:
    for s in SPLITS:
        rows = csv_rows(release, s)
        lines = [json.loads(x) for x in (release / f"native/{s}/labels.jsonl").read_text().splitlines()]
        assert [r["id"] for r in rows] == [x["id"] for x in lines]
        for r, x in zip(rows, lines, strict=True):
            assert r["split"] == s
            img = Image.open(release / f"native/{s}" / r["image"])
            assert img.size == (64, 64) == (int(r["width"]), int(r["height"]))
            np.testing.assert_allclose(points(r), x["keypoints"])
            assert ((points(r) >= 0) & (points(r) <= 64)).all()


def test_rotated_copies_are_the_rotated_points_of_the_original(release) -> None:
    rows = {r["id"]: r for r in csv_rows(release, "train")}
    originals = [r for r in rows.values() if r["rotation"] == "0"]
    assert originals
    for r in originals:
        stem = r["id"][: -len("_r000")]
        for angle in (90, 180, 270):
            rot = rows[f"{stem}_r{angle:03d}"]
            want = augment.rotate_points(points(r), angle, 64, 64)
            np.testing.assert_allclose(points(rot), want, atol=2e-4)  # 4-decimal text
            assert [rot[f"v{k}"] for k in range(6)] == [r[f"v{k}"] for k in range(6)]


def test_coco_keypoints(release) -> None:
    for s in SPLITS:
        coco = json.loads((release / f"coco/annotations/{s}.json").read_text())
        cat = coco["categories"][0]
        assert cat["keypoints"] == list(KEYPOINT_NAMES)
        assert cat["skeleton"] == [[a + 1, b + 1] for a, b in SKELETON]
        images = {i["id"]: i for i in coco["images"]}
        rows = {r["id"] + ".jpg": r for r in csv_rows(release, s)}
        assert len(images) == len(coco["annotations"]) == len(rows)
        for ann in coco["annotations"]:
            img = images[ann["image_id"]]
            assert (release / f"coco/images/{s}" / img["file_name"]).is_file()
            kp = np.array(ann["keypoints"]).reshape(6, 3)
            assert ann["num_keypoints"] == int((kp[:, 2] > 0).sum())
            assert ann["bbox"] == [0, 0, img["width"], img["height"]]
            assert ann["area"] == img["width"] * img["height"]
            seen = kp[:, 2] > 0  # COCO writes a point not in the crop as 0, 0, 0
            np.testing.assert_allclose(kp[seen, :2], points(rows[img["file_name"]])[seen])
            assert not kp[~seen].any()


def parse_yaml(text: str) -> dict[str, object]:
    """Enough YAML for data.yaml (keys, inline lists, one nested mapping)."""
    out: dict[str, object] = {}
    current: dict[int, str] | None = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        if line.startswith("  ") and current is not None:
            k, v = line.strip().split(":", 1)
            current[int(k)] = v.strip()
            continue
        k, v = line.split(":", 1)
        v = v.strip()
        if not v:
            current = {}
            out[k] = current
        elif v.startswith("["):
            out[k] = json.loads(v)
        else:
            out[k] = v
    return out


def test_yolo_pose_layout(release) -> None:
    data = parse_yaml((release / "yolo/data.yaml").read_text())
    assert data["kpt_shape"] == [6, 3] and data["flip_idx"] == [5, 4, 3, 2, 1, 0]
    assert data["train"] == "images/train" and 4 in data["names"]  # type: ignore[operator]
    for s in SPLITS:
        rows = {r["id"]: r for r in csv_rows(release, s)}
        images = sorted(p.stem for p in (release / f"yolo/images/{s}").iterdir())
        labels = sorted(p.stem for p in (release / f"yolo/labels/{s}").iterdir())
        assert images == labels == sorted(rows)
        for stem in labels:
            vals = (release / f"yolo/labels/{s}/{stem}.txt").read_text().split()
            assert len(vals) == 5 + 6 * 3
            assert vals[1:5] == ["0.5", "0.5", "1", "1"]
            kp = np.array([float(v) for v in vals[5:]]).reshape(6, 3)
            assert ((kp[:, :2] >= 0) & (kp[:, :2] <= 1)).all()
            seen = kp[:, 2] > 0  # as in COCO, a point not in the crop is 0 0 0
            np.testing.assert_allclose(kp[seen, :2] * 64, points(rows[stem])[seen], atol=1e-3)
            assert not kp[~seen].any()


class AuthorsConeDataset:
    """The authors' public `ConeDataset` loader, unchanged in behaviour."""

    def __init__(self, root: Path) -> None:
        self.img_dir, self.ann_dir = root / "cone_img", root / "annotations"
        self.samples = []
        for ann_file in sorted(os.listdir(self.ann_dir)):
            with open(self.ann_dir / ann_file) as f:
                ann_data = json.load(f)
            if ann_data.get("status") == "rejected":
                continue
            self.samples.append((ann_file.replace(".json", ""), ann_data.get("keypoints", [])))
        self.dummies = 0

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        name, keypoints = self.samples[i]
        if len(keypoints) != 6:
            self.dummies += 1  # "Returning dummy values instead of None"
            return np.zeros((80, 80, 3)), np.zeros((6, 2))
        img = Image.open(self.img_dir / name).convert("RGB")
        w, h = img.size
        kp = np.array(keypoints, dtype=np.float32) * [80 / w, 80 / h]
        return np.asarray(img.resize((80, 80))), kp


def test_legacy_loads_in_the_authors_cone_dataset(release) -> None:
    ds = AuthorsConeDataset(release / "legacy")
    total = sum(len(csv_rows(release, s)) for s in SPLITS)
    assert len(ds.samples) == total
    for i in range(len(ds.samples)):
        img, kp = ds[i]
        assert img.shape == (80, 80, 3) and ((kp >= 0) & (kp <= 80)).all()
    assert ds.dummies == 0
    listed = [n for s in SPLITS for n in (release / f"legacy/splits/{s}.txt").read_text().split()]
    assert sorted(listed) == sorted(n for n, _ in ds.samples)


def test_npz_feeds_a_training_loop(release) -> None:
    for s in SPLITS:
        d = np.load(release / f"npz/{s}.npz")
        rows = csv_rows(release, s)
        n = len(rows)
        assert d["images"].shape == (n, 64, 64, 3) and d["images"].dtype == np.uint8
        assert d["keypoints"].shape == (n, 6, 2) and d["keypoints"].dtype == np.float32
        assert d["visibility"].shape == (n, 6)
        assert list(d["ids"]) == [r["id"] for r in rows]
        for i, r in enumerate(rows[:5]):
            np.testing.assert_allclose(d["keypoints"][i], points(r), atol=1e-4)
            jpeg = np.asarray(Image.open(release / f"native/{s}" / r["image"]).convert("RGB"))
            assert np.array_equal(d["images"][i], jpeg) or np.abs(
                d["images"][i].astype(int) - jpeg).mean() < 4  # npz holds the pre-JPEG pixels


def test_kaggle_metadata(release) -> None:
    meta = json.loads((release / "dataset-metadata.json").read_text())
    assert 6 <= len(meta["title"]) <= 50 and 20 <= len(meta["subtitle"]) <= 80
    assert meta["id"] == "tester/cone-keypoints"
    assert len(meta["licenses"]) == 1 and meta["licenses"][0]["name"] == "CC-BY-4.0"
    (inputs,) = [r for r in meta["resources"] if "schema" in r]
    header = (release / inputs["path"]).read_text().splitlines()[0].split(",")
    assert [f["name"] for f in inputs["schema"]["fields"]] == header
    assert all(f["type"] in ("string", "integer", "numeric", "boolean")
               for f in inputs["schema"]["fields"])


def test_kaggle_client_attaches_every_resource_and_column(release, monkeypatch) -> None:
    """The kaggle 2.2.5 client's own create path, from the folder to the request it would
    send, with the blob upload and the HTTP client stood in for: no network."""
    from kaggle.api.kaggle_api_extended import ApiCreateDatasetResponse, KaggleApi
    from requests.exceptions import HTTPError

    api = KaggleApi()
    api.config_values = {api.CONFIG_NAME_USER: "tester"}
    uploaded: dict[str, str] = {}  # token -> the name the client uploaded the file under

    def upload_blob(path: str, *args: object, **kwargs: object) -> str:
        uploaded[token := f"t{len(uploaded)}"] = os.path.basename(path)
        return token

    def no_such_dataset(ref: str) -> None:
        raise HTTPError(f"404 {ref}")

    sent = []

    class Client:
        def __enter__(self) -> Client:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

        @property
        def datasets(self) -> object:
            def create(request: object) -> ApiCreateDatasetResponse:
                sent.append(request)
                return ApiCreateDatasetResponse()

            return type("D", (), {"dataset_api_client": type("C", (), {
                "create_dataset": staticmethod(create)})})()

    monkeypatch.setattr(api, "_upload_blob", upload_blob)
    monkeypatch.setattr(api, "dataset_status", no_such_dataset)
    monkeypatch.setattr(api, "build_kaggle_client", Client)
    api.dataset_create_new(str(release), dir_mode="zip", quiet=True)
    (request,) = sent
    assert request.owner_slug == "tester" and request.slug == "cone-keypoints"
    files = {uploaded[f.token]: f for f in request.files}
    assert {"native.zip", "coco.zip", "yolo.zip", "legacy.zip", "npz.zip", "inputs.csv"} <= set(files)
    meta = json.loads((release / "dataset-metadata.json").read_text())
    for res in meta["resources"]:  # each one reached the file it describes
        assert files[res["path"]].description == res["description"], res["path"]
    header = (release / "inputs.csv").read_text().splitlines()[0].split(",")
    assert [c.name for c in files["inputs.csv"].columns] == header
    assert [c.type for c in files["inputs.csv"].columns] == [
        f["type"] for f in export.inputs_schema()]


@pytest.mark.parametrize("kaggle_id", ["me/abcde", "me/" + "a" * 51, "Me/Cone_Keypoints!",
                                       "noslash", "/cone-keypoints", "me/cone/keypoints"])
def test_kaggle_ids_the_client_would_refuse_are_refused(kaggle_id: str) -> None:
    with pytest.raises(BuildError, match="--kaggle-id must be OWNER/SLUG"):
        BuildConfig.load(None, kaggle_id=kaggle_id)
    assert BuildConfig.load(None, kaggle_id="Me-2/cone-keypoints-6").kaggle_id


def test_yolo_data_yaml_names_the_points_per_class(release) -> None:
    import yaml

    data = yaml.safe_load((release / "yolo/data.yaml").read_text())
    assert data["kpt_names"] == {i: list(KEYPOINT_NAMES) for i in range(len(CONE_COLORS))}
    assert data["kpt_shape"] == [6, 3] and len(data["names"]) == len(CONE_COLORS)


def test_npz_holds_the_pixels_before_jpeg_encoding_as_the_datacard_says(release) -> None:
    assert "pixels before JPEG encoding" in " ".join((release / "README.md").read_text().split())
    d = np.load(release / "npz/train.npz")
    rows = {r["id"]: r for r in csv_rows(release, "train")}
    diffs = []
    for i, oid in enumerate(d["ids"][:8]):
        jpeg = np.asarray(Image.open(release / "native/train" / rows[str(oid)]["image"]).convert("RGB"))
        diffs.append(np.abs(jpeg.astype(int) - d["images"][i]).mean())
    assert 0 < float(np.mean(diffs)) < 6  # not the decoded JPEG, but the same picture


def test_manifest_lists_every_file_with_its_sha256(release) -> None:
    man = json.loads((release / "manifest.json").read_text())
    on_disk = {str(p.relative_to(release)) for p in release.rglob("*") if p.is_file()}
    assert set(man["files"]) == on_disk - {"manifest.json"}
    for rel, info in man["files"].items():
        data = (release / rel).read_bytes()
        assert hashlib.sha256(data).hexdigest() == info["sha256"] and len(data) == info["size"]
    assert "continuous" in man["convention"] and man["split"]["salt"] == "conedata-v1"
    assert man["versions"]["opencv"] and man["inputs"]["crops"] == 30
    inputs = (release / "inputs.csv").read_bytes()
    assert hashlib.sha256(inputs).hexdigest() == man["inputs"]["sha256"]


def test_readme_datacard(release) -> None:
    text = (release / "README.md").read_text()
    for needle in ["keypoints.png", "base_left", "continuous", "conedata build --store",
                   "same physical point", "| train |"]:
        assert needle in text, needle
    assert Image.open(release / "keypoints.png").size[0] > 200


def test_zip_holds_the_release(release) -> None:
    with zipfile.ZipFile(release.with_name(release.name + ".zip")) as zf:
        names = zf.namelist()
        assert names == sorted(names)
        on_disk = sorted(str(p.relative_to(release)) for p in release.rglob("*") if p.is_file())
        assert names == on_disk
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        assert zf.read("manifest.json") == (release / "manifest.json").read_bytes()


def test_stripe_keypoints_variant(tmp_path) -> None:
    store = LocalStore(tmp_path / "s")
    good_store(store, 8)
    cfg = BuildConfig(size=32, keypoints="stripe", formats=("native", "coco", "yolo", "npz"))
    build(store, tmp_path / "r", cfg)
    rel = tmp_path / "r"
    data = parse_yaml((rel / "yolo/data.yaml").read_text())
    assert data["kpt_shape"] == [4, 3] and data["flip_idx"] == [3, 2, 1, 0]
    rows = [r for s in SPLITS for r in csv_rows(rel, s)]
    assert "kp3_x" in rows[0] and "kp4_x" not in rows[0]
    coco = json.loads((rel / "coco/annotations/train.json").read_text())
    assert coco["categories"][0]["keypoints"] == list(KEYPOINT_NAMES[1:5])
    assert np.load(rel / "npz/train.npz")["keypoints"].shape[1:] == (4, 2)


def test_awkward_names_survive_every_text_format(tmp_path) -> None:
    from pipeline_data import put_crop

    from conedata import synth

    store = LocalStore(tmp_path / "s")
    crop = next(iter(synth.generate(1, seed=3)))
    odd = crop.__class__(**{**crop.__dict__, "name": 'frame,1 "ü".jpg', "source": 'fr,"ame"'})
    put_crop(store, odd, labeler='lab,"eler"')
    build(store, tmp_path / "r", BuildConfig(size=32, rotations=(0,), split=(100, 0, 0)))
    rows = csv_rows(tmp_path / "r", "train")
    assert [(r["id"], r["source"], r["labeler"]) for r in rows] == [
        ('frame,1 "ü"_r000', 'fr,"ame"', 'lab,"eler"')]
    line = json.loads((tmp_path / "r/native/train/labels.jsonl").read_text())
    assert line["crop"] == 'frame,1 "ü".jpg'
    coco = json.loads((tmp_path / "r/coco/annotations/train.json").read_text())
    assert coco["images"][0]["file_name"] == 'frame,1 "ü"_r000.jpg'
    assert (tmp_path / "r/native/train" / rows[0]["image"]).is_file()


@pytest.mark.parametrize("text", ["plain_r090.jpg", 'q"uote', "back\\slash", "tab\there", "ü.jpg",
                                  "del\x7f", "", " ~!#[]{}", "\u2028", "x\ny"])
def test_json_str_is_json_dumps(text: str) -> None:
    assert export.json_str(text) == json.dumps(text)


@given(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=30))
def test_number_texts_are_four_places_without_trailing_zeros(values: list[float]) -> None:
    texts = export_text.number_texts(values + [-0.0, -0.00001, 20.0])
    for v, t in texts.items():
        assert float(t) == round(v, 4) + 0.0  # the value, correctly rounded to 1/10000 px
        assert not t.startswith("-0") or float(t) != 0  # never "-0"
        assert "." not in t or not t.endswith(("0", "."))  # no trailing zeros
    assert texts[20.0] == "20" and texts[-0.00001] == "0"


def test_compressed_npz_holds_the_same_arrays_deflated(release, tmp_path) -> None:
    store = LocalStore(release.parent / "store")
    build(store, tmp_path / "small", BuildConfig(size=64, formats=("npz",), compress=True),
          workers=2)
    for s in SPLITS:
        plain, small = release / f"npz/{s}.npz", tmp_path / f"small/npz/{s}.npz"
        assert {i.compress_type for i in zipfile.ZipFile(plain).infolist()} == {zipfile.ZIP_STORED}
        assert {i.compress_type for i in zipfile.ZipFile(small).infolist()} == {zipfile.ZIP_DEFLATED}
        with np.load(plain) as a, np.load(small) as b:
            assert sorted(a.files) == sorted(b.files)
            for name in a.files:
                assert np.array_equal(a[name], b[name]), (s, name)
        assert small.stat().st_size < plain.stat().st_size
    assert json.loads((tmp_path / "small/manifest.json").read_text())["config"]["compress"] is True


def test_a_build_of_several_chunks_tells_its_expected_size_first(tmp_path) -> None:
    from click.testing import CliRunner

    from cli import main

    good_store(LocalStore(tmp_path / "store"), 136, seed=4)  # a chunk is 128 crops
    out = tmp_path / "rel"
    res = CliRunner().invoke(main, ["build", "--store", str(tmp_path / "store"), "--out", str(out),
                                    "--size", "24", "--formats", "native,npz", "--compress",
                                    "--workers", "2"])
    assert res.exit_code == 0, res.output
    told = re.search(r"expected release size: about ([\d.]+) (kB|MB) for 136 annotations \(from "
                     r"the first 128\), npz ([\d.]+) (kB|MB) of it before deflating", res.output)
    assert told, res.output
    assert res.output.index(told.group(0)) < res.output.index("release: ")  # before the end
    unit = {"kB": 1e3, "MB": 1e6}
    expected = float(told.group(1)) * unit[told.group(2)]
    npz = float(told.group(3)) * unit[told.group(4)]
    files = [p for p in out.rglob("*") if p.is_file()]
    actual = sum(p.stat().st_size for p in files)
    raw = sum(len(np.load(p)[a].tobytes()) for p in out.glob("npz/*.npz") for a in
              ("images", "keypoints", "visibility"))
    # An estimate from 128 of 136 crops: near, not exact (the split of the rest differs).
    assert 0.6 < npz / raw < 1.6, (npz, raw)
    assert 0.6 < expected / (actual - sum(p.stat().st_size for p in out.glob("npz/*")) + raw) < 1.6

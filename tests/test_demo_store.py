"""The demo store through the real commands (issue 24, items 12 and 13): every crop has its
`crops/` record, so a crop labelled later still shares its frame's split; `validate` warns
about a labelled crop without a frame where others have one; `demo` refuses a non-empty store."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli import main
from conedata.hard_cases import CropTags
from conedata.layout import annotation_key, crop_info_key
from conedata.schema import CropInfo, parse_crop_info
from conedata.storage import LocalStore

COUNT, SEED = 60, 3


@pytest.fixture
def demo(tmp_path: Path) -> Path:
    out = tmp_path / "data"
    res = CliRunner().invoke(main, ["demo", "--out", str(out), "--count", str(COUNT),
                                    "--seed", str(SEED)])
    assert res.exit_code == 0, res.output
    return out


def _unlabelled(store: LocalStore) -> list[str]:
    images = [k.removeprefix("cone_img/") for k in store.list("cone_img/")]
    return [n for n in images if store.etag(annotation_key(n)) is None]


def _label_without_source(store: LocalStore, name: str) -> None:
    """Label a crop as the app did before saves read `crops/`: `"source": null`."""
    from conedata import images
    from conedata.layout import image_key
    from conedata.schema import Annotation

    h, w = images.decode(store.get(image_key(name))[0]).shape[:2]
    pts = [[0.2 * w, 0.8 * h], [0.3 * w, 0.5 * h], [0.4 * w, 0.2 * h], [0.6 * w, 0.2 * h],
           [0.7 * w, 0.5 * h], [0.8 * w, 0.8 * h]]
    ann = Annotation.model_validate({
        "image": image_key(name), "width": w, "height": h, "status": "labeled",
        "keypoints": pts, "visibility": [2] * 6, "color": "blue_cone", "labeler": "ann",
        "source": None, "revision": 1})
    store.put(annotation_key(name), ann.to_json(), if_none_match=True)


def _inputs(release: Path) -> dict[str, tuple[str, str]]:
    with open(release / "inputs.csv", newline="") as f:
        return {r["crop"]: (r["group"], r["split"]) for r in csv.DictReader(f)}


def test_every_demo_crop_has_its_frame_in_crops(demo: Path) -> None:
    store = LocalStore(demo)
    images = [k.removeprefix("cone_img/") for k in store.list("cone_img/")]
    assert len(images) == COUNT
    for name in images:
        info = parse_crop_info(store.get(crop_info_key(name))[0])
        assert info is not None and info.source == name.rsplit("_", 1)[0] and info.color


def test_a_crop_labelled_later_shares_its_frames_split(demo: Path, tmp_path: Path) -> None:
    store = LocalStore(demo)
    # An unlabelled crop whose frame has labelled crops too: its frame-mates' split is its own.
    labelled = {k.removeprefix("annotations/").removesuffix(".json")
                for k in store.list("annotations/")}
    frames = defaultdict(list)
    for name in labelled:
        frames[name.rsplit("_", 1)[0]].append(name)
    later = [n for n in _unlabelled(store) if n.rsplit("_", 1)[0] in frames]
    assert later
    for name in later:
        _label_without_source(store, name)
    res = CliRunner().invoke(main, ["build", "--store", str(demo), "--out", str(tmp_path / "r"),
                                    "--size", "32", "--formats", "native", "--workers", "1"])
    assert res.exit_code == 0, res.output
    inputs = _inputs(tmp_path / "r")
    for name in later:
        frame = name.rsplit("_", 1)[0]
        assert inputs[name][0] == frame
        mates = {inputs[m][1] for m in frames[frame] if m in inputs}
        assert mates <= {inputs[name][1]}
    readme = (tmp_path / "r/README.md").read_text()
    assert "by source frame." in readme and "whose frame is unknown" not in readme


def test_validate_warns_about_a_labelled_crop_without_a_frame(demo: Path, tmp_path: Path) -> None:
    store = LocalStore(demo)
    run = CliRunner()
    res = run.invoke(main, ["validate", "--store", str(demo), "--json", str(tmp_path / "a.json")])
    assert res.exit_code == 0, res.output
    assert "no_source" not in res.output
    # A labelled crop whose frame nobody recorded, in a store where every other crop has one.
    name = next(k.removeprefix("annotations/").removesuffix(".json")
                for k in sorted(store.list("annotations/"))
                if json.loads(store.get(k)[0])["status"] == "labeled")
    body = json.loads(store.get(annotation_key(name))[0])
    body["source"] = None
    store.put(annotation_key(name), json.dumps(body).encode())
    res = run.invoke(main, ["validate", "--store", str(demo), "--json", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    assert "no_source" not in res.output  # crops/ still names its frame: the build uses it
    store.delete(crop_info_key(name))
    res = run.invoke(main, ["validate", "--store", str(demo), "--json", str(tmp_path / "c.json")])
    assert res.exit_code == 0, res.output
    assert "warning  no_source" in res.output, res.output
    rep = json.loads((tmp_path / "c.json").read_text())
    found = [p for p in rep["problems"] if p["reason"] == "no_source"]
    assert [p["key"] for p in found] == [annotation_key(name)]
    assert found[0]["severity"] == "warning" and "split on its own" in found[0]["message"]
    res = run.invoke(main, ["build", "--store", str(demo), "--out", str(tmp_path / "r"),
                            "--size", "32", "--formats", "native", "--workers", "1"])
    assert res.exit_code == 0, res.output
    readme = " ".join((tmp_path / "r/README.md").read_text().split())
    assert "by source frame (1 of the" in readme and "whose frame is unknown, each on its own" in readme


def test_no_warning_where_no_crop_has_a_frame(tmp_path: Path) -> None:
    from pipeline_data import good_store

    store = LocalStore(tmp_path / "s")
    crops = good_store(store, 6, seed=1)
    for c in crops:
        body = json.loads(store.get(annotation_key(c.name))[0])
        body["source"] = None
        store.put(annotation_key(c.name), json.dumps(body).encode())
    res = CliRunner().invoke(main, ["validate", "--store", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert "no_source" not in res.output
    # No annotation names a frame, but one crop's crops/ record does: the others are warned of.
    store.put(crop_info_key(crops[0].name), CropInfo(source="frame_a").to_json())
    res = CliRunner().invoke(main, ["validate", "--store", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert "no_source" in res.output and "0 errors, 5 warnings" in res.output


@pytest.mark.parametrize("already", ["demo", "other_file"])
def test_demo_refuses_a_store_that_is_not_empty(already: str, tmp_path: Path) -> None:
    out = tmp_path / "data"
    run = CliRunner()
    if already == "demo":
        res = run.invoke(main, ["demo", "--out", str(out), "--count", "10", "--seed", "1"])
        assert res.exit_code == 0, res.output
    else:
        out.mkdir()
        (out / "notes.txt").write_text("mine\n")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    res = run.invoke(main, ["demo", "--out", str(out), "--count", "30", "--seed", "2"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "is not empty" in lines[0] and "Traceback" not in res.output
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_demo_states_its_hard_case_rates_and_counts(tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path / "d"), "--count", "20"])
    assert res.exit_code == 0, res.output
    records = [CropTags.model_validate_json(p.read_bytes())
               for p in (tmp_path / "d" / "crops").iterdir()]
    cut, crowded = sum(r.truncated for r in records), sum(r.crowded for r in records)
    assert f"{cut} truncated, {crowded} crowded" in res.output
    assert "8 % truncated" in res.output and "6 % crowded" in res.output

"""The paper's failure cases (issue 26 items 8-10): truncated and crowded crops in the demo,
training-time jitter that trains for them, and `evaluate` scoring whole, truncated and crowded
crops apart."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from pipeline_data import put_crop

import cli
from conedata import dataset, hard_cases, metrics, synth, train
from conedata.build import BuildConfig, build
from conedata.hard_cases import CropTags
from conedata.layout import crop_info_key
from conedata.storage import LocalStore
from conedata.synth import crops as synth_crops
from conedata.synth.demo import crop_info
from conedata.train_data import Augment, ReleaseDataset, colour_jitter

FLAGS = {"truncate": 1.0, "shift": 0.5, "scale": 0.5, "colour": 0.5}


def blob(size: int, x: float, y: float, sigma: float = 2.0) -> np.ndarray:
    jj, ii = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    g = np.exp(-((jj - x) ** 2 + (ii - y) ** 2) / (2 * sigma**2)).astype(np.float32)
    return np.repeat(g[..., None], 3, axis=2)


def centroid(img: np.ndarray) -> tuple[float, float]:
    g = img[..., 0]
    jj, ii = np.meshgrid(np.arange(g.shape[1]) + 0.5, np.arange(g.shape[0]) + 0.5)
    return float((g * jj).sum() / g.sum()), float((g * ii).sum() / g.sum())


def test_every_geometric_step_moves_a_painted_point_where_its_point_goes() -> None:
    aug = Augment(truncate=1.0, shift=1.0, scale=1.0)
    rng = np.random.default_rng(0)
    checked = hidden = 0
    for _ in range(40):
        # Near the centre, so no cut (the box keeps at least 48 px from its far side) clips it.
        x, y = rng.uniform(38, 42, 2)
        # The second point starts near an edge: some cuts and shifts take it out of the crop.
        pts = np.array([[x, y], [rng.uniform(1, 79), 1.5]])
        img, moved, vis = aug.item(blob(80, x, y, 1.5), pts, [2, 2], rng)
        assert img.shape == (80, 80, 3)
        assert ((moved >= 0) & (moved <= 80)).all()  # every point in [0, W] x [0, H]
        hidden += vis[1] == 0
        # A blob the border clips has its centroid moved, so only one well inside is compared
        # (a cut stretches the blob up to 1.7x, so 5 of its sigmas are about 13 px).
        if vis[0] and (moved[0] > 13).all() and (moved[0] < 67).all():
            cx, cy = centroid(img)
            assert abs(cx - moved[0, 0]) < 0.05 and abs(cy - moved[0, 1]) < 0.05
            checked += 1
    assert checked >= 20 and hidden >= 3


def test_no_step_draws_nothing_and_copies_nothing() -> None:
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    images, pts, vis = np.zeros((2, 8, 8, 3), np.uint8), np.ones((2, 6, 2)), np.full((2, 6), 2)
    out = Augment().batch(images, pts, vis, rng)
    assert rng.bit_generator.state == before
    assert out[0] is images and out[1] is pts and out[2] is vis


def test_colour_jitter_changes_the_pixels_only() -> None:
    rng = np.random.default_rng(1)
    img = (np.random.default_rng(2).random((40, 40, 3)) * 255).astype(np.uint8)
    pts = np.array([[10.0, 12.0]])
    out, moved, vis = Augment(colour=1.0).item(img, pts, [2], rng)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() > 2
    assert moved.tolist() == pts.tolist() and vis == [2]
    assert colour_jitter(img, np.random.default_rng(3)).tolist() == \
        colour_jitter(img, np.random.default_rng(3)).tolist()


@pytest.fixture(scope="module")
def hard_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[LocalStore, list[synth.SynthCrop]]:
    """Labelled demo crops with their crops/ records, the hard cases made common (a small
    store at the demo's 8 % and 6 % would hold hardly any)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(synth_crops, "TRUNCATE_P", 0.4)
        mp.setattr(synth_crops, "CROWD_P", 0.3)
        made = list(synth.generate(40, seed=11))
    store = LocalStore(tmp_path_factory.mktemp("hard") / "store")
    for c in made:
        put_crop(store, c)
        store.put(crop_info_key(c.name), crop_info(c).to_json())
    return store, made


@pytest.fixture(scope="module")
def release(hard_store: tuple[LocalStore, list[synth.SynthCrop]],
            tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("hard") / "release"
    build(hard_store[0], out, BuildConfig(size=32, formats=("native", "npz"), split=(50, 10, 40)),
          workers=1)
    return out


@pytest.fixture(scope="module")
def model(release: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("hard") / "model"
    args = ["train", "--release", str(release), "--width", "4", "--epochs", "1", "--batch", "16",
            "--seed", "3", "--out", str(out)]
    res = CliRunner().invoke(cli.main, args + [x for k, v in FLAGS.items()
                                                for x in (f"--aug-{k}", str(v))])
    assert res.exit_code == 0, res.output
    return out


def test_the_dataset_truncates_its_items_repeatably(release: Path) -> None:
    ds = ReleaseDataset(release, "train", augment=Augment(truncate=1.0))
    plain = ReleaseDataset(release, "train")
    torch.manual_seed(0)
    first = [ds[i] for i in range(len(ds))]
    torch.manual_seed(0)
    again = [ds[i] for i in range(len(ds))]
    assert all(torch.equal(a["image"], b["image"]) for a, b in zip(first, again, strict=True))
    assert sum(int((a["visibility"] == 0).sum()) for a in first) > \
        sum(int((plain[i]["visibility"] == 0).sum()) for i in range(len(plain)))


def test_train_applies_the_steps_its_flags_ask_for(release: Path, model: Path,
                                                  tmp_path: Path) -> None:
    saved = torch.load(model / "model.pt", weights_only=False)
    assert {k: saved["config"][f"aug_{k}"] for k in FLAGS} == FLAGS
    assert "aug_truncate" in (model / "card.md").read_text()
    # The same seed: only the jitter tells the two runs apart.
    tr, va = (dataset.load_split(release, s) for s in ("train", "val"))
    # Two batches are enough to tell the runs apart.
    tr = replace(tr, images=tr.images[:32], keypoints=tr.keypoints[:32],
                 visibility=tr.visibility[:32], ids=tr.ids[:32], crops=tr.crops[:32])
    base = train.TrainConfig(width=4, epochs=1, batch=16, seed=3)
    nets = [train.fit(cfg, tr, va, progress=False, echo=lambda s: None)[0].state_dict()
            for cfg in (base, base.model_copy(update={f"aug_{k}": v for k, v in FLAGS.items()}),
                        base)]
    assert all(torch.equal(nets[0][k], nets[2][k]) for k in nets[0])  # repeatable
    assert any(not torch.equal(nets[0][k], nets[1][k]) for k in nets[0])
    bad = CliRunner().invoke(cli.main, ["train", "--release", str(release), "--out",
                                        str(tmp_path / "bad"), "--aug-shift", "2"])
    assert bad.exit_code == 2 and "Traceback" not in bad.output


# ---- evaluate: whole, truncated and crowded apart (item 10) ------------------------------------


def test_the_demo_records_what_is_hard_about_each_crop(
        hard_store: tuple[LocalStore, list[synth.SynthCrop]]) -> None:
    store, made = hard_store
    for c in made:
        tags = CropTags.model_validate_json(store.get(crop_info_key(c.name))[0])
        assert (tags.truncated, tags.crowded) == (c.cut is not None, c.crowded)
    assert 0 < sum(c.crowded for c in made) < len(made)


def test_evaluate_scores_the_hard_cases_apart(release: Path, model: Path,
                                              hard_store: tuple[LocalStore, list]) -> None:
    store, made = hard_store
    test = dataset.load_split(release, "test")
    by_name = {c.name: c for c in made}
    cut = np.array([by_name[n].cut is not None for n in test.crops])
    crowd = np.array([by_name[n].crowded for n in test.crops])
    assert cut.any() and crowd.any() and (~cut & ~crowd).any()
    res = CliRunner().invoke(cli.main, ["evaluate", "--release", str(release), "--model",
                                        str(model), "--store", str(store.root), "--json",
                                        str(model / "hard.json")])
    assert res.exit_code == 0, res.output
    hard = json.loads((model / "hard.json").read_text())["hard_cases"]
    assert f"crop records in {store.root}" in hard["tags"] and "hard cases" in res.output
    assert [hard[g]["crops"] for g in hard_cases.GROUPS] == \
        [int((~cut & ~crowd).sum()), int(cut.sum()), int(crowd.sum())]
    # Each group's figures are conedata.metrics' on that group's crops, nothing else.
    from conedata import predict
    found, _ = predict.run_batched(predict.load_model(model), test.images)
    want = metrics.compare(found[cut], test.keypoints[cut], test.visibility[cut],
                           (test.size, test.size), names=test.names)
    assert hard["truncated"]["overall"]["mean"] == pytest.approx(want.overall.mean, rel=1e-6)
    # Without the store: truncated by the rule (a point not in the crop), crowded not known.
    plain = CliRunner().invoke(cli.main, ["evaluate", "--release", str(release), "--model",
                                          str(model), "--store", str(store.root) + "-none"])
    assert plain.exit_code == 2 and "Traceback" not in plain.output
    out, _ = hard_cases.report(test, found)
    rule = (test.visibility == 0).any(axis=1)
    assert "crowded" not in out and out["truncated"]["crops"] == int(rule.sum())
    assert rule.sum() <= cut.sum() and (rule <= cut).all()  # every cut point is a cut crop


def test_crowded_on_real_crops_from_overlapping_boxes_of_one_frame() -> None:
    def rec(frame: str, box: tuple[int, int, int, int]) -> CropTags:
        return CropTags(source=frame, frame=f"{frame}.jpg", box=box)

    # Crop 0's rectangle holds most of crop 1's cone; crop 2 stands apart; crop 3 is another
    # frame's, at the same place; crop 4 has no record.
    records = [rec("f", (0, 0, 60, 100)), rec("f", (40, 10, 100, 110)),
               rec("f", (300, 0, 360, 100)), rec("g", (40, 10, 100, 110)), None]
    assert hard_cases.crowded_by_boxes(records).tolist() == [True, True, False, False, False]

"""conedata train / evaluate and the release Dataset: a real tiny model trained for a few steps."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch
from click.testing import CliRunner
from pipeline_data import good_store
from torch.utils.data import DataLoader

import cli
from conedata import augment, dataset, evaluate, predict, train, train_model
from conedata.build import BuildConfig, build
from conedata.schema import KEYPOINT_NAMES, STRIPE_IDX
from conedata.storage import LocalStore
from conedata.train_data import ReleaseDataset

SIZE = 32
TINY = train.TrainConfig(width=4, epochs=2, batch=16, seed=3)
FIGURE_KEYS = {"mse", "mse_per_axis", "rmse", "norm_me", "std", "mean", "within_3px", "pck",
               "oks_ap", "oks_ar", "points"}


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    store = LocalStore(root / "store")
    good_store(store, count=40, seed=5)
    out = root / "release"
    build(store, out, BuildConfig(size=SIZE, formats=("native", "npz"), split=(50, 25, 25)),
          workers=1)
    return out


@pytest.fixture(scope="module")
def model_dir(release: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("model")
    train.run(release, out, TINY, progress=False, echo=lambda s: None)
    return out


def test_model_folder_holds_weights_onnx_metrics_and_card(release: Path, model_dir: Path):
    saved = torch.load(model_dir / "model.pt", weights_only=False)
    assert saved["config"] == TINY.model_dump()
    assert saved["release"]["manifest_sha256"] == dataset.manifest(release)["sha256"]
    assert [r["epoch"] for r in saved["curve"]] == [1, 2]
    # A few steps do learn: the second epoch's loss is below the first's.
    assert saved["curve"][1]["loss"] < saved["curve"][0]["loss"]
    result = json.loads((model_dir / "metrics.json").read_text())
    assert set(result["overall"]) == FIGURE_KEYS
    assert list(result["per_keypoint"]) == list(KEYPOINT_NAMES)
    assert set(result["rotated"]) == {"90", "180", "270"}
    test_points = int(dataset.load_split(release, "test").visibility.astype(bool).sum())
    assert result["overall"]["points"] == test_points
    card = (model_dir / "card.md").read_text()
    assert dataset.manifest(release)["sha256"] in card
    assert "| width | `4` |" in card and "| 2 |" in card  # the config and the curve's rows
    for key, value in TINY.model_dump().items():  # every value of the config, defaults too
        assert f"| {key} | `{value}` |" in card
    assert f"torch {torch.__version__} on {train.DEFAULT_THREADS} CPU threads" in card
    assert "MSE = mean d^2" in card  # the test metrics with their formulas
    assert "twice the per-coordinate MSE of torch's nn.MSELoss" in card
    # The curve, val loss beside the val error, in metrics.json too.
    assert [set(r) for r in result["curve"]] == [
        {"epoch", "loss", "val_loss", "val_mean_px", "lr", "seconds"}] * 2
    assert result["curve"] == saved["curve"] and all(r["val_loss"] > 0 for r in result["curve"])
    assert (model_dir / "curve.png").read_bytes()[:4] == b"\x89PNG"


def test_onnx_matches_torch_within_1e_4(release: Path, model_dir: Path):
    saved = torch.load(model_dir / "model.pt", weights_only=False)
    net = train_model.build("unet", 6, saved["config"]["width"])
    net.load_state_dict(saved["state_dict"])
    net.eval()
    images = dataset.load_split(release, "val").images
    x = train.to_tensor(images)
    with torch.no_grad():
        pts, _, conf = net(x)
    sess = onnxruntime.InferenceSession(str(model_dir / "model.onnx"))
    got_pts, got_conf = sess.run(None, {"images": x.numpy()})
    assert got_pts.shape == (len(images), 6, 2)
    np.testing.assert_allclose(got_pts, pts.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got_conf, conf.numpy(), atol=1e-4, rtol=0)
    assert ((got_conf >= 0) & (got_conf <= 1)).all()


def test_seeded_training_repeats_exactly(release: Path, model_dir: Path, tmp_path: Path):
    train.run(release, tmp_path, TINY, progress=False, echo=lambda s: None)
    a = torch.load(model_dir / "model.pt", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "model.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resnet_on_four_stripe_points(release: Path, tmp_path: Path):
    cfg = train.TrainConfig(arch="resnet", width=4, epochs=1, batch=16, keypoints=4)
    result = train.run(release, tmp_path, cfg, progress=False, echo=lambda s: None)
    assert list(result["per_keypoint"]) == [KEYPOINT_NAMES[k] for k in STRIPE_IDX]
    sess = onnxruntime.InferenceSession(str(tmp_path / "model.onnx"))
    assert sess.get_outputs()[0].shape[1:] == [4, 2]
    # Its confidence: agreement with the mirrored crop's points mirrored back (flip_idx of the
    # four stripe points), recomputed here with onnxruntime and augment.mirror_points.
    model = predict.load_model(tmp_path)
    test = dataset.load_split(release, "test", 4)
    pts, conf = model.run(test.images)
    seen, _ = model.run(np.ascontiguousarray(test.images[:, :, ::-1]))
    back = np.stack([augment.mirror_points(p.astype(np.float64), [2] * 4, SIZE, test.flip_idx)[0]
                     for p in seen])
    want = 1 / (1 + ((pts - back) ** 2).sum(-1) / (2 * train_model.CONFIDENCE_RADIUS ** 2))
    assert model.has_confidence and conf.std() > 0
    np.testing.assert_allclose(conf, want, atol=1e-4)
    assert result["overall"]["oks_ap"] is not None  # ranked by that confidence


def test_error_estimate_is_calibrated_on_val_and_written_by_predict(release: Path,
                                                                    model_dir: Path,
                                                                    tmp_path: Path):
    model = predict.load_model(model_dir)
    assert model.error_bins is not None
    edges, rmse = model.error_bins
    assert len(rmse) == len(edges) + 1 and (np.diff(edges) > 0).all()
    # Each confidence share's RMS error on val, measured again with onnxruntime alone.
    val = dataset.load_split(release, "val")
    pts, conf = model.run(val.images)
    counted = val.visibility > 0
    d = np.linalg.norm(pts - val.keypoints, axis=2)[counted]
    share = np.searchsorted(edges, conf[counted], side="right")
    for b in np.unique(share):
        assert rmse[b] == pytest.approx(np.sqrt(np.mean(d[share == b] ** 2)), abs=1e-3)
    # predict writes each point's estimate in the crop's own pixels.
    from conedata.layout import image_key, prediction_key
    from conedata.schema import parse_prediction

    store = LocalStore(tmp_path / "s")
    crop = good_store(store, count=1, seed=8)[0]
    predict.predict_store(store, model, only="all", progress=False)
    got = parse_prediction(store.read(prediction_key(crop.name)))
    image, w, h = predict.prepare(store.read(image_key(crop.name)), crop.name, SIZE)
    _, c = model.run(image[None])
    want = model.error_px(c[0]) * np.sqrt(w * h) / SIZE
    assert got.error_px == pytest.approx(want.tolist(), abs=1e-3)


def test_mirroring_uses_flip_idx(release: Path):
    split = dataset.load_split(release, "train")
    idx = np.array([0, 1])
    images, pts, vis = train._mirrored(split, idx, np.array([True, False]))
    assert (images[0] == split.images[0][:, ::-1]).all() and (images[1] == split.images[1]).all()
    # The mirrored cone's base_left is the old base_right at W - x.
    assert pts[0, 0, 0] == pytest.approx(SIZE - split.keypoints[0, 5, 0], abs=1e-5)
    assert pts[0, 0, 1] == pytest.approx(split.keypoints[0, 5, 1], abs=1e-5)
    np.testing.assert_allclose(pts[1], split.keypoints[1], atol=1e-6)


def test_dataset_items_and_loader(release: Path):
    ds = ReleaseDataset(release, "train")
    item = ds[0]
    assert item["image"].shape == (3, SIZE, SIZE) and item["image"].dtype == torch.float32
    assert float(item["image"].min()) >= 0 and float(item["image"].max()) <= 1
    assert item["keypoints"].shape == (6, 2) and item["visibility"].shape == (6,)
    rotations = {ds[i]["rotation"] for i in range(len(ds))}
    assert rotations == {0, 90, 180, 270}  # the release's rotated copies, from labels.jsonl
    batch = next(iter(DataLoader(ds, batch_size=8)))
    assert batch["image"].shape == (8, 3, SIZE, SIZE) and batch["keypoints"].shape == (8, 6, 2)
    native = json.loads((release / "native/train/labels.jsonl").read_text().splitlines()[0])
    assert ds[0]["id"] == native["id"] and ds[0]["color"] >= 0
    np.testing.assert_allclose(ds[0]["keypoints"].numpy(), native["keypoints"], atol=1e-4)


def test_evaluate_cli_json_has_the_issue_keys(release: Path, model_dir: Path, tmp_path: Path):
    out = tmp_path / "m.json"
    res = CliRunner().invoke(cli.main, ["evaluate", "--release", str(release), "--model",
                                        str(model_dir), "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "NormME = mean d / sqrt(W*H)" in res.output and "rotated  90" in res.output
    got = json.loads(out.read_text())
    assert {"overall", "per_keypoint"} <= set(got)
    for figures in [got["overall"], *got["per_keypoint"].values(), got["rotated"]["90"]["overall"]]:
        assert set(figures) == FIGURE_KEYS
        assert set(figures["pck"]) == {"1", "2", "3", "5"}
    # The file holds the same figures as the training run's metrics.json (which adds the curve).
    trained = json.loads((model_dir / "metrics.json").read_text())
    assert trained.pop("curve") and got == trained


def test_rotated_copies_are_scored_against_rotated_points(release: Path, model_dir: Path):
    # The expected truth of a 90 degree turn, by the project's formula x' = H - y, y' = x.
    split = dataset.load_split(release, "test")
    images, pts = evaluate._rotated(split, 90)
    np.testing.assert_allclose(pts[:, :, 0], SIZE - split.keypoints[:, :, 1], atol=1e-5)
    assert (images[0] == np.rot90(split.images[0], k=-1)).all()


@pytest.mark.parametrize("case", ["no_onnx", "corrupt_onnx", "not_a_release", "other_size"])
def test_evaluate_bad_input_is_one_line_exit_2(case: str, release: Path, model_dir: Path,
                                               tmp_path: Path):
    model, rel = str(model_dir), str(release)
    if case == "no_onnx":
        model = str(tmp_path)
        want = "holds no model.onnx"
    elif case == "corrupt_onnx":
        (tmp_path / "model.onnx").write_bytes((model_dir / "model.onnx").read_bytes()[:500])
        model = str(tmp_path)
        want = "is not a readable ONNX model"
    elif case == "not_a_release":
        rel = str(tmp_path)
        want = "is not a release"
    else:
        other = tmp_path / "rel"
        store = LocalStore(tmp_path / "store")
        good_store(store, count=12, seed=1)
        build(store, other, BuildConfig(size=48, formats=("npz",), split=(34, 33, 33)), workers=1)
        rel = str(other)
        want = "takes 32 px crops, the release's are 48 px"
    res = CliRunner().invoke(cli.main, ["evaluate", "--release", rel, "--model", model])
    assert res.exit_code == 2, res.output
    assert want in res.output and len(res.output.strip().splitlines()) == 1
    assert "Traceback" not in res.output


def test_train_cli_refuses_a_folder_that_is_not_a_release(tmp_path: Path):
    res = CliRunner().invoke(cli.main, ["train", "--release", str(tmp_path), "--out",
                                        str(tmp_path / "m")])
    assert res.exit_code == 2 and "is not a release" in res.output


def test_readme_dataset_lines_run(release: Path, monkeypatch: pytest.MonkeyPatch):
    text = (Path(__file__).parent.parent / "README.md").read_text()
    block = text.split("Bring your own model")[1].split("```python\n")[1].split("```")[0]
    monkeypatch.chdir(release.parent)  # where "release/" is
    scope: dict = {}
    exec(block, scope)  # as written: it defines everything it uses
    assert math.isfinite(scope["loss"].item()) and scope["k"] == 6
    assert scope["optimizer"].state  # it stepped


def test_one_default_width_for_the_classes_the_config_and_the_cli():
    w = train_model.DEFAULT_WIDTH
    assert train_model.UNet().head.in_channels == w == train.TrainConfig().width
    assert train_model.ResNet().fc.in_features == 8 * w
    help_text = CliRunner().invoke(cli.main, ["train", "--help"]).output
    assert f"64 is for a GPU. [{w}]" in " ".join(help_text.split())


# ---- the paper's recipe from the command line: flags, checkpoints, resuming ------------------

STEPS = train.TrainConfig(width=4, epochs=2, batch=16, seed=1, limit=16)


@pytest.fixture(scope="module")
def splits(release: Path) -> tuple[dataset.Split, dataset.Split]:
    return dataset.load_split(release, "train"), dataset.load_split(release, "val")


@pytest.fixture(scope="module")
def baseline(splits: tuple[dataset.Split, dataset.Split]) -> list[train.EpochRow]:
    train_split, val = splits
    limited = _limited(train_split, STEPS.limit)
    return train.fit(STEPS, limited, val, progress=False, echo=lambda s: None)[1]


def _limited(split: dataset.Split, n: int | None) -> dataset.Split:
    keep = np.arange(min(n or len(split), len(split)))
    return dataset.Split(split.images[keep], split.keypoints[keep], split.visibility[keep],
                         [split.ids[i] for i in keep], [split.colors[i] for i in keep],
                         [split.rotations[i] for i in keep], split.names, split.flip_idx)


def test_point_losses_by_hand():
    pred = torch.tensor([[[3.0, 4.0], [0.5, 0.0]]])
    truth = torch.zeros(1, 2, 2)
    spread, vis = torch.tensor([[2.0, 0.0]]), torch.tensor([[2, 2]])
    w = train.SPREAD_WEIGHT
    assert float(train.point_loss(pred, spread, truth, vis, "l2")) == pytest.approx(
        (25 + 0.25 + 2 * w) / 2)
    assert float(train.point_loss(pred, spread, truth, vis, "l1")) == pytest.approx(
        (7 + 0.5 + 2 * w) / 2)
    # smooth L1, beta 1: |d| - 0.5 above 1 px, d^2 / 2 below.
    assert float(train.point_loss(pred, spread, truth, vis, "smooth-l1")) == pytest.approx(
        (2.5 + 3.5 + 0.125 + 2 * w) / 2)


@pytest.mark.parametrize("flags", [
    {"schedule": "exponential", "lr_decay": 0.8}, {"weight_decay": 0.5}, {"loss": "l1"},
    {"loss": "smooth-l1"}, {"dropout": 0.0}, {"arch": "resnet", "dropout": 0.5},
])
def test_each_recipe_flag_trains_and_changes_the_run(flags: dict, splits, baseline):
    cfg = train.TrainConfig(**{**STEPS.model_dump(exclude={"dropout"}), **flags})
    train_split, val = splits
    net, curve = train.fit(cfg, _limited(train_split, cfg.limit), val, progress=False,
                           echo=lambda s: None)
    assert [r.epoch for r in curve] == [1, 2] and all(math.isfinite(r.val_loss) for r in curve)
    assert [r.val_loss for r in curve] != [r.val_loss for r in baseline]  # it reached training
    if "lr_decay" in flags:
        assert [r.lr for r in curve] == pytest.approx([cfg.lr * 0.8, cfg.lr * 0.64])
    else:
        assert curve[-1].lr == pytest.approx(0, abs=1e-12)  # cosine: to zero at the end
    drops = [m.p for m in net.modules() if isinstance(m, torch.nn.Dropout | torch.nn.Dropout2d)]
    assert drops == [cfg.dropout]
    assert baseline[-1].lr == pytest.approx(0, abs=1e-12) and STEPS.dropout == 0.3


def test_cli_flags_and_build_keypoint_names_reach_the_card(release: Path, tmp_path: Path):
    out = tmp_path / "m"
    args = ["train", "--release", str(release), "--out", str(out), "--width", "3", "--epochs",
            "1", "--batch", "16", "--schedule", "exponential", "--lr-decay", "0.9",
            "--weight-decay", "0.01", "--loss", "smooth-l1", "--dropout", "0.1", "--best",
            "loss", "--patience", "3", "--threads", "1", "--keypoints", "stripe"]
    res = CliRunner().invoke(cli.main, args)
    assert res.exit_code == 0, res.output
    card = (out / "card.md").read_text()
    for row in ["| schedule | `exponential` |", "| lr_decay | `0.9` |", "| weight_decay | `0.01` |",
                "| loss | `smooth-l1` |", "| dropout | `0.1` |", "| best | `loss` |",
                "| patience | `3` |", "| threads | `1` |", "| keypoints | `4` |"]:
        assert row in card
    assert "on 1 CPU threads" in card and "lowest val loss" in card
    # A folder that holds a model is not replaced without --overwrite: one line, exit 2.
    before = (out / "model.onnx").read_bytes()
    res = CliRunner().invoke(cli.main, args)
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert "holds a model (model.onnx): give --overwrite" in res.output
    assert (out / "model.onnx").read_bytes() == before
    res = CliRunner().invoke(cli.main, [*args[:-2], "--keypoints", "all", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert "| keypoints | `6` |" in (out / "card.md").read_text()


def test_best_by_val_loss_and_patience_stop_early(splits, tmp_path: Path):
    # lr 1 makes the tiny net jump about: the val loss stops improving within a few epochs.
    cfg = train.TrainConfig(width=4, epochs=8, batch=16, seed=1, limit=16, lr=1.0, best="loss",
                            patience=2)
    train_split, val = splits
    echoed: list[str] = []
    net, curve = train.fit(cfg, _limited(train_split, cfg.limit), val, progress=False,
                           echo=echoed.append, folder=tmp_path)
    best = min(curve, key=lambda r: r.val_loss)
    assert len(curve) == best.epoch + 2 < 8, [r.val_loss for r in curve]
    assert any(line.startswith("early stop") for line in echoed)
    kept = torch.load(tmp_path / "best.pt", weights_only=False)
    assert kept["epoch"] == best.epoch and kept["best"] == "loss"
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in kept["state_dict"].items())
    last = torch.load(tmp_path / "last.pt", weights_only=False)
    assert last["epoch"] == len(curve) and last["stopped"] and {"optimizer", "scheduler", "rng"} <= set(last)


def test_a_sigkilled_training_resumes_to_the_same_weights(release: Path, tmp_path: Path):
    import signal
    import subprocess
    import sys
    import time

    opts = ["--width", "4", "--epochs", "3", "--batch", "8", "--seed", "2", "--threads", "1"]
    whole = tmp_path / "whole"
    cfg = train.TrainConfig(width=4, epochs=3, batch=8, seed=2, threads=1)
    train.run(release, whole, cfg, progress=False, echo=lambda s: None)
    killed = tmp_path / "killed"
    log = tmp_path / "stderr"
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-c", "import cli; cli.main()", "train",
                                 "--release", str(release), "--out", str(killed), *opts],
                                stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 600  # a hang guard only: a loaded machine starts slowly
        while not (killed / "last.pt").exists() and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)  # mid epoch 2: last.pt holds epoch 1
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, log.read_text()[-2000:]
    assert not (killed / "model.onnx").exists()
    done = torch.load(killed / "last.pt", weights_only=False)["epoch"]
    assert done < 3
    # Without --resume the unfinished training is not replaced; other options are refused.
    run = CliRunner()
    res = run.invoke(cli.main, ["train", "--release", str(release), "--out", str(killed), *opts])
    assert res.exit_code == 2 and "an unfinished training (last.pt; --resume continues it)" \
        in res.output, res.output
    res = run.invoke(cli.main, ["train", "--release", str(release), "--out", str(killed),
                                "--resume", "--lr", "0.1"])
    assert res.exit_code == 2 and "--lr 0.1 differs from its 0.003" in res.output, res.output
    res = run.invoke(cli.main, ["train", "--release", str(release), "--out", str(killed),
                                "--resume"])
    assert res.exit_code == 0, res.output
    assert f"resumed after epoch {done} of 3" in res.output
    a = torch.load(whole / "model.pt", weights_only=False)
    b = torch.load(killed / "model.pt", weights_only=False)
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert [r["val_loss"] for r in a["curve"]] == [r["val_loss"] for r in b["curve"]]
    last_a = torch.load(whole / "last.pt", weights_only=False)["state_dict"]
    last_b = torch.load(killed / "last.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(last_a[k], last_b[k]) for k in last_a)

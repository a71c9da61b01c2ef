"""conedata predict (onnxruntime, no torch) on folder and S3 stores, and evaluate --predictions."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pipeline_data import good_store

import cli
from conedata import augment, dataset, layout, predict, synth, train
from conedata.build import BuildConfig, build
from conedata.layout import annotation_key, image_key, prediction_key
from conedata.schema import Prediction, parse_prediction
from conedata.storage import LocalStore, Store

SIZE = 32


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("predict")
    store = LocalStore(root / "store")
    good_store(store, count=24, seed=2)
    build(store, root / "release", BuildConfig(size=SIZE, formats=("npz",), split=(50, 25, 25)),
          workers=1)
    cfg = train.TrainConfig(width=4, epochs=1, batch=16)
    train.run(root / "release", root / "model", cfg, progress=False, echo=lambda s: None)
    return root / "model"


def _store_with_crops(store: Store, labelled: int = 4, unlabelled: int = 6) -> list[str]:
    crops = good_store(store, count=labelled + unlabelled, seed=9)
    for crop in crops[labelled:]:
        store.delete(annotation_key(crop.name))
    return [c.name for c in crops]


def test_prepare_resizes_exactly_as_the_build(tmp_path: Path):
    store = LocalStore(tmp_path / "store")
    crops = good_store(store, count=10, seed=4)
    build(store, tmp_path / "rel", BuildConfig(size=SIZE, formats=("npz",), rotations=(0,),
                                               split=(100, 0, 0)), workers=1)
    split = dataset.load_split(tmp_path / "rel", "train")
    for i, ident in enumerate(split.ids):
        name = next(c.name for c in crops if c.name.rsplit(".", 1)[0] == ident[: -len("_r000")])
        got = predict.prepare(store.read(image_key(name)), name, SIZE)
        assert not isinstance(got, str)
        assert (got[0] == split.images[i]).all()  # byte-identical pixels


def test_points_map_back_to_crop_pixels():
    # A point at the centre of the 32 px input is the centre of a 64 x 48 crop.
    pts = predict.to_crop(np.array([[16.0, 16.0], [0.0, 32.0]]), SIZE, 64, 48)
    assert pts == [(32.0, 24.0), (0.0, 48.0)]
    back = augment.resize_points(np.array(pts), 64, 48, SIZE, SIZE)
    np.testing.assert_allclose(back, [[16, 16], [0, 32]])


@pytest.mark.parametrize("kind", ["local", pytest.param("seaweed", marks=pytest.mark.s3real)])
def test_predict_writes_resumes_and_replaces(kind: str, model_dir: Path, tmp_path: Path,
                                             request: pytest.FixtureRequest):
    store: Store = (LocalStore(tmp_path / "s") if kind == "local"
                    else request.getfixturevalue("seaweed_store"))
    names = _store_with_crops(store)
    model = predict.load_model(model_dir)
    s = predict.predict_store(store, model, batch=4, progress=False)
    assert (s.written, s.kept, s.labelled) == (6, 0, 4)
    keys = sorted(store.list(predict.PREDICTIONS))
    assert keys == sorted(prediction_key(n) for n in names[4:])
    pred = parse_prediction(store.read(keys[0]))
    assert pred.model == model.model_id and len(pred.keypoints) == 6
    assert all(c is not None and 0 <= c <= 1 for c in pred.confidence)
    assert min(x for x, _ in pred.keypoints) >= 0 and max(x for x, _ in pred.keypoints) <= pred.width
    assert not any(k.startswith(layout.ANNOTATIONS) for k in keys)
    # Resumed: nothing to do. --only all adds the labelled crops.
    again = predict.predict_store(store, model, batch=4, progress=False)
    assert (again.written, again.kept) == (0, 6)
    every = predict.predict_store(store, model, only="all", batch=4, progress=False)
    assert (every.written, every.kept) == (4, 6)
    # Another model's prediction and an unreadable one are replaced, conditionally.
    other = json.loads(store.read(keys[0]))
    other["model"] = "someone-else"
    store.put(keys[0], json.dumps(other).encode())
    store.put(keys[1], b"{not json")
    fixed = predict.predict_store(store, model, batch=4, progress=False)
    assert (fixed.written, fixed.replaced) == (2, 2)
    assert parse_prediction(store.read(keys[1])).model == model.model_id


def test_predict_holds_three_batches_at_most_and_runs_one_batch_shape(
        model_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    # Flat memory without measuring RSS: the crops loaded and not yet written never exceed
    # three batches (one loading ahead, one in the model, one being written), however large
    # the store, and the model sees one input shape (the short last batch is padded).
    store = LocalStore(tmp_path / "s")
    for crop in synth.generate(30, seed=5):
        store.put(image_key(crop.name), crop.data)
    model = predict.load_model(model_dir)
    lock, held, peak, shapes = threading.Lock(), [0], [0], []
    load, write, run = predict._load, predict.write_prediction, model.run

    def counted_load(*args):  # noqa: ANN002, ANN202
        got = load(*args)
        if isinstance(got, predict.Ready):
            with lock:
                held[0] += 1
                peak[0] = max(peak[0], held[0])
        return got

    def counted_write(*args):  # noqa: ANN002, ANN202
        done = write(*args)
        with lock:
            held[0] -= 1
        return done

    def shaped_run(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shapes.append(images.shape)
        return run(images)

    monkeypatch.setattr(predict, "_load", counted_load)
    monkeypatch.setattr(predict, "write_prediction", counted_write)
    monkeypatch.setattr(model, "run", shaped_run)
    summary = predict.predict_store(store, model, only="all", batch=4, progress=False)
    assert summary.written == 30 and held[0] == 0
    assert 4 <= peak[0] <= 3 * 4
    assert len(shapes) == 8 and set(shapes) == {(4, SIZE, SIZE, 3)}  # 30 = 7 x 4 + 2 padded
    assert len(list(store.list(predict.PREDICTIONS))) == 30


def test_predict_cli_on_a_folder_and_evaluate_predictions(model_dir: Path, tmp_path: Path):
    store = LocalStore(tmp_path / "s")
    _store_with_crops(store)
    res = CliRunner().invoke(cli.main, ["predict", "--store", str(tmp_path / "s"), "--model",
                                        str(model_dir), "--only", "all"])
    assert res.exit_code == 0, res.output
    assert "10 predictions written" in res.output
    out = tmp_path / "e.json"
    res = CliRunner().invoke(cli.main, ["evaluate", "--store", str(tmp_path / "s"),
                                        "--predictions", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "4 predicted crops with labels" in res.output
    assert json.loads(out.read_text())["overall"]["points"] == 4 * 6


def test_predict_runs_without_torch(model_dir: Path, tmp_path: Path):
    _store_with_crops(LocalStore(tmp_path / "s"))
    # torch made unimportable: predict must not need it.
    code = ("import sys; sys.modules['torch'] = None; import cli; "
            f"cli.main(['predict', '--store', {str(tmp_path / 's')!r}, '--model', "
            f"{str(model_dir)!r}])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "6 predictions written" in done.stdout


def test_build_and_validate_ignore_predictions(model_dir: Path, tmp_path: Path):
    store = LocalStore(tmp_path / "s")
    good_store(store, count=8, seed=3)
    cfg = BuildConfig(size=SIZE, formats=("native",), split=(50, 25, 25))
    build(store, tmp_path / "before", cfg, workers=1)
    predict.predict_store(store, predict.load_model(model_dir), only="all", progress=False)
    assert len(list(store.list(predict.PREDICTIONS))) == 8
    build(store, tmp_path / "after", cfg, workers=1)
    before = json.loads((tmp_path / "before/manifest.json").read_text())["files"]
    after = json.loads((tmp_path / "after/manifest.json").read_text())["files"]
    assert before == after
    res = CliRunner().invoke(cli.main, ["validate", "--store", str(tmp_path / "s"), "--strict"])
    assert res.exit_code == 0, res.output
    assert "predictions" not in res.output


@pytest.mark.parametrize("case", ["corrupt_onnx", "four_points", "empty_store",
                                  "unreadable_prediction"])
def test_bad_input_is_one_line_exit_2(case: str, model_dir: Path, tmp_path: Path):
    store = LocalStore(tmp_path / "s")
    _store_with_crops(store)
    args = ["predict", "--store", str(tmp_path / "s"), "--model", str(model_dir)]
    if case == "corrupt_onnx":
        (tmp_path / "m").mkdir()
        (tmp_path / "m/model.onnx").write_bytes(b"\x08\x07garbage" * 10)
        args[-1], want = str(tmp_path / "m"), "is not a readable ONNX model"
    elif case == "four_points":
        release = model_dir.parent / "release"
        cfg = train.TrainConfig(width=4, epochs=1, batch=16, keypoints=4)
        train.run(release, tmp_path / "m4", cfg, progress=False, echo=lambda s: None)
        args[-1], want = str(tmp_path / "m4"), "pre-labels need all 6"
    elif case == "empty_store":
        (tmp_path / "empty").mkdir()
        args[2], want = str(tmp_path / "empty"), "not a conedata store"
    else:
        predict.predict_store(store, predict.load_model(model_dir), progress=False)
        key = sorted(store.list(predict.PREDICTIONS))[0]
        store.put(key, b'{"keypoints": "no"}')
        args, want = ["evaluate", "--store", str(tmp_path / "s"), "--predictions"], key
    res = CliRunner().invoke(cli.main, args)
    assert res.exit_code == 2, res.output
    assert want in res.output and len(res.output.strip().splitlines()) == 1, res.output


def test_serve_order_uncertain_hands_out_the_least_confident_first(tmp_path: Path):
    from app import create_app

    store = LocalStore(tmp_path / "s")
    crops = list(synth.generate(5, seed=6))
    for c in crops:
        store.put(image_key(c.name), c.data)
    lowest = {crops[0].name: 0.9, crops[1].name: 0.2, crops[2].name: 0.6}  # 3 and 4: none
    for name, low in lowest.items():
        pred = Prediction(image=name, width=10, height=10, keypoints=[(1.0, 1.0)] * 6,
                          confidence=[0.95, low, 0.99, 0.97, 0.99, 0.98], model="m")
        store.put(prediction_key(name), pred.to_json())
    order = []
    for mode in ("uncertain", "name"):
        app = create_app({"STORE": store, "NO_AUTH": True, "ORDER": mode,
                          "SECRET_KEY": "order-test-key-0123456789abcdef"})
        got = []
        for i in range(5):  # a labeler each: one claim each, handed in the cursor's order
            c = app.test_client()
            token = c.get("/api/session").json["csrf_token"]
            token = c.post("/api/session", json={"labeler": f"l{i}"},
                           headers={"X-CSRF-Token": token}).json["csrf_token"]
            got.append(c.post("/api/next", headers={"X-CSRF-Token": token}).json["image"])
        order.append(got)
        for key in list(store.list(layout.CLAIMS)):
            store.delete(key)
    names = [c.name for c in crops]
    assert order[0][:3] == [image_key(names[1]), image_key(names[2]), image_key(names[0])]
    assert sorted(order[0][3:]) == sorted(image_key(n) for n in names[3:])
    assert order[1][0] == image_key(sorted(names)[0])  # the default order stays by name


def test_evaluate_predictions_leaves_the_models_train_crops_out(model_dir: Path, tmp_path: Path):
    """The model was trained on a release of this very store: its train crops are scored apart
    (issue 24, item 16), the release found through the model's card."""
    import csv
    import shutil

    shutil.copytree(model_dir.parent / "store", tmp_path / "s")
    release = model_dir.parent / "release"
    with open(release / "inputs.csv", newline="") as f:
        splits = {r["crop"]: r["split"] for r in csv.DictReader(f)}
    train = sum(s == "train" for s in splits.values())
    assert 0 < train < len(splits) == 24
    run = CliRunner()
    res = run.invoke(cli.main, ["predict", "--store", str(tmp_path / "s"), "--model",
                                str(model_dir), "--only", "all"])
    assert res.exit_code == 0, res.output
    res = run.invoke(cli.main, ["evaluate", "--store", str(tmp_path / "s"), "--predictions",
                                "--json", str(tmp_path / "all.json")])
    assert res.exit_code == 0, res.output
    assert "24 predicted crops with labels" in res.output
    everything = json.loads((tmp_path / "all.json").read_text())["overall"]["points"]
    assert "may include crops it has seen" in res.output
    out = tmp_path / "e.json"
    res = run.invoke(cli.main, ["evaluate", "--store", str(tmp_path / "s"), "--predictions",
                                "--model", str(model_dir), "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert f"{24 - train} predicted crops with labels" in res.output
    assert f"left out: {train} crops the model was trained on (the train split of {release}" \
        in res.output
    assert "on those seen crops, apart" in res.output
    got = json.loads(out.read_text())
    assert got["trained_on"]["left_out"] == train
    apart = got["trained_on"]["figures"]["overall"]["points"]
    assert 0 < apart < everything and got["overall"]["points"] + apart == everything
    # A release that is not the model's is refused in one line.
    other = tmp_path / "other"
    build(LocalStore(tmp_path / "s"), other, BuildConfig(size=SIZE, formats=("npz",),
                                                         salt="another"), workers=1)
    res = run.invoke(cli.main, ["evaluate", "--store", str(tmp_path / "s"), "--predictions",
                                "--model", str(model_dir), "--release", str(other)])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert "is not the one model" in res.output

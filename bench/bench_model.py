"""Benchmark the model loop: predict crops/s and memory, train s/epoch per 1,000 crops.

    python bench/bench_model.py [--crops 2000] [--train-batches 6] [--converge RELEASE]
                                [--only predict|train|events|converge ...]

predict: a folder store of --crops synthetic crops (native sizes, as labelers see them), the
default-width UNet exported to ONNX (speed does not depend on the weights). Three figures from
one run: the floor (read + decode + resize every crop, what predict cannot skip), the model
alone (onnxruntime on ready batches), and `predict_store` end to end (list, read, decode,
resize, run, write JSON), then each stage's CPU per crop beside the end to end figure. Peak
memory is read per child process for a fresh store and one four times its size (each child's
own VmHWM): flat means the same.

train: seconds per epoch per 1,000 crops at the default width and at --width 64 (80 x 80,
batch 32, mirroring on), wall and CPU, against a matmul floor measured in the same run.

events: the label page in Chromium (Playwright) on crops whose predictions are within 1 px of
the truth: input events (key presses and pointer presses, counted in the page) and seconds per
cone with pre-labels (Enter) against six clicks from scratch. The seconds are the page's and the
server's, not a person's: a person adds the time to look.

--converge RELEASE trains the default model on RELEASE (the demo: `conedata demo --count 3000`,
`conedata build --size 80 --formats native,npz`) and prints minutes and test mean error.
The machine is shared: each figure prints the load average it was taken under.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as conedata.train sets it, before torch

import numpy as np  # noqa: E402
import torch  # noqa: E402

from conedata import dataset, layout, metrics, predict, synth, train, train_model  # noqa: E402
from conedata.layout import image_key  # noqa: E402
from conedata.schema import KEYPOINT_NAMES, Prediction  # noqa: E402
from conedata.storage import LocalStore  # noqa: E402

SIZE = 80
DEFAULT_WIDTH = train.TrainConfig().width
TARGET_PREDICT = 250.0
T = TypeVar("T")
PARTS = ("predict", "train", "events")


def _load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


def _store(root: Path, crops: list[synth.SynthCrop]) -> LocalStore:
    store = LocalStore(root)
    for crop in crops:
        store.put(image_key(crop.name), crop.data)
    return store


def _model(out: Path, width: int) -> Path:
    torch.manual_seed(0)
    net = train_model.UNet(6, width).eval()
    out.mkdir(parents=True, exist_ok=True)
    train.export_onnx(net, out / "model.onnx", SIZE, {
        "model": f"bench-w{width}", "size": str(SIZE), "names": ",".join(KEYPOINT_NAMES),
        "confidence": "yes"})
    return out


def _timed(f: Callable[[], T]) -> tuple[tuple[float, T], float]:
    """((wall seconds, result), CPU seconds of this process) of f()."""
    start, cpu0 = time.perf_counter(), time.process_time()
    got = f()
    return (time.perf_counter() - start, got), time.process_time() - cpu0


def _child_peak_mb(store_root: Path, model_dir: Path) -> tuple[float, float]:
    """(seconds, peak RSS MB) of `conedata predict` in a child process; the peak is the child's
    own VmHWM (rusage's maxrss counts the forking parent's pages too)."""
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); import cli\n"
            "try:\n"
            f"    cli.main(['predict', '--store', {str(store_root)!r}, '--model', "
            f"{str(model_dir)!r}, '--only', 'all'])\n"
            "finally:\n"
            "    print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0])")
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if "VmHWM" not in done.stdout:
        raise SystemExit(f"predict child failed: {done.stderr[-300:]}")
    kb = int(done.stdout.split("VmHWM:")[1].split()[0])
    return time.perf_counter() - start, kb / 1024


def bench_predict(n: int, tmp: Path) -> None:
    print(f"== predict: {n} crops, UNet width {DEFAULT_WIDTH}, {SIZE} x {SIZE}, batch "
          f"{predict.BATCH}, 2 cores ({_load()})")
    crops = list(synth.generate(4 * n, seed=7))  # made once: the three stores share them
    store = _store(tmp / "store", crops[:n])
    model_dir = _model(tmp / "model", DEFAULT_WIDTH)
    model = predict.load_model(model_dir)
    (_, names), list_cpu = _timed(lambda: list(store.list(layout.IMAGES)))
    (read_s, datas), read_cpu = _timed(lambda: [store.read(k) for k in names])
    (prep_s, ready), prep_cpu = _timed(lambda: [predict.prepare(d, k, SIZE)
                                                for d, k in zip(datas, names, strict=True)])
    floor, floor_cpu = n / (read_s + prep_s), n / (read_cpu + prep_cpu)
    images = np.stack([r[0] for r in ready if not isinstance(r, str)])
    predict.run_batched(model, images[:predict.BATCH])  # warm-up
    (model_s, (pts, conf)), model_cpu = _timed(lambda: predict.run_batched(model, images,
                                                                           predict.BATCH))
    scratch = LocalStore(tmp / "scratch")
    (_, _), write_cpu = _timed(lambda: [predict.write_prediction(scratch, model, predict.Ready(
        layout.image_name(k), None, r[0], r[1], r[2]), pts[i], conf[i])
        for i, (k, r) in enumerate(zip(names, ready, strict=True))])
    (full_s, summary), full_cpu = _timed(lambda: predict.predict_store(store, model, only="all",
                                                                       progress=False))
    full = summary.written / full_s
    # Crops per CPU-second: what two idle cores would give at most twice over, whatever the
    # other processes on the machine take.
    print(f"floor (read + decode + resize): {floor:8.0f} crops/s  {floor_cpu:6.0f} per CPU-s")
    print(f"model alone (onnxruntime):      {n / model_s:8.0f} crops/s  {n / model_cpu:6.0f} per CPU-s")
    print(f"predict end to end:             {full:8.0f} crops/s  {n / full_cpu:6.0f} per CPU-s  "
          f"(x{full / floor:.2f} of the floor, target {TARGET_PREDICT:.0f}/s: "
          f"{'met' if full >= TARGET_PREDICT else 'NOT met'}; 25k crops in {25000 / full:.0f} s)")
    stages = {"list": list_cpu, "read": read_cpu, "decode + resize": prep_cpu, "model": model_cpu,
              "JSON write": write_cpu}
    print("stages, ms CPU per crop: " + ", ".join(f"{k} {v / n * 1e3:.3f}" for k, v in stages.items())
          + f"; their sum {sum(stages.values()) / n * 1e3:.3f}, end to end {full_cpu / n * 1e3:.3f}")
    # Fresh stores (the one above is predicted already: a child would only resume).
    _store(tmp / "store1", crops[:n])
    _store(tmp / "store4", crops)
    s1, m1 = _child_peak_mb(tmp / "store1", model_dir)
    s4, m4 = _child_peak_mb(tmp / "store4", model_dir)
    print(f"peak memory of `conedata predict`: {m1:.0f} MB at {n} crops, {m4:.0f} MB at {4 * n} "
          f"(x{m4 / m1:.2f}); {n / s1:.0f} and {4 * n / s4:.0f} crops/s with start-up ({_load()})")


def _matmul_gflops() -> float:
    a, b = torch.rand(512, 512), torch.rand(512, 512)
    a @ b
    start = time.perf_counter()
    for _ in range(20):
        a @ b
    return 20 * 2 * 512**3 / (time.perf_counter() - start) / 1e9


def bench_train(batches: int) -> None:
    floor = _matmul_gflops()
    print(f"== train: s/epoch per 1,000 crops, {SIZE} x {SIZE}, batch 32 ({_load()}; "
          f"floor: matmul {floor:.1f} GFLOP/s)")
    rng = np.random.default_rng(0)
    images = torch.rand(32, 3, SIZE, SIZE)
    truth = torch.from_numpy(rng.uniform(10, 70, (32, 6, 2))).float()
    vis = torch.full((32, 6), 2)
    for width in (DEFAULT_WIDTH, 64):
        torch.manual_seed(0)
        net = train_model.UNet(6, width).train()
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        walls, cpus = [], []
        for i in range(batches + 1):
            w, c = time.perf_counter(), time.process_time()
            pred, spread, _ = net(images)
            loss = train.point_loss(pred, spread, truth, vis)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i:  # the first batch allocates
                walls.append(time.perf_counter() - w)
                cpus.append(time.process_time() - c)
        per_k = 1000 / 32
        wall, cpu = float(np.median(walls)) * per_k, float(np.median(cpus)) * per_k
        params = sum(p.numel() for p in net.parameters())
        print(f"width {width:>3} ({params:>9,} parameters): {wall:7.1f} s wall, {cpu:7.1f} s CPU "
              f"per epoch per 1,000 crops; x{wall * floor:.0f} GFLOP-s of floor ({_load()})")


def converge(release: str, tmp: Path) -> None:
    print(f"== converge: default model on {release} ({_load()})")
    start, cpu0 = time.perf_counter(), time.process_time()
    train.run(release, tmp / "converge", train.TrainConfig(), progress=False)
    minutes = (time.perf_counter() - start) / 60
    cpu = time.process_time() - cpu0
    test = dataset.load_split(release, "test")
    found, _ = predict.run_batched(predict.load_model(tmp / "converge"), test.images)
    o = metrics.compare(found, test.keypoints, test.visibility, (test.size, test.size)).overall
    # CPU seconds: 1,200 of them is ten minutes of two idle cores, whatever else runs.
    print(f"trained in {minutes:.1f} min wall, {cpu:.0f} s CPU (target <= 10 min on 2 cores, "
          f"<= 1200 CPU-s): test mean error {o.mean:.3f} px (target <= 1 px: "
          f"{'met' if (o.mean or 99) <= 1 else 'NOT met'}), RMSE {o.rmse:.3f}, within 3 px "
          f"{o.within_3px:.3f} ({_load()})")


def _label_run(store: LocalStore, crops: list, prelabel: bool) -> tuple[float, float]:
    """(input events per cone, seconds per cone) of labelling every crop on the page."""
    from playwright.sync_api import sync_playwright

    from app import create_app
    from app.live import ARGS, CHROMIUM, LiveServer, crop_of, screen_point, wait_crop

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a line per request otherwise
    app = create_app({"STORE": store, "NO_AUTH": True, "SECRET_KEY": "bench-model-0123456789abcdef"})
    srv = LiveServer(app)
    srv.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_context(viewport={"width": 1366, "height": 768}).new_page()
            page.add_init_script("window.__inputs = 0; for (const t of ['keydown', 'pointerdown'])"
                                 " window.addEventListener(t, () => window.__inputs++, true);")
            page.goto(srv.url + "/label")
            page.fill("#name-input", "bench")
            page.click("#name-form button")
            image = wait_crop(page)
            start_inputs = page.evaluate("() => window.__inputs")
            start = time.perf_counter()
            for _ in range(len(crops)):
                crop = crop_of(crops, image)
                if prelabel:
                    page.wait_for_function("() => window.__prelabel && window.__prelabel.prediction",
                                           timeout=10000)
                    page.keyboard.press("Enter")
                else:
                    for x, y in crop.keypoints:
                        page.mouse.click(*screen_point(page, crop, x, y))
                if _ < len(crops) - 1:
                    image = wait_crop(page, other_than=image)
            seconds = time.perf_counter() - start
            inputs = page.evaluate("() => window.__inputs") - start_inputs
            browser.close()
    finally:
        srv.stop()
    return inputs / len(crops), seconds / len(crops)


def bench_events(n: int, tmp: Path) -> None:
    print(f"== label page: input events and seconds per cone, {n} crops, Chromium ({_load()})")
    crops = list(synth.generate(n, seed=12))
    runs = {}
    for prelabel in (True, False):
        store = LocalStore(tmp / f"label-{prelabel}")
        rng = np.random.default_rng(1)
        for c in crops:
            store.put(image_key(c.name), c.data)
            if prelabel:  # a model within 1 px: each point off by up to 0.7 px on each axis
                pts = [(x + float(rng.uniform(-0.7, 0.7)), y + float(rng.uniform(-0.7, 0.7)))
                       for x, y in c.keypoints]
                store.put(layout.prediction_key(c.name), Prediction(
                    image=c.name, width=c.width, height=c.height, keypoints=pts,
                    confidence=[0.9] * 6, model="bench").to_json())
        runs[prelabel] = _label_run(store, crops, prelabel)
    (e1, s1), (e0, s0) = runs[True], runs[False]
    print(f"with pre-labels (Enter): {e1:.2f} input events per cone (target <= 1.5), "
          f"{s1:.2f} s per cone")
    print(f"from scratch (6 clicks): {e0:.2f} input events per cone, {s0:.2f} s per cone "
          f"(pre-labels x{s1 / s0:.2f} of the time, x{e1 / e0:.2f} of the events)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--crops", type=int, default=2000)
    parser.add_argument("--train-batches", type=int, default=6)
    parser.add_argument("--converge", metavar="RELEASE")
    parser.add_argument("--label-crops", type=int, default=12)
    parser.add_argument("--only", choices=(*PARTS, "converge"), action="append",
                        help="run only these parts (repeatable), e.g. --only converge")
    args = parser.parse_args()
    parts = args.only or [*PARTS, "converge"]
    with tempfile.TemporaryDirectory(prefix="bench-model-") as t:
        tmp = Path(t)
        if "predict" in parts:
            bench_predict(args.crops, tmp)
        if "train" in parts:
            bench_train(args.train_batches)
        if "events" in parts:
            bench_events(args.label_crops, tmp)
        if args.converge and "converge" in parts:
            converge(args.converge, tmp)


if __name__ == "__main__":
    main()

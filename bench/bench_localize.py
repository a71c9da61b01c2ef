"""Benchmark localization on rendered stereo frames (issue 29): metres, colour and frames/s.

    python bench/bench_localize.py [--frames 20] [--train-frames 120] [--model DIR] [--work DIR]

1. `conedata demo --stereo` renders --frames evaluation frames (seed 3) and --train-frames
   training frames (seed 2, other frames than the evaluated ones; the σ calibration of
   conedata/localize/estimate.py was fitted on seed 1's, so seed 3 checks it out of sample).
2. `conedata build` + `conedata train` with the default settings on the training frames' crop
   store (DIR/store), unless --model names a trained model folder (then reused; training takes
   several minutes on 2 cores).
3. `conedata localize --truth` on the evaluation frames with every method, on the truth's boxes
   and on the demo's detector boxes; the estimator fed the TRUE keypoints of both views (what
   the geometry alone gives); and frames/s end to end from JPEG with the default method.

Prints figures against the issue's targets; never asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

import numpy as np  # noqa: E402

from conedata.localize import estimate  # noqa: E402
from conedata.localize.run import read_truth  # noqa: E402

CLI = [sys.executable, str(ROOT / "cli.py")]
TARGET_RANGE = {"0-5": 0.08, "5-10": 0.15, "10-15": 0.35, "15-20": 0.7}
TARGET_LATERAL = 0.05  # m, out to 10 m
TARGET_FPS = 10.0


def sh(*args: str, quiet: bool = True) -> float:
    """Run the CLI with `args`; the seconds it took."""
    start = time.perf_counter()
    subprocess.run([*CLI, *args], check=True, stdout=subprocess.DEVNULL if quiet else None,
                   stderr=subprocess.DEVNULL if quiet else None)
    return time.perf_counter() - start


def fps(*args: str) -> tuple[float, float]:
    """(frames/s of the localize loop as it reports it, wall seconds with start-up)."""
    start = time.perf_counter()
    out = subprocess.run([*CLI, *args], check=True, capture_output=True, text=True).stdout
    wall = time.perf_counter() - start
    first = out.splitlines()[0]  # "N frames, M cones by robust in S s (F frames/s) -> ..."
    return float(first.split("(")[1].split(" frames/s")[0]), wall


def _load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


def render(out: Path, frames: int, seed: int) -> None:
    if not (out / "truth.jsonl").is_file():
        t = sh("demo", "--stereo", "--frames", str(frames), "--seed", str(seed), "--out", str(out))
        print(f"rendered {frames} frames (seed {seed}) in {t:.1f} s -> {out} ({_load()})")


def trained(work: Path, train_frames: int, model: Path | None) -> Path:
    if model is not None and (model / "model.onnx").is_file():
        print(f"model: {model} (reused)")
        return model
    data = work / "train"
    render(data, train_frames, 2)
    release, model = work / "release", model or work / "model"
    if not (release / "manifest.json").is_file():
        t = sh("build", "--store", str(data / "store"), "--out", str(release), "--overwrite")
        print(f"built the release in {t:.1f} s")
    t = sh("train", "--release", str(release), "--out", str(model), quiet=False)
    print(f"trained the default model in {t / 60:.1f} min ({_load()})")
    return model


def oracle(data: Path) -> dict[str, dict[str, float]]:
    """Per bin, the median |range error| of each estimator fed the true keypoints of both views
    (visible ones), σ 0.1 px: what the geometry gives without a model."""
    from conedata.calib import load_calibration
    from conedata.localize.evaluation import bin_name

    cam = load_calibration(data / "calib.conf", (1280, 720))
    errs: dict[str, dict[str, list[float]]] = {}
    for rec in read_truth(data / "truth.jsonl").values():
        for c in rec["cones"]:
            if not (c.get("left") and c.get("right")):
                continue
            lk, rk = np.array(c["left"]["keypoints"]), np.array(c["right"]["keypoints"])
            vis = (np.array(c["left"]["visibility"]) > 0) & (np.array(c["right"]["visibility"]) > 0)
            t = np.array(c["position"][:2])
            for name, fn in (("keypoints", estimate.paper_disparity),
                             ("robust", estimate.robust_disparity)):
                pos = estimate.locate(cam, fn(lk, rk, np.full(6, 0.1), np.full(6, 0.1), vis))
                if pos is None:
                    continue
                e = abs(float(np.hypot(*pos.point[:2]) - np.linalg.norm(t)))
                errs.setdefault(bin_name(float(np.linalg.norm(t))), {}).setdefault(name, []).append(e)
    return {b: {m: float(np.median(v)) for m, v in ms.items()} for b, ms in errs.items()}


def report(metrics: dict, label: str) -> None:
    bins = metrics["bins"]
    methods = metrics["methods"]
    print(f"\n== {label}: median |range error| m (RMSE), lateral, within 1σ, recall")
    print(f"{'bin':>6} " + " ".join(f"{m:>26}" for m in methods) + "   target")
    for b, figs in bins.items():
        cells = []
        for m in methods:
            f = figs[m]
            if f.get("median_abs_range_error") is None:
                cells.append(f"{'-':>26}")
                continue
            cells.append(f"{f['median_abs_range_error']:>6.3f} ({f['rmse_range']:.2f}) "
                         f"{f['median_abs_lateral_error']:.3f} {f['within_1sigma']:.2f} "
                         f"{f['recall']:.2f}".rjust(26))
        print(f"{b:>6} " + " ".join(cells) + f"   {TARGET_RANGE.get(b, '-')}")
    for b in ("10-15", "15-20"):
        if b not in bins:
            continue
        mine = bins[b].get("robust", {}).get("median_abs_range_error")
        paper = bins[b].get("keypoints", {}).get("median_abs_range_error")
        box = bins[b].get("box", {}).get("median_abs_range_error")
        sift = bins[b].get("sift", {}).get("median_abs_range_error")
        if mine and box and sift and paper:
            print(f"{b}: box/robust {box / mine:.1f}x (target >= 3), sift/robust {sift / mine:.1f}x "
                  f"(target >= 2); box/paper {box / paper:.1f}x, sift/paper {sift / paper:.1f}x")
    for m in ("keypoints", "robust"):
        c = metrics["overall"][m].get("color") or {}
        print(f"colour ({m}): {c.get('accuracy_confident')} correct among confident "
              f"(target >= 0.98), unknown {c.get('unknown_share')} (<= 0.05), swaps "
              f"{c.get('swaps')} (0)")
    print("failure rate: " + ", ".join(f"{m} {v}" for m, v in metrics["failure_rate"].items()))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--train-frames", type=int, default=120)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_localize"))
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    data = work / "eval"
    render(data, args.frames, 3)
    model = trained(work, args.train_frames, args.model)
    common = ["--frames", str(data), "--calib", str(data / "calib.conf"), "--model", str(model)]
    t = sh("localize", "--overwrite", *common, "--truth", str(data / "truth.jsonl"), "--out",
           str(work / "all.jsonl"), "--csv", str(work / "all.csv"), "--json",
           str(work / "metrics.json"), "--plot", str(work / "plots"))
    print(f"localize --truth, every method, truth boxes: {t:.1f} s ({_load()})")
    report(json.loads((work / "metrics.json").read_text()), "truth boxes")
    sh("localize", "--overwrite", *common, "--boxes", str(data / "boxes"), "--truth", str(data / "truth.jsonl"),
       "--out", str(work / "det.jsonl"), "--json", str(work / "metrics_det.json"))
    report(json.loads((work / "metrics_det.json").read_text()), "detector boxes (jitter, misses)")
    print("\n== the estimators on TRUE keypoints (σ 0.1 px): median |range error| m")
    for b, ms in sorted(oracle(data).items(), key=lambda kv: float(kv[0].split("-")[0])):
        print(f"{b:>6} " + ", ".join(f"{m} {v:.3f}" for m, v in ms.items()))
    # Frames/s end to end from JPEG, the default method, detector boxes, best of two runs.
    cones = sum(len(r["cones"]) for r in read_truth(data / "truth.jsonl").values()) / args.frames
    runs = [fps("localize", "--overwrite", *common, "--boxes", str(data / "boxes"), "--out",
                str(work / "fps.jsonl")) for _ in range(2)]
    loop, wall = max(r[0] for r in runs), min(r[1] for r in runs)
    print(f"\nframes/s end to end from JPEG (robust, detector boxes, {cones:.1f} true cones a "
          f"frame): {loop:.1f} (target >= {TARGET_FPS}); {args.frames / wall:.1f} counting the "
          f"process start and model load ({_load()})")
    print(f"plots: {work / 'plots'}")


if __name__ == "__main__":
    main()

"""What `conedata localize` does, end to end, for the thin CLI command."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from conedata import calib, predict
from conedata.localize import evaluation, output, plot
from conedata.localize.estimate import Extrinsic
from conedata.localize.run import (
    METHODS,
    BoxSource,
    LocalizeError,
    Localizer,
    check_sizes,
    frame_size,
    localize,
    pair_frames,
    read_truth,
)

DEFAULT_METHOD = "robust"


def run(frames: str | Path, calib_file: str | Path, model_dir: str | Path | None, *,
        boxes: str | Path | None = None, method: str = DEFAULT_METHOD, out: str | Path,
        csv_path: str | Path | None = None, truth: str | Path | None = None,
        json_path: str | Path | None = None, plot_dir: str | Path | None = None,
        extrinsic: str | None = None, overwrite: bool = False,
        progress: bool = True) -> tuple[dict[str, Any], str]:
    """(summary, printed text) of a localize run; LocalizeError, CalibrationError or ModelError
    (one line each) on input it cannot use, or on an output already there without `overwrite`."""
    made = [Path(p) for p in (out, csv_path, json_path) if p]
    made += [Path(plot_dir) / f for f in plot.FILES] if plot_dir else []
    if not overwrite and (there := next((p for p in made if p.exists()), None)):
        raise LocalizeError(f"{there} exists already: give --overwrite to replace it")
    pairs = pair_frames(frames)
    camera = calib.load_calibration(calib_file, frame_size(pairs[0].left))
    check_sizes(pairs, camera.width, camera.height)
    methods = list(METHODS) if truth else [method]
    model = None
    if set(methods) & {"keypoints", "robust"}:
        if model_dir is None:
            raise LocalizeError("--model is needed for the keypoint methods")
        model = predict.load_model(model_dir, threads=0)
    ext = Extrinsic.parse(extrinsic) if extrinsic else None
    truths = read_truth(truth) if truth else None
    if boxes is not None:
        if not Path(boxes).is_dir():
            raise LocalizeError(f"--boxes {boxes} is not a folder of YOLO txt files")
        source = BoxSource(camera, folder=Path(boxes))
    elif truths is not None:
        source = BoxSource(camera, truth=truths)
    elif (Path(frames) / "boxes").is_dir():
        source = BoxSource(camera, folder=Path(frames) / "boxes")
    else:
        raise LocalizeError(f"no boxes: give --boxes, --truth, or put them in {frames}/boxes")
    localizer = Localizer(camera, model, methods, ext)
    all_records = {}
    writer = output.CsvWriter(csv_path) if csv_path else None
    cones = 0
    start = time.perf_counter()
    try:
        with open(out, "w") as f:
            for name, records in localize(pairs, localizer, source, progress=progress):
                output.write_jsonl_line(f, name, method, records)
                if writer:
                    writer.write(records)
                cones += sum(r.method == method for r in records)
                if truths is not None:
                    all_records[name] = records
    finally:
        if writer:
            writer.close()
    seconds = time.perf_counter() - start
    summary: dict[str, Any] = {"frames": len(pairs), "cones": cones, "method": method,
                               "seconds": round(seconds, 3),
                               "frames_per_second": round(len(pairs) / seconds, 2)}
    text = (f"{len(pairs)} frames, {cones} cones by {method} in {seconds:.1f} s "
            f"({len(pairs) / seconds:.1f} frames/s{', all methods' if truth else ''}) -> {out}")
    if truths is not None:
        result = evaluation.evaluate(all_records, truths, methods, ext)
        result["run"] = dict(summary)
        summary["evaluation"] = result
        text += "\n" + evaluation.table(result)
        if plot_dir:
            drawn = plot.draw(evaluation.pairs(all_records, truths, methods, ext), truths,
                              all_records, plot_dir)
            text += "\nplots: " + ", ".join(str(p) for p in drawn)
            if json_path:  # named from the JSON's folder, for `conedata report --localization`
                base = Path(json_path).resolve().parent
                result["plots"] = [os.path.relpath(p.resolve(), base) for p in drawn]
        if json_path:
            Path(json_path).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    return summary, text

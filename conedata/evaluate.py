"""`conedata evaluate`: a model on a release split (as released and rotated), with conedata.metrics.

Runs model.onnx with onnxruntime, so evaluating needs no torch. The rotated copies are the split's
crops turned 90, 180 and 270 degrees clockwise with augment.rotate (points keep their identity):
a model that is right at 0 degrees and wrong at 90 shows it. Pixels are the release's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from conedata import augment, crop, dataset, hard_cases, layout, metrics, predict
from conedata.labels.saving import crop_source
from conedata.layout import annotation_key
from conedata.schema import SchemaError, parse_annotation, parse_prediction
from conedata.split import group_of
from conedata.storage import NotFound, Store
from conedata.trained_on import TrainedOn

ROTATED = (90, 180, 270)


def _rotated(split: dataset.Split, angle: int) -> tuple[np.ndarray, np.ndarray]:
    s = split.size
    images = np.stack([augment.rotate_image(im, angle) for im in split.images])
    pts = np.stack([augment.rotate_points(p.astype(np.float64), angle, s, s)
                    for p in split.keypoints])
    return images, pts


def evaluate_release(release: str | Path, model_dir: str | Path, split: str = "test",
                     keypoints: int | None = None, batch: int = 256, store: Store | None = None
                     ) -> tuple[dict[str, Any], str]:
    """(JSON: {"overall", "per_keypoint", "rotated": {"90": {...}, ...}}, the printed tables)."""
    model = predict.load_model(model_dir)
    k = keypoints if keypoints is not None else len(model.names)
    data = dataset.load_split(release, split, k)
    if len(data.names) != len(model.names):
        raise predict.ModelError(f"model {model.model_id} gives {len(model.names)} keypoints, "
                                 f"the release has {len(data.names)}")
    if data.size != model.size:
        raise predict.ModelError(f"model {model.model_id} takes {model.size} px crops, the "
                                 f"release's are {data.size} px")
    size = (data.size, data.size)
    found, conf = predict.run_batched(model, data.images, batch)
    result = metrics.compare(found, data.keypoints, data.visibility, size, names=data.names,
                             confidence=conf if model.has_confidence else None)
    out = result.as_json()
    out["size"] = data.size  # the px the figures are in (evaluate --calib scales them)
    # Whole, truncated and crowded crops apart (tags from `store`'s crops/ records if given).
    out["hard_cases"], hard = hard_cases.report(
        data, found, conf if model.has_confidence else None, store)
    texts = [f"{split} split, {len(data)} crops, model {model.model_id}, px at "
             f"{data.size} x {data.size}:", metrics.table(result), hard]
    out["rotated"] = {}
    for angle in ROTATED:
        images, truth = _rotated(data, angle)
        found, conf = predict.run_batched(model, images, batch)
        rot = metrics.compare(found, truth, data.visibility, size, names=data.names,
                              confidence=conf if model.has_confidence else None)
        out["rotated"][str(angle)] = rot.as_json()
        o = rot.overall
        texts.append(f"rotated {angle:>3}: mean {o.mean:.3f} px, RMSE {o.rmse:.3f}, within 3 px "
                     f"{o.within_3px:.3f}, OKS AP {metrics.cell(o.oks_ap, 3)}, OKS AR "
                     f"{o.oks_ar:.3f}")
    return out, "\n".join(texts)


def evaluate_store(store: Store, seen: TrainedOn | None = None) -> tuple[dict[str, Any], str]:
    """Predictions against the store's labelled annotations, in each crop's own pixels.

    With `seen` (the train split of the model's release, `trained_on`), the crops the model was
    trained on, and the other crops of their frames, are left out of the figures and scored
    apart; without it the output says that they may be in."""
    # (found, truth, vis, size, confidence): scored by metrics.compare
    pairs: dict[str, list[Any]] = {"unseen": [], "train": []}
    models: set[str] = set()
    frames = other_models = 0
    keys = list(store.list(predict.PREDICTIONS))
    if not keys:
        raise predict.ModelError(f"{store.url} holds no predictions/: run conedata predict first")
    for key in keys:
        name = layout.json_name(layout.PREDICTIONS, key)
        if name is None:
            continue
        try:
            pred = parse_prediction(store.read(key), key)
        except SchemaError as e:
            raise predict.ModelError(str(e)) from None
        try:
            ann = parse_annotation(store.read(annotation_key(name)))
        except NotFound:
            continue
        if ann.status != "labeled" or ann.keypoints is None or ann.visibility is None:
            continue
        if seen is not None and seen.model is not None and pred.model != seen.model:
            other_models += 1  # another model's prediction: not the one whose split is known
            continue
        where = "unseen"
        if seen is not None:
            how = seen.seen(name, group_of(name, ann.source or crop_source(store, name)))
            frames += how == "frame"
            where = "train" if how else "unseen"
        pairs[where].append((pred.keypoints, ann.keypoints, ann.visibility,
                             (pred.width, pred.height), pred.confidence))
        models.add(pred.model)
    unseen, train = pairs["unseen"], pairs["train"]
    if seen is not None and not unseen:
        raise predict.ModelError(
            f"all {len(train)} predicted crops with labels are crops model "
            f"{seen.model or ''} was trained on (the train split of {seen.release}, or their "
            "frames): nothing unseen to score")
    if not unseen:
        raise predict.ModelError(f"none of the {len(keys)} predictions has a labelled annotation")
    result = _compare(unseen)
    out: dict[str, Any] = result.as_json()
    head = (f"{len(unseen)} predicted crops with labels ({len(keys)} predictions), model "
            f"{', '.join(sorted(models))}, px of each crop:")
    lines = [head, metrics.table(result)]
    if seen is None:
        out["trained_on"] = None
        lines.append("note: which crops the model was trained on is not known here; give "
                     "--model DIR (its card names the release) to leave them out: these figures "
                     "may include crops it has seen")
    else:
        out["trained_on"] = {"release": seen.release, "model": seen.model,
                             "left_out": len(train), "frame_mates": frames,
                             "other_models": other_models}
        lines.append(f"left out: {len(train)} crops the model was trained on (the train split "
                     f"of {seen.release}" + (f", {frames} of them other crops of its frames"
                                             if frames else "") + ")"
                     + (f"; {other_models} predictions of other models" if other_models else ""))
        if train:
            apart = _compare(train)
            out["trained_on"]["figures"] = apart.as_json()
            o = apart.overall
            lines.append(f"on those seen crops, apart (not a measure of the model): mean "
                         f"{o.mean:.3f} px, RMSE {o.rmse:.3f}, within 3 px {o.within_3px:.3f}")
    return out, "\n".join(lines)


def _compare(pairs: list[Any]) -> metrics.Comparison:
    """metrics.compare of (found, truth, vis, size, confidence) rows; oks_ap only when every
    prediction has its confidences."""
    found, truth, vis, size, conf = (list(col) for col in zip(*pairs, strict=True))
    known = all(c is not None for row in conf for c in row)
    return metrics.compare(found, truth, vis, size, confidence=conf if known else None)


# ---- what a pixel costs in metres (`evaluate --calib`) ----------------------------------------

SMALL_CONE_M = (0.228, 0.325)  # width, height of a small cone (Formula Student rules)
COST_DEPTHS = (5.0, 10.0, 15.0, 20.0)


def depth_cost(rmse_px: float, camera: Any, size: int | None,
               depths: tuple[float, ...] = COST_DEPTHS) -> tuple[dict[str, Any], str]:
    """The depth error the model's keypoint error implies for `camera` (a calib.StereoCamera).

    A keypoint's column error is taken as RMSE / √2 (the RMSE is of 2D distances). With `size`
    (a release's S x S crops) it is in model px and becomes frame px at each depth through the
    small cone's crop there (1.2 × fx × 0.228 m / Z wide, resized to S); without it (a store's
    predictions) it is in crop px, which are frame px. Six points a view, two views: σ_D =
    √(2 / 6) σ; dZ = Z² / (fx·T) · σ_D (the stereo error model).
    """
    sigma = rmse_px / np.sqrt(2)
    rows: dict[str, Any] = {}
    lines = [f"depth error implied by {rmse_px:.3f} px RMSE per keypoint (σ_x {sigma:.3f} px"
             f"{' of the model input' if size else ' of the crop'}), fx {camera.fx:.1f} px, "
             f"baseline {camera.baseline:.4f} m:",
             f"{'depth m':>8} {'crop px':>8} {'σ_kp px':>8} {'σ_D px':>7} {'dZ m':>7} {'dZ/Z %':>7}"]
    for z in depths:
        crop_w = (1 + 2 * crop.PAD) * camera.fx * SMALL_CONE_M[0] / z
        frame_sigma = sigma * crop_w / size if size else sigma
        sigma_d = float(np.sqrt(2 / 6) * frame_sigma)
        dz = float(camera.depth_per_px(np.array(z)) * sigma_d)
        rows[f"{z:g}"] = {"crop_width_px": round(crop_w, 2),
                          "sigma_keypoint_frame_px": round(float(frame_sigma), 4),
                          "sigma_disparity_px": round(sigma_d, 4), "depth_error_m": round(dz, 4)}
        lines.append(f"{z:>8g} {crop_w:>8.1f} {frame_sigma:>8.3f} {sigma_d:>7.3f} {dz:>7.3f} "
                     f"{100 * dz / z:>7.2f}")
    return {"rmse_px": round(rmse_px, 4), "sigma_x_px": round(float(sigma), 4),
            "fx": camera.fx, "baseline": camera.baseline, "depths": rows}, "\n".join(lines)

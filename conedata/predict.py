"""Running a trained model with onnxruntime (no torch): model.onnx loaded and checked, batches run.

model.onnx takes float32 RGB images (B, 3, S, S) in 0..1 and gives `keypoints` (B, K, 2) in
pixels of the S x S input and `confidence` (B, K) in 0..1; its metadata names the model, the size
and the keypoints, and `error_px` maps a confidence to the RMS error (px) that points of that
confidence had on the val split (train.calibrate_error), which predictions record per point.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from conedata import layout
from conedata.layout import image_key, prediction_key
from conedata.schema import NUM_KEYPOINTS, Prediction, SchemaError, parse_prediction
from conedata.storage import NotFound, PreconditionFailed, Store


class ModelError(ValueError):
    """A model folder that cannot be used (one line, for the CLI)."""


@dataclass
class OnnxModel:
    """A loaded model.onnx and what its metadata says about it."""

    session: object
    model_id: str
    size: int
    names: tuple[str, ...]
    has_confidence: bool
    # (confidence edges, RMS error px of each share) from the val split; None: not calibrated
    error_bins: tuple[np.ndarray, np.ndarray] | None = None

    def error_px(self, confidence: np.ndarray) -> np.ndarray | None:
        """Each point's expected error (RMS distance, px of the S x S input) at its confidence."""
        if self.error_bins is None:
            return None
        edges, rmse = self.error_bins
        return rmse[np.searchsorted(edges, confidence, side="right")]

    def run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, K, 2) px of the S x S input, confidence (N, K)) of uint8 RGB (N, S, S, 3)."""
        if images.shape[1:] != (self.size, self.size, 3):
            raise ModelError(f"model {self.model_id} takes {self.size} x {self.size} RGB images, "
                             f"got {images.shape[1:]}")
        # One pass: uint8 to float32 and / 255 (torch's to_tensor arithmetic) into the NCHW array.
        x = np.empty((len(images), 3, self.size, self.size), np.float32)
        np.divide(images.transpose(0, 3, 1, 2), np.float32(255), out=x)
        pts, conf = self.session.run(None, {"images": x})  # type: ignore[attr-defined]
        return pts, conf


def load_model(model_dir: str | Path, threads: int = 1) -> OnnxModel:
    """model_dir/model.onnx in onnxruntime, refusing a missing, corrupted or unfit file.

    `threads` is onnxruntime's intra-op threads (0: one per core). One does more per CPU-second
    than two on a shared 2-core machine, and leaves the other core to predict_store's pool,
    which reads, decodes and writes meanwhile.
    """
    try:
        import onnxruntime as ort
    except ImportError:
        raise ModelError("onnxruntime is not installed: pip install 'conedata[predict]'") from None
    path = Path(model_dir) / "model.onnx"
    if not path.is_file():
        raise ModelError(f"{model_dir} holds no model.onnx")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    # Waiting threads sleep instead of spinning: the machine is shared.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # The arena keeps the activations' memory between runs (without it every batch's pages are
    # faulted in afresh), but a block per batch shape it has seen: predict_store pads its
    # last batch so that there is one.
    opts.enable_cpu_mem_arena = True
    opts.intra_op_num_threads = threads
    try:
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf types
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"{path} is not a readable ONNX model ({first[:200]})") from None
    meta = session.get_modelmeta().custom_metadata_map
    inputs, outputs = session.get_inputs(), session.get_outputs()
    shape = inputs[0].shape if len(inputs) == 1 else None
    if (shape is None or len(shape) != 4 or shape[1] != 3 or not isinstance(shape[2], int)
            or shape[2] != shape[3]):
        raise ModelError(f"{path} does not take one batch of square RGB images (B, 3, S, S)")
    if len(outputs) != 2:
        raise ModelError(f"{path} does not give keypoints (B, K, 2) and confidence (B, K)")
    size = int(shape[2])
    try:  # one blank image: the output shapes, whatever the graph declares
        pts, conf = session.run(None, {inputs[0].name: np.zeros((1, 3, size, size), np.float32)})
    except Exception as e:
        raise ModelError(f"{path} does not run on a {size} x {size} image ({str(e)[:200]})") from None
    k = pts.shape[1] if pts.ndim == 3 and pts.shape[2] == 2 else None
    if k is None or conf.shape != (1, k):
        raise ModelError(f"{path} does not give keypoints (B, K, 2) and confidence (B, K)")
    names = tuple(meta.get("names", "").split(",")) if meta.get("names") else ()
    if len(names) != k:
        raise ModelError(f"{path} gives {k} keypoints but its metadata names {len(names)}")
    return OnnxModel(session=session, model_id=meta.get("model", path.parent.name),
                     size=size, names=names, has_confidence=meta.get("confidence") == "yes",
                     error_bins=_error_bins(meta.get("error_px"), path))


def _error_bins(text: str | None, path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The `error_px` metadata as arrays; None for a model that has none (an older one)."""
    if not text:
        return None
    try:
        cal = json.loads(text)
        edges = np.asarray(cal["edges"], np.float64)
        rmse = np.asarray(cal["rmse_px"], np.float64)
    except (ValueError, KeyError, TypeError):
        raise ModelError(f"{path}'s error_px metadata is not readable") from None
    if edges.ndim != 1 or rmse.shape != (len(edges) + 1,) or not np.isfinite(rmse).all():
        raise ModelError(f"{path}'s error_px metadata does not hold one error per share")
    return edges, rmse


def run_batched(model: OnnxModel, images: np.ndarray, batch: int = 256
                ) -> tuple[np.ndarray, np.ndarray]:
    """`model.run` over `images` in batches of `batch`."""
    pts, conf = [], []
    for i in range(0, len(images), batch):
        p, c = model.run(images[i:i + batch])
        pts.append(p)
        conf.append(c)
    if not pts:
        k = len(model.names)
        return np.zeros((0, k, 2), np.float32), np.zeros((0, k), np.float32)
    return np.concatenate(pts), np.concatenate(conf)


# ---- predicting a store's crops -------------------------------------------------------------

PREDICTIONS = layout.PREDICTIONS
BATCH = 32  # crops per model run: as fast per crop as 256, an eighth of the activations held


@dataclass
class PredictSummary:
    """What one `predict` run did, for its closing line."""

    written: int = 0
    replaced: int = 0
    kept: int = 0  # already predicted by this model (a resumed run)
    labelled: int = 0  # left out by --only unlabelled
    unreadable: list[str] = field(default_factory=list)
    conflicts: list[str] = field(default_factory=list)  # written by someone else meanwhile

    def line(self, model_id: str) -> str:
        parts = [f"{self.written} predictions written by {model_id}"]
        if self.replaced:
            parts.append(f"{self.replaced} of them replacing another model's or unreadable ones")
        parts.append(f"{self.kept} already done")
        if self.labelled:
            parts.append(f"{self.labelled} labelled crops left out")
        if self.unreadable:
            parts.append(f"{len(self.unreadable)} unreadable images ({', '.join(self.unreadable[:3])}"
                         + (", ..." if len(self.unreadable) > 3 else "") + ")")
        if self.conflicts:
            parts.append(f"{len(self.conflicts)} changed by another writer meanwhile, left alone")
        return "; ".join(parts)


def prepare(data: bytes, key: str, size: int) -> tuple[np.ndarray, int, int] | str:
    """(RGB S x S image, W, H) of a crop's bytes, decoded and resized as the build does; or why not."""
    from conedata import validate

    img = validate.decode(key, data)
    if isinstance(img, validate.Problem):
        return f"{key}: {img.reason}"
    height, width = img.shape[:2]
    return prepare_image(img, size), width, height


def prepare_image(img: np.ndarray, size: int) -> np.ndarray:
    """The model's RGB S x S input of a decoded BGR crop, resized as the build does."""
    from conedata import augment

    return cv2.cvtColor(augment.resize_image(img, size, size), cv2.COLOR_BGR2RGB)


def to_crop(points: np.ndarray, size: int, width: int, height: int) -> list[tuple[float, float]]:
    """Points of the S x S input in the crop's own pixels (augment.resize_points)."""
    from conedata import augment

    back = augment.resize_points(points.astype(np.float64), size, size, width, height)
    return [(round(float(x), 4), round(float(y), 4)) for x, y in back]


def read_prediction(store: Store, name: str) -> Prediction | None:
    """Crop `name`'s stored prediction; None if it has none or one the schema refuses."""
    try:
        return parse_prediction(store.read(prediction_key(name)), prediction_key(name))
    except (NotFound, SchemaError):
        return None


def _existing(store: Store, key: str) -> tuple[Prediction | None, str | None]:
    """(the stored prediction or None if unreadable, its etag); (None, None) when there is none."""
    try:
        data, etag = store.get(key)
    except NotFound:
        return None, None
    try:
        return parse_prediction(data, key), etag
    except SchemaError:
        return None, etag


def predict_store(store: Store, model: OnnxModel, *, only: str = "unlabelled", batch: int = BATCH,
                  progress: bool = True, threads: int = 8) -> PredictSummary:
    """Write predictions/<image>.json for the store's crops (unlabelled ones, or all).

    Resumable: a crop this model already predicted is skipped; one predicted by another model
    (or unreadable) is replaced with a conditional write on its ETag, a new one is written only
    if none exists, so a concurrent writer's file is never overwritten.
    """
    if len(model.names) != NUM_KEYPOINTS:
        raise ModelError(f"model {model.model_id} gives {len(model.names)} keypoints; "
                         f"pre-labels need all {NUM_KEYPOINTS} (train with --keypoints 6)")
    summary = PredictSummary()
    # The listing is held whole (a name per crop, for the bar's total and the two filters):
    # a thousandth of what a batch of images holds per crop.
    names = [layout.image_name(k) for k in store.list(layout.IMAGES)]
    if not names:
        raise ModelError(f"{store.url} holds no crops under {layout.IMAGES}")
    if only == "unlabelled":
        labelled = {layout.annotation_name(k) for k in store.list(layout.ANNOTATIONS)}
        summary.labelled = sum(1 for n in names if n in labelled)
        names = [n for n in names if n not in labelled]
    predicted = {n for k in store.list(PREDICTIONS) if (n := layout.json_name(PREDICTIONS, k))}
    bar = tqdm(total=len(names), desc="predict", unit="crop", disable=not progress)
    try:
        with ThreadPoolExecutor(threads) as pool:
            writing: list[Future[tuple[str, str | None, bool]]] = []
            first = 0  # the first batch's length: only the last batch can be shorter
            for ready in _batches(pool, store, model, names, predicted, batch, summary, bar):
                first = first or len(ready)
                pts, conf = model.run(_padded([r.image for r in ready], first))
                _collect(writing, summary)  # the batch before's writes: one batch in flight at most
                writing = [pool.submit(write_prediction, store, model, r, pts[i], conf[i])
                           for i, r in enumerate(ready)]
            _collect(writing, summary)
    finally:
        bar.close()
    return summary


def _padded(images: list[np.ndarray], length: int) -> np.ndarray:
    """The images stacked, blank ones added up to `length`: every run of the model sees one
    batch shape, as onnxruntime's arena keeps a block per shape (a shorter last batch would add
    its own to the peak)."""
    out = np.zeros((max(length, len(images)), *images[0].shape), images[0].dtype)
    out[:len(images)] = images
    return out


@dataclass
class Ready:
    """A crop ready for the model: its name, the ETag of the prediction it replaces, the pixels."""

    name: str
    etag: str | None
    image: np.ndarray
    width: int
    height: int


def _batches(pool: ThreadPoolExecutor, store: Store, model: OnnxModel, names: list[str],
             predicted: set[str], batch: int, summary: PredictSummary, bar: tqdm
             ) -> Iterator[list[Ready]]:
    """Batches of `batch` crops ready for the model, read and decoded by `pool` while the model
    runs the batch before: one batch loading ahead of the one yielded, never more."""
    ahead: deque[Future[Ready | str | None]] = deque()
    todo = iter(names)
    ready: list[Ready] = []
    while True:
        while len(ahead) < batch and (name := next(todo, None)) is not None:
            ahead.append(pool.submit(_load, store, model, name, predicted))
        if not ahead:
            break
        got = ahead.popleft().result()
        bar.update(1)
        if got is None:
            summary.kept += 1
        elif isinstance(got, str):
            summary.unreadable.append(got)
        else:
            ready.append(got)
            if len(ready) == batch:
                yield ready
                ready = []
    if ready:
        yield ready


def _load(store: Store, model: OnnxModel, name: str, predicted: set[str]) -> Ready | str | None:
    """The crop ready for the model; None if this model predicted it, its name if unreadable."""
    etag = None
    if name in predicted:
        have, etag = _existing(store, prediction_key(name))
        if have is not None and have.model == model.model_id:
            return None
    got = prepare(store.read(image_key(name)), image_key(name), model.size)
    if isinstance(got, str):
        return name
    return Ready(name, etag, *got)


def _collect(writing: list[Future[tuple[str, str | None, bool]]], summary: PredictSummary) -> None:
    for future in writing:
        name, etag, written = future.result()
        if written:
            summary.written += 1
            summary.replaced += etag is not None
        else:
            summary.conflicts.append(name)


def _record(model: OnnxModel, name: str, pts: np.ndarray, conf: np.ndarray, width: int,
            height: int) -> bytes:
    error = model.error_px(conf) if model.has_confidence else None
    # In the crop's own pixels, as the points: the input's px scaled by the resize's mean factor.
    scale = float(np.sqrt(width * height)) / model.size
    return Prediction(
        image=image_key(name), width=width, height=height,
        keypoints=to_crop(pts, model.size, width, height),
        confidence=[round(float(c), 4) if model.has_confidence else None for c in conf],
        error_px=None if error is None else [round(float(e) * scale, 4) for e in error],
        model=model.model_id, created_at=datetime.now(UTC).replace(microsecond=0),
    ).to_json()


def write_prediction(store: Store, model: OnnxModel, crop: Ready, pts: np.ndarray,
                     conf: np.ndarray) -> tuple[str, str | None, bool]:
    """(name, replaced ETag, written?) of the crop's prediction put conditionally; not written
    when another writer got there first."""
    key, data = prediction_key(crop.name), _record(model, crop.name, pts, conf, crop.width,
                                                        crop.height)
    # Not fsynced: a prediction is recomputed by the next run if a crash loses it, and an fsync
    # per file cost more CPU than the model's run of the crop.
    try:
        if crop.etag is None:
            store.put(key, data, if_none_match=True, durable=False)
        else:
            store.put(key, data, if_match=crop.etag, durable=False)
    except PreconditionFailed:
        return crop.name, crop.etag, False
    return crop.name, crop.etag, True


def uncertain_order(store: Store, names: list[str], threads: int = 16) -> list[str]:
    """`names` with the least confident predictions first (a prediction's lowest point
    confidence), then crops without a readable prediction, each group in name order."""
    predicted = {n for k in store.list(PREDICTIONS) if (n := layout.json_name(PREDICTIONS, k))}

    def score(name: str) -> float | None:
        pred = read_prediction(store, name)
        if pred is None:
            return None
        known = [c for c in pred.confidence if c is not None]
        return min(known) if known else None

    wanted = [n for n in names if n in predicted]
    with ThreadPoolExecutor(threads) as pool:
        scores = dict(zip(wanted, pool.map(score, wanted), strict=True))
    scored = sorted((s, n) for n, s in scores.items() if s is not None)
    first = [n for _, n in scored]
    seen = set(first)
    return first + sorted(n for n in names if n not in seen)

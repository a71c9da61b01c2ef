"""`conedata train`: fit the UNet (or the ResNet baseline) on a release and write the model folder.

Reads only the release (train split to fit, val to pick the best epoch, test for the card), never
the store. Writes model.pt (weights + config), model.onnx (checked against torch), metrics.json
(`evaluate`'s JSON on the test split and the curve per epoch), curve.png and card.md; while it trains, last.pt (everything a resume
needs: weights, optimizer, schedule and random states, the curve) and best.pt after every epoch.
Choices the paper leaves open are named in the card: AdamW with a one-epoch linear warm-up, then
a cosine decay to zero over the run (or, with `schedule="exponential"`, the paper's x0.99 per
epoch), a position loss on the soft-argmax points (squared distance, L1 or smooth L1) plus a small
heatmap-spread term (the paper's "heatmap-based and position-based losses"), batch norm,
mirroring with flip_idx on the fly, a fixed number of CPU threads (results differ with it).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Literal

# OpenMP threads that spin while they wait burn the cores a shared machine's other processes
# need, and stall each other when one is descheduled (batches ran several times slower
# with spinning under load). libgomp reads this once, when torch is first imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from pydantic import BaseModel, ConfigDict, Field, model_validator  # noqa: E402
from tqdm import tqdm  # noqa: E402

from conedata import augment, dataset, evaluate, metrics, predict, train_data, train_model  # noqa: E402
from conedata.split import SPLITS  # noqa: E402

SPREAD_WEIGHT = 0.05  # px^2 of heatmap spread per px^2 of point error: sharpens, never leads
ONNX_TOLERANCE = 1e-4
SMOOTH_L1_BETA = 1.0  # px: smooth L1 is quadratic below, linear above (torch's default)
ERROR_BINS = 8  # confidence shares of the val points, each with its measured RMS error
DEFAULT_THREADS = 2  # the same weights need the same count: fixed, not the machine's cores
# What a training writes into --out: a folder holding any of them holds our work.
MODEL_FILES = ("model.pt", "model.onnx", "metrics.json", "card.md", "curve.png", "last.pt",
               "best.pt")


class TrainConfig(BaseModel):
    """Everything that decides the model; saved in model.pt and the card."""

    model_config = ConfigDict(extra="forbid")

    arch: Literal["unet", "resnet"] = "unet"
    width: int = Field(train_model.DEFAULT_WIDTH, ge=1, le=512)
    epochs: int = Field(12, ge=1, le=10_000)
    batch: int = Field(32, ge=1, le=4096)
    lr: float = Field(3e-3, gt=0, le=1)
    # cosine: to zero over the run, for runs of minutes; exponential: the paper's x lr_decay
    # per epoch, for its long runs (on the demo, the exponential
    # schedule stalled after a few epochs, its learning rate still high).
    schedule: Literal["cosine", "exponential"] = "cosine"
    lr_decay: float = Field(0.99, gt=0, le=1)
    weight_decay: float = Field(1e-4, ge=0)
    seed: int = 0
    keypoints: Literal[6, 4] = 6
    device: Literal["cpu", "cuda"] = "cpu"
    mirror: bool = True
    limit: int | None = Field(None, ge=1)  # train on the first N crops only (tests, benches)
    # The position loss per counted point: l2 = squared distance (px^2), l1 = |dx| + |dy|,
    # smooth-l1 = torch's smooth L1 (beta 1 px) summed over x and y; the spread term is added to each.
    loss: Literal["l2", "l1", "smooth-l1"] = "l2"
    dropout: float | None = Field(None, ge=0, lt=1)  # None: the arch's (UNet 0.3, ResNet 0)
    # The epoch kept: the lowest val mean error in px, or the lowest val loss (the paper's).
    best: Literal["error", "loss"] = "error"
    patience: int | None = Field(None, ge=1)  # stop after N epochs without a better best
    threads: int = Field(DEFAULT_THREADS, ge=1, le=256)
    # Jitter for the paper's failure cases, each step's probability (train_data.Augment).
    aug_truncate: float = Field(0.0, ge=0, le=1)
    aug_shift: float = Field(0.0, ge=0, le=1)
    aug_scale: float = Field(0.0, ge=0, le=1)
    aug_colour: float = Field(0.0, ge=0, le=1)

    @model_validator(mode="after")
    def _arch_dropout(self) -> TrainConfig:
        if self.dropout is None:
            self.dropout = train_model.UNET_DROPOUT if self.arch == "unet" else 0.0
        return self


class EpochRow(BaseModel):
    epoch: int
    loss: float
    val_loss: float
    val_mean_px: float
    lr: float  # at the epoch's end
    seconds: float


def _batches(n: int, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    order = rng.permutation(n)
    return [order[i:i + batch] for i in range(0, n, batch)]


def _mirrored(split: dataset.Split, idx: np.ndarray, flips: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images, points and visibility of `idx`, mirrored (augment.mirror_points) where `flips`."""
    images = split.images[idx].copy()
    pts = split.keypoints[idx].astype(np.float64)
    vis = split.visibility[idx].copy()
    for j in np.flatnonzero(flips):
        images[j] = images[j][:, ::-1]
        p, v = augment.mirror_points(pts[j], vis[j].tolist(), split.size, split.flip_idx)
        pts[j], vis[j] = p, v
    return images, pts, vis


def to_tensor(images: np.ndarray, device: str = "cpu") -> torch.Tensor:
    """(N, S, S, 3) uint8 RGB -> (N, 3, S, S) float32 in 0..1, the model's input."""
    return torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float() / 255


def point_loss(pred: torch.Tensor, spread: torch.Tensor, truth: torch.Tensor,
               vis: torch.Tensor, kind: str = "l2") -> torch.Tensor:
    """Mean over points with v > 0 of the position loss `kind` plus the weighted spread."""
    mask = (vis > 0).float()
    if kind == "l2":
        per = ((pred - truth) ** 2).sum(-1)
    elif kind == "l1":
        per = (pred - truth).abs().sum(-1)
    elif kind == "smooth-l1":
        per = F.smooth_l1_loss(pred, truth, reduction="none", beta=SMOOTH_L1_BETA).sum(-1)
    else:
        raise ValueError(f"unknown loss {kind!r}: use l2, l1 or smooth-l1")
    return ((per + SPREAD_WEIGHT * spread) * mask).sum() / mask.sum().clamp(min=1)


@torch.no_grad()
def validate(net: torch.nn.Module, split: dataset.Split, cfg: TrainConfig,
             batch: int = 256) -> tuple[float, float]:
    """(val loss, val mean error px) of `split` as released (no mirroring), in eval mode."""
    net.eval()
    pts, spreads = [], []
    for i in range(0, len(split), batch):
        p, spread, _ = net(to_tensor(split.images[i:i + batch], cfg.device))
        pts.append(p.cpu())
        spreads.append(spread.cpu())
    pred = torch.cat(pts)
    loss = point_loss(pred, torch.cat(spreads), torch.from_numpy(split.keypoints).float(),
                      torch.from_numpy(split.visibility), cfg.loss)
    mean = metrics.compare(pred.numpy(), split.keypoints, split.visibility,
                           (split.size, split.size), names=split.names).overall.mean
    return float(loss), mean or 0.0


def seed_everything(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)


def _save(obj: dict, path: Path) -> None:
    """torch.save through a temporary file: a kill mid-write leaves the previous file whole."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _state(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}


def fit(cfg: TrainConfig, train: dataset.Split, val: dataset.Split, progress: bool = True,
        echo: Callable[[str], None] = print, folder: Path | None = None,
        resume: dict | None = None, release_sha: str = ""
        ) -> tuple[torch.nn.Module, list[EpochRow]]:
    """Train from a seeded start (or from `resume`, a last.pt); returns the network at its best
    epoch and the curve. With `folder`, last.pt and best.pt are written there after each epoch."""
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = train_model.build(cfg.arch, len(train.names), cfg.width, cfg.dropout).to(cfg.device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = -(-len(train) // cfg.batch)
    # A linear warm-up over the first epoch keeps batch norm's early statistics from blowing up
    # the soft-argmax; then the paper's decay per epoch.
    run_steps = steps * cfg.epochs

    def factor(s: int) -> float:
        warm = min(1.0, (s + 1) / steps)
        if cfg.schedule == "exponential":
            return warm * cfg.lr_decay ** (s // steps)
        return warm * 0.5 * (1 + math.cos(math.pi * min(s, run_steps) / run_steps))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    curve: list[EpochRow] = []
    best, best_epoch, best_state, first, stopped = float("inf"), 0, None, 1, False
    if resume is not None:
        net.load_state_dict(resume["state_dict"])
        opt.load_state_dict(resume["optimizer"])
        sched.load_state_dict(resume["scheduler"])
        rng.bit_generator.state = resume["rng"]["numpy"]
        torch.set_rng_state(resume["rng"]["torch"])
        random.setstate(resume["rng"]["python"])
        curve = [EpochRow.model_validate(r) for r in resume["curve"]]
        best, best_epoch, stopped = resume["best"], resume["best_epoch"], resume["stopped"]
        best_state = resume["best_state"]
        first = resume["epoch"] + 1
        echo(f"resumed after epoch {resume['epoch']} of {cfg.epochs} "
             f"(best so far: epoch {best_epoch}, val {_BEST_NAME[cfg.best]} {best:.4f})")
    for epoch in range(first, cfg.epochs + 1):
        if stopped:
            break
        start = time.perf_counter()
        net.train()
        total, seen = 0.0, 0
        bar = tqdm(_batches(len(train), cfg.batch, rng), desc=f"epoch {epoch}/{cfg.epochs}",
                   unit="batch", disable=not progress, leave=True)
        augment = train_data.Augment.of(cfg)
        for idx in bar:
            flips = rng.random(len(idx)) < 0.5 if cfg.mirror else np.zeros(len(idx), bool)
            images, pts, vis = _mirrored(train, idx, flips)
            images, pts, vis = augment.batch(images, pts, vis, rng)
            pred, spread, _ = net(to_tensor(images, cfg.device))
            loss = point_loss(pred, spread, torch.from_numpy(pts).float().to(cfg.device),
                              torch.from_numpy(vis).to(cfg.device), cfg.loss)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
            bar.set_postfix(loss=f"{total / seen:.3f}")
        val_loss, val_px = validate(net, val, cfg)
        row = EpochRow(epoch=epoch, loss=total / seen, val_loss=val_loss, val_mean_px=val_px,
                       lr=float(sched.get_last_lr()[0]), seconds=time.perf_counter() - start)
        curve.append(row)
        # The bar closed with its batches; the epoch's val figures get a line of their own.
        echo(f"epoch {epoch}/{cfg.epochs}: loss {row.loss:.3f}, val loss {val_loss:.3f}, "
             f"val mean error {val_px:.3f} px, {row.seconds:.1f} s")
        value = val_px if cfg.best == "error" else val_loss
        if value < best:
            best, best_epoch, best_state = value, epoch, _state(net)
            if folder is not None:
                _save({"epoch": epoch, "state_dict": best_state, "config": cfg.model_dump(),
                       "best": cfg.best, "value": value}, folder / "best.pt")
        if cfg.patience and epoch - best_epoch >= cfg.patience:
            stopped = True
            echo(f"early stop: no better val {_BEST_NAME[cfg.best]} for {cfg.patience} epochs "
                 f"(best: epoch {best_epoch})")
        if folder is not None:
            _save({"epoch": epoch, "config": cfg.model_dump(), "release_sha256": release_sha,
                   "state_dict": _state(net), "optimizer": opt.state_dict(),
                   "scheduler": sched.state_dict(),
                   "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
                           "python": random.getstate()},
                   "curve": [r.model_dump() for r in curve], "best": best,
                   "best_epoch": best_epoch, "best_state": best_state, "stopped": stopped,
                   "torch": torch.__version__}, folder / "last.pt")
    assert best_state is not None
    net.load_state_dict(best_state)
    net.eval()
    return net, curve


_BEST_NAME = {"error": "mean error (px)", "loss": "loss"}


def export_onnx(net: torch.nn.Module, path: Path, size: int, meta: dict[str, str],
                flip_idx: list[int] | None = None) -> None:
    """Write model.onnx (dynamic batch) with `meta` as its metadata properties; a net without
    confidence (the ResNet) needs `flip_idx` for the mirrored copy that gives it one."""
    import onnx

    net = net.cpu().eval()
    dummy = torch.zeros(1, 3, size, size)
    buf = io.BytesIO()
    # The TorchScript exporter: the torch.export one took minutes for this small graph and
    # needs onnxscript; its deprecation notice is not the user's business. torch's hint names
    # only paths for `f`, though a file object is documented and works.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(train_model.Exported(net, size, flip_idx), (dummy,),
                          buf,  # type: ignore[arg-type]
                          input_names=["images"],
                          output_names=["keypoints", "confidence"],
                          dynamic_axes={"images": {0: "batch"}, "keypoints": {0: "batch"},
                                        "confidence": {0: "batch"}},
                          dynamo=False, opset_version=17)
    model = onnx.load_from_string(buf.getvalue())
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


def add_metadata(path: Path, meta: dict[str, str]) -> None:
    """Add metadata properties to the ONNX model at `path`."""
    import onnx

    model = onnx.load(str(path))
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


@torch.no_grad()
def run_exported(exported: torch.nn.Module, images: np.ndarray, batch: int = 256
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(points, confidence) of what model.onnx computes, run in torch on uint8 RGB images."""
    exported.eval()
    pts, conf = [], []
    for i in range(0, len(images), batch):
        p, c = exported(to_tensor(images[i:i + batch]))
        pts.append(p.numpy())
        conf.append(c.numpy())
    return np.concatenate(pts), np.concatenate(conf)


def calibrate_error(model: predict.OnnxModel, split: dataset.Split, bins: int = ERROR_BINS
                    ) -> dict:
    """The error a point's confidence predicts, measured on `split` (val) with model.onnx as
    predict runs it: the counted points cut into `bins` equal shares by confidence, each share's
    RMS distance to the label (px of the model's input). OnnxModel.error_px looks it up."""
    pts, conf = predict.run_batched(model, split.images)
    dist = metrics.compare(pts, split.keypoints, split.visibility, (split.size, split.size),
                           names=split.names).distances
    counted = ~np.isnan(dist)
    c, d = conf[counted].astype(np.float64), dist[counted]
    edges = np.unique(np.quantile(c, np.linspace(0, 1, bins + 1)[1:-1]))
    share = np.searchsorted(edges, c, side="right")
    known = {int(b): float(np.sqrt(np.mean(d[share == b] ** 2))) for b in np.unique(share)}
    # An empty share (an edge on the lowest confidence) takes its nearest neighbour's figure.
    rmse = [known.get(b, known[min(known, key=lambda k: abs(k - b))])
            for b in range(len(edges) + 1)]
    return {"split": "val", "points": int(d.size), "edges": [float(e) for e in edges],
            "rmse_px": [round(r, 4) for r in rmse]}


def check_onnx(exported: torch.nn.Module, path: Path, images: np.ndarray) -> float:
    """Largest |onnxruntime - torch| on `images` (points and confidence); raises above 1e-4."""
    model = predict.load_model(path.parent)
    pts, conf = run_exported(exported, images)
    got_pts, got_conf = model.run(images)
    diff = float(max(np.abs(got_pts - pts).max(), np.abs(got_conf - conf).max()))
    if diff > ONNX_TOLERANCE:
        raise RuntimeError(f"model.onnx differs from torch by {diff:.2e} (> {ONNX_TOLERANCE})")
    return diff


def prepare_out(out: Path, overwrite: bool, resume: bool) -> dict | None:
    """Check --out before training: a folder holding a model or an unfinished training is
    replaced only with `overwrite` (its MODEL_FILES removed first), continued only with
    `resume`; returns the last.pt to resume from. ModelError (one line) otherwise."""
    have = [f for f in MODEL_FILES if (out / f).exists()]
    if resume:
        if not (out / "last.pt").is_file():
            raise predict.ModelError(f"{out} holds no last.pt to resume from")
        if (out / "model.onnx").exists():
            raise predict.ModelError(f"the training in {out} has finished (model.onnx): "
                                     "nothing to resume; --overwrite trains it again")
        try:
            return torch.load(out / "last.pt", weights_only=False, map_location="cpu")
        except Exception as e:  # a file torch cannot read: its own error types
            raise predict.ModelError(f"{out}/last.pt is not a checkpoint torch can read "
                                     f"({str(e).splitlines()[0][:120] if str(e) else ''})") from None
    if have and not overwrite:
        what = ("a model (model.onnx)" if "model.onnx" in have or "model.pt" in have
                else f"an unfinished training ({have[0]}; --resume continues it)")
        raise predict.ModelError(f"{out} holds {what}: give --overwrite to replace it")
    for f in have:
        (out / f).unlink()
    out.mkdir(parents=True, exist_ok=True)
    return None


def resume_config(out: str | Path, given: dict) -> TrainConfig:
    """The config of the training in `out`/last.pt; options in `given` must repeat it."""
    path = Path(out) / "last.pt"
    if not path.is_file():
        raise predict.ModelError(f"{out} holds no last.pt to resume from")
    saved = TrainConfig.model_validate(torch.load(path, weights_only=False,
                                                  map_location="cpu")["config"])
    merged = TrainConfig.model_validate({**saved.model_dump(), **given})
    differ = [k for k, v in merged.model_dump().items() if v != getattr(saved, k)]
    if differ:
        k = differ[0]
        raise predict.ModelError(
            f"--resume continues the training in {out} as it was set up: "
            f"--{k.replace('_', '-')} {given.get(k)} differs from its {getattr(saved, k)}")
    return saved


def run(release: str | Path, out: str | Path, cfg: TrainConfig, progress: bool = True,
        echo: Callable[[str], None] = print, overwrite: bool = False,
        resume: bool = False) -> dict:
    """Train on `release`, write the model folder `out`; returns evaluate's JSON on test.

    `out` holding a model is refused without `overwrite`; `resume` continues its last.pt."""
    release, out = Path(release), Path(out)
    manifest = dataset.manifest(release)
    splits = {s: dataset.load_split(release, s, cfg.keypoints) for s in SPLITS}
    train = splits["train"]
    if cfg.limit:
        keep = np.arange(min(cfg.limit, len(train)))
        train = dataset.Split(train.images[keep], train.keypoints[keep], train.visibility[keep],
                              [train.ids[i] for i in keep], [train.colors[i] for i in keep],
                              [train.rotations[i] for i in keep], train.names, train.flip_idx)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device here")
    checkpoint = prepare_out(out, overwrite, resume)
    if checkpoint is not None:
        if checkpoint.get("release_sha256") != manifest["sha256"]:
            raise predict.ModelError(f"{out}/last.pt was trained on another release than "
                                     f"{release} (manifest sha256 differs)")
        if checkpoint["config"] != cfg.model_dump():
            raise predict.ModelError(f"{out}/last.pt was trained with another config")
    echo(f"train {len(train)} crops, val {len(splits['val'])}, test {len(splits['test'])}, "
         f"{train.size} x {train.size} px, {len(train.names)} keypoints, {cfg.arch} width "
         f"{cfg.width}, {cfg.threads} threads")
    started = time.perf_counter()
    net, curve = fit(cfg, train, splits["val"], progress, echo, folder=out, resume=checkpoint,
                     release_sha=manifest["sha256"])
    seconds = time.perf_counter() - started
    params = sum(p.numel() for p in net.parameters())
    state = {k: v.cpu() for k, v in net.state_dict().items()}
    digest = hashlib.sha256()
    for k in sorted(state):
        digest.update(k.encode())
        digest.update(state[k].numpy().tobytes())
    model_id = f"{cfg.arch}-w{cfg.width}-{digest.hexdigest()[:12]}"
    info = {
        "model": model_id, "config": cfg.model_dump(), "size": train.size,
        "names": list(train.names), "flip_idx": list(train.flip_idx),
        "release": {"path": str(release), "manifest_sha256": manifest["sha256"],
                    "name": manifest.get("name")},
        "curve": [r.model_dump() for r in curve], "parameters": params,
        "train_seconds": seconds, "torch": torch.__version__, "threads": cfg.threads,
        "resumed_after": checkpoint["epoch"] if checkpoint else None,
    }
    net = net.cpu().eval()
    exported = train_model.Exported(net, train.size, list(train.flip_idx))
    kind = "mirror" if exported.mirror else "heatmap"
    info["confidence"] = kind
    export_onnx(net, out / "model.onnx", train.size, {
        "model": model_id, "size": str(train.size), "names": ",".join(train.names),
        "confidence": "yes", "confidence_kind": kind,
        "release_manifest_sha256": manifest["sha256"],
    }, list(train.flip_idx))
    # Calibrated on what predict will see: onnxruntime's confidences, not torch's (a point at a
    # share's edge could fall either side of it on a 1e-6 difference).
    info["error_px"] = calibrate_error(predict.load_model(out), splits["val"])
    add_metadata(out / "model.onnx", {"error_px": json.dumps(info["error_px"])})
    torch.save({"state_dict": state, **info}, out / "model.pt")
    test = splits["test"]
    diff = check_onnx(exported, out / "model.onnx", test.images[:64])
    result, text = evaluate.evaluate_release(release, out, "test", keypoints=cfg.keypoints)
    # evaluate's JSON on test, and the curve: per epoch the train and val loss, val mean error.
    result["curve"] = info["curve"]
    (out / "metrics.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    _curve_png(curve, out / "curve.png")
    (out / "card.md").write_text(card(info, text, diff))
    echo(text)
    echo(f"model {model_id}: {out}/model.pt, model.onnx (onnxruntime within {diff:.1e} of torch), "
         f"metrics.json, card.md; {seconds:.0f} s")
    return result


def _curve_png(curve: list[EpochRow], path: Path) -> None:
    """The losses (train and val, left axis) and the val mean error (right), legend below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter, MaxNLocator

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100, layout="constrained")
    epochs = [r.epoch for r in curve]
    ax.plot(epochs, [r.loss for r in curve], "s--", color="tab:orange", label="train loss")
    ax.plot(epochs, [r.val_loss for r in curve], "^-", color="tab:red", label="val loss")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    ax2.plot(epochs, [r.val_mean_px for r in curve], "o-", color="tab:blue",
             label="val mean error (px)")
    ax2.set_ylabel("val mean error (px)")
    ax2.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for axis in (ax.yaxis, ax2.yaxis):  # 3, 4 px rather than 3 x 10^0; minor ticks labelled
        axis.set_major_formatter(LogFormatter())  # some where it spans two decades or less
        axis.set_minor_formatter(LogFormatter(minor_thresholds=(2, 0.5)))
    # Below the axes, outside them: inside it covered the curves and the right axis.
    fig.legend(loc="outside lower center", ncols=3, frameon=False)
    fig.savefig(path)
    plt.close(fig)


def _confidence_text(info: dict) -> str:
    """The card's account of the confidence and of the error each confidence predicts."""
    kind = info.get("confidence", "heatmap")
    how = ("the heatmap's mass near the point" if kind == "heatmap" else
           "the agreement with a mirrored copy of the crop run alongside, 1 / (1 + d^2 / (2 x "
           f"{train_model.CONFIDENCE_RADIUS}^2)) of the distance d between the two (model.onnx "
           "runs the net twice)")
    cal = info["error_px"]
    lows = [0.0, *cal["edges"]]
    highs = [*cal["edges"], 1.0]
    rows = "\n".join(f"| {lo:.4f} - {hi:.4f} | {r:.3f} |"
                     for lo, hi, r in zip(lows, highs, cal["rmse_px"], strict=True))
    return f"""Confidence: {how}. Each point's error estimate (`error_px` in predictions, in the crop's
pixels) is the RMS error that points of its confidence had on the val split ({cal['points']}
points in {len(cal['rmse_px'])} equal shares; px of the model's input here):

| confidence | RMS error (px) |
|---|---|
{rows}"""


def card(info: dict, table: str, onnx_diff: float) -> str:
    """card.md: where the model came from, how it was trained, how it scores."""
    cfg = info["config"]
    rel = info["release"]
    rows = "\n".join(f"| {k} | `{v}` |" for k, v in cfg.items())
    curve = "\n".join(f"| {r['epoch']} | {r['loss']:.4f} | {r['val_loss']:.4f} | "
                      f"{r['val_mean_px']:.4f} | {r['lr']:.2e} | {r['seconds']:.1f} |"
                      for r in info["curve"])
    d = TrainConfig.model_validate({})  # the defaults
    schedule = ("a cosine decay to zero" if cfg.get("schedule", "cosine") == "cosine"
                else f"x{cfg['lr_decay']} per epoch (the paper's)")
    arch = ("the paper's UNet (heatmap per keypoint, soft-argmax)" if cfg["arch"] == "unet"
            else "the authors' ResNet regression baseline (kpr_nn)")
    loss = {"l2": "the squared pixel distance (px^2)",
            "l1": "the L1 distance |dx| + |dy| (px)",
            "smooth-l1": f"smooth L1 (beta {SMOOTH_L1_BETA} px) summed over x and y"}[cfg["loss"]]
    best = {"error": "the lowest val mean error (px)",
            "loss": "the lowest val loss (the paper's choice)"}[cfg["best"]]
    chosen = min(info["curve"], key=lambda r: r["val_mean_px" if cfg["best"] == "error"
                                                else "val_loss"])
    stop = (f"; early stopping after {cfg['patience']} epochs without a better one"
            if cfg.get("patience") else "")
    last = info["curve"][-1]["epoch"]
    ended = (f" It stopped early, after epoch {last} of {cfg['epochs']}."
             if last < cfg["epochs"] else "")
    resumed = (f" Resumed from last.pt after epoch {info['resumed_after']} (training time counts "
               "the resumed part)." if info.get("resumed_after") else "")
    return f"""# Model `{info['model']}`

{arch}, {info['parameters']:,} parameters, input {info['size']} x {info['size']} px RGB in 0..1,
keypoints {', '.join(info['names'])}.

## Release

- path: `{rel['path']}`
- manifest.json sha256: `{rel['manifest_sha256']}`
- name: {rel['name']}

## Config

| option | value |
|---|---|
{rows}

Choices where the paper is vague: every encoder block opens with a stride-2 convolution (the
first too: 80 -> 40 px), the decoder upsamples bilinearly and concatenates the encoder's block of
the same size, dropout (here {cfg['dropout']}; the paper's 0.3 is the UNet's default) is channel
dropout on the bottleneck, and the "linear prediction
layer" is a 1x1 convolution to one heatmap per keypoint, softmax-normalised, each point its
expectation over pixel centres (soft-argmax); confidence = the heatmap's mass within
{train_model.CONFIDENCE_RADIUS} px of the point (a one-pixel soft edge). (ResNet: the authors' 6x6 stem, four residual
blocks, average pooling, dropout before a linear layer to 2K pixels, none by default.)
Loss (`{cfg['loss']}`): mean over points with v > 0 of {loss} between the soft-argmax point and
the label, plus {SPREAD_WEIGHT} x the heatmap's spread (px^2). AdamW (weight decay
{cfg['weight_decay']}), a linear warm-up over the first epoch, then {schedule};
horizontal mirroring with flip_idx {info['flip_idx']} on a random half of the crops
{'(on)' if cfg['mirror'] else '(off)'}; rotations are the release's. The epoch kept is the one
with {best}: epoch {chosen['epoch']}{stop}.{ended}{resumed} The defaults (width {d.width},
{d.epochs} epochs, batch {d.batch}, lr {d.lr:g}, the {d.schedule} schedule, the {d.loss} loss,
best by val {d.best}) are sized for two CPU cores: minutes of training on the demo's 3,000-crop
release; `--width 64` is the paper's width, for a GPU. The paper's recipe: `--schedule
exponential --lr-decay 0.99 --loss l1 --best loss` (or `--loss smooth-l1`). Trained in
{info['train_seconds']:.0f} s with torch {info['torch']} on {info['threads']} CPU threads
(`--threads`: the same release, config and thread count give the same weights).

## Confidence and error estimate

{_confidence_text(info)}

## Curve

![curve](curve.png)

| epoch | train loss | val loss | val mean error (px) | lr | seconds |
|---|---|---|---|---|---|
{curve}

## Test metrics

ONNX (onnxruntime) matches torch within {onnx_diff:.1e}. MSE is the mean squared Euclidean
distance (px^2), twice the per-coordinate MSE of torch's nn.MSELoss, which is MSE/axis.

```
{table}
```
"""

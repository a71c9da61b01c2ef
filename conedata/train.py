"""`conedata train`: fit the UNet (or the ResNet baseline) on a release and write the model folder.

Reads only the release (train split to fit, val to pick the best epoch, test for the card), never
the store. Writes model.pt (weights + config), model.onnx (checked against torch), metrics.json
(`evaluate`'s JSON on the test split) and card.md. Choices the paper leaves open are named in
the card: AdamW with a one-epoch linear warm-up, then a cosine decay to zero over the run (or,
with `schedule="exponential"`, the paper's x0.99 per epoch),
MSE on the soft-argmax points plus a small heatmap-spread term (the paper's "heatmap-based and
position-based losses"), batch norm, mirroring with flip_idx on the fly.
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
from pydantic import BaseModel, ConfigDict, Field  # noqa: E402
from tqdm import tqdm  # noqa: E402

from conedata import augment, dataset, evaluate, metrics, predict, train_model  # noqa: E402
from conedata.split import SPLITS  # noqa: E402

SPREAD_WEIGHT = 0.05  # px^2 of heatmap spread per px^2 of point error: sharpens, never leads
ONNX_TOLERANCE = 1e-4


class TrainConfig(BaseModel):
    """Everything that decides the model; saved in model.pt and the card."""

    model_config = ConfigDict(extra="forbid")

    arch: Literal["unet", "resnet"] = "unet"
    width: int = Field(12, ge=1, le=512)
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


class EpochRow(BaseModel):
    epoch: int
    loss: float
    val_mean_px: float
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
               vis: torch.Tensor) -> torch.Tensor:
    """Mean over points with v > 0 of the squared distance (px^2) plus the weighted spread."""
    mask = (vis > 0).float()
    sq = ((pred - truth) ** 2).sum(-1) + SPREAD_WEIGHT * spread
    return (sq * mask).sum() / mask.sum().clamp(min=1)


@torch.no_grad()
def predict_points(net: torch.nn.Module, images: np.ndarray, device: str = "cpu",
                   batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, K, 2), confidence (N, K)) of uint8 RGB images, in eval mode."""
    net.eval()
    pts, conf = [], []
    for i in range(0, len(images), batch):
        p, _, c = net(to_tensor(images[i:i + batch], device))
        pts.append(p.cpu().numpy())
        conf.append(c.cpu().numpy())
    return np.concatenate(pts), np.concatenate(conf)


def mean_error(net: torch.nn.Module, split: dataset.Split, device: str) -> float:
    pts, _ = predict_points(net, split.images, device)
    return metrics.compare(pts, split.keypoints, split.visibility, (split.size, split.size),
                           names=split.names).overall.mean or 0.0


def seed_everything(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)


def fit(cfg: TrainConfig, train: dataset.Split, val: dataset.Split, progress: bool = True,
        echo: Callable[[str], None] = print) -> tuple[torch.nn.Module, list[EpochRow]]:
    """Train from a seeded start; returns the network at its best val epoch and the curve."""
    seed_everything(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = train_model.build(cfg.arch, len(train.names), cfg.width).to(cfg.device)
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
    best, best_state, curve = float("inf"), None, []
    for epoch in range(1, cfg.epochs + 1):
        start = time.perf_counter()
        net.train()
        total, seen = 0.0, 0
        bar = tqdm(_batches(len(train), cfg.batch, rng), desc=f"epoch {epoch}/{cfg.epochs}",
                   unit="batch", disable=not progress, leave=True)
        for idx in bar:
            flips = rng.random(len(idx)) < 0.5 if cfg.mirror else np.zeros(len(idx), bool)
            images, pts, vis = _mirrored(train, idx, flips)
            pred, spread, _ = net(to_tensor(images, cfg.device))
            loss = point_loss(pred, spread, torch.from_numpy(pts).float().to(cfg.device),
                              torch.from_numpy(vis).to(cfg.device))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            seen += len(idx)
            bar.set_postfix(loss=f"{total / seen:.3f}")
        val_px = mean_error(net, val, cfg.device)
        row = EpochRow(epoch=epoch, loss=total / seen, val_mean_px=val_px,
                       seconds=time.perf_counter() - start)
        curve.append(row)
        # The bar closed with its batches; the epoch's val error gets a line of its own.
        echo(f"epoch {epoch}/{cfg.epochs}: loss {row.loss:.3f}, val mean error {val_px:.3f} px, "
             f"{row.seconds:.1f} s")
        if val_px < best:
            best = val_px
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    assert best_state is not None
    net.load_state_dict(best_state)
    net.eval()
    return net, curve


def export_onnx(net: torch.nn.Module, path: Path, size: int, meta: dict[str, str]) -> None:
    """Write model.onnx (dynamic batch) with `meta` as its metadata properties."""
    import onnx

    net = net.cpu().eval()
    dummy = torch.zeros(1, 3, size, size)
    buf = io.BytesIO()
    # The TorchScript exporter: the torch.export one took minutes for this small graph and
    # needs onnxscript; its deprecation notice is not the user's business. torch's hint names
    # only paths for `f`, though a file object is documented and works.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(train_model.Exported(net), (dummy,), buf,  # type: ignore[arg-type]
                          input_names=["images"],
                          output_names=["keypoints", "confidence"],
                          dynamic_axes={"images": {0: "batch"}, "keypoints": {0: "batch"},
                                        "confidence": {0: "batch"}},
                          dynamo=False, opset_version=17)
    model = onnx.load_from_string(buf.getvalue())
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


def check_onnx(net: torch.nn.Module, path: Path, images: np.ndarray) -> float:
    """Largest |onnxruntime - torch| on `images` (points and confidence); raises above 1e-4."""
    model = predict.load_model(path.parent)
    pts, conf = predict_points(net.cpu(), images)
    got_pts, got_conf = model.run(images)
    diff = float(max(np.abs(got_pts - pts).max(), np.abs(got_conf - conf).max()))
    if diff > ONNX_TOLERANCE:
        raise RuntimeError(f"model.onnx differs from torch by {diff:.2e} (> {ONNX_TOLERANCE})")
    return diff


def run(release: str | Path, out: str | Path, cfg: TrainConfig, progress: bool = True,
        echo: Callable[[str], None] = print) -> dict:
    """Train on `release`, write the model folder `out`; returns evaluate's JSON on test."""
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
    echo(f"train {len(train)} crops, val {len(splits['val'])}, test {len(splits['test'])}, "
         f"{train.size} x {train.size} px, {len(train.names)} keypoints, {cfg.arch} width "
         f"{cfg.width}")
    started = time.perf_counter()
    net, curve = fit(cfg, train, splits["val"], progress, echo)
    seconds = time.perf_counter() - started
    out.mkdir(parents=True, exist_ok=True)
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
        "train_seconds": seconds, "torch": torch.__version__,
    }
    torch.save({"state_dict": state, **info}, out / "model.pt")
    export_onnx(net, out / "model.onnx", train.size, {
        "model": model_id, "size": str(train.size), "names": ",".join(train.names),
        "confidence": "yes" if getattr(net, "has_confidence", False) else "no",
        "release_manifest_sha256": manifest["sha256"],
    })
    test = splits["test"]
    diff = check_onnx(net, out / "model.onnx", test.images[:64])
    result, text = evaluate.evaluate_release(release, out, "test", keypoints=cfg.keypoints)
    (out / "metrics.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    _curve_png(curve, out / "curve.png")
    (out / "card.md").write_text(card(info, text, diff))
    echo(text)
    echo(f"model {model_id}: {out}/model.pt, model.onnx (onnxruntime within {diff:.1e} of torch), "
         f"metrics.json, card.md; {seconds:.0f} s")
    return result


def _curve_png(curve: list[EpochRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3), dpi=100)
    epochs = [r.epoch for r in curve]
    ax.plot(epochs, [r.val_mean_px for r in curve], "o-", label="val mean error (px)")
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax2 = ax.twinx()
    ax2.plot(epochs, [r.loss for r in curve], "s--", color="tab:orange", label="train loss")
    ax2.set_yscale("log")
    fig.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def card(info: dict, table: str, onnx_diff: float) -> str:
    """card.md: where the model came from, how it was trained, how it scores."""
    cfg = info["config"]
    rel = info["release"]
    rows = "\n".join(f"| {k} | `{v}` |" for k, v in cfg.items())
    curve = "\n".join(f"| {r['epoch']} | {r['loss']:.4f} | {r['val_mean_px']:.4f} | "
                      f"{r['seconds']:.1f} |" for r in info["curve"])
    d = TrainConfig.model_validate({})  # the defaults
    schedule = ("a cosine decay to zero" if cfg.get("schedule", "cosine") == "cosine"
                else f"x{cfg['lr_decay']} per epoch (the paper's)")
    arch = ("the paper's UNet (heatmap per keypoint, soft-argmax)" if cfg["arch"] == "unet"
            else "the authors' ResNet regression baseline (kpr_nn)")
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
the same size, dropout {0.3} is channel dropout on the bottleneck, and the "linear prediction
layer" is a 1x1 convolution to one heatmap per keypoint, softmax-normalised, each point its
expectation over pixel centres (soft-argmax); confidence = the heatmap's mass within
{train_model.CONFIDENCE_RADIUS} px of the point. (ResNet: the authors' 6x6 stem, four residual
blocks, average pooling, a linear layer to 2K pixels; no confidence.)
Loss: mean over points with v > 0 of the squared pixel distance between the soft-argmax point and
the label, plus {SPREAD_WEIGHT} x the heatmap's spread (px^2). AdamW (weight decay
{cfg['weight_decay']}), a linear warm-up over the first epoch, then {schedule};
horizontal mirroring with flip_idx {info['flip_idx']} on a random half of the crops
{'(on)' if cfg['mirror'] else '(off)'}; rotations are the release's. The epoch with the lowest
val mean error is kept. The defaults (width {d.width}, {d.epochs} epochs, batch {d.batch}, lr
{d.lr:g}, the {d.schedule} schedule) are sized for two CPU cores: minutes of training on the
demo's 3,000-crop release; `--width 64` is the paper's width, for a GPU. Trained in {info['train_seconds']:.0f} s
with torch {info['torch']}.

## Curve

![curve](curve.png)

| epoch | train loss | val mean error (px) | seconds |
|---|---|---|---|
{curve}

## Test metrics

ONNX (onnxruntime) matches torch within {onnx_diff:.1e}.

```
{table}
```
"""

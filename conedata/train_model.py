"""The networks `conedata train` fits: the paper's UNet and the authors' ResNet regression baseline.

UNet (the paper, where it is vague our choices are marked *): blocks of two 3x3 convolutions, each
with batch norm and ReLU; the encoder's blocks after the first open with a stride-2 convolution
(80 -> 40 -> 20 -> 10 px) while channels double (W, 2W, 4W, 8W: 64 -> 512 at `--width 64`); the
decoder *upsamples bilinearly, *concatenates the encoder's block of the same size and halves the
channels back to W. *Dropout (the paper's 0.3) sits on the bottleneck as channel dropout. The
"linear prediction layer" is a 1x1 convolution to one heatmap per keypoint, *normalised by a
softmax over the pixels; each point is the heatmap's expectation (soft-argmax) over pixel
centres (j + 0.5, i + 0.5), so points are continuous pixels of the input, the release's
convention. Confidence is the heatmap's mass within CONFIDENCE_RADIUS px of that point (a window
falling linearly in d^2 from 1 at R - 0.5 px to 0 at R + 0.5 px).

ResNet (the authors' kpr_nn baseline): a 6x6 stride-2 stem, four residual blocks (W, 2W/s2, 4W/s2,
8W/s2), global average pooling, dropout (none by default) and a linear layer to 2K outputs, read
as pixels. No confidence of its own: model.onnx gives it one from a mirrored copy (Exported).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

CONFIDENCE_RADIUS = 2.0  # px of the model's input
DEFAULT_WIDTH = 12  # channels of the first block: the class's, TrainConfig's and the CLI's
UNET_DROPOUT = 0.3  # the paper's


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True)]


class Block(nn.Sequential):
    """Two 3x3 convolution + batch norm + ReLU; the first one strided when downsampling."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__(*_conv_bn_relu(cin, cout, stride), *_conv_bn_relu(cout, cout))


def soft_argmax(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(points (B, K, 2) px, spread (B, K) px^2, confidence (B, K)) of heatmap logits (B, K, H, W)."""
    b, k, h, w = logits.shape
    prob = torch.softmax(logits.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)
    xs = torch.arange(w, dtype=logits.dtype, device=logits.device) + 0.5
    ys = torch.arange(h, dtype=logits.dtype, device=logits.device) + 0.5
    px, py = prob.sum(dim=2), prob.sum(dim=3)  # marginals (B, K, W) and (B, K, H)
    x = (px * xs).sum(-1)
    y = (py * ys).sum(-1)
    spread = (px * (xs - x[..., None]) ** 2).sum(-1) + (py * (ys - y[..., None]) ** 2).sum(-1)
    d2 = (xs[None, None, None, :] - x[..., None, None]) ** 2 + (
        ys[None, None, :, None] - y[..., None, None]) ** 2
    # A window that falls from 1 to 0 over the pixel around the radius instead of a hard edge:
    # with the edge, a pixel centre at the radius flipped in or out on a 1e-5 px difference
    # (onnxruntime against torch), moving the confidence by a whole pixel's mass.
    inner, outer = (CONFIDENCE_RADIUS - 0.5) ** 2, (CONFIDENCE_RADIUS + 0.5) ** 2
    window = ((outer - d2) / (outer - inner)).clamp(0, 1)
    confidence = (prob * window).sum(dim=(2, 3))
    return torch.stack([x, y], dim=-1), spread, confidence


class UNet(nn.Module):
    """The paper's UNet with a heatmap per keypoint and soft-argmax points."""

    has_confidence = True

    def __init__(self, keypoints: int = 6, width: int = DEFAULT_WIDTH,
                 dropout: float = UNET_DROPOUT) -> None:
        super().__init__()
        w = width
        # Every encoder block opens with a stride-2 convolution, the first one too (80 -> 40):
        # full-resolution blocks cost four times as much for a point the soft-argmax places
        # between pixels anyway.
        self.down = nn.ModuleList([Block(3, w, 2), Block(w, 2 * w, 2), Block(2 * w, 4 * w, 2),
                                   Block(4 * w, 8 * w, 2)])
        self.drop = nn.Dropout2d(dropout)
        self.up = nn.ModuleList([Block(8 * w + 4 * w, 4 * w), Block(4 * w + 2 * w, 2 * w),
                                 Block(2 * w + w, w)])
        self.head = nn.Conv2d(w, keypoints, 1)

    def heatmaps(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        x = self.drop(skips.pop())
        for block in self.up:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        # The heatmaps of the 40 x 40 grid, bilinearly brought to the input's pixels.
        return F.interpolate(self.head(x), size=size, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return soft_argmax(self.heatmaps(x))


class ResBlock(nn.Module):
    """A residual block: two 3x3 convolutions, a 1x1 projection when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(*_conv_bn_relu(cin, cout, stride),
                                  nn.Conv2d(cout, cout, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(cout))
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False),
                                      nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


class ResNet(nn.Module):
    """The authors' kpr_nn regression baseline: ResNet blocks and a linear head to 2K numbers."""

    has_confidence = False

    def __init__(self, keypoints: int = 6, width: int = DEFAULT_WIDTH, dropout: float = 0.0) -> None:
        super().__init__()
        w = width
        self.keypoints = keypoints
        self.drop = nn.Dropout(dropout)
        self.features = nn.Sequential(
            nn.Conv2d(3, w, 6, stride=2, padding=3, bias=False), nn.BatchNorm2d(w),
            nn.ReLU(inplace=True),
            ResBlock(w, w), ResBlock(w, 2 * w, 2), ResBlock(2 * w, 4 * w, 2),
            ResBlock(4 * w, 8 * w, 2), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.fc = nn.Linear(8 * w, 2 * keypoints)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pts = self.fc(self.drop(self.features(x))).reshape(-1, self.keypoints, 2)
        zeros = torch.zeros(pts.shape[:2], dtype=pts.dtype, device=pts.device)
        return pts, zeros, torch.ones_like(zeros)


def build(arch: str, keypoints: int, width: int, dropout: float | None = None) -> nn.Module:
    """The network named by `--arch`; `dropout` None is the arch's own (UNet 0.3, ResNet 0)."""
    if arch == "unet":
        return UNet(keypoints, width, UNET_DROPOUT if dropout is None else dropout)
    if arch == "resnet":
        return ResNet(keypoints, width, 0.0 if dropout is None else dropout)
    raise ValueError(f"unknown arch {arch!r}: use unet or resnet")


class Exported(nn.Module):
    """What model.onnx computes: (points, confidence) of float32 RGB images (B, 3, S, S) in 0..1.

    A net without a confidence of its own (the ResNet) gets one from a mirrored copy of each
    image, run alongside: its points mirrored back (x -> S - x, keypoints by flip_idx, as
    augment.mirror_points) should land on the first run's; confidence = 1 / (1 + d^2 / (2 R^2))
    of their distance d, R = CONFIDENCE_RADIUS (1 when they agree, 0.5 at 2 px apart, 0.02 at
    20 px). The points are the first run's alone, the model as trained.
    """

    columns: torch.Tensor
    flip: torch.Tensor

    def __init__(self, net: nn.Module, size: int | None = None,
                 flip_idx: Sequence[int] | None = None) -> None:
        super().__init__()
        self.net = net
        self.mirror = not getattr(net, "has_confidence", False)
        if self.mirror:
            if size is None or flip_idx is None:
                raise ValueError("a net without confidence is exported with its size and flip_idx")
            self.register_buffer("columns", torch.arange(size - 1, -1, -1))
            self.register_buffer("flip", torch.tensor(list(flip_idx)))
            self.size = float(size)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pts, _, conf = self.net(x)
        if self.mirror:
            seen, _, _ = self.net(x.index_select(3, self.columns))
            seen = seen.index_select(1, self.flip)
            back = torch.stack([self.size - seen[..., 0], seen[..., 1]], dim=-1)
            d2 = ((pts - back) ** 2).sum(-1)
            # Heavy-tailed, not exp(-d^2 / 2R^2): that is 0 in float32 past ~26 px, and a crop
            # the model is lost on should still rank below one it is merely unsure of.
            conf = 1 / (1 + d2 / (2 * CONFIDENCE_RADIUS**2))
        return pts, conf

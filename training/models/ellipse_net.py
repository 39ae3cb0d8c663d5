"""The 3D-aware ellipse predictor (the paper §4): a CNN on square crops, MultiBin angle.

Backbones: ``"lite"`` (the default: a stride-2 stem then four depthwise-separable stages of
stride 2, :func:`_lite_backbone`, ~25 MFLOP per 128 px crop), ``"small"`` (the first default:
five plain 3×3 conv blocks with batch norm, ReLU and stride 2, ~110 MFLOP) or VGG-19's
convolutional part (the paper's; from scratch, no weights can be fetched here). All reduce
the crop 32 times (the side must be a multiple of 32) and the
heads see the whole (S/32)² grid of features flattened, as the paper's fully connected heads
see VGG's 7×7 map at 224 px: a global average pool would throw away where things are in the
crop, which is what the centre and axes depend on (measured on the demo data: held-out IoU
0.858 after 6 epochs with a global pool, 0.890 with the grid). A 1×1 convolution first
squeezes the grid to ``squeeze`` channels, which keeps the heads (and the ONNX file) small.

Heads: four parallel 3-layer MLPs with ReLU, as in the paper — centre (2), axes (2), bin
scores (n) and bin corrections (2n, normalized to unit cos/sin) — one set per scene object,
so that one batched call predicts, for every crop, the ellipse of every object (the pose
layer matches them by label, like the reference code's one network per object). Centre and
axes are sigmoids: fractions of the crop size.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn

from training.models.blocks import conv_bn, separable

BACKBONES = ("lite", "small", "vgg19")


@dataclass(frozen=True)
class EllipseNetConfig:
    """Architecture: crop size, backbone, bins, objects, widths."""

    input_size: int = 128
    backbone: str = "lite"  # "lite", "small" or "vgg19"
    num_bins: int = 4
    num_objects: int = 1
    width: int = 32
    head_width: int = 128
    squeeze: int = 64


def _squeeze(cin: int, cout: int, grid: int) -> tuple[list[nn.Module], int]:
    """1×1 conv to ``cout`` channels, then flatten the grid."""
    return ([nn.Conv2d(cin, cout, 1), nn.ReLU(inplace=True), nn.Flatten()],
            cout * grid * grid)


def _small_backbone(width: int, grid: int, squeeze: int) -> tuple[nn.Module, int]:
    layers: list[nn.Module] = []
    channels = [3, width, width * 2, width * 4, width * 4, width * 8]
    for cin, cout in itertools.pairwise(channels):
        layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False),
                   nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
    tail, features = _squeeze(channels[-1], squeeze, grid)
    return nn.Sequential(*layers, *tail), features


#: The lite backbone after its stem: (channels, separable blocks) per stride-2 stage.
LITE_STAGES = ((48, 2), (96, 2), (160, 2), (256, 1))


def _lite_backbone(width: int, grid: int, squeeze: int) -> tuple[nn.Module, int]:
    """Stem (3×3, stride 2, ``width`` channels), then separable stages of stride 2 each."""
    layers: list[nn.Module] = [conv_bn(3, width, 3, 2)]
    cin = width
    for cout, blocks in LITE_STAGES:
        layers.append(separable(cin, cout, 2))
        layers += [separable(cout, cout) for _ in range(blocks - 1)]
        cin = cout
    tail, features = _squeeze(cin, squeeze, grid)
    return nn.Sequential(*layers, *tail), features


def _vgg19_backbone(grid: int, squeeze: int) -> tuple[nn.Module, int]:
    cfg: list[int | str] = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M",
                            512, 512, 512, 512, "M", 512, 512, 512, 512, "M"]
    layers: list[nn.Module] = []
    cin = 3
    for v in cfg:
        if isinstance(v, str):  # "M"
            layers.append(nn.MaxPool2d(2))
        else:
            layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=True)]
            cin = v
    tail, features = _squeeze(512, squeeze, grid)
    return nn.Sequential(*layers, *tail), features


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                         nn.ReLU(inplace=True), nn.Linear(hidden, cout))


class EllipseNet(nn.Module):
    """Crops (B, 3, S, S) in [0, 1] → per object: centre, axes, bin scores, corrections."""

    mean: torch.Tensor  # (1, 3, 1, 1) buffers: ImageNet's normalization
    std: torch.Tensor

    def __init__(self, config: EllipseNetConfig) -> None:
        super().__init__()
        self.config = config
        if config.input_size % 32:
            raise ValueError(f"input_size must be a multiple of 32, got {config.input_size}")
        grid = config.input_size // 32
        if config.backbone == "vgg19":
            self.backbone, features = _vgg19_backbone(grid, config.squeeze)
        elif config.backbone == "small":
            self.backbone, features = _small_backbone(config.width, grid, config.squeeze)
        elif config.backbone == "lite":
            self.backbone, features = _lite_backbone(config.width, grid, config.squeeze)
        else:
            raise ValueError(f"unknown backbone {config.backbone!r} "
                             f"(known: {', '.join(BACKBONES)})")
        m, n, h = config.num_objects, config.num_bins, config.head_width
        self.center = _mlp(features, h, 2 * m)
        self.axes = _mlp(features, h, 2 * m)
        self.bins = _mlp(features, h, n * m)
        self.corrections = _mlp(features, h, 2 * n * m)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, crops: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Per object: centre, axes (B, M, 2), bin logits (B, M, n), corrections (B, M, n, 2).

        Corrections have unit norm; centre and axes are fractions of the crop size.
        """
        b = crops.shape[0]
        m, n = self.config.num_objects, self.config.num_bins
        f = self.backbone((crops - self.mean) / self.std)
        center = torch.sigmoid(self.center(f)).view(b, m, 2)
        axes = torch.sigmoid(self.axes(f)).view(b, m, 2)
        bins = self.bins(f).view(b, m, n)
        corr = self.corrections(f).view(b, m, n, 2)
        corr = corr / corr.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return center, axes, bins, corr

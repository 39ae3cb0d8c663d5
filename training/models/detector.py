"""A small anchor-free object detector in plain torch (CenterNet-style, Zhou et al. 2019).

torchvision does not install beside torch 2.13.0 here, and an anchor-free design exports to
ONNX with ordinary operators. Two architectures (``DetectorConfig.arch``):

* ``"lite"`` (the default): an inverted-residual backbone (MobileNetV2's blocks, strides 2 to
  32), a feature pyramid of depthwise-separable convolutions back to stride 4 and **one**
  shared head whose last 1×1 convolution gives every output at once (:class:`LiteDetector`);
* ``"centernet-small"``: the first design, plain 3×3 convolutions and three full heads
  (:class:`CenterDetector`), ~7× the FLOPs; kept so that its run folders still export.

The network sees the frame letterboxed into ``W × H`` px (multiples of 4; any such size, the
pyramid's upsampling follows the encoder's sizes) and predicts, at stride 4:

* ``heatmap`` (B, C, H/4, W/4): per class, the probability that an object's box centre falls
  in that cell (trained against Gaussians splatted at the centres, focal loss);
* ``size`` (B, 2, H/4, W/4): box width and height in input px, as ``log`` (L1 at centres);
* ``offset`` (B, 2, H/4, W/4): sub-cell position of the centre (L1 at centres).

:class:`DetectorWithDecoding` appends the decoding (3×3 max-pool peak picking, top-K) so
that the exported graph returns the common ``boxes`` (B, K, 4) ``[x1, y1, x2, y2]`` input px,
``scores`` (B, K) and ``labels`` (B, K) layout that :mod:`service.inference.detector` reads.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from training.models.blocks import separable, stage

STRIDE = 4
ARCHITECTURES = ("lite", "centernet-small")


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture: input size (W, H), classes, width, detections kept, architecture.

    ``width`` is the pyramid's channel count for ``"lite"`` and the first stage's for
    ``"centernet-small"``.
    """

    input_width: int = 320
    input_height: int = 240
    num_classes: int = 1
    width: int = 48
    max_detections: int = 50
    arch: str = "lite"


def build_detector(config: DetectorConfig) -> LiteDetector | CenterDetector:
    """The network of a configuration (fresh weights): forward gives (logits, size, offset)."""
    if config.input_width % STRIDE or config.input_height % STRIDE:
        raise ValueError(f"input size {config.input_width}x{config.input_height}: width and "
                         f"height must be multiples of {STRIDE}")
    if config.arch == "lite":
        return LiteDetector(config)
    if config.arch == "centernet-small":
        return CenterDetector(config)
    raise ValueError(f"unknown detector architecture {config.arch!r} "
                     f"(known: {', '.join(ARCHITECTURES)})")


#: The lite backbone's stages after the stride-2 stem: (channels, blocks, expansion), at
#: strides 4, 8, 16 and 32.
LITE_STAGES = ((24, 2, 4), (40, 3, 4), (80, 3, 4), (128, 2, 4))


class LiteDetector(nn.Module):
    """Inverted-residual encoder, a separable feature pyramid to stride 4, one shared head."""

    mean: torch.Tensor  # (1, 3, 1, 1) buffers: ImageNet's normalization
    std: torch.Tensor

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.stem = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16),
                                  nn.ReLU(inplace=True))
        chans, cin = [], 16
        stages = []
        for cout, blocks, expand in LITE_STAGES:
            stages.append(stage(cin, cout, blocks, expand))
            chans.append(cout)
            cin = cout
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList(nn.Conv2d(c, w, 1) for c in chans)
        self.smooth = nn.ModuleList(separable(w, w) for _ in chans[:-1])
        out = nn.Conv2d(w, config.num_classes + 4, 1)
        assert out.bias is not None
        nn.init.constant_(out.bias[: config.num_classes], -2.19)  # prior 0.1
        self.head = nn.Sequential(separable(w, w), out)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Images (B, 3, H, W) RGB in [0, 1] → heatmap logits, log-size, offset (stride 4)."""
        x = self.stem((images - self.mean) / self.std)
        feats = []
        for layer in self.stages:
            x = layer(x)
            feats.append(x)  # strides 4, 8, 16, 32
        y = self.lateral[3](feats[3])
        for i in (2, 1, 0):  # up to stride 16, 8, 4
            y = F.interpolate(y, size=feats[i].shape[-2:], mode="nearest")
            y = self.smooth[i](y + self.lateral[i](feats[i]))
        out = self.head(y)
        c = self.config.num_classes
        return out[:, :c], out[:, c : c + 2], out[:, c + 2 :]


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class CenterDetector(nn.Module):
    """Encoder (stride 32) with a U-Net-like decoder back to stride 4, then three heads."""

    mean: torch.Tensor  # (1, 3, 1, 1) buffers: ImageNet's normalization
    std: torch.Tensor

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        chans = [w, 2 * w, 4 * w, 6 * w, 8 * w]  # strides 2, 4, 8, 16, 32
        self.stem = _block(3, chans[0], 2)
        self.down = nn.ModuleList(_block(a, b, 2) for a, b in itertools.pairwise(chans))
        self.lateral = nn.ModuleList(nn.Conv2d(c, 4 * w, 1) for c in chans[1:4])
        self.top = nn.Conv2d(chans[4], 4 * w, 1)
        self.smooth = nn.ModuleList(_block(4 * w, 4 * w, 1) for _ in range(3))
        self.heatmap = self._head(4 * w, config.num_classes)
        heat_out = self.heatmap[-1]
        assert isinstance(heat_out, nn.Conv2d) and heat_out.bias is not None
        self.size = self._head(4 * w, 2)
        self.offset = self._head(4 * w, 2)
        nn.init.constant_(heat_out.bias, -2.19)  # prior 0.1, as CenterNet
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    @staticmethod
    def _head(cin: int, cout: int) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1), nn.ReLU(inplace=True),
                             nn.Conv2d(cin, cout, 1))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Images (B, 3, H, W) RGB in [0, 1] → heatmap logits, log-size, offset (stride 4)."""
        x = self.stem((images - self.mean) / self.std)
        feats = []
        for layer in self.down:
            x = layer(x)
            feats.append(x)  # strides 4, 8, 16, 32
        y = self.top(feats[3])
        for i in (2, 1, 0):  # up to stride 16, 8, 4
            y = F.interpolate(y, size=feats[i].shape[-2:], mode="nearest")
            y = self.smooth[i](y + self.lateral[i](feats[i]))
        return self.heatmap(y), self.size(y), self.offset(y)


class DetectorWithDecoding(nn.Module):
    """The detector plus peak picking: ``boxes`` (B, K, 4), ``scores`` (B, K), ``labels``."""

    def __init__(self, net: LiteDetector | CenterDetector) -> None:
        super().__init__()
        self.net = net
        c = net.config
        self.k = min(c.max_detections,
                     c.num_classes * (c.input_height // STRIDE) * (c.input_width // STRIDE))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Images (B, 3, H, W) → the K best peaks as boxes in input px, scores and labels."""
        logits, log_size, offset = self.net(images)
        return decode_peaks(logits, log_size, offset, self.k)


def decode_peaks(logits: torch.Tensor, log_size: torch.Tensor, offset: torch.Tensor, k: int
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heads (stride 4) → boxes (B, K, 4) input px, scores (B, K), class indices (B, K).

    A peak is a cell that is the maximum of its 3×3 neighbourhood (CenterNet's NMS); ``k``
    must not exceed the number of cells times classes.
    """
    heat = torch.sigmoid(logits)
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
    b, _, h, w = heat.shape
    scores, index = peaks.reshape(b, -1).topk(k)
    labels = index // (h * w)
    cell = index % (h * w)
    ys, xs = (cell // w).float(), (cell % w).float()
    off = offset.reshape(b, 2, -1).gather(2, cell.unsqueeze(1).expand(b, 2, k))
    size = log_size.reshape(b, 2, -1).gather(2, cell.unsqueeze(1).expand(b, 2, k)).exp()
    cx, cy = (xs + off[:, 0]) * STRIDE, (ys + off[:, 1]) * STRIDE
    boxes = torch.stack([cx - size[:, 0] / 2, cy - size[:, 1] / 2,
                         cx + size[:, 0] / 2, cy + size[:, 1] / 2], -1)
    return boxes, scores, labels


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0,
               beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalized by the number of centres."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p ** alpha * (1 - target) ** beta * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp_min(1.0)


def detector_loss(pred: tuple[torch.Tensor, torch.Tensor, torch.Tensor], heatmap: torch.Tensor,
                  size: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor,
                  size_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """Loss terms: focal on the heatmap, L1 on log-size and offset at the centre cells.

    Args:
        pred: the network's (logits, log-size, offset).
        heatmap: (B, C, h, w) Gaussian targets (1 at the centre cells).
        size: (B, 2, h, w) log width and height, valid where ``mask``.
        offset: (B, 2, h, w) sub-cell centre position, valid where ``mask``.
        mask: (B, 1, h, w) 1 at the centre cells.
        size_weight: weight of the size term.
    """
    logits, log_size, off = pred
    n = mask.sum().clamp_min(1.0)
    l_heat = focal_loss(logits, heatmap)
    l_size = (F.l1_loss(log_size, size, reduction="none") * mask).sum() / n
    l_off = (F.l1_loss(off, offset, reduction="none") * mask).sum() / n
    return {"total": l_heat + size_weight * l_size + l_off, "heatmap": l_heat, "size": l_size,
            "offset": l_off}

"""Light convolution blocks shared by the detector and the ellipse predictor.

Depthwise-separable convolutions (MobileNet, Howard et al. 2017) and inverted residuals
(MobileNetV2, Sandler et al. 2018): a 3×3 depthwise convolution costs ``9·C`` multiply-adds
per pixel against ``9·C²`` for a full one, and ONNX Runtime's CPU kernels run them near the
dense kernels' rate (``make bench-pipeline``, FLOP table), so these nets cost a fraction of
the plain-convolution ones at the same depth.
"""

from __future__ import annotations

from typing import TypeVar

import torch
from torch import Tensor, nn

NetT = TypeVar("NetT", bound=nn.Module)


def in_memory_format(net: NetT, memory_format: torch.memory_format) -> NetT:
    """``net.to(memory_format=...)`` (channels-last for training, contiguous for export).

    The call is torch's own; its type stubs do not declare that overload.
    """
    return net.to(memory_format=memory_format)  # type: ignore[call-overload,no-any-return]


def conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1,
            act: bool = True) -> nn.Sequential:
    """Convolution (no bias) → batch norm → ReLU (unless ``act`` is False)."""
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def separable(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """A 3×3 depthwise convolution then a 1×1 pointwise one, each with BN and ReLU."""
    return nn.Sequential(conv_bn(cin, cin, 3, stride, groups=cin), conv_bn(cin, cout, 1))


class InvertedResidual(nn.Module):
    """MobileNetV2's block: 1×1 expansion, 3×3 depthwise, linear 1×1 projection (+ skip).

    The skip is added when the block keeps the resolution and the channel count.
    """

    def __init__(self, cin: int, cout: int, stride: int, expand: int) -> None:
        super().__init__()
        hidden = cin * expand
        layers: list[nn.Module] = [conv_bn(cin, hidden, 1)] if expand != 1 else []
        layers += [conv_bn(hidden, hidden, 3, stride, groups=hidden),
                   conv_bn(hidden, cout, 1, act=False)]
        self.body = nn.Sequential(*layers)
        self.skip = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        """(B, cin, H, W) → (B, cout, H / stride, W / stride)."""
        y: Tensor = self.body(x)
        return x + y if self.skip else y


def stage(cin: int, cout: int, blocks: int, expand: int) -> nn.Sequential:
    """``blocks`` inverted residuals, the first of stride 2."""
    return nn.Sequential(InvertedResidual(cin, cout, 2, expand),
                         *(InvertedResidual(cout, cout, 1, expand) for _ in range(blocks - 1)))

"""Export of the ellipse predictor and the detector to ONNX, metadata in and beside the model.

Both graphs take 8-bit RGB pixels as the server has them, channels last — ``crops``
(B, S, S, 3) uint8 for the predictor, ``images`` (1, H, W, 3) uint8 for the detector — and do
the conversion to float, the transpose and the normalization inside the graph
(``input_format: "uint8_nhwc"`` in the metadata), where ONNX Runtime fuses them; the numpy
conversion it replaces took longer than the lite detector itself. Models exported before
(``"float_nchw"``: (B, 3, H, W) float in [0, 1]) still load (:mod:`service.inference`).

The predictor returns ``center``, ``axes``, ``bin_scores``, ``corrections`` (dynamic
batch). The metadata — input size and format, bins, object ids, labels, architecture,
training commit and held-out metrics — is stored as ONNX ``metadata_props`` and in a
``model.json`` next to ``model.onnx``.

It uses torch's TorchScript-based exporter (``dynamo=False``): the torch.export-based one
needs the ``onnxscript`` package, which is not in the extra yet; torch warns that the legacy
path is deprecated.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import onnx
import torch
from torch import nn

from training.models.detector import DetectorWithDecoding
from training.models.ellipse_net import EllipseNet

OUTPUTS = ("center", "axes", "bin_scores", "corrections")
INPUT_FORMAT = "uint8_nhwc"


class Uint8Input(nn.Module):
    """A network of (B, 3, H, W) float [0, 1] input behind a (B, H, W, 3) uint8 one."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(B, H, W, 3) uint8 RGB → the wrapped network's outputs."""
        return tuple(self.net(pixels.permute(0, 3, 1, 2).float() * (1.0 / 255)))


def export_ellipse_net(model: EllipseNet, folder: Path, metadata: dict[str, Any]) -> Path:
    """Write ``folder/model.onnx`` and ``folder/model.json``; returns the ONNX path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "model.onnx"
    size = model.config.input_size
    model.eval()
    dummy = torch.randint(0, 256, (2, size, size, 3), dtype=torch.uint8)
    torch.onnx.export(Uint8Input(model).eval(), (dummy,), str(path), input_names=["crops"],
                      output_names=list(OUTPUTS), opset_version=17, dynamo=False,
                      dynamic_axes={"crops": {0: "batch"}, **{k: {0: "batch"} for k in OUTPUTS}})
    meta = {"kind": "ellipse_predictor", "input_size": size, "input_format": INPUT_FORMAT,
            "input": "RGB uint8, channels last",
            "normalization": "mean/std inside the graph", "num_bins": model.config.num_bins,
            "num_objects": model.config.num_objects, "backbone": model.config.backbone,
            **metadata}
    _write(path, folder, meta)
    return path


def _write(path: Path, folder: Path, meta: dict[str, Any]) -> None:
    """Store ``meta`` as ONNX metadata_props (JSON values) and as ``folder/model.json``."""
    proto = onnx.load(str(path))
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(proto, str(path))
    (folder / "model.json").write_text(json.dumps(meta, indent=2) + "\n")


def export_detector(model: DetectorWithDecoding, folder: Path, metadata: dict[str, Any]
                    ) -> Path:
    """Write the detector (with its decoding) as ``folder/model.onnx`` and ``model.json``.

    Input ``images`` (1, H, W, 3) uint8 RGB (conversion and normalization inside the graph);
    outputs ``boxes`` (1, K, 4), ``scores`` (1, K), ``labels`` (1, K): the
    ``boxes_scores_labels`` layout of :mod:`service.inference.detector`.
    """
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "model.onnx"
    config = model.net.config
    model.eval()
    dummy = torch.randint(0, 256, (1, config.input_height, config.input_width, 3),
                          dtype=torch.uint8)
    torch.onnx.export(Uint8Input(model).eval(), (dummy,), str(path), input_names=["images"],
                      output_names=["boxes", "scores", "labels"], opset_version=17,
                      dynamo=False)
    meta = {"kind": "detector", "layout": "boxes_scores_labels",
            "input_size": [config.input_width, config.input_height], "channels": "RGB",
            "input_format": INPUT_FORMAT, "resize": "letterbox", "architecture": config.arch,
            "width": config.width, "max_detections": config.max_detections, **metadata}
    _write(path, folder, meta)
    return path

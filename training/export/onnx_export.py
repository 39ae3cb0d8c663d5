"""Export of the ellipse predictor to ONNX, with its metadata in the model and beside it.

The graph takes ``crops`` (B, 3, S, S) float in [0, 1] (RGB) and returns ``center``, ``axes``,
``bin_scores``, ``corrections`` (dynamic batch). The metadata — input size, normalization,
bins, object ids, labels, training commit — is stored as ONNX ``metadata_props`` and in a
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

from training.models.ellipse_net import EllipseNet

OUTPUTS = ("center", "axes", "bin_scores", "corrections")


def export_ellipse_net(model: EllipseNet, folder: Path, metadata: dict[str, Any]) -> Path:
    """Write ``folder/model.onnx`` and ``folder/model.json``; returns the ONNX path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "model.onnx"
    size = model.config.input_size
    model.eval()
    dummy = torch.rand(2, 3, size, size)
    torch.onnx.export(model, (dummy,), str(path), input_names=["crops"],
                      output_names=list(OUTPUTS), opset_version=17, dynamo=False,
                      dynamic_axes={"crops": {0: "batch"}, **{k: {0: "batch"} for k in OUTPUTS}})
    meta = {"kind": "ellipse_predictor", "input_size": size, "input": "RGB float [0, 1]",
            "normalization": "mean/std inside the graph", "num_bins": model.config.num_bins,
            "num_objects": model.config.num_objects, "backbone": model.config.backbone,
            **metadata}
    proto = onnx.load(str(path))
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(proto, str(path))
    (folder / "model.json").write_text(json.dumps(meta, indent=2) + "\n")
    return path

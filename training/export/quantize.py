"""INT8 models: static quantization of an exported detector or predictor (``reloc export --int8``).

ONNX Runtime's own tool (``onnxruntime.quantization.quantize_static``): weights INT8 per
output channel, activations UINT8 with ranges calibrated on real inputs — frames of a posed
dataset put through the service's own preprocessing (the detector's letterbox, the
predictor's crops of the dataset's boxes), so the ranges are the ones serving will see. The
graph is stored in QDQ form, which the CPU provider runs as integer kernels. Only ``Conv``,
``MatMul`` and ``Gemm`` are quantized, and not the last layer of each head (a layer whose
output no ``Relu`` follows: the detector's heatmap, size and offset, the predictor's
outputs) — quantizing the heatmap's logits moved scores across the detection threshold
(precision 0.993 → 0.884 on the demo's held-out views); the decoding stays float too.

The output folder holds ``model.onnx`` and the input's ``model.json`` with a
``quantization`` entry (the method and the calibration frames), so the service loads it as it
loads the float model.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.inference.detector import Detector
from service.inference.predictor import EllipsePredictor
from service.inference.preprocess import read_image, to_rgb
from service.scene.dataset import PosedImage, load_dataset
from training.runs import held_out_split


def calibration_inputs(model_dir: Path, images: list[PosedImage]) -> Iterator[dict[str, Any]]:
    """The network's feeds for each calibration image (the service's preprocessing)."""
    path = model_dir / "model.onnx"
    kind = json.loads((model_dir / "model.json").read_text()).get("kind")
    detector = Detector(path, threads=1) if kind == "detector" else None
    predictor = None if detector is not None else EllipsePredictor(path, threads=1)
    for im in images:
        bgr = read_image(im.path, cv2.IMREAD_COLOR)
        rgb = to_rgb(bgr)
        if detector is not None:
            x, _ = detector.input_tensor(rgb)
            yield {detector.model.input_names[0]: x}
        elif predictor is not None:
            boxes = np.array([a.bbox for a in im.annotations], float).reshape(-1, 4)
            if len(boxes):
                crops, _ = predictor.crops(rgb, boxes)
                yield {"crops": crops}


class _Reader:
    """``onnxruntime.quantization.CalibrationDataReader``: the feeds, one at a time."""

    def __init__(self, feeds: list[dict[str, Any]]) -> None:
        self._feeds = iter(feeds)

    def get_next(self) -> dict[str, Any] | None:
        return next(self._feeds, None)


QUANTIZED = ("Conv", "MatMul", "Gemm")


def head_outputs(model_path: Path) -> list[str]:
    """Names of the quantizable nodes whose output no ``Relu`` follows (heads' last layers)."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    consumers: dict[str, list[str]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node.op_type)
    return [n.name for n in graph.node if n.op_type in QUANTIZED
            and "Relu" not in consumers.get(n.output[0], [])]


def quantize(model_dir: Path, dataset: Path, output: Path, frames: int = 32,
             val_every: int = 5) -> Path:
    """Write the INT8 version of ``model_dir`` (model.onnx + model.json) to ``output``.

    Args:
        model_dir: an exported model folder (detector or predictor).
        dataset: a posed-image dataset whose images (and, for a predictor, boxes) calibrate
            the activation ranges.
        output: the folder to write.
        frames: how many of its training views calibrate, evenly spread.
        val_every: the views ``reloc eval`` holds out (every ``val_every``-th by name, as
            training held them out) are never used, so the evaluation stays honest.
    """
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    meta = json.loads((model_dir / "model.json").read_text())
    images, _ = held_out_split(load_dataset(dataset), lambda im: im.path, val_every)
    if not images:
        raise ValueError(f"{dataset}: no images to calibrate with")
    picked = [images[int(i)] for i in np.linspace(0, len(images) - 1,
                                                  min(frames, len(images)))]
    feeds = list(calibration_inputs(model_dir, picked))
    if not feeds:
        raise ValueError(f"{dataset}: no calibration input (a predictor needs boxes)")
    output.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(model_dir / "model.onnx"), str(prepared))
        quantize_static(str(prepared), str(output / "model.onnx"), _Reader(feeds),
                        quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=list(QUANTIZED),
                        nodes_to_exclude=head_outputs(prepared),
                        calibrate_method=CalibrationMethod.MinMax)
    meta["quantization"] = {"method": "onnxruntime quantize_static, QDQ, per-channel INT8 "
                                      "weights, UINT8 activations, MinMax calibration; "
                                      "heads' last layers float",
                            "calibration_frames": len(picked),
                            "calibration_held_out_every": val_every,
                            "calibration_dataset": dataset.name,
                            "float_model": (model_dir / "model.onnx").name}
    (output / "model.json").write_text(json.dumps(meta, indent=2) + "\n")
    if (model_dir / "curves.png").exists():  # the training curves go with the model
        shutil.copy(model_dir / "curves.png", output / "curves.png")
    return output / "model.onnx"

"""The ellipse predictor at run time: crops → one ONNX call → ellipses in the image frame.

The ONNX graph (``training/export``) takes ``crops`` — (B, S, S, 3) uint8 RGB for
``input_format: "uint8_nhwc"`` (our exports), or (B, 3, S, S) float RGB in [0, 1] for
``"float_nchw"`` (the default, models exported before) — and returns, per crop and per scene
object, ``center`` and ``axes`` (B, M, 2) as fractions of S, ``bin_scores`` (B, M, n) and
``corrections`` (B, M, n, 2). Its metadata (``model.json`` beside
the file, or the ONNX ``metadata_props``) gives S, the MultiBin layout, the crop margin and
which object each head predicts.

The ellipse predicted in crop pixels is mapped back to the image exactly through the inverse
of the crop homography (:func:`service.geometry.crop.crop_from_image`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.crop import crop_from_image
from service.geometry.ellipse import Ellipse
from service.geometry.multibin import MultiBin
from service.geometry.types import FloatArray
from service.inference.preprocess import warp_crop
from service.inference.runtime import OnnxModel

OUTPUTS = ("center", "axes", "bin_scores", "corrections")


@dataclass(frozen=True)
class PredictorInfo:
    """What the server needs to know about a predictor model.

    Attributes:
        input_size: crop side S (px).
        multibin: the angle bins it was trained with.
        margin: relative margin of the square crop around a box.
        object_ids: the scene object each head predicts, in head order (M,).
        input_format: ``"uint8_nhwc"`` or ``"float_nchw"`` (see the module).
    """

    input_size: int
    multibin: MultiBin
    margin: float
    object_ids: tuple[int, ...]
    input_format: str = "float_nchw"

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> PredictorInfo:
        """Read the metadata written by the exporter (raises KeyError/ValueError if wrong)."""
        if meta.get("kind") != "ellipse_predictor":
            raise ValueError(f"not an ellipse predictor model (kind {meta.get('kind')!r})")
        input_format = str(meta.get("input_format", "float_nchw"))
        if input_format not in ("float_nchw", "uint8_nhwc"):
            raise ValueError(f"unknown input_format {input_format!r}")
        return cls(int(meta["input_size"]), MultiBin(int(meta["num_bins"]),
                                                     float(meta["overlap"])),
                   float(meta["margin"]), tuple(int(i) for i in meta["object_ids"]),
                   input_format)


def decode_ellipses(center: FloatArray, axes: FloatArray, scores: FloatArray,
                    corrections: FloatArray, crop_from_image: FloatArray, size: int,
                    multibin: MultiBin) -> Ellipse:
    """Image-frame ellipses (B,) from one head's outputs and the crop maps.

    Args:
        center: (B, 2) fraction of the crop side ``size``.
        axes: (B, 2) fraction of the crop side.
        scores: (B, n) bin scores.
        corrections: (B, n, 2) cos/sin per bin.
        crop_from_image: (B, 3, 3) the maps the crops were resampled with.
        size: crop side (px).
        multibin: the bin layout.
    """
    angle = multibin.decode(np.asarray(scores, float), np.asarray(corrections, float))
    in_crop = Ellipse(np.asarray(center, float) * size,
                      np.maximum(np.asarray(axes, float) * size, 1e-3), angle)
    return in_crop.transform(np.linalg.inv(np.asarray(crop_from_image, float)), strict=False)


class EllipsePredictor:
    """An ONNX ellipse predictor: one session, shared by every request (thread-safe)."""

    def __init__(self, path: Path, threads: int = 0) -> None:
        self.model = OnnxModel(path, threads)
        self.info = self.model.parse_metadata(PredictorInfo.from_metadata, "predictor")
        missing = set(OUTPUTS) - set(self.model.output_names)
        if missing:
            raise ValueError(f"{path}: predictor lacks outputs {sorted(missing)}")
        self.heads = {oid: i for i, oid in enumerate(self.info.object_ids)}

    def crops(self, image_rgb: np.ndarray, boxes: FloatArray) -> tuple[np.ndarray, FloatArray]:
        """The network input of boxes (B, 4) and the crop maps (B, 3, 3).

        (B, S, S, 3) uint8 for ``uint8_nhwc`` models, else (B, 3, S, S) float32 in [0, 1].
        """
        s = self.info.input_size
        H = crop_from_image(np.asarray(boxes, float).reshape(-1, 4), s, self.info.margin)
        batch = np.empty((len(H), s, s, 3), np.uint8)
        for i, h in enumerate(H):
            warp_crop(image_rgb, h, s, out=batch[i])
        if self.info.input_format == "uint8_nhwc":
            return batch, H
        return np.ascontiguousarray(batch.transpose(0, 3, 1, 2), np.float32) * (1 / 255), H

    def predict_heads(self, image_rgb: np.ndarray, boxes: FloatArray) -> Ellipse:
        """Every head's ellipse for every box (B, M), image px; one network call per frame.

        Args:
            image_rgb: (H, W, 3) uint8.
            boxes: (B, 4) ``[x1, y1, x2, y2]`` px.

        Column ``j`` is the ellipse that object ``info.object_ids[j]`` would project to, if
        the box is that object (the paper's one network per object).
        """
        m = len(self.info.object_ids)
        if len(boxes) == 0:
            return Ellipse(np.zeros((0, m, 2)), np.ones((0, m, 2)), np.zeros((0, m)))
        batch, H = self.crops(image_rgb, boxes)
        center, axes, scores, corr = self.model.run({"crops": batch}, OUTPUTS)
        b = len(H)
        flat = decode_ellipses(center.reshape(b * m, 2), axes.reshape(b * m, 2),
                               scores.reshape(b * m, -1), corr.reshape(b * m, -1, 2),
                               np.repeat(H, m, axis=0), self.info.input_size,
                               self.info.multibin)
        return Ellipse.from_params(flat.as_params().reshape(b, m, 5))

    def predict(self, image_rgb: np.ndarray, boxes: FloatArray, object_ids: list[int]
                ) -> Ellipse:
        """One ellipse per box (B,): the head of each box's object (``object_ids``, (B,)).

        Raises:
            ValueError: an object id the model has no head for.
        """
        unknown = sorted(set(object_ids) - set(self.heads))
        if unknown:
            raise ValueError(f"the predictor has no head for objects {unknown}")
        every = self.predict_heads(image_rgb, boxes)
        if len(boxes) == 0:
            return Ellipse(np.zeros((0, 2)), np.ones((0, 2)), np.zeros(0))
        return every[np.arange(len(boxes)), np.array([self.heads[o] for o in object_ids])]

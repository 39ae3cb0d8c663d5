"""Object detectors at run time: any ONNX detector of a known output layout → boxes per label.

The contract (``model.json`` beside ``model.onnx``, or the same keys as ONNX metadata):

``kind``            ``"detector"``
``layout``          ``"boxes_scores_labels"`` or ``"yolo"`` (below)
``input_size``      ``[W, H]``: the frame is letterboxed into it (aspect kept, centred,
                    padded with grey 114), or stretched when ``resize`` is ``"stretch"``
``labels``          class index → label of the scene map
``channels``        ``"RGB"`` (default) or ``"BGR"``; ``scale`` (default 1/255), ``mean``
                    and ``std`` (per channel, after scaling; default 0 and 1)
``score_threshold`` default 0.3; ``nms_iou`` default 0.5 (used when the layout needs NMS)
``input_format``    ``"float_nchw"`` (default): one float32 tensor (1, 3, H, W), scaled and
                    normalized here; ``"uint8_nhwc"``: the letterboxed pixels as they are,
                    (1, H, W, 3) uint8, converted and normalized inside the graph (our own
                    exports; ``scale``, ``mean`` and ``std`` are then not used)

Layouts:

* ``boxes_scores_labels`` — three outputs ``boxes`` (1, K, 4) or (K, 4) ``[x1, y1, x2, y2]``
  in input px, ``scores`` (1, K) or (K,), ``labels`` (1, K) or (K,) class indices; boxes are
  final (NMS done in the graph). Our own detector (``training/models/detector.py``) and
  torchvision-style exports use it. The outputs are found by name (``outputs`` in the
  metadata maps ``boxes``/``scores``/``labels`` to the graph's names; by default the graph's
  own ``boxes``, ``scores``, ``labels``), else taken in that order.
* ``yolo`` — one output (1, 4 + C, N) (YOLOv8/YOLO11 exports) or (1, N, 4 + C): per
  candidate ``cx, cy, w, h`` in input px, then C class scores; class-wise NMS runs here.

Boxes come back in the frame's pixels (the letterbox undone).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.geometry.types import FloatArray
from service.inference.runtime import OnnxModel

LAYOUTS = ("boxes_scores_labels", "yolo")
INPUT_FORMATS = ("float_nchw", "uint8_nhwc")
PAD_VALUE = 114


@dataclass(frozen=True)
class DetectorInfo:
    """A detector's contract (see the module docstring)."""

    layout: str
    input_size: tuple[int, int]
    labels: tuple[str, ...]
    channels: str = "RGB"
    scale: float = 1 / 255
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    resize: str = "letterbox"
    score_threshold: float = 0.3
    nms_iou: float = 0.5
    outputs: dict[str, str] = field(default_factory=dict)
    input_format: str = "float_nchw"

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> DetectorInfo:
        """Read and check the contract (raises ValueError/KeyError/TypeError when wrong)."""
        if meta.get("kind") != "detector":
            raise ValueError(f"not a detector model (kind {meta.get('kind')!r})")
        layout = str(meta["layout"])
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
        w, h = (int(v) for v in meta["input_size"])
        if w <= 0 or h <= 0:
            raise ValueError("input_size must be positive")
        resize = str(meta.get("resize", "letterbox"))
        channels = str(meta.get("channels", "RGB"))
        if resize not in ("letterbox", "stretch") or channels not in ("RGB", "BGR"):
            raise ValueError("resize must be letterbox|stretch and channels RGB|BGR")
        mean = tuple(float(v) for v in meta.get("mean", (0.0, 0.0, 0.0)))
        std = tuple(float(v) for v in meta.get("std", (1.0, 1.0, 1.0)))
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError("mean and std need 3 values, std > 0")
        outputs = {str(k): str(v) for k, v in dict(meta.get("outputs", {})).items()}
        input_format = str(meta.get("input_format", "float_nchw"))
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"unknown input_format {input_format!r} "
                             f"(known: {', '.join(INPUT_FORMATS)})")
        return cls(layout, (w, h), tuple(str(v) for v in meta["labels"]), channels,
                   float(meta.get("scale", 1 / 255)), (mean[0], mean[1], mean[2]),
                   (std[0], std[1], std[2]), resize,
                   float(meta.get("score_threshold", 0.3)), float(meta.get("nms_iou", 0.5)),
                   outputs, input_format)


@dataclass(frozen=True)
class Detections:
    """Boxes (N, 4) ``[x1, y1, x2, y2]`` frame px, scores (N,), labels (N,) as strings."""

    boxes: FloatArray
    scores: FloatArray
    labels: tuple[str, ...]


def letterbox_matrix(width: int, height: int, input_size: tuple[int, int],
                     stretch: bool = False) -> FloatArray:
    """The (3, 3) map from frame px to network-input px (scale, then centring pad).

    The frame is resized to whole pixels (``round(s·width) × round(s·height)``) and padded by
    whole pixels, so that :func:`letterbox` can resize it with area averaging. Pixel centres
    sit at integers in both images: ``x_in = s_x (x + 0.5) - 0.5 + pad_x`` with ``s_x`` the
    resized width over the frame's.
    """
    W, H = input_size
    sx, sy = W / width, H / height
    if not stretch:
        sx = sy = min(sx, sy)
    nw, nh = max(1, min(W, round(sx * width))), max(1, min(H, round(sy * height)))
    sx, sy = nw / width, nh / height
    px, py = (W - nw) // 2, (H - nh) // 2
    return np.array([[sx, 0.0, 0.5 * sx - 0.5 + px], [0.0, sy, 0.5 * sy - 0.5 + py],
                     [0.0, 0.0, 1.0]])


def letterbox(image: np.ndarray, A: FloatArray, input_size: tuple[int, int]) -> np.ndarray:
    """Resample an (H, W, 3) uint8 frame through the map ``A`` into the network input size.

    A map of :func:`letterbox_matrix` is a resize (area averaging when it shrinks, so a
    large photo does not alias) and a grey pad; any other affine map is resampled
    bilinearly, grey outside the frame.
    """
    W, H = input_size
    h, w = image.shape[:2]
    nw, nh = A[0, 0] * w, A[1, 1] * h
    px, py = A[0, 2] - 0.5 * A[0, 0] + 0.5, A[1, 2] - 0.5 * A[1, 1] + 0.5
    whole = np.allclose([nw, nh, px, py], np.round([nw, nh, px, py]), atol=1e-6)
    if whole and A[0, 1] == 0 and A[1, 0] == 0 and nw >= 1 and nh >= 1:
        nw, nh, px, py = (round(float(v)) for v in (nw, nh, px, py))
        if px >= 0 and py >= 0 and px + nw <= W and py + nh <= H:
            shrink = nw < w or nh < h
            resized = cv2.resize(image, (nw, nh),
                                 interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            if (nw, nh) == (W, H):
                return np.asarray(resized)
            out = np.full((H, W, *image.shape[2:]), PAD_VALUE, np.uint8)
            out[py : py + nh, px : px + nw] = resized
            return out
    return np.asarray(cv2.warpAffine(image, np.asarray(A[:2], np.float64), input_size,
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=(PAD_VALUE, PAD_VALUE, PAD_VALUE)))


def map_boxes(boxes: FloatArray, A: FloatArray) -> FloatArray:
    """Boxes (N, 4) through an axis-aligned (3, 3) scale-and-shift map (no rotation)."""
    b = np.asarray(boxes, float).reshape(-1, 4)
    s = np.array([A[0, 0], A[1, 1], A[0, 0], A[1, 1]])
    t = np.array([A[0, 2], A[1, 2], A[0, 2], A[1, 2]])
    out = b * s + t
    return np.concatenate([np.minimum(out[:, :2], out[:, 2:]),
                           np.maximum(out[:, :2], out[:, 2:])], 1)


class Detector:
    """An ONNX detector of a known layout: one session, shared by every request."""

    def __init__(self, path: Path, threads: int = 0) -> None:
        self.model = OnnxModel(path, threads)
        self.info = self.model.parse_metadata(DetectorInfo.from_metadata, "detector")
        if len(self.model.input_names) != 1:
            raise ValueError(f"{path}: a detector takes one input, this one takes "
                             f"{len(self.model.input_names)}")
        want = 3 if self.info.layout == "boxes_scores_labels" else 1
        if len(self.model.output_names) < want:
            raise ValueError(f"{path}: layout {self.info.layout} needs {want} outputs")
        self.output_order = self._output_order(path)

    def _output_order(self, path: Path) -> tuple[str, ...]:
        """The graph's output names for boxes, scores, labels (or the one YOLO output)."""
        names = self.model.output_names
        if self.info.layout == "yolo":
            return (self.info.outputs.get("output", names[0]),)
        roles = ("boxes", "scores", "labels")
        if self.info.outputs:
            chosen = tuple(self.info.outputs.get(r, "") for r in roles)
        elif set(roles) <= set(names):
            chosen = roles
        else:
            chosen = tuple(names[:3])
        missing = [c for c in chosen if c not in names]
        if missing:
            raise ValueError(f"{path}: no output named {missing} (outputs: {names})")
        return chosen

    def input_tensor(self, image_rgb: np.ndarray) -> tuple[np.ndarray, FloatArray]:
        """The network input of an RGB frame and the frame → input map.

        (1, H, W, 3) uint8 for ``uint8_nhwc`` models, else (1, 3, H, W) float32 scaled and
        normalized as the metadata says.
        """
        info = self.info
        A = letterbox_matrix(image_rgb.shape[1], image_rgb.shape[0], info.input_size,
                             info.resize == "stretch")
        pixels = letterbox(image_rgb, A, info.input_size)
        if info.channels == "BGR":
            pixels = pixels[:, :, ::-1]
        if info.input_format == "uint8_nhwc":
            return np.ascontiguousarray(pixels[None]), A
        x = cv2.dnn.blobFromImage(np.ascontiguousarray(pixels), info.scale)  # (1, 3, H, W)
        mean, std = np.array(info.mean, np.float32), np.array(info.std, np.float32)
        if mean.any() or (std != 1).any():
            x = (x - mean[None, :, None, None]) / std[None, :, None, None]
        return np.ascontiguousarray(x, np.float32), A

    def detect(self, image_rgb: np.ndarray) -> Detections:
        """Detections of one RGB frame (H, W, 3) uint8, in frame pixels, best first."""
        x, A = self.input_tensor(image_rgb)
        outputs = self.model.run({self.model.input_names[0]: x}, self.output_order)
        if self.info.layout == "boxes_scores_labels":
            boxes, scores, classes = decode_boxes_scores_labels(outputs)
        else:
            boxes, scores, classes = decode_yolo(outputs[0], len(self.info.labels),
                                                 self.info.score_threshold, self.info.nms_iou)
        keep = (scores >= self.info.score_threshold) & (classes >= 0) & (
            classes < len(self.info.labels)) & np.all(np.isfinite(boxes), 1)
        boxes, scores, classes = boxes[keep], scores[keep], classes[keep]
        order = np.argsort(-scores, kind="stable")
        frame = map_boxes(boxes[order], np.asarray(np.linalg.inv(A), float))
        return Detections(frame, scores[order].astype(float),
                          tuple(self.info.labels[int(c)] for c in classes[order]))


def decode_boxes_scores_labels(outputs: list[np.ndarray]
                               ) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Final boxes (K, 4), scores (K,), class indices (K,) of a batch of one."""
    boxes, scores, labels = (np.asarray(o) for o in outputs)
    boxes = boxes.reshape(-1, 4).astype(float)
    scores, labels = scores.reshape(-1).astype(float), labels.reshape(-1).astype(np.int64)
    if not len(boxes) == len(scores) == len(labels):
        raise ValueError("detector outputs disagree on the number of boxes")
    return boxes, scores, labels


def decode_yolo(output: np.ndarray, num_classes: int, score_threshold: float, nms_iou: float
                ) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """YOLO candidates (1, 4 + C, N) or (1, N, 4 + C) → class-wise NMS'd boxes, scores, classes."""
    if output.ndim < 2:
        raise ValueError(f"yolo output of shape {output.shape}: need (1, 4 + C, N)")
    a = np.asarray(output, float).reshape(output.shape[-2], output.shape[-1])
    if a.shape[0] == 4 + num_classes and a.shape[1] != 4 + num_classes:
        a = a.T
    if a.shape[1] != 4 + num_classes:
        raise ValueError(f"yolo output {output.shape} does not carry {num_classes} classes")
    cls = np.argmax(a[:, 4:], 1)
    score = a[np.arange(len(a)), 4 + cls]
    keep = score >= score_threshold
    a, cls, score = a[keep], cls[keep], score[keep]
    xywh = np.stack([a[:, 0] - a[:, 2] / 2, a[:, 1] - a[:, 3] / 2, a[:, 2], a[:, 3]], 1)
    if len(a) == 0:
        return np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64)
    kept = np.asarray(cv2.dnn.NMSBoxesBatched(xywh.tolist(), score.tolist(), cls.tolist(),
                                              score_threshold, nms_iou), np.int64).reshape(-1)
    boxes = np.concatenate([xywh[kept, :2], xywh[kept, :2] + xywh[kept, 2:]], 1)
    return boxes, score[kept], cls[kept]

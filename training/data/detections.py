"""Detector training examples from an annotated dataset (``reloc map annotate`` output).

The boxes are those of the projected ellipses (the paper's step vi), the same boxes the
ellipse predictor is trained around. An example is the frame letterboxed into the network
input (:func:`service.inference.detector.letterbox_matrix`, shared with the server) after a
random scale, shift and horizontal flip — axis-aligned maps, so boxes follow exactly — plus
the colour and blur jitter of the predictor, and CenterNet targets at stride 4.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.inference.detector import letterbox, letterbox_matrix, map_boxes
from service.scene.dataset import load_dataset
from training.data.augment import AugmentOptions, photometric
from training.data.crops import ImageCache
from training.models.detector import STRIDE


@dataclass(frozen=True)
class DetectionSample:
    """One frame: boxes (N, 4) frame px and class indices (N,)."""

    image: Path
    boxes: np.ndarray
    classes: np.ndarray


@dataclass(frozen=True)
class DetectionTargets:
    """An input image (H, W, 3) uint8 RGB, its boxes in input px and the stride-4 targets."""

    image: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    heatmap: np.ndarray  # (C, h, w)
    size: np.ndarray     # (2, h, w) log width, log height
    offset: np.ndarray   # (2, h, w)
    mask: np.ndarray     # (1, h, w)


def detection_samples(dataset: Path, labels: list[str], category_to_label: dict[int, str],
                      min_visible: float = 0.3) -> list[DetectionSample]:
    """Every frame with the boxes of its annotations that are visible enough."""
    index = {label: i for i, label in enumerate(labels)}
    out = []
    for im in load_dataset(dataset):
        boxes, classes = [], []
        for a in im.annotations:
            label = category_to_label.get(a.category_id)
            if label not in index:
                continue
            if float(a.extra.get("visible_fraction", 1.0)) < min_visible:
                continue
            boxes.append(a.bbox)
            classes.append(index[label])
        out.append(DetectionSample(im.path, np.array(boxes, float).reshape(-1, 4),
                                   np.array(classes, np.int64)))
    return out


def random_affine(rng: np.random.Generator, size: tuple[int, int], max_scale: float = 0.25,
                  max_shift: float = 0.1) -> np.ndarray:
    """A random zoom about the centre, shift and horizontal flip (3, 3) in input px."""
    W, H = size
    s = rng.uniform(1 - max_scale, 1 + max_scale)
    flip = -1.0 if rng.random() < 0.5 else 1.0
    dx, dy = rng.uniform(-max_shift, max_shift, 2) * (W, H)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    return np.array([[s * flip, 0, cx - s * flip * cx + dx], [0, s, cy - s * cy + dy],
                     [0, 0, 1.0]])


def make_example(sample: DetectionSample, size: tuple[int, int], num_classes: int,
                 rng: np.random.Generator | None, images: ImageCache,
                 augment: AugmentOptions | None = None) -> DetectionTargets:
    """The (augmented) input and targets of a frame."""
    bgr = images(sample.image)
    A = letterbox_matrix(bgr.shape[1], bgr.shape[0], size)
    if rng is not None:
        A = random_affine(rng, size) @ A
    image = letterbox(np.ascontiguousarray(bgr[:, :, ::-1]), A, size)
    if rng is not None and augment is not None:
        image = photometric(rng, image, augment)
    boxes = map_boxes(sample.boxes, A)
    return centernet_targets(image, boxes, sample.classes, size, num_classes)


def centernet_targets(image: np.ndarray, boxes: np.ndarray, classes: np.ndarray,
                      size: tuple[int, int], num_classes: int) -> DetectionTargets:
    """Stride-4 targets of boxes (N, 4) in input px.

    Gaussians of σ = box size / 24 at the centre cells (elliptical, as in TTFNet), and the
    log sizes and sub-cell offsets at those cells.
    """
    W, H = size
    w, h = W // STRIDE, H // STRIDE
    heat = np.zeros((num_classes, h, w), np.float32)
    wh = np.zeros((2, h, w), np.float32)
    off = np.zeros((2, h, w), np.float32)
    mask = np.zeros((1, h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    for box, c in zip(boxes, classes, strict=True):
        bw, bh = box[2] - box[0], box[3] - box[1]
        centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]) / STRIDE
        ix, iy = int(np.floor(centre[0])), int(np.floor(centre[1]))
        if not (0 <= ix < w and 0 <= iy < h) or bw < 2 or bh < 2:
            continue
        sx, sy = max(bw / STRIDE / 6, 0.5), max(bh / STRIDE / 6, 0.5)
        g = np.exp(-((xs - ix) ** 2 / (2 * sx**2) + (ys - iy) ** 2 / (2 * sy**2)))
        heat[c] = np.maximum(heat[c], g.astype(np.float32))
        wh[:, iy, ix] = np.log([bw, bh])
        off[:, iy, ix] = centre - (ix, iy)
        mask[0, iy, ix] = 1
    return DetectionTargets(image, boxes, classes, heat, wh, off, mask)

"""Detector training examples from an annotated dataset (``reloc map annotate`` output).

The boxes are those of the projected ellipses (the paper's step vi), the same boxes the
ellipse predictor is trained around. An example is the frame letterboxed into the network
input (:func:`service.inference.detector.letterbox_matrix`, shared with the server) after a
random zoom about one of its objects (0.4–2.5× by default), a shift across the border and a
horizontal flip — axis-aligned maps, so boxes follow exactly — over a random background,
plus the colour, blur, noise and JPEG changes of :func:`training.data.augment.photometric`,
and CenterNet targets at stride 4.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import cv2

from service.geometry.types import FloatArray
from service.inference.detector import letterbox, letterbox_matrix, map_boxes
from service.scene.dataset import PosedImage, load_dataset
from training.data.augment import AugmentOptions, photometric, random_background, random_zoom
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


def detection_samples(dataset: Path | list[PosedImage], labels: list[str],
                      category_to_label: dict[int, str], min_visible: float = 0.3
                      ) -> list[DetectionSample]:
    """Every frame with the boxes of its annotations that are visible enough.

    ``dataset``: an annotated dataset's path, or its images already loaded.
    """
    index = {label: i for i, label in enumerate(labels)}
    out = []
    for im in load_dataset(dataset) if isinstance(dataset, Path) else dataset:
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


def balanced_pool(samples: list[DetectionSample], num_classes: int) -> np.ndarray:
    """Sample indices (M,) with each frame repeated for the rarest label it shows.

    Repeat-factor sampling (Gupta et al., LVIS, 2019): a label in a share ``f`` of the
    frames repeats its frames ``round(sqrt(f_max / f))`` times, ``f_max`` the share of the
    most common label, a frame taking its rarest label's factor (frames without an object
    once). An object a capture saw in 16 times fewer frames than the most common one (the
    room's can: 8 of 250 near frames) is then drawn 4 times as often — each draw with its own
    zoom, background and colours — instead of being nearly absent from the training.
    """
    shows = np.zeros((len(samples), num_classes), bool)
    for i, s in enumerate(samples):
        shows[i, s.classes] = True
    share = shows.mean(axis=0)
    if not share.any():
        return np.arange(len(samples))
    factor = np.where(share > 0, np.round(np.sqrt(share.max() / np.maximum(share, 1e-12))), 1)
    repeats = np.where(shows, factor, 1.0).max(axis=1, initial=1.0).astype(int)
    return np.repeat(np.arange(len(samples)), repeats)


def make_example(sample: DetectionSample, size: tuple[int, int], num_classes: int,
                 rng: np.random.Generator | None, images: ImageCache,
                 augment: AugmentOptions | None = None) -> DetectionTargets:
    """The input and targets of a frame: augmented when ``rng`` and ``augment`` are given."""
    rgb = np.ascontiguousarray(images(sample.image)[:, :, ::-1])
    A = letterbox_matrix(rgb.shape[1], rgb.shape[0], size)
    if rng is None or augment is None:
        return centernet_targets(letterbox(rgb, A, size), map_boxes(sample.boxes, A),
                                 sample.classes, size, num_classes)
    image, boxes = _zoomed(rgb, sample.boxes, A, size, rng, augment,
                           lambda: random_background(rng, size))
    return centernet_targets(photometric(rng, image, augment), boxes, sample.classes, size,
                             num_classes)


def _zoomed(rgb: np.ndarray, boxes: FloatArray, A: FloatArray, size: tuple[int, int],
            rng: np.random.Generator, augment: AugmentOptions,
            background: Callable[[], np.ndarray]) -> tuple[np.ndarray, FloatArray]:
    """A frame (H, W, 3) letterboxed by ``A`` into ``size``, then zoomed about one of its
    objects (:func:`random_zoom`) onto ``background()`` (drawn after the zoom); its boxes
    (N, 4) frame px as they land there."""
    placed = map_boxes(boxes, A)
    A = random_zoom(rng, size, (placed[:, :2] + placed[:, 2:]) / 2, augment) @ A
    return warp_onto(rgb, A, background()), map_boxes(boxes, A)


def make_mosaic(samples: list[DetectionSample], size: tuple[int, int], num_classes: int,
                rng: np.random.Generator, images: ImageCache, augment: AugmentOptions
                ) -> DetectionTargets:
    """Four frames in the four cells of a random 2×2 split of the input (YOLOv4's mosaic).

    The split point falls in the middle half of the input; each frame is letterboxed into
    its cell and zoomed about one of its objects there (:func:`random_zoom` over the cell),
    so its objects come out at a cell's scale: 0.25-0.75 of a whole-input frame's, the sizes
    of objects seen from farther away, among real neighbours rather than a blank border.
    A cell keeps the objects whose box centre it holds; the rest of a cell is the random
    background. Then the photometric changes, over the whole input.

    ``samples``: 4 frames (the first is the one the epoch drew).
    """
    W, H = size
    cx, cy = int(rng.uniform(0.25, 0.75) * W), int(rng.uniform(0.25, 0.75) * H)
    canvas = random_background(rng, size)
    cells = ((0, 0, cx, cy), (cx, 0, W, cy), (0, cy, cx, H), (cx, cy, W, H))
    all_boxes, all_classes = [], []
    for sample, (x0, y0, x1, y1) in zip(samples, cells, strict=True):
        cell = (x1 - x0, y1 - y0)
        rgb = np.ascontiguousarray(images(sample.image)[:, :, ::-1])
        canvas[y0:y1, x0:x1], boxes = _zoomed(
            rgb, sample.boxes, letterbox_matrix(rgb.shape[1], rgb.shape[0], cell), cell, rng,
            augment, lambda: np.ascontiguousarray(canvas[y0:y1, x0:x1]))
        centres = (boxes[:, :2] + boxes[:, 2:]) / 2
        inside = np.all((centres >= 0) & (centres < cell), axis=1)
        all_boxes.append(boxes[inside] + (x0, y0, x0, y0))
        all_classes.append(sample.classes[inside])
    image = photometric(rng, canvas, augment)
    return centernet_targets(image, np.concatenate(all_boxes).reshape(-1, 4),
                             np.concatenate(all_classes).astype(np.int64), size, num_classes)


def warp_onto(image: np.ndarray, A: FloatArray, background: np.ndarray) -> np.ndarray:
    """``image`` (h, w, 3) resampled through the axis-aligned map ``A`` onto ``background``.

    A shrinking map first resizes with area averaging (as a camera farther away would see
    the scene, without aliasing), then places the result bilinearly; pixels the frame does
    not cover keep the background.
    """
    k = min(abs(A[0, 0]), abs(A[1, 1]))
    if k < 1:
        h, w = image.shape[:2]
        nw, nh = max(1, round(w * k)), max(1, round(h * k))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        fx, fy = nw / w, nh / h  # frame px from resized px: x = (x' + 0.5) / f - 0.5
        A = A @ np.array([[1 / fx, 0, 0.5 / fx - 0.5], [0, 1 / fy, 0.5 / fy - 0.5],
                          [0, 0, 1.0]])
    H, W = background.shape[:2]
    return np.asarray(cv2.warpAffine(image, np.asarray(A[:2], np.float64), (W, H),
                                     dst=background, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_TRANSPARENT))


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

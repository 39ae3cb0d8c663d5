"""Predictor training samples from an annotated dataset (``reloc map annotate`` output).

Each sample is one object in one image: its ground-truth ellipse (the reprojection of the
map's ellipsoid — never a fit to pixels) and the box a detector would give (the box of that
ellipse, the paper's step vi). The crop is the paper's square around the box, completed with
image content; augmentation composes a random homography with the crop map and the target
follows exactly. Targets: centre and axes as fractions of the crop size, MultiBin angle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.geometry.crop import crop_from_image
from service.geometry.ellipse import Ellipse
from service.geometry.multibin import MultiBin
from service.inference.preprocess import read_image, warp_crop
from service.scene.dataset import PosedImage, load_dataset
from training.data.augment import (
    AugmentOptions,
    lower_resolution,
    photometric,
    random_homography,
)


@dataclass(frozen=True, eq=False)
class Sample:
    """One object in one image: its ellipse, and the box its crop is taken around.

    ``box`` (4,) ``[x1, y1, x2, y2]`` px, or None for the ellipse's own box (the paper's
    step vi).
    """

    image: Path
    ellipse: Ellipse
    object_index: int
    box: np.ndarray | None = None

    def crop_box(self) -> np.ndarray:
        """The box (4,) the sample's crop is taken around."""
        return self.ellipse.box() if self.box is None else self.box


@dataclass(frozen=True)
class CropTargets:
    """A crop (S, S, 3) uint8 RGB and its targets."""

    crop: np.ndarray
    center: np.ndarray  # (2,) fraction of S
    axes: np.ndarray    # (2,) fraction of S
    angle: float        # canonical radians
    covering: np.ndarray  # (n,) bool
    corrections: np.ndarray  # (n, 2)
    bin: int
    object_index: int
    crop_from_image: np.ndarray  # (3, 3) image px -> crop px (augmentation included)


def samples(dataset: Path | list[PosedImage], object_ids: list[int], min_visible: float = 0.6,
            crop_boxes: str = "ellipse") -> list[Sample]:
    """Every annotation with an ellipse, enough of it in the image, of a known object.

    ``dataset``: an annotated dataset's path, or its images already loaded.
    ``crop_boxes``: ``ellipse`` (crops around the box of the annotated ellipse) or
    ``annotation`` (around the annotation's own ``bbox``: a mask's box, a person's, a
    detector's, so that the predictor learns from crops defined as its test boxes are).
    """
    if crop_boxes not in ("ellipse", "annotation"):
        raise ValueError(f"crop_boxes: 'ellipse' or 'annotation', not {crop_boxes!r}")
    index = {oid: i for i, oid in enumerate(object_ids)}
    out = []
    for im in load_dataset(dataset) if isinstance(dataset, Path) else dataset:
        for a in im.annotations:
            if a.ellipse is None or a.object_id not in index:
                continue
            if float(a.extra.get("visible_fraction", 1.0)) < min_visible:
                continue
            box = np.array(a.bbox, float) if crop_boxes == "annotation" else None
            out.append(Sample(im.path, a.ellipse, index[a.object_id], box))
    return out


class ImageCache:
    """Decoded images by path, kept in memory (a training set of a few hundred frames fits)."""

    def __init__(self, max_images: int = 2000) -> None:
        self.max_images = max_images
        self._images: dict[Path, np.ndarray] = {}

    def __call__(self, path: Path) -> np.ndarray:
        """The BGR image at ``path`` (H, W, 3) uint8."""
        image = self._images.get(path)
        if image is None:
            image = read_image(path, cv2.IMREAD_COLOR)
            if len(self._images) >= self.max_images:
                self._images.pop(next(iter(self._images)))
            self._images[path] = image
        return image


_UNCACHED = ImageCache(max_images=1)


def jitter_box(box: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """A detector-like box: each side moved by N(0, sigma × the box's width or height)."""
    w, h = box[2] - box[0], box[3] - box[1]
    noise = rng.normal(0.0, sigma, 4) * np.array([w, h, w, h])
    out: np.ndarray = box + noise
    if out[2] - out[0] < 2 or out[3] - out[1] < 2:
        return box
    return out


def make_crop(sample: Sample, size: int, multibin: MultiBin, rng: np.random.Generator | None,
              augment: AugmentOptions | None = None, margin: float = 0.1,
              box: np.ndarray | None = None, images: ImageCache = _UNCACHED
              ) -> CropTargets | None:
    """The (augmented) crop and targets of a sample; None if augmentation broke the ellipse.

    ``box`` is the detection the crop is taken around (default: the sample's,
    :meth:`Sample.crop_box`).
    """
    image = images(sample.image)
    H = crop_from_image(sample.crop_box() if box is None else box, size, margin)
    if rng is not None and augment is not None:
        H = random_homography(rng, size, augment) @ H
    target = sample.ellipse.transform(H, strict=False)
    if not target.valid:
        return None
    crop = warp_crop(image, H, size)[:, :, ::-1]  # RGB
    if rng is not None and augment is not None:
        crop = photometric(rng, lower_resolution(rng, crop, augment), augment)
    covering, corr, best = multibin.encode(np.asarray(target.angle))
    return CropTargets(np.ascontiguousarray(crop), target.center / size, target.axes / size,
                       float(target.angle), covering, corr, int(best), sample.object_index,
                       np.asarray(H))

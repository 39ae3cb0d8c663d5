"""Augmented crops: the target ellipse follows the pixels exactly."""

from __future__ import annotations

import cv2
import numpy as np

from service.geometry.crop import crop_from_image
from service.geometry.ellipse import Ellipse
from service.inference.preprocess import warp_crop
from training.data.augment import AugmentOptions, photometric, random_homography


def filled(shape: tuple[int, int], e: Ellipse) -> np.ndarray:
    """A uint8 mask of the ellipse's interior (pixel centres inside)."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    r = e.normalized_radius(np.stack([u.ravel(), v.ravel()], 1)).reshape(shape)
    return (r < 1).astype(np.uint8) * 255


def test_warped_mask_matches_the_transformed_ellipse(rng: np.random.Generator) -> None:
    image_e = Ellipse([300.0, 200.0], [70.0, 35.0], 0.6)
    image = cv2.merge([filled((480, 640), image_e)] * 3)
    box = image_e.box()
    options = AugmentOptions(p=1.0)
    for _ in range(10):
        G = random_homography(rng, 96, options)
        H = G @ crop_from_image(box, 96, margin=0.1)
        crop = warp_crop(image, H, 96)[..., 0] > 127
        target = filled((96, 96), image_e.transform(H)) > 127
        iou = np.sum(crop & target) / np.sum(crop | target)
        assert iou > 0.97  # bilinear resampling blurs the edge by about a pixel


def test_augmentations_change_the_crop_but_keep_its_type(rng: np.random.Generator) -> None:
    crop = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    out = photometric(rng, crop, AugmentOptions(p=1.0))
    assert out.dtype == np.uint8 and out.shape == crop.shape and not np.array_equal(out, crop)
    assert np.array_equal(photometric(rng, crop, AugmentOptions(p=0.0)), crop)
    np.testing.assert_array_equal(random_homography(rng, 64, AugmentOptions(p=0.0)), np.eye(3))

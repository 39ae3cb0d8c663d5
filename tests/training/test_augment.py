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
    assert np.array_equal(photometric(rng, crop, AugmentOptions(p=0.0, p_degrade=0.0)), crop)
    np.testing.assert_array_equal(random_homography(rng, 64, AugmentOptions(p=0.0)), np.eye(3))


def test_zoomed_frames_keep_their_boxes_exact(rng: np.random.Generator) -> None:
    from service.inference.detector import map_boxes
    from training.data.augment import random_background, random_zoom
    from training.data.detections import warp_onto

    frame = np.zeros((480, 640, 3), np.uint8)
    box = np.array([[200.0, 150.0, 300.0, 230.0]])  # pixel centres 200..299, 150..229
    frame[150:230, 200:300] = 255
    options = AugmentOptions()
    zooms = []
    for _ in range(30):
        A = random_zoom(rng, (320, 240), (box[:, :2] + box[:, 2:]) / 2, options)
        A = A @ np.diag([0.5, 0.5, 1.0])  # after the letterbox's halving
        zooms.append(abs(A[0, 0]) / 0.5)
        out = warp_onto(frame, A, np.zeros((240, 320, 3), np.uint8))
        want = map_boxes(box - [0.5, 0.5, 0.5, 0.5], A)[0] + [0.5, 0.5, 0.5, 0.5]
        ys, xs = np.nonzero(out[..., 0] > 127)
        if len(xs) == 0 or want[0] < 1 or want[1] < 1 or want[2] > 318 or want[3] > 238:
            continue  # pushed across the border
        np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], want,
                                   atol=1.5)
    assert min(zooms) >= 0.4 - 1e-9 and max(zooms) <= 2.5 + 1e-9
    assert min(zooms) < 0.6 and max(zooms) > 1.6  # the whole range is drawn
    background = random_background(rng, (320, 240))
    assert background.shape == (240, 320, 3) and background.dtype == np.uint8


def test_phone_like_degradations_change_pixels_not_shapes(rng: np.random.Generator) -> None:
    from training.data.augment import jpeg_roundtrip, lower_resolution

    crop = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
    low = lower_resolution(rng, crop, AugmentOptions(p_degrade=1.0, max_downscale=3.0))
    assert low.shape == crop.shape and not np.array_equal(low, crop)
    assert np.array_equal(lower_resolution(rng, crop, AugmentOptions(max_downscale=1.0)), crop)
    jpeg = jpeg_roundtrip(crop, 40)
    assert jpeg.shape == crop.shape and jpeg.dtype == np.uint8

"""Online augmentation of predictor crops, with the target ellipse transformed exactly.

The paper's five augmentations (§5.2): colour jitter, Gaussian blur of random size, random
shift (noisy boxes), in-plane rotation and perspective deformation. The geometric ones are one
homography ``G`` in crop pixels, composed with the crop map before resampling — so the crop
is completed with real image content rather than black — and the target ellipse follows as
``E.transform(G @ crop_from_image)``: it is never re-estimated from pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.geometry.types import FloatArray


@dataclass(frozen=True)
class AugmentOptions:
    """Ranges of the augmentations (each applied with probability ``p``).

    Attributes:
        shift: max translation as a fraction of the crop size.
        rotation_deg: max in-plane rotation.
        perspective: max corner displacement as a fraction of the crop size.
        brightness, contrast, saturation: max relative change.
        max_blur_sigma: max Gaussian blur sigma (px of the crop).
        p: probability of each augmentation.
    """

    shift: float = 0.08
    rotation_deg: float = 30.0
    perspective: float = 0.04
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    max_blur_sigma: float = 1.5
    p: float = 0.5


def random_homography(rng: np.random.Generator, size: int, options: AugmentOptions
                      ) -> FloatArray:
    """A random shift ∘ rotation ∘ perspective (3, 3) in crop pixels, about the crop centre."""
    c = (size - 1) / 2
    G = np.eye(3)
    if rng.random() < options.p:  # perspective: jitter the four corners
        src = np.array([[0, 0], [size - 1, 0], [size - 1, size - 1], [0, size - 1]],
                       np.float32)
        dst = src + rng.uniform(-1, 1, (4, 2)).astype(np.float32) * options.perspective * size
        G = cv2.getPerspectiveTransform(src, dst) @ G
    if rng.random() < options.p:
        a = np.radians(rng.uniform(-options.rotation_deg, options.rotation_deg))
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1]])
        T = np.array([[1.0, 0, c], [0, 1, c], [0, 0, 1]])
        G = T @ R @ np.linalg.inv(T) @ G
    if rng.random() < options.p:
        dx, dy = rng.uniform(-options.shift, options.shift, 2) * size
        G = np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]]) @ G
    return np.asarray(G)


def photometric(rng: np.random.Generator, crop: np.ndarray, options: AugmentOptions
                ) -> np.ndarray:
    """Colour jitter (brightness, contrast, saturation) and a random Gaussian blur (uint8)."""
    img = crop.astype(np.float32)
    if rng.random() < options.p:
        img *= 1 + rng.uniform(-options.brightness, options.brightness)
    if rng.random() < options.p:
        mean = img.mean()
        img = (img - mean) * (1 + rng.uniform(-options.contrast, options.contrast)) + mean
    if rng.random() < options.p and img.ndim == 3:
        grey = img.mean(-1, keepdims=True)
        img = grey + (img - grey) * (1 + rng.uniform(-options.saturation, options.saturation))
    if rng.random() < options.p:
        sigma = rng.uniform(0.3, options.max_blur_sigma)
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.asarray(np.clip(img, 0, 255).astype(np.uint8))

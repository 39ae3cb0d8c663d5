"""Online augmentation of training examples, geometric targets transformed exactly.

Predictor crops get the paper's five augmentations (§5.2) — colour jitter, Gaussian blur of
random size, random shift (noisy boxes), in-plane rotation and perspective deformation — plus
a box-size jitter and what a phone adds to a far object: a lower resolution, sensor noise and
JPEG compression. The geometric ones are one homography ``G`` in crop pixels, composed with
the crop map before resampling — so the crop is completed with real image content rather
than black — and the target ellipse follows as ``E.transform(G @ crop_from_image)``: it is
never re-estimated from pixels.

Detector frames get a random zoom about one of their objects over ``zoom`` (0.4–2.5× by
default: an object seen from 2.5 times farther or closer than in the capture), a shift that
may push objects across the border, a horizontal flip, a random background where the zoomed-
out frame leaves the input uncovered, and the same photometric changes
(:func:`random_zoom`, :func:`random_background`, :func:`photometric`).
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
        scale: max relative change of the crop's size (a detector's box-size error).
        rotation_deg: max in-plane rotation.
        perspective: max corner displacement as a fraction of the crop size.
        brightness, contrast, saturation: max relative change.
        white_balance: max relative change of each colour channel's gain.
        max_blur_sigma: max Gaussian blur sigma (px of the crop).
        max_noise: max standard deviation of Gaussian sensor noise (grey levels).
        jpeg_quality: lowest JPEG quality of a re-compression (the highest is 95).
        max_downscale: a crop is resampled down by up to this factor and back up (the
            resolution of an object seen from farther away); 1 turns it off.
        zoom: detector frames: the range of the zoom about an object (log-uniform).
        p: probability of each augmentation.
        p_degrade: probability of each degradation (noise, JPEG, lower resolution): less
            often than the others, so that clean frames stay the common case.
    """

    shift: float = 0.08
    scale: float = 0.08
    rotation_deg: float = 30.0
    perspective: float = 0.04
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    white_balance: float = 0.08
    max_blur_sigma: float = 1.5
    max_noise: float = 6.0
    jpeg_quality: int = 40
    max_downscale: float = 3.0
    zoom: tuple[float, float] = (0.4, 2.5)
    p: float = 0.5
    p_degrade: float = 0.3


def random_homography(rng: np.random.Generator, size: int, options: AugmentOptions
                      ) -> FloatArray:
    """A random shift ∘ scale ∘ rotation ∘ perspective (3, 3) in crop px, about the centre."""
    c = (size - 1) / 2
    G = np.eye(3)
    T = np.array([[1.0, 0, c], [0, 1, c], [0, 0, 1]])
    if rng.random() < options.p:  # perspective: jitter the four corners
        src = np.array([[0, 0], [size - 1, 0], [size - 1, size - 1], [0, size - 1]],
                       np.float32)
        dst = src + rng.uniform(-1, 1, (4, 2)).astype(np.float32) * options.perspective * size
        G = cv2.getPerspectiveTransform(src, dst) @ G
    if rng.random() < options.p:
        a = np.radians(rng.uniform(-options.rotation_deg, options.rotation_deg))
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1]])
        G = T @ R @ np.linalg.inv(T) @ G
    if rng.random() < options.p:
        k = 1 + rng.uniform(-options.scale, options.scale)
        G = T @ np.diag([k, k, 1.0]) @ np.linalg.inv(T) @ G
    if rng.random() < options.p:
        dx, dy = rng.uniform(-options.shift, options.shift, 2) * size
        G = np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]]) @ G
    return np.asarray(G)


def photometric(rng: np.random.Generator, image: np.ndarray, options: AugmentOptions
                ) -> np.ndarray:
    """Colour (brightness, contrast, saturation, white balance), blur, noise, JPEG (uint8).

    Args:
        rng: the random source.
        image: (H, W, 3) or (H, W) uint8.
        options: the ranges.
    """
    img = image.astype(np.float32)
    if rng.random() < options.p:
        img *= 1 + rng.uniform(-options.brightness, options.brightness)
    if rng.random() < options.p:
        mean = img.mean()
        img = (img - mean) * (1 + rng.uniform(-options.contrast, options.contrast)) + mean
    if img.ndim == 3:
        if rng.random() < options.p:
            grey = img.mean(-1, keepdims=True)
            img = grey + (img - grey) * (1 + rng.uniform(-options.saturation,
                                                         options.saturation))
        if rng.random() < options.p:
            img *= 1 + rng.uniform(-options.white_balance, options.white_balance, 3
                                   ).astype(np.float32)
    if rng.random() < options.p:
        sigma = rng.uniform(0.3, options.max_blur_sigma)
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), sigma), np.float32)
    if options.max_noise > 0 and rng.random() < options.p_degrade:
        img += rng.normal(0.0, rng.uniform(0.5, options.max_noise), img.shape
                          ).astype(np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if options.jpeg_quality < 95 and rng.random() < options.p_degrade:
        out = jpeg_roundtrip(out, int(rng.integers(options.jpeg_quality, 96)))
    return np.asarray(out)


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """The image (uint8) encoded as JPEG at ``quality`` and decoded again."""
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(image),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        return image
    out = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    assert out is not None  # OpenCV decodes what it encoded
    return np.asarray(out.reshape(image.shape))


def lower_resolution(rng: np.random.Generator, crop: np.ndarray, options: AugmentOptions
                     ) -> np.ndarray:
    """With probability ``p_degrade``, the crop resampled down by up to ``max_downscale`` and
    back."""
    if options.max_downscale <= 1 or rng.random() >= options.p_degrade:
        return crop
    f = float(np.exp(rng.uniform(0.0, np.log(options.max_downscale))))
    h, w = crop.shape[:2]
    small = cv2.resize(crop, (max(1, round(w / f)), max(1, round(h / f))),
                       interpolation=cv2.INTER_AREA)
    return np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))


def random_zoom(rng: np.random.Generator, size: tuple[int, int], centres: FloatArray,
                options: AugmentOptions) -> FloatArray:
    """A random zoom, shift and horizontal flip (3, 3) of the network input (px).

    The zoom ``s`` is log-uniform over ``options.zoom``, about one of the frame's object
    centres (``centres`` (N, 2) input px; the input's centre when there is none), which then
    lands anywhere in the input — objects are pushed across the border as often as not.
    """
    W, H = size
    lo, hi = options.zoom
    s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    anchor = (centres[rng.integers(len(centres))] if len(centres)
              else np.array([(W - 1) / 2, (H - 1) / 2]))
    target = rng.uniform([0.1 * W, 0.1 * H], [0.9 * W, 0.9 * H])
    flip = rng.random() < 0.5
    A = np.array([[s, 0.0, target[0] - s * anchor[0]], [0.0, s, target[1] - s * anchor[1]],
                  [0.0, 0.0, 1.0]])
    if flip:
        A = np.array([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
    return A


def random_background(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A (H, W, 3) uint8 background: the letterbox grey, or smooth random colour and noise.

    What a zoomed-out frame leaves uncovered; it holds no object, so it teaches the detector
    nothing false.
    """
    W, H = size
    kind = rng.random()
    if kind < 0.2:
        return np.full((H, W, 3), 114, np.uint8)
    cells = int(rng.integers(2, 24))
    grid = rng.uniform(20, 235, (max(1, cells * H // W), cells, 3)).astype(np.float32)
    grey = grid.mean(-1, keepdims=True)
    grid = grey + (grid - grey) * rng.uniform(0.1, 1.0)  # muted colours as often as vivid
    out = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    if kind > 0.6:  # fine texture on top
        out += rng.normal(0, rng.uniform(5, 30), (H, W, 3)).astype(np.float32)
    return np.asarray(np.clip(out, 0, 255).astype(np.uint8))

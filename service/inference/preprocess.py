"""Resampling crops for the ellipse predictor (shared by the server and the training data)."""

from __future__ import annotations

import cv2
import numpy as np

from service.geometry.types import FloatArray


def warp_crop(image: np.ndarray, crop_from_image: FloatArray, out_size: int) -> np.ndarray:
    """The ``out_size`` × ``out_size`` crop seen through a (3, 3) image → crop homography.

    Bilinear; outside the image the border pixels are repeated ("padded at borders").
    """
    return np.asarray(cv2.warpPerspective(
        image, np.asarray(crop_from_image, np.float64), (out_size, out_size),
        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))

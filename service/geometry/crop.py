"""The square crop around a box that the ellipse predictor sees (the paper §3).

The crop keeps the aspect ratio: a square of side ``max(w, h)·(1 + margin)`` centred on the
box, *completed with image content* (not padded with black unless the square leaves the
image), resampled to ``out_size`` px. Pixel coordinates are OpenCV's in both images (pixel
centres at integers), so with ``k = out_size / side``::

    x_crop = k (x - cx + side/2) - 0.5,   y_crop = k (y - cy + side/2) - 0.5

maps the square's left edge ``cx - side/2`` to the crop's left edge ``-0.5``. The map is
returned as a 3×3 homography so that augmentations compose with it and ellipses follow it
exactly (:meth:`service.geometry.ellipse.Ellipse.transform`).
"""

from __future__ import annotations

import numpy as np

from service.geometry.types import FloatArray, as_float_array


def crop_from_image(box: FloatArray, out_size: int, margin: float = 0.0) -> FloatArray:
    """The (…, 3, 3) map from image pixels to crop pixels for boxes ``[x1, y1, x2, y2]`` (…, 4).

    >>> crop_from_image([10.0, 20.0, 30.0, 60.0], 64) @ [20.0, 40.0, 1.0]
    array([31.5, 31.5,  1. ])
    """
    b = as_float_array(box, (4,), "box")
    side = np.maximum(b[..., 2] - b[..., 0], b[..., 3] - b[..., 1]) * (1 + margin)
    if np.any(side <= 0):
        raise ValueError("box: need x2 > x1 or y2 > y1")
    k = out_size / side
    cx, cy = (b[..., 0] + b[..., 2]) / 2, (b[..., 1] + b[..., 3]) / 2
    H = np.zeros((*b.shape[:-1], 3, 3))
    H[..., 0, 0] = H[..., 1, 1] = k
    H[..., 0, 2] = k * (side / 2 - cx) - 0.5
    H[..., 1, 2] = k * (side / 2 - cy) - 0.5
    H[..., 2, 2] = 1.0
    return H

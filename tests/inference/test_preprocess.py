"""Frames as decoded by OpenCV become RGB for the networks; anything else is a clear error."""

from __future__ import annotations

import numpy as np
import pytest

from service.inference.preprocess import to_rgb


def test_grey_bgr_and_bgra_become_rgb() -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    np.testing.assert_array_equal(to_rgb(grey), np.repeat(grey[:, :, None], 3, 2))
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 255  # blue
    assert to_rgb(bgr)[0, 0].tolist() == [0, 0, 255]
    bgra = np.concatenate([bgr, np.full((2, 2, 1), 7, np.uint8)], 2)
    assert to_rgb(bgra).shape == (2, 2, 3) and to_rgb(bgra)[0, 0].tolist() == [0, 0, 255]


@pytest.mark.parametrize("image", [np.zeros((4, 4, 3), np.uint16), np.zeros((4, 4, 2), np.uint8),
                                   np.zeros((4, 4, 3), np.float32)])
def test_other_pixel_formats_are_refused(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"8-bit|shape"):
        to_rgb(image)

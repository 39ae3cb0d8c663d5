"""Reading frames and resampling crops (shared by the server, the tooling and training)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from service.geometry.types import FloatArray


def warp_crop(image: np.ndarray, crop_from_image: FloatArray, out_size: int,
              out: np.ndarray | None = None) -> np.ndarray:
    """The ``out_size`` × ``out_size`` crop seen through a (3, 3) image → crop homography.

    Bilinear; outside the image the border pixels are repeated ("padded at borders"). An
    affine map (last row ``[0, 0, 1]``: every crop the server takes) is resampled by
    ``warpAffine`` (the same pixels as ``warpPerspective`` within one grey level, in an
    eighth of its time). ``out``, when given, receives the crop (``(out_size, out_size,
    C)``, the image's dtype).
    """
    H = np.asarray(crop_from_image, np.float64)
    size = (out_size, out_size)
    if H[2, 0] == 0 and H[2, 1] == 0 and H[2, 2] == 1:
        crop = cv2.warpAffine(image, H[:2], size, dst=out, flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    else:
        crop = cv2.warpPerspective(image, H, size, dst=out, flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(crop)


def read_image(path: Path | str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The pixels of an image file as OpenCV decodes them (``flags``: ``cv2.IMREAD_*``).

    Raises:
        ValueError: the file is missing or not an image OpenCV reads, naming the file.
    """
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"{path}: not a readable image (missing, or not JPEG/PNG)")
    return np.asarray(image)


def to_rgb(image: np.ndarray) -> np.ndarray:
    """An 8-bit frame as decoded by OpenCV (grey, BGR or BGRA) → (H, W, 3) RGB uint8.

    Raises:
        ValueError: not 8-bit, or not 1, 3 or 4 channels.
    """
    if image.dtype != np.uint8:
        raise ValueError(f"the image has {image.dtype} pixels: send an 8-bit image")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2RGB))
    if image.ndim == 3 and image.shape[2] == 3:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    if image.ndim == 3 and image.shape[2] == 4:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGRA2RGB))
    raise ValueError(f"the image has shape {image.shape}: need grey, RGB or RGBA")

"""Image decoding within a CPU budget: everything cheap is checked before a pixel is decoded.

An image's size is read from its container header (:mod:`service.inference.image_header`)
before it is decoded, and a file whose size cannot be read is not decoded at all; only the
documented formats, JPEG and PNG, reach the decoder; a JPEG's scans are counted first.
"""

from __future__ import annotations

import cv2
import numpy as np

from service.api.errors import ApiError
from service.api.settings import Settings
from service.inference.image_header import image_format, image_size, jpeg_scan_count


def decode_image(data: bytes, settings: Settings,
                 expected: tuple[int, int] | None = None) -> np.ndarray:
    """Decode JPEG/PNG bytes (grey, RGB or RGBA; EXIF orientation ignored) or raise ApiError.

    Everything that costs nothing is checked before a pixel is decoded: only JPEG and PNG
    (other formats: 415 ``not_an_image``) whose header gives a size (else 400
    ``malformed_image``) within ``max_image_pixels`` (413 ``image_too_large``), equal to the
    camera's (``expected`` (width, height): 422 ``image_size_mismatch``), and for JPEG at most
    ``max_jpeg_scans`` scans (413 ``image_too_complex``: each scan of a progressive JPEG is one
    more pass over the image, so a small file of thousands of scans would cost seconds). The
    decode's CPU is then bounded by pixels × scans.
    """
    kind = image_format(data)
    if kind is None:
        raise ApiError(415, "not_an_image", "the image is not a JPEG or PNG file")
    declared = image_size(data)
    if declared is None:
        raise ApiError(400, "malformed_image", f"the {kind} header gives no image size")
    if declared[0] * declared[1] > settings.max_image_pixels:
        raise ApiError(413, "image_too_large",
                       f"image is {declared[0]}x{declared[1]}: more than "
                       f"{settings.max_image_pixels} pixels")
    if expected is not None and declared != expected:
        raise ApiError(422, "image_size_mismatch",
                       f"image is {declared[0]}x{declared[1]} but camera says "
                       f"{expected[0]}x{expected[1]}")
    if kind == "JPEG":
        scans = jpeg_scan_count(data)
        if scans > settings.max_jpeg_scans:
            raise ApiError(413, "image_too_complex",
                           f"the JPEG has {scans} scans: more than {settings.max_jpeg_scans} "
                           "(re-encode it as baseline or standard progressive JPEG)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ApiError(400, "malformed_image", f"the {kind} data cannot be decoded")
    if image.shape[0] * image.shape[1] > settings.max_image_pixels:  # header disagreed
        raise ApiError(413, "image_too_large",
                       f"image has more than {settings.max_image_pixels} pixels")
    return np.asarray(image)

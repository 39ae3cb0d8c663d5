"""What both transports share: API errors with stable codes, limits, image decoding."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from service.api.rest.schemas import LocalizeFields
from service.api.settings import Settings
from service.inference.image_header import image_size
from service.pipeline.localizer import LocalizeError

#: HTTP status of each pipeline error kind.
KIND_STATUS = {"not_found": 404, "invalid": 422, "unsupported": 422}


class ApiError(Exception):
    """An error answered with a problem document (REST) or a status (gRPC)."""

    def __init__(self, status: int, code: str, detail: str,
                 errors: list[dict[str, Any]] | None = None) -> None:
        super().__init__(detail)
        self.status, self.code, self.detail, self.errors = status, code, detail, errors

    @classmethod
    def from_localize(cls, exc: LocalizeError) -> ApiError:
        """The API error of a pipeline error."""
        return cls(KIND_STATUS.get(exc.kind, 422), exc.code, exc.message)


def decode_image(data: bytes, settings: Settings) -> np.ndarray:
    """Decode JPEG/PNG bytes (grey, RGB or RGBA; EXIF orientation ignored) or raise ApiError.

    The pixel limit is checked on the header first, so a small file that would decode into a
    huge bitmap is refused without being decoded.
    """
    declared = image_size(data)
    if declared is not None and declared[0] * declared[1] > settings.max_image_pixels:
        raise ApiError(413, "image_too_large",
                       f"image is {declared[0]}x{declared[1]}: more than "
                       f"{settings.max_image_pixels} pixels")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise ApiError(415, "not_an_image", "the image is not a decodable JPEG or PNG")
    if image.shape[0] * image.shape[1] > settings.max_image_pixels:
        raise ApiError(413, "image_too_large",
                       f"image has more than {settings.max_image_pixels} pixels")
    return np.asarray(image)


def checked_image(req: LocalizeFields, raw_image: bytes | None,
                  settings: Settings) -> np.ndarray | None:
    """Enforce the per-request limits and decode the image, if any."""
    if req.detections is not None and len(req.detections) > settings.max_detections:
        raise ApiError(413, "too_many_detections",
                       f"more than {settings.max_detections} detections")
    if raw_image is None:
        return None
    image = decode_image(raw_image, settings)
    if image.shape[1] != req.camera.width or image.shape[0] != req.camera.height:
        raise ApiError(422, "image_size_mismatch",
                       f"image is {image.shape[1]}x{image.shape[0]} but camera says "
                       f"{req.camera.width}x{req.camera.height}")
    return image

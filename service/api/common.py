"""What both transports share: API errors with stable codes, limits, image decoding, serving.

Cheap checks come before expensive work: detections are counted before they are converted,
an image's size is read from its container header before it is decoded (and a file whose size
cannot be read is not decoded at all), and only the documented formats, JPEG and PNG, reach
the decoder. :func:`serve` is the whole blocking part of a request (decode, localize, build
the answer); the transports run it on worker threads, never on an event loop.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from pydantic import ValidationError

from service.api.metrics import Metrics
from service.api.rest.convert import to_query, to_response
from service.api.rest.schemas import LocalizeFields, LocalizeResponse
from service.api.settings import Settings
from service.inference.image_header import image_format, image_size
from service.pipeline.localizer import LocalizeError, Localizer

#: HTTP status of each pipeline error kind.
KIND_STATUS = {"not_found": 404, "invalid": 422, "unsupported": 422}
#: A problem lists at most this many failing fields (and says how many there were).
MAX_PROBLEM_ERRORS = 20
#: A problem's detail (and a gRPC status message) is cut to this many characters.
MAX_DETAIL_CHARS = 1000


class ApiError(Exception):
    """An error answered with a problem document (REST) or a status (gRPC).

    ``errors`` is cut to :data:`MAX_PROBLEM_ERRORS` entries (``error_count`` keeps the total)
    and ``detail`` to :data:`MAX_DETAIL_CHARS`, so that a request with a million bad values
    cannot make an answer larger than itself.
    """

    def __init__(self, status: int, code: str, detail: str,
                 errors: list[dict[str, Any]] | None = None) -> None:
        detail = _cut(detail, MAX_DETAIL_CHARS)
        super().__init__(detail)
        self.status, self.code, self.detail = status, code, detail
        self.error_count = None if errors is None else len(errors)
        self.errors = None if errors is None else errors[:MAX_PROBLEM_ERRORS]

    @classmethod
    def from_localize(cls, exc: LocalizeError) -> ApiError:
        """The API error of a pipeline error."""
        return cls(KIND_STATUS.get(exc.kind, 422), exc.code, exc.message)

    @classmethod
    def from_validation(cls, exc: ValidationError) -> ApiError:
        """400 ``malformed_json`` for unparsable JSON, else 422 ``invalid_request``."""
        errors = [{"loc": ".".join(str(p) for p in e["loc"]), "msg": _cut(e["msg"], 300),
                   "type": e["type"]}
                  for e in exc.errors(include_url=False, include_context=False,
                                      include_input=False)]
        if any(e["type"] in ("json_invalid", "json_type") for e in errors):
            return cls(400, "malformed_json", "the body is not valid JSON", errors)
        summary = "; ".join(f"{e['loc']}: {e['msg']}" for e in errors[:5])
        return cls(422, "invalid_request", f"the request has invalid values: {summary}", errors)

    @property
    def message(self) -> str:
        """``code: detail``, the gRPC status message."""
        return f"{self.code}: {self.detail}"


def _cut(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def check_detection_count(count: int, settings: Settings) -> None:
    """413 ``too_many_detections`` before any detection is converted or validated."""
    if count > settings.max_detections:
        raise ApiError(413, "too_many_detections",
                       f"{count} detections: more than {settings.max_detections}")


def decode_image(data: bytes, settings: Settings) -> np.ndarray:
    """Decode JPEG/PNG bytes (grey, RGB or RGBA; EXIF orientation ignored) or raise ApiError.

    Only JPEG and PNG are decoded (other formats: 415 ``not_an_image``), and only once their
    header has given a size within ``max_image_pixels`` (413 ``image_too_large``); a JPEG or
    PNG whose header cannot be read is refused (400 ``malformed_image``) rather than decoded.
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
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ApiError(400, "malformed_image", f"the {kind} data cannot be decoded")
    if image.shape[0] * image.shape[1] > settings.max_image_pixels:  # header disagreed
        raise ApiError(413, "image_too_large",
                       f"image has more than {settings.max_image_pixels} pixels")
    return np.asarray(image)


def checked_image(req: LocalizeFields, raw_image: bytes | None,
                  settings: Settings) -> np.ndarray | None:
    """Enforce the per-request limits and decode the image, if any."""
    if req.detections is not None:
        check_detection_count(len(req.detections), settings)
    if raw_image is None:
        return None
    image = decode_image(raw_image, settings)
    if image.shape[1] != req.camera.width or image.shape[0] != req.camera.height:
        raise ApiError(422, "image_size_mismatch",
                       f"image is {image.shape[1]}x{image.shape[0]} but camera says "
                       f"{req.camera.width}x{req.camera.height}")
    return image


def serve(req: LocalizeFields, raw_image: bytes | None, settings: Settings,
          localizer: Localizer, metrics: Metrics) -> LocalizeResponse:
    """Decode, localize, count the outcome and build the answer (blocking: worker threads).

    Raises:
        ApiError: the request cannot be served (a problem with a stable code).
    """
    image = checked_image(req, raw_image, settings)
    try:
        result = localizer.localize(to_query(req, image))
    except LocalizeError as exc:
        raise ApiError.from_localize(exc) from exc
    metrics.localized(result)
    return to_response(result, req)  # a non-finite number fails here: a 500, a bug

"""Errors with stable codes, and the one table from an error to its HTTP status and gRPC code.

Every failure a client can cause is an :class:`ApiError`: a status, a stable ``code`` and a
detail. REST answers it as ``application/problem+json`` (RFC 9457); gRPC as the status
:data:`GRPC_CODE` names, with the code leading the message and in the ``problem-code``
trailing metadata. Both transports read this table and nothing else.
"""

from __future__ import annotations

import difflib
from typing import Any

from pydantic import ValidationError

from service.api.schemas import FIELD_NAMES
from service.pipeline.localizer import LocalizeError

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
        errors = [{"loc": ".".join(str(p) for p in e["loc"]),
                   "msg": _cut(_suggest(e["loc"], e["type"], e["msg"]), 300), "type": e["type"]}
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


#: Field names people send for ours (other tools' spellings), for "did you mean".
ALIASES = {"bbox": "box", "bounding_box": "box", "boxes": "box", "class": "label",
           "class_name": "label", "name": "label", "confidence": "score", "conf": "score",
           "intrinsics": "camera", "K": "camera", "quaternion": "orientation",
           "rotation": "orientation", "centre": "center", "radius": "radius_m"}


def _suggest(loc: tuple[Any, ...], kind: str, message: str) -> str:
    """A validation message, with "did you mean" for an unknown field that has a near name."""
    if kind != "extra_forbidden" or not loc:
        return message
    name = str(loc[-1])
    guess = ALIASES.get(name) or next(iter(difflib.get_close_matches(name, FIELD_NAMES, 1,
                                                                     0.75)), None)
    return f"unknown field {name!r}" + (f": did you mean {guess!r}?" if guess else "")


def _cut(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


#: The gRPC status (by name, so that this module needs no gRPC) of each HTTP status.
GRPC_CODE = {400: "INVALID_ARGUMENT", 401: "UNAUTHENTICATED", 404: "NOT_FOUND",
             408: "DEADLINE_EXCEEDED", 413: "RESOURCE_EXHAUSTED", 415: "INVALID_ARGUMENT",
             422: "INVALID_ARGUMENT", 500: "INTERNAL", 503: "UNAVAILABLE",
             504: "DEADLINE_EXCEEDED"}
#: The HTTP reason phrase of each status a problem may carry.
TITLES = {400: "Bad Request", 401: "Unauthorized", 404: "Not Found", 405: "Method Not Allowed",
          408: "Request Timeout", 413: "Content Too Large", 415: "Unsupported Media Type",
          422: "Unprocessable Content", 500: "Internal Server Error",
          503: "Service Unavailable"}
INTERNAL = ApiError(500, "internal_error", "the server failed on this request; it is logged")


def as_api_error(exc: Exception) -> ApiError | None:
    """The API error of a pipeline or API exception; None for anything else (a bug)."""
    if isinstance(exc, ApiError):
        return exc
    if isinstance(exc, LocalizeError):
        return ApiError.from_localize(exc)
    return None

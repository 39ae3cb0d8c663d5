"""The REST application: ``create_app(settings, localizer)``, thin routes, problem responses.

``GET /metrics`` exposes the process's Prometheus metrics (:mod:`service.api.metrics`);
``/health/ready`` answers 503 once the server is draining (:class:`Lifecycle`).

Errors are ``application/problem+json`` (RFC 9457) with a stable ``code``: 400 malformed body,
404 unknown scene, 413 too large (checked before the body is parsed), 415 not JSON/multipart or
not an image, 422 invalid values. Bad input never produces a 500.
"""

from __future__ import annotations

import base64
import binascii
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.common import ApiError, checked_image
from service.api.metrics import Metrics
from service.api.rest.convert import to_query, to_response
from service.api.rest.openapi import PROBLEM, install_openapi, problem_responses
from service.api.rest.schemas import (
    Live,
    LocalizeFields,
    LocalizeRequest,
    LocalizeResponse,
    Problem,
    Ready,
    SceneDocument,
    SceneSummary,
)
from service.api.settings import Settings
from service.pipeline.localizer import LocalizeError, Localizer
from service.scene.scene_map import scene_map_to_dict

log = logging.getLogger(__name__)


def problem(status: int, code: str, detail: str,
            errors: list[dict[str, Any]] | None = None) -> JSONResponse:
    """A problem+json response."""
    titles = {400: "Bad Request", 401: "Unauthorized", 404: "Not Found",
              405: "Method Not Allowed", 413: "Content Too Large",
              415: "Unsupported Media Type", 422: "Unprocessable Content",
              500: "Internal Server Error", 503: "Service Unavailable"}
    body = Problem(title=titles.get(status, "Error"), status=status, detail=detail, code=code,
                   errors=errors)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status,
                        media_type=PROBLEM)


class BodyLimit:
    """ASGI middleware: 413 for bodies over ``limit`` bytes, before anything parses them.

    Checks ``Content-Length`` first, then counts the bytes of chunked bodies as they arrive.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on, or answer 413."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._reject(scope, receive, send)
            return
        seen = 0

        async def counting() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, counting, send)
        except _TooLarge:
            await self._reject(scope, receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem(413, "body_too_large", f"request body exceeds {self.limit} bytes")
        await response(scope, receive, send)


class _TooLarge(Exception):
    pass


def _validation_problem(exc: ValidationError) -> ApiError:
    errors = [{"loc": ".".join(str(p) for p in e["loc"]), "msg": e["msg"], "type": e["type"]}
              for e in exc.errors(include_url=False, include_context=False, include_input=False)]
    if any(e["type"] in ("json_invalid", "json_type") for e in errors):
        return ApiError(400, "malformed_json", "the body is not valid JSON", errors)
    return ApiError(422, "invalid_request", "the request has invalid values", errors)


async def _parse(request: Request, settings: Settings
                 ) -> tuple[LocalizeFields, np.ndarray | None]:
    """The request model and image from a JSON or multipart body."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    raw_image: bytes | None = None
    req: LocalizeFields
    if ctype == "application/json":
        body = await request.body()
        try:
            req = LocalizeRequest.model_validate_json(body)
        except ValidationError as exc:
            raise _validation_problem(exc) from exc
        if req.image is not None:
            try:
                raw_image = base64.b64decode(req.image, validate=True)
            except (binascii.Error, ValueError) as exc:
                raise ApiError(400, "malformed_image", "image is not valid base64") from exc
    elif ctype == "multipart/form-data":
        req, raw_image = await _parse_multipart(request)
    else:
        raise ApiError(415, "unsupported_media_type",
                       "send application/json or multipart/form-data")
    return req, checked_image(req, raw_image, settings)


async def _parse_multipart(request: Request) -> tuple[LocalizeFields, bytes | None]:
    try:
        form = await request.form()
    except Exception as exc:  # the multipart parser's own errors
        raise ApiError(400, "malformed_multipart", f"unreadable multipart body: {exc}") from exc
    part = form.get("request")
    text = part if isinstance(part, str) else (await part.read()).decode() if part else None
    if text is None:
        raise ApiError(422, "invalid_request", "multipart body needs a 'request' part (JSON)")
    try:
        req = LocalizeFields.model_validate_json(text)
    except ValidationError as exc:
        raise _validation_problem(exc) from exc
    upload = form.get("image")
    raw = None if upload is None or isinstance(upload, str) else await upload.read()
    return req, raw


@dataclass
class Lifecycle:
    """Whether the process still takes work; ``draining`` flips first on shutdown."""

    draining: bool = False


def create_app(settings: Settings, localizer: Localizer, metrics: Metrics | None = None,
               lifecycle: Lifecycle | None = None) -> FastAPI:
    """The FastAPI app over one localizer (tests inject their own).

    ``metrics`` and ``lifecycle`` are shared with the gRPC server when both run in one
    process (``reloc serve``); by default the app has its own.
    """
    app = FastAPI(title="reloc", version="0.1.0",
                  description="Object-based camera relocalization with 3D-aware ellipses.")
    install_openapi(app, settings)
    app.state.metrics = metrics = metrics or Metrics()
    app.state.lifecycle = lifecycle = lifecycle or Lifecycle()
    metrics.describe(localizer)

    @app.middleware("http")
    async def _count(request: Request, call_next: Any) -> Any:
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        method = f"{request.method} {getattr(route, 'path', 'unmatched')}"
        metrics.request("rest", method, str(response.status_code), time.perf_counter() - start)
        return response

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return problem(exc.status, exc.code, exc.detail, exc.errors)

    @app.exception_handler(LocalizeError)
    async def _localize_error(_: Request, exc: LocalizeError) -> JSONResponse:
        err = ApiError.from_localize(exc)
        return problem(err.status, err.code, err.detail)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> Response:
        codes = {404: "not_found", 405: "method_not_allowed"}
        response = problem(exc.status_code, codes.get(exc.status_code, "http_error"),
                           str(exc.detail))
        response.headers.update(exc.headers or {})
        return response

    @app.exception_handler(RequestValidationError)
    async def _request_invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": ".".join(str(p) for p in e["loc"]), "msg": e["msg"]}
                  for e in exc.errors()]
        return problem(422, "invalid_request", "the request has invalid values", errors)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return problem(500, "internal_error", "the server failed on this request; it is logged")

    _add_routes(app, settings, localizer, metrics, lifecycle)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    return app


def _add_routes(app: FastAPI, settings: Settings, localizer: Localizer, metrics: Metrics,
                lifecycle: Lifecycle) -> None:
    @app.post("/v1/localize", response_model=LocalizeResponse,
              responses=problem_responses(400, 404, 413, 415, 422),
              summary="Localize one frame", operation_id="localize",
              description="JSON (`LocalizeRequest`, the image as base64) or multipart "
              "(`request` JSON part + `image` file part). HTTP 200 whether or not it "
              "localized: see `status` and `failure_reason`.")
    async def localize(request: Request) -> LocalizeResponse:
        req, image = await _parse(request, settings)
        query = to_query(req, image)
        result = await run_in_threadpool(localizer.localize, query)
        metrics.localized(result)
        return to_response(result, req)

    @app.get("/v1/scenes", response_model=list[SceneSummary], operation_id="list_scenes")
    async def scenes() -> list[SceneSummary]:
        return [SceneSummary(name=s.name, num_objects=len(s.objects),
                             labels=sorted(set(s.category_id_to_label.values())),
                             has_detector="detector" in s.models,
                             has_predictor="predictor" in s.models)
                for s in localizer.scenes.values()]

    @app.get("/v1/scenes/{name}", response_model=SceneDocument,
             responses=problem_responses(404), operation_id="get_scene")
    async def scene(name: str) -> SceneDocument:
        doc = scene_map_to_dict(localizer.scene(name))
        doc.pop("models", None)  # server file paths are not the client's business
        return SceneDocument.model_validate(doc)

    @app.get("/health/live", response_model=Live, operation_id="live")
    async def live() -> Live:
        return Live(status="ok")

    @app.get("/health/ready", response_model=Ready, responses=problem_responses(503),
             operation_id="ready")
    async def ready() -> Any:
        if lifecycle.draining:
            return problem(503, "shutting_down", "the server is shutting down")
        if not localizer.scenes:
            return problem(503, "no_scenes", "no scene map is loaded")
        return Ready(status="ready", scenes=sorted(localizer.scenes))

    _add_demo(app, settings)

    @app.get("/metrics", response_class=Response, operation_id="metrics",
             responses={200: {"content": {"text/plain": {}}}})
    async def prometheus() -> Response:
        metrics.ready.set(0 if lifecycle.draining else 1)
        return Response(metrics.render(), media_type=metrics.content_type)



#: The demo page may load nothing from elsewhere (``conventions.md``, Demo page).
DEMO_POLICY = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
               "img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; "
               "form-action 'none'; frame-ancestors 'none'")


def _add_demo(app: FastAPI, settings: Settings) -> None:
    """``GET /demo`` (one self-contained page) and the sample frame it sends by default."""
    page = (Path(__file__).parent / "static" / "demo.html").read_bytes()

    @app.get("/demo", include_in_schema=False)
    async def demo() -> Response:
        return Response(page, media_type="text/html; charset=utf-8",
                        headers={"Content-Security-Policy": DEMO_POLICY})

    @app.get("/demo/sample.jpg", include_in_schema=False)
    async def sample() -> Response:
        if not settings.demo_sample.is_file():
            return problem(404, "not_found", "this server has no demo sample frame")
        return FileResponse(settings.demo_sample, media_type="image/jpeg")

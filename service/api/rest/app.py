"""The REST application: ``create_app(settings, localizer)``, thin routes, problem responses.

``GET /metrics`` exposes the process's Prometheus metrics (:mod:`service.api.metrics`);
``/health/ready`` answers 503 once the server is draining (:class:`Lifecycle`).

Errors are ``application/problem+json`` (RFC 9457) with a stable ``code``: 400 malformed body,
404 unknown scene or route, 405 method, 413 too large (checked before the body is parsed),
415 not JSON/multipart or not an image, 422 invalid values. Bad input never produces a 500.

The event loop only moves bytes: the body is read (at most ``max_body_bytes``, whatever its
framing), then parsing, validation, image decoding and the pipeline run on a worker thread.
"""

from __future__ import annotations

import base64
import binascii
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import logs
from service.api.access import Keys
from service.api.admission import Admission, OverloadedError, Ticket
from service.api.common import ApiError, check_detection_count, serve
from service.api.metrics import Metrics
from service.api.registry import Registry, fixed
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
#: A JSON body may hold at most this many commas per allowed detection (plus a margin): a
#: cheap count that refuses a million tiny detections before anything parses them. A real
#: detection needs fewer than ten.
COMMAS_PER_DETECTION = 64


def problem(status: int, code: str, detail: str, errors: list[dict[str, Any]] | None = None,
            error_count: int | None = None) -> JSONResponse:
    """A problem+json response."""
    titles = {400: "Bad Request", 401: "Unauthorized", 404: "Not Found",
              405: "Method Not Allowed", 413: "Content Too Large",
              415: "Unsupported Media Type", 422: "Unprocessable Content",
              500: "Internal Server Error", 503: "Service Unavailable"}
    body = Problem(title=titles.get(status, "Error"), status=status, detail=detail, code=code,
                   errors=errors, error_count=error_count)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status,
                        media_type=PROBLEM)


def error_response(exc: ApiError) -> JSONResponse:
    """The problem response of an :class:`ApiError` (401s say how to authenticate)."""
    response = problem(exc.status, exc.code, exc.detail, exc.errors, exc.error_count)
    if exc.status == 401:
        response.headers["WWW-Authenticate"] = "Bearer"
    if isinstance(exc, OverloadedError):
        response.headers["Retry-After"] = str(exc.retry_after_s)
    return response


class BodyLimit:
    """ASGI middleware: reads the whole body first, 413 beyond ``limit`` bytes.

    ``Content-Length`` is checked before anything is read; a chunked body is counted as it
    arrives. The app then sees the complete body at once, so no parser ever meets a body cut
    short by the limit.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on with its buffered body, or answer 413."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._reject(scope, receive, send)
            return
        chunks, seen = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.limit:
                await self._reject(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = problem(413, "body_too_large", f"request body exceeds {self.limit} bytes")
        await response(scope, receive, send)


class Counting:
    """Outermost ASGI middleware: every answer counted in ``reloc_requests_total``.

    Early 413s, unknown routes and unexpected failures (counted as 500, then re-raised to
    the server-error handler) included.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on; count its status and duration."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), 500

        async def watch(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, watch)
        finally:
            method = f"{scope['method']} {_route_path(scope)}"
            seconds = time.perf_counter() - start
            self.metrics.request("rest", method, str(status), seconds)
            state = scope.get("state") or {}
            logs.access("rest", method, str(status), seconds, state.get("access"),
                        state.get("problem"))


def _route_path(scope: Scope) -> str:
    """The path template of the request's route, or ``unmatched``.

    Also for answers given before routing (an early 413). Never the raw path, whose values
    are unbounded.
    """
    route = scope.get("route")
    if route is None and "app" in scope:
        route = next((r for r in scope["app"].router.routes
                      if r.matches(scope)[0] is not Match.NONE), None)
    return str(getattr(route, "path", "unmatched"))


async def _read(request: Request, settings: Settings
                ) -> tuple[LocalizeFields, bytes | None]:
    """The request model and raw image of a JSON or multipart body (parsing on a worker)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        body = await request.body()
        req, image = await run_in_threadpool(parse_json, body, settings)
    elif ctype == "multipart/form-data":
        text, image = await _multipart(request)
        req = await run_in_threadpool(parse_request_part, text, settings)
    else:
        raise ApiError(415, "unsupported_media_type",
                       "send application/json or multipart/form-data")
    if req.detections is not None:  # before the scene is resolved, as gRPC counts
        check_detection_count(len(req.detections), settings)
    return req, image


def _compute(ticket: Ticket, req: LocalizeFields, image: bytes | None, settings: Settings,
             localizer: Localizer, metrics: Metrics) -> LocalizeResponse:
    """The frame on a worker thread, once a computing slot is free."""
    with ticket.slot():
        return serve(req, image, settings, localizer, metrics)


def _check_value_budget(commas: int, settings: Settings) -> None:
    """413 ``too_many_detections`` before anything parses the JSON.

    Refuses JSON with more values than the detections allowed could hold
    (:data:`COMMAS_PER_DETECTION`).
    """
    if commas > COMMAS_PER_DETECTION * settings.max_detections + 1000:
        raise ApiError(413, "too_many_detections", "the request holds more values than "
                       f"{settings.max_detections} detections can")


def parse_json(body: bytes, settings: Settings) -> tuple[LocalizeFields, bytes | None]:
    """The request model and raw image of a JSON body (blocking)."""
    _check_value_budget(body.count(b","), settings)
    try:
        req = LocalizeRequest.model_validate_json(body)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc
    raw_image = None
    if req.image is not None:
        try:
            raw_image = base64.b64decode(req.image, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ApiError(400, "malformed_image", "image is not valid base64") from exc
    return req, raw_image


def parse_request_part(data: bytes, settings: Settings) -> LocalizeFields:
    """The multipart ``request`` part: UTF-8 JSON of the fields (blocking)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ApiError(400, "malformed_json", "the 'request' part is not UTF-8") from exc
    _check_value_budget(text.count(","), settings)
    try:
        return LocalizeFields.model_validate_json(text)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc


async def _multipart(request: Request) -> tuple[bytes, bytes | None]:
    """The raw ``request`` part and ``image`` file of a multipart body."""
    try:
        form = await request.form(max_files=2, max_fields=4)
    except Exception as exc:  # the multipart parser's own errors
        raise ApiError(400, "malformed_multipart", "unreadable multipart body") from exc
    unknown = sorted(set(form.keys()) - {"request", "image"})
    if unknown:
        raise ApiError(400, "malformed_multipart", f"unknown parts {unknown}: send 'request' "
                       "(JSON) and optionally 'image' (a file part)")
    for name in ("request", "image"):
        if len(form.getlist(name)) > 1:
            raise ApiError(400, "malformed_multipart", f"more than one {name!r} part")
    part = form.get("request")
    if part is None:
        raise ApiError(422, "invalid_request", "multipart body needs a 'request' part (JSON)")
    text = await part.read() if isinstance(part, UploadFile) else part.encode()
    upload = form.get("image")
    if isinstance(upload, str):
        raise ApiError(400, "malformed_multipart", "'image' must be a file part (with a "
                       "filename), not a text field")
    return text, None if upload is None else await upload.read()


@dataclass
class Lifecycle:
    """Whether the process still takes work; ``draining`` flips first on shutdown."""

    draining: bool = False


def create_app(settings: Settings, localizer: Localizer | Registry,
               metrics: Metrics | None = None, lifecycle: Lifecycle | None = None,
               admission: Admission | None = None) -> FastAPI:
    """The FastAPI app over a registry (reloadable), or one fixed localizer (tests).

    ``metrics``, ``lifecycle`` and ``admission`` are shared with the gRPC server when both
    run in one process (``reloc serve``); by default the app has its own. Every request
    takes the registry's state once, when it starts.
    """
    app = FastAPI(title="reloc", version="0.1.0",
                  description="Object-based camera relocalization with 3D-aware ellipses.")
    registry = localizer if isinstance(localizer, Registry) else fixed(
        localizer, Keys.load(settings.api_keys_file))
    install_openapi(app, settings, secured=registry.now.keys.enabled)
    app.state.metrics = metrics = metrics or Metrics()
    app.state.lifecycle = lifecycle = lifecycle or Lifecycle()
    admission = admission or Admission(settings.max_concurrency, settings.max_queue, metrics)
    metrics.describe(registry.now.localizer)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        request.state.problem = exc.code
        return error_response(exc)

    @app.exception_handler(LocalizeError)
    async def _localize_error(request: Request, exc: LocalizeError) -> JSONResponse:
        request.state.problem = exc.code
        return error_response(ApiError.from_localize(exc))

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
        return error_response(ApiError(422, "invalid_request",
                                       "the request has invalid values", errors))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return problem(500, "internal_error", "the server failed on this request; it is logged")

    _add_routes(app, settings, registry, metrics, lifecycle, admission)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(Counting, metrics=metrics)  # outermost: sees every answer
    return app


def _add_routes(app: FastAPI, settings: Settings, registry: Registry, metrics: Metrics,
                lifecycle: Lifecycle, admission: Admission) -> None:
    @app.post("/v1/localize", response_model=LocalizeResponse,
              responses=problem_responses(400, 401, 404, 413, 415, 422, 503),
              summary="Localize one frame", operation_id="localize",
              description="JSON (`LocalizeRequest`, the image as base64) or multipart "
              "(`request` JSON part + `image` file part). HTTP 200 whether or not it "
              "localized: see `status` and `failure_reason`.")
    async def localize(request: Request) -> LocalizeResponse:
        now = registry.now  # this request's scenes and keys, whatever reloads meanwhile
        localizer = now.localizer
        caller = now.keys.authenticate(request.headers)  # before the body is even parsed
        ticket = admission.admit("rest")  # 503 at once when computing and waiting are full
        try:
            req, image = await _read(request, settings)
            req = req.model_copy(update={"scene": caller.scene(req.scene, localizer.scenes)})
            answer = await run_in_threadpool(_compute, ticket, req, image, settings, localizer,
                                             metrics)
        finally:
            ticket.leave()
        request.state.access = logs.summary(answer.request_id, answer.scene, answer.status,
                                            answer.quality.solver, answer.quality.num_inliers,
                                            answer.timings_ms)
        return answer

    @app.get("/v1/scenes", response_model=list[SceneSummary], operation_id="list_scenes",
             responses=problem_responses(401))
    async def scenes(request: Request) -> list[SceneSummary]:
        now = registry.now
        localizer = now.localizer
        caller = now.keys.authenticate(request.headers)
        return [SceneSummary(name=s.name, num_objects=len(s.objects),
                             labels=sorted(set(s.category_id_to_label.values())),
                             has_detector="detector" in s.models,
                             has_predictor="predictor" in s.models)
                for s in localizer.scenes.values() if caller.may_use(s.name)]

    @app.get("/v1/scenes/{name}", response_model=SceneDocument,
             responses=problem_responses(401, 404), operation_id="get_scene")
    async def scene(name: str, request: Request) -> SceneDocument:
        now = registry.now
        localizer = now.localizer
        caller = now.keys.authenticate(request.headers)
        doc = scene_map_to_dict(localizer.scene(caller.scene(name, localizer.scenes)))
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
        scenes = registry.now.localizer.scenes
        if not scenes:
            return problem(503, "no_scenes", "no scene map is loaded")
        return Ready(status="ready", scenes=sorted(scenes))

    _add_demo(app, settings)

    @app.get("/metrics", response_class=Response, operation_id="metrics",
             responses={200: {"content": {"text/plain": {}}}})
    async def prometheus() -> Response:
        metrics.ready.set(0 if lifecycle.draining else 1)
        return Response(metrics.render(), media_type=metrics.content_type)



#: The demo page may load nothing from elsewhere (``docs/conventions.md``, Demo page).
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

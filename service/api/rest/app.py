"""The REST application: ``create_app(settings, localizer)``, thin routes, problem responses.

``GET /metrics`` exposes the process's Prometheus metrics (:mod:`service.api.metrics`);
``/health/ready`` answers 503 once the server is draining (:class:`Lifecycle`).

Errors are ``application/problem+json`` (RFC 9457) with a stable ``code``: 400 malformed body,
404 unknown scene or route, 405 method, 413 too large (checked before the body is parsed),
415 not JSON/multipart or not an image, 422 invalid values. Bad input never produces a 500.

The routes are adapters over :class:`service.api.application.Application`. Before a body is
read, :class:`Intake` refuses what costs nothing to refuse: past ``max_requests_in_flight``
(503), a missing or unknown key (401), a declared length past ``max_body_bytes`` (413); it
then reads the body within a time budget (408 when a chunk takes longer than
``body_idle_timeout_s`` or the whole longer than ``body_timeout_s``) and a memory budget
(503 when bodies of more than a MiB would hold more than ``max_buffered_bytes`` together),
and only then asks the admission for the frame (503 ``overloaded``), before anything is
parsed: a body still arriving holds no computing slot or queue place. The event loop only
moves bytes: parsing, validation, image decoding and the pipeline run on a worker thread.
Every answer carries ``X-Content-Type-Options: nosniff``; ``HEAD`` is answered on every
``GET`` route; paths are never redirected (a trailing slash is a 404).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import logging
import re
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path as FilePath
from typing import Annotated, Any

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import logs
from service.api.admission import OverloadedError, Ticket
from service.api.application import (
    Application,
    application_of,
    check_detection_count,
    check_session_size,
)
from service.api.errors import TITLES, ApiError
from service.api.metrics import Metrics
from service.api.registry import Registry
from service.api.rest.openapi import PROBLEM, install_openapi, problem_responses
from service.api.schemas import (
    MAX_SESSION_FRAMES,
    SCENE_NAME_MAX,
    Live,
    LocalizeFields,
    LocalizeRequest,
    LocalizeResponse,
    LocalizeSessionFields,
    LocalizeSessionRequest,
    LocalizeSessionResponse,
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
    body = Problem(title=TITLES.get(status, "Error"), status=status, detail=detail, code=code,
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


#: Bodies up to this size do not count against ``max_buffered_bytes``: the frames clients
#: send are JPEGs of a few hundred KB, and a flood of large stalled bodies must not keep
#: them out.
SMALL_BODY_BYTES = 1 << 20
#: The routes whose caller is authenticated from the headers, before any body is read.
KEYED_PREFIX = "/v1/"
#: The routes whose frame is admitted (or refused) once its body is in, before it is parsed.
ADMITTED = {("POST", "/v1/localize"), ("POST", "/v1/localize/session")}
#: The file parts of a session's multipart body: ``image_0``, ``image_1``, ... (no zero padding).
IMAGE_PART = re.compile(r"image_(0|[1-9][0-9]{0,5})")


class Intake:
    """ASGI middleware: refuse early, then read the whole body within time and memory.

    See the module docstring for the order of the checks. The route finds the caller and
    the admission ticket in ``scope["state"]`` (``caller``, ``ticket``) and the complete
    body at once, so no parser ever meets a body cut short by a limit.
    """

    def __init__(self, app: ASGIApp, application: Application) -> None:
        self.app, self.application = app, application
        self.settings = application.settings
        self.in_flight = 0
        self.buffered = 0  # bytes held by bodies over SMALL_BODY_BYTES

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Check, read and pass the request on, or answer its problem."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings = self.settings
        if self.in_flight >= settings.max_requests_in_flight:
            await self._answer(scope, receive, send, OverloadedError.requests(
                settings.max_requests_in_flight))
            return
        self.in_flight += 1
        ticket: Ticket | None = None
        try:
            state = scope.setdefault("state", {})
            headers = [(k.decode("latin-1"), v.decode("latin-1"))
                       for k, v in scope.get("headers") or []]
            if scope["path"].startswith(KEYED_PREFIX):
                state["caller"] = self.application.authenticate(headers)
            body = await self._body(scope, receive, headers)
            if (scope["method"], scope["path"]) in ADMITTED:  # after the body: a slow one
                state["ticket"] = ticket = self.application.admit("rest")  # holds no slot
        except ApiError as exc:
            if ticket is not None:
                ticket.abandon()
            self.in_flight -= 1
            scope.setdefault("state", {})["problem"] = exc.code
            await self._answer(scope, receive, send, exc)
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        try:
            await self.app(scope, replay, send)
        finally:
            if ticket is not None:
                ticket.abandon()
            self.in_flight -= 1

    async def _body(self, scope: Scope, receive: Receive, headers: list[tuple[str, str]]
                    ) -> bytes:
        """The whole body within ``max_body_bytes``, the timeouts and the memory budget."""
        settings, limit = self.settings, self.settings.max_body_bytes
        length = next((v for k, v in headers if k.lower() == "content-length"), None)
        if length is not None and length.strip().isdigit() and int(length) > limit:
            raise ApiError(413, "body_too_large", f"request body exceeds {limit} bytes")
        chunks: list[bytes] = []
        seen = counted = 0
        start = time.monotonic()
        try:
            while True:
                left = settings.body_timeout_s - (time.monotonic() - start)
                try:
                    message = await asyncio.wait_for(
                        receive(), timeout=max(0.0, min(settings.body_idle_timeout_s, left)))
                except TimeoutError:
                    raise ApiError(408, "body_timeout", "the request body did not arrive in "
                                   f"time (a chunk every {settings.body_idle_timeout_s:g} s, "
                                   f"the whole in {settings.body_timeout_s:g} s)") from None
                if message["type"] != "http.request":  # the client went away
                    raise ApiError(400, "body_incomplete", "the client closed the connection "
                                   "before the body was complete")
                chunk = message.get("body", b"")
                seen += len(chunk)
                if seen > limit:
                    raise ApiError(413, "body_too_large", f"request body exceeds {limit} bytes")
                if seen > SMALL_BODY_BYTES:
                    grow = seen - counted if counted else seen
                    if self.buffered + grow > settings.max_buffered_bytes:
                        raise OverloadedError.memory(settings.max_buffered_bytes)
                    self.buffered += grow
                    counted = seen
                chunks.append(chunk)
                if not message.get("more_body", False):
                    self.application.metrics.phases.labels("body").observe(
                        time.monotonic() - start)
                    return b"".join(chunks)
        finally:
            self.buffered -= counted

    @staticmethod
    async def _answer(scope: Scope, receive: Receive, send: Send, exc: ApiError) -> None:
        await error_response(exc)(scope, receive, send)


class LoopLag:
    """A timer every 100 ms on the event loop, its delay observed in the metrics."""

    PERIOD_S = 0.1

    def __init__(self, metrics: Metrics, transport: str) -> None:
        self.metrics, self.transport = metrics, transport
        self.task: asyncio.Task[None] | None = None

    @contextlib.asynccontextmanager
    async def running(self, _: Any) -> AsyncIterator[None]:
        """The app's lifespan: the timer runs while the server does."""
        self.task = asyncio.get_running_loop().create_task(self._run())
        try:
            yield
        finally:
            self.task.cancel()

    async def _run(self) -> None:
        histogram = self.metrics.loop_lag.labels(self.transport)
        while True:
            before = time.monotonic()
            await asyncio.sleep(self.PERIOD_S)
            histogram.observe(max(0.0, time.monotonic() - before - self.PERIOD_S))


class Headers:
    """ASGI middleware: ``HEAD`` as ``GET`` without the body; ``nosniff`` on every answer."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on, adding the header and dropping a HEAD answer's body."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        head = scope["method"] == "HEAD"
        if head:
            scope = {**scope, "method": "GET"}

        async def wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []),
                                                  (b"x-content-type-options", b"nosniff")]}
            elif head and message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app(scope, receive, wrapped)


class Counting:
    """Outermost ASGI middleware: every answer counted in ``reloc_requests_total``.

    Early refusals and unknown routes included. An unexpected failure is logged here, once,
    with its traceback, and answered as a 500 problem; nothing re-raises it to the server
    (which would log it a second time).
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Pass the request on; count its status and duration."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status, started = time.perf_counter(), 500, False

        async def watch(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = int(message["status"]), True
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception as exc:  # a bug: logged once, answered as a problem
            log.error("unexpected error on %s %s", scope["method"], scope["path"],
                      exc_info=exc)
            scope.setdefault("state", {})["problem"] = "internal_error"
            if not started:
                await problem(500, "internal_error", "the server failed on this request; "
                              "it is logged")(scope, receive, watch)
        finally:
            method = f"{scope['method']} {_route_path(scope)}"
            seconds = time.perf_counter() - start
            self.metrics.request("rest", method, str(status), seconds)
            state = scope.get("state") or {}
            caller = state.get("caller")
            answer = dict(state.get("access") or {})
            if caller is not None and caller.name is not None:
                answer["key"] = caller.name
            logs.access("rest", method, str(status), seconds, answer or None,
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
        part = await run_in_threadpool(parse_request_part, text, settings)
        assert isinstance(part, LocalizeFields)
        req = part
    else:
        raise ApiError(415, "unsupported_media_type",
                       "send application/json or multipart/form-data")
    if req.detections is not None:  # before the scene is resolved, as gRPC counts
        check_detection_count(len(req.detections), settings)
    return req, image


async def _read_session(request: Request, settings: Settings
                        ) -> tuple[LocalizeSessionFields, list[bytes | None]]:
    """A session's request model and each frame's raw image (JSON or multipart)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        body = await request.body()
        return await run_in_threadpool(parse_session_json, body, settings)
    if ctype == "multipart/form-data":
        text, files = await _multipart_parts(
            request, lambda name: IMAGE_PART.fullmatch(name) is not None, MAX_SESSION_FRAMES,
            "a file part 'image_i' per frame i with an image")
        if len(files) > MAX_SESSION_FRAMES:
            raise ApiError(413, "too_many_frames", f"{len(files)} image parts: a session "
                           f"holds at most {MAX_SESSION_FRAMES} frames")
        req = await run_in_threadpool(parse_request_part, text, settings,
                                      LocalizeSessionFields)
        assert isinstance(req, LocalizeSessionFields)
        check_session_size(len(req.frames), sum(len(f.detections or ()) for f in req.frames),
                           settings)
        index = {int(name.removeprefix("image_")): data for name, data in files.items()}
        extra = sorted(i for i in index if i >= len(req.frames))
        if extra:
            names = [f"image_{i}" for i in extra]
            raise ApiError(422, "image_without_frame", f"image parts {names} have no frame: "
                           f"the request holds {len(req.frames)} frames (image_0 is "
                           "frames[0]'s)")
        return req, [index.get(i) for i in range(len(req.frames))]
    raise ApiError(415, "unsupported_media_type", "send application/json or multipart/form-data")


def parse_session_json(body: bytes, settings: Settings
                       ) -> tuple[LocalizeSessionFields, list[bytes | None]]:
    """A JSON session's request model and each frame's raw image (blocking)."""
    _check_value_budget(body.count(b","), settings)
    try:
        req = LocalizeSessionRequest.model_validate_json(body)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc
    check_session_size(len(req.frames), sum(len(f.detections or ()) for f in req.frames),
                       settings)
    images: list[bytes | None] = []
    for i, frame in enumerate(req.frames):
        try:
            images.append(None if frame.image is None
                          else base64.b64decode(frame.image, validate=True))
        except (binascii.Error, ValueError) as exc:
            raise ApiError(400, "malformed_image", f"frames[{i}].image is not valid base64"
                           ) from exc
    fields = LocalizeSessionFields.model_validate(
        req.model_dump(exclude={"frames": {i: {"image"} for i in range(len(req.frames))}}))
    return fields, images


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


def parse_request_part(data: bytes, settings: Settings,
                       model: type[LocalizeFields | LocalizeSessionFields] = LocalizeFields
                       ) -> LocalizeFields | LocalizeSessionFields:
    """The multipart ``request`` part: UTF-8 JSON of the fields of ``model`` (blocking)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ApiError(400, "malformed_json", "the 'request' part is not UTF-8") from exc
    _check_value_budget(text.count(","), settings)
    try:
        return model.model_validate_json(text)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc


async def _multipart(request: Request) -> tuple[bytes, bytes | None]:
    """The raw ``request`` part and ``image`` file of a multipart body."""
    text, files = await _multipart_parts(request, lambda name: name == "image", 1,
                                         "optionally 'image' (a file part)")
    return text, files.get("image")


async def _multipart_parts(request: Request, is_file: Callable[[str], bool], max_files: int,
                           files_are: str) -> tuple[bytes, dict[str, bytes]]:
    """The raw ``request`` part and the file parts (by name) of a multipart body.

    The body must end with its closing boundary: a body cut short would otherwise lose its
    last part (an image) without a word. Parts other than ``request`` and the names
    ``is_file`` accepts are refused; so are repeated parts, and files sent as text fields.
    """
    boundary = _boundary(request.headers.get("content-type", ""))
    body = await request.body()
    if boundary is None or not body.rstrip(b"\r\n").endswith(b"--" + boundary + b"--"):
        raise ApiError(400, "malformed_multipart", "the multipart body does not end with its "
                       "closing boundary (--BOUNDARY--): it was cut short")
    try:
        form = await request.form(max_files=max_files + 1, max_fields=max_files + 3)
    except Exception as exc:  # the multipart parser's own errors
        raise ApiError(400, "malformed_multipart", "unreadable multipart body") from exc
    unknown = sorted(k for k in set(form.keys()) if k != "request" and not is_file(k))
    if unknown:
        raise ApiError(400, "malformed_multipart", f"unknown parts {unknown[:10]}: send "
                       f"'request' (JSON) and {files_are}")
    for name in form.keys():
        if len(form.getlist(name)) > 1:
            raise ApiError(400, "malformed_multipart", f"more than one {name!r} part")
    part = form.get("request")
    if part is None:
        raise ApiError(422, "invalid_request", "multipart body needs a 'request' part (JSON)")
    text = await part.read() if isinstance(part, UploadFile) else part.encode()
    files: dict[str, bytes] = {}
    for name in form.keys():
        if name == "request":
            continue
        upload = form.get(name)
        if not isinstance(upload, UploadFile):
            raise ApiError(400, "malformed_multipart", f"{name!r} must be a file part (with "
                           "a filename), not a text field")
        files[name] = await upload.read()
    return text, files


def _boundary(content_type: str) -> bytes | None:
    """The ``boundary`` parameter of a multipart content type (quotes removed), if any."""
    for param in content_type.split(";")[1:]:
        key, _, value = param.strip().partition("=")
        if key.strip().lower() == "boundary" and value.strip():
            return value.strip().strip('"').encode("latin-1")
    return None


def create_app(settings: Settings, target: Localizer | Registry | Application,
               metrics: Metrics | None = None) -> FastAPI:
    """The FastAPI app over the application the transports share, or over its own.

    ``reloc serve`` passes the one :class:`Application` both transports serve; tests pass
    a registry or a fixed localizer. Every request takes the registry's state once, when it
    starts.
    """
    application = application_of(settings, target, metrics)
    lag = LoopLag(application.metrics, "rest")
    app = FastAPI(title="reloc", version="0.1.0", redirect_slashes=False, lifespan=lag.running,
                  description="Object-based camera relocalization with 3D-aware ellipses.")
    install_openapi(app, settings, secured=application.registry.now.keys.enabled)
    app.state.metrics = application.metrics
    app.state.lifecycle = application.lifecycle
    app.state.application = application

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

    _add_routes(app, application)
    app.add_middleware(Intake, application=application)
    app.add_middleware(Headers)
    app.add_middleware(Counting, metrics=application.metrics)  # outermost: every answer
    return app


def _add_routes(app: FastAPI, application: Application) -> None:
    settings = application.settings

    @app.post("/v1/localize", response_model=LocalizeResponse,
              responses=problem_responses(400, 401, 404, 408, 413, 415, 422, 503),
              summary="Localize one frame", operation_id="localize",
              description="JSON (`LocalizeRequest`, the image as base64) or multipart "
              "(`request` JSON part + `image` file part). HTTP 200 whether or not it "
              "localized: see `status` and `failure_reason`.")
    async def localize(request: Request) -> LocalizeResponse:
        caller, ticket = request.state.caller, request.state.ticket  # Intake's
        req, image = await _read(request, settings)
        answer = await run_in_threadpool(application.localize, ticket, caller, req, image)
        request.state.access = application.summary(answer)
        return answer

    @app.post("/v1/localize/session", response_model=LocalizeSessionResponse,
              responses=problem_responses(400, 401, 404, 408, 413, 415, 422, 503),
              summary="Align an AR session to the map", operation_id="localize_session",
              description="Frames tracked in one session frame (ARKit, ARCore, odometry), "
              "each with the tracker's camera pose: the transform from the session to the "
              "map, and the last frame's pose. JSON (`LocalizeSessionRequest`, each frame's "
              "image as base64) or multipart (`request` JSON part + an `image_i` file part "
              "per frame i with an image). HTTP 200 whether or not it aligned.")
    async def localize_session(request: Request) -> LocalizeSessionResponse:
        caller, ticket = request.state.caller, request.state.ticket  # Intake's
        req, images = await _read_session(request, settings)
        answer = await run_in_threadpool(application.localize_session, ticket, caller, req,
                                         images)
        request.state.access = logs.summary(answer.request_id, answer.scene, answer.status,
                                            answer.quality.solver, answer.quality.num_inliers,
                                            answer.timings_ms)
        return answer

    @app.get("/v1/scenes", response_model=list[SceneSummary], operation_id="list_scenes",
             responses=problem_responses(401))
    async def scenes(request: Request) -> list[SceneSummary]:
        return application.scenes(request.state.caller)

    @app.get("/v1/scenes/{name}", response_model=SceneDocument,
             responses=problem_responses(401, 404, 422), operation_id="get_scene")
    async def scene(request: Request,
                    name: Annotated[str, Path(max_length=SCENE_NAME_MAX)]) -> SceneDocument:
        doc = scene_map_to_dict(application.scene(request.state.caller, name))
        doc.pop("models", None)  # server file paths are not the client's business
        return SceneDocument.model_validate(doc)

    @app.get("/health/live", response_model=Live, operation_id="live")
    async def live() -> Live:
        return Live(status="ok")

    @app.get("/health/ready", response_model=Ready, responses=problem_responses(503),
             operation_id="ready")
    async def ready(request: Request) -> Any:
        reason, count = application.readiness()
        if reason == "shutting_down":
            return problem(503, reason, "the server is shutting down")
        if reason == "no_scenes":
            return problem(503, reason, "no scene map is loaded")
        names: list[str] = []
        try:  # names only for a caller who may list them (everyone on an open service)
            caller = application.authenticate(request.headers.items())
            names = [s.name for s in application.scenes(caller)]
        except ApiError:
            pass
        return Ready(status="ready", scene_count=count, scenes=names)

    _add_demo(app, settings)

    @app.get("/metrics", response_class=Response, operation_id="metrics",
             responses={200: {"content": {"text/plain": {}}}})
    async def prometheus() -> Response:
        metrics = application.metrics
        metrics.ready.set(0 if application.lifecycle.draining else 1)
        return Response(metrics.render(), media_type=metrics.content_type)


#: The demo page may load nothing from elsewhere (``docs/conventions.md``, Demo page).
DEMO_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; "
               "img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; "
               "form-action 'none'; frame-ancestors 'none'")
#: The page and the files it loads, with their media types.
DEMO_FILES = {"demo.html": "text/html; charset=utf-8",
              "demo.js": "text/javascript; charset=utf-8", "demo.css": "text/css; charset=utf-8"}


def _add_demo(app: FastAPI, settings: Settings) -> None:
    """``GET /demo`` (the page, its script and style), the sample frame and session it sends.

    Nothing inline: the policy allows scripts and styles from this server only.
    """
    static = FilePath(__file__).parent / "static"
    files = {name: (static / name).read_bytes() for name in DEMO_FILES}

    def serve_file(name: str) -> Response:
        return Response(files[name], media_type=DEMO_FILES[name],
                        headers={"Content-Security-Policy": DEMO_POLICY})

    @app.get("/demo", include_in_schema=False)
    async def demo() -> Response:
        return serve_file("demo.html")

    @app.get("/demo/demo.js", include_in_schema=False)
    async def demo_js() -> Response:
        return serve_file("demo.js")

    @app.get("/demo/demo.css", include_in_schema=False)
    async def demo_css() -> Response:
        return serve_file("demo.css")

    session = (FilePath(__file__).parent / "examples" / "localize_session_demo.json").read_bytes()

    @app.get("/demo/session.json", include_in_schema=False)
    async def demo_session() -> Response:
        return Response(session, media_type="application/json")

    @app.get("/demo/sample.jpg", include_in_schema=False)
    async def sample() -> Response:
        if not settings.demo_sample.is_file():
            return problem(404, "not_found", "this server has no demo sample frame")
        return FileResponse(settings.demo_sample, media_type="image/jpeg")

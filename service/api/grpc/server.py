"""The gRPC server on ``grpc.aio``: ``Relocalizer`` (reloc.v1), ``grpc.health.v1``, reflection.

Requests are validated by the same request model as REST (the protobuf message is turned into
that model's fields), so both transports accept and reject exactly the same things; REST
problem statuses map to gRPC codes (:data:`GRPC_CODE`), the stable problem code leads the
status message (``"unknown_scene: no scene named ..."``) and is sent as trailing metadata
``problem-code``.

The server runs an asyncio event loop on a thread of its own. Handlers receive raw bytes and
parse them themselves (random bytes are ``INVALID_ARGUMENT malformed_message``, not a logged
``INTERNAL``); the blocking part of a frame (:func:`service.api.common.serve`) runs on a pool
of ``grpc_workers`` threads. An open stream costs a coroutine, not a thread: idle streams
cannot starve unary calls, health or reflection. Open streams are limited to ``max_streams``
and each ends after ``stream_idle_s`` without a frame. Every call is counted in
``reloc_requests_total`` with its final status, failures included.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
from google.protobuf.json_format import MessageToDict, ParseDict
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pydantic import ValidationError

from service.api import logs
from service.api.access import Keys, Principal
from service.api.admission import Admission, Ticket
from service.api.common import ApiError, check_detection_count, serve
from service.api.grpc._generated.reloc.v1 import relocalizer_pb2 as pb
from service.api.metrics import Metrics
from service.api.registry import Registry, fixed
from service.api.rest.schemas import LocalizeFields, LocalizeResponse
from service.api.settings import Settings
from service.pipeline.localizer import LocalizeError, Localizer
from service.scene.scene_map import SceneMap

log = logging.getLogger(__name__)
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Relocalizer"].full_name

#: gRPC status of each HTTP problem status.
GRPC_CODE = {400: grpc.StatusCode.INVALID_ARGUMENT, 401: grpc.StatusCode.UNAUTHENTICATED,
             404: grpc.StatusCode.NOT_FOUND, 413: grpc.StatusCode.RESOURCE_EXHAUSTED,
             415: grpc.StatusCode.INVALID_ARGUMENT, 422: grpc.StatusCode.INVALID_ARGUMENT,
             500: grpc.StatusCode.INTERNAL, 503: grpc.StatusCode.UNAVAILABLE,
             504: grpc.StatusCode.DEADLINE_EXCEEDED}
INTERNAL = ApiError(500, "internal_error", "the server failed on this request; it is logged")


def request_model(msg: pb.LocalizeRequest, settings: Settings) -> LocalizeFields:
    """The REST request model of a protobuf request (validated the same way).

    Detections are counted before any is converted (413 ``too_many_detections``).

    Presence follows ``docs/conventions.md``: non-empty ``detections`` were sent whatever
    ``has_detections`` says (a client that builds the message with ``json_format.ParseDict``
    from the REST JSON never sets it); ``has_detections`` only marks an explicitly empty
    list. The camera's scalars are read as sent, so ``cx = 0`` is a value, not a missing field.
    """
    check_detection_count(len(msg.detections), settings)
    fields: dict[str, Any] = {"camera_axes": msg.camera_axes or "opencv",
                              "ellipse_mode": msg.ellipse_mode or "predicted",
                              "orientation_sigma_deg": msg.orientation_sigma_deg}
    for key in ("scene", "request_id"):
        if msg.HasField(key):
            fields[key] = getattr(msg, key)
    if msg.HasField("capture_timestamp"):
        fields["capture_timestamp"] = MessageToDict(msg.capture_timestamp)
    if msg.HasField("camera"):
        c = msg.camera
        fields["camera"] = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy,
                            "cx": c.cx, "cy": c.cy}
        if len(c.distortion):
            fields["camera"]["distortion"] = list(c.distortion)
    if msg.HasField("orientation"):
        q = msg.orientation
        fields["orientation"] = {"x": q.x, "y": q.y, "z": q.z, "w": q.w}
    if len(msg.gravity):
        fields["gravity"] = list(msg.gravity)
    if msg.HasField("location_prior"):
        fields["location_prior"] = {"position": list(msg.location_prior.position),
                                    "radius_m": msg.location_prior.radius_m}
    if len(msg.detections) or msg.has_detections:
        fields["detections"] = [_detection(det) for det in msg.detections]
    try:
        return LocalizeFields.model_validate(fields)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc


def _detection(det: pb.Detection) -> dict[str, Any]:
    """The REST fields of one protobuf detection (an empty ``box`` is no box)."""
    out: dict[str, Any] = {"label": det.label}
    if len(det.box):
        out["box"] = list(det.box)
    if det.HasField("ellipse"):
        e = det.ellipse
        out["ellipse"] = {"center": list(e.center), "axes": list(e.axes), "angle": e.angle}
    if det.HasField("score"):
        out["score"] = det.score
    return out


def response_message(r: LocalizeResponse) -> pb.LocalizeResponse:
    """The protobuf response of a REST response model."""
    msg = pb.LocalizeResponse(status=r.status, failure_reason=r.failure_reason or "",
                              scene=r.scene, timings_ms=r.timings_ms,
                              quality=pb.Quality(**r.quality.model_dump(exclude_none=True)),
                              conventions=pb.Conventions(**r.conventions.model_dump()))
    if r.request_id is not None:
        msg.request_id = r.request_id
    if r.capture_timestamp is not None:
        ParseDict(r.capture_timestamp, msg.capture_timestamp)
    if r.pose is not None:
        msg.pose.CopyFrom(pb.Pose(
            position=list(r.pose.position),
            orientation=pb.Quaternion(**r.pose.orientation.model_dump()),
            world_from_cam=[v for row in r.pose.world_from_cam for v in row],
            cam_from_world=[v for row in r.pose.cam_from_world for v in row]))
    for e in r.ellipses:
        item = pb.EllipseResult(label=e.label, box=list(e.box), inlier=e.inlier,
                                ellipse=pb.Ellipse(center=list(e.ellipse.center),
                                                   axes=list(e.ellipse.axes),
                                                   angle=e.ellipse.angle))
        if e.score is not None:
            item.score = e.score
        if e.object_id is not None:
            item.object_id = e.object_id
        msg.ellipses.append(item)
    return msg


def scene_message(scene: SceneMap) -> pb.SceneMap:
    """The protobuf form of a scene map (no server paths)."""
    message = pb.SceneMap(
        name=scene.name, units=scene.units, up=scene.up.tolist(),
        category_id_to_label=scene.category_id_to_label,
        objects=[pb.SceneObject(object_id=o.object_id, category_id=o.category_id,
                                ellipsoid=pb.Ellipsoid(center=o.ellipsoid.center.tolist(),
                                                       axes=o.ellipsoid.axes.tolist(),
                                                       R=o.ellipsoid.R.ravel().tolist()))
                 for o in scene.objects])
    if scene.floor is not None:
        message.floor = scene.floor
    if scene.ceiling is not None:
        message.ceiling = scene.ceiling
    return message


def parse_request(data: bytes, settings: Settings) -> tuple[LocalizeFields, bytes | None]:
    """A ``LocalizeRequest``'s request model and image from its wire bytes."""
    try:
        msg = pb.LocalizeRequest.FromString(data)
    except DecodeError as exc:
        raise ApiError(400, "malformed_message", "the bytes are not a reloc.v1.LocalizeRequest"
                       ) from exc
    return request_model(msg, settings), msg.image or None


class Relocalizer:
    """The ``reloc.v1.Relocalizer`` handlers: bytes in, pipeline on the pool, bytes out."""

    def __init__(self, settings: Settings, registry: Registry, metrics: Metrics,
                 pool: ThreadPoolExecutor, admission: Admission) -> None:
        self.settings, self.registry, self.metrics, self.pool = (settings, registry, metrics,
                                                                 pool)
        self.admission = admission
        self.open_streams = 0

    def _caller(self, context: grpc.aio.ServicerContext) -> Principal:
        """The caller named by the call's metadata (``authorization`` or ``x-api-key``)."""
        metadata = {k.lower(): v for k, v in context.invocation_metadata() or ()
                    if isinstance(v, str)}
        return self.registry.now.keys.authenticate(metadata)

    def handlers(self) -> grpc.GenericRpcHandler:
        """The generic handler of the service (raw bytes in, serialized messages out)."""
        out = {"Localize": grpc.unary_unary_rpc_method_handler(
                   self._counted("Localize", self.localize), response_serializer=_bytes),
               "LocalizeStream": grpc.stream_stream_rpc_method_handler(
                   self.localize_stream, response_serializer=_bytes),
               "ListScenes": grpc.unary_unary_rpc_method_handler(
                   self._counted("ListScenes", self.list_scenes), response_serializer=_bytes),
               "GetScene": grpc.unary_unary_rpc_method_handler(
                   self._counted("GetScene", self.get_scene), response_serializer=_bytes)}
        return grpc.method_handlers_generic_handler(SERVICE_NAME, out)

    def _counted(self, method: str,
                 handler: Callable[[bytes, Principal, grpc.aio.ServicerContext], Awaitable[Any]]
                 ) -> Callable[[bytes, grpc.aio.ServicerContext], Awaitable[Any]]:
        """A unary behaviour: the caller authenticated, every outcome counted.

        Problems become statuses with their ``problem-code``.
        """

        async def behaviour(data: bytes, context: grpc.aio.ServicerContext) -> Any:
            start = time.perf_counter()
            try:
                reply = await handler(data, self._caller(context), context)
            except Exception as exc:  # every failure ends in a status, counted
                err = _problem(exc, method)
                status = GRPC_CODE.get(err.status, grpc.StatusCode.INVALID_ARGUMENT)
                self._count(method, status, start, problem=err.code)
                context.set_trailing_metadata((("problem-code", err.code),))
                await context.abort(status, err.message)
            self._count(method, grpc.StatusCode.OK, start, reply)
            return reply

        return behaviour

    def _count(self, method: str, status: grpc.StatusCode, start: float, reply: Any = None,
               problem: str | None = None) -> None:
        """Count the call in the metrics and write its access-log line."""
        seconds = time.perf_counter() - start
        self.metrics.request("grpc", method, status.name, seconds)
        answer = None
        if isinstance(reply, pb.LocalizeResponse):
            answer = logs.summary(reply.request_id if reply.HasField("request_id") else None,
                                  reply.scene, reply.status, reply.quality.solver or None,
                                  reply.quality.num_inliers, dict(reply.timings_ms))
        logs.access("grpc", method, status.name, seconds, answer, problem)

    async def _frame(self, data: bytes, caller: Principal,
                     deadline: float | None = None) -> pb.LocalizeResponse:
        """One frame: admitted (or refused) at once, then parsed and served on the pool."""
        ticket = self.admission.admit("grpc")
        try:
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(self.pool, self._frame_blocking, ticket, data,
                                              caller, deadline)
        finally:
            ticket.leave()

    def _frame_blocking(self, ticket: Ticket, data: bytes, caller: Principal,
                        deadline: float | None) -> pb.LocalizeResponse:
        with ticket.slot(deadline):  # a frame whose deadline passes waiting is dropped
            localizer = self.registry.now.localizer  # this frame's, whatever reloads
            req, image = parse_request(data, self.settings)
            req = req.model_copy(update={"scene": caller.scene(req.scene, localizer.scenes)})
            return response_message(serve(req, image, self.settings, localizer,
                                          self.metrics))

    async def localize(self, data: bytes, caller: Principal,
                       context: grpc.aio.ServicerContext) -> pb.LocalizeResponse:
        """One frame."""
        remaining = context.time_remaining()
        deadline = None if remaining is None else time.monotonic() + remaining
        return await self._frame(data, caller, deadline)

    async def localize_stream(self, requests: AsyncIterator[bytes],
                              context: grpc.aio.ServicerContext
                              ) -> AsyncIterator[pb.LocalizeStreamResponse]:
        """One answer per frame, in order; a bad frame gets its problem, the stream goes on."""
        try:
            caller = self._caller(context)
        except ApiError as exc:
            self._count("LocalizeStream", grpc.StatusCode.UNAUTHENTICATED, time.perf_counter())
            context.set_trailing_metadata((("problem-code", exc.code),))
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, exc.message)
        if self.open_streams >= self.settings.max_streams:
            self._count("LocalizeStream", grpc.StatusCode.RESOURCE_EXHAUSTED, time.perf_counter())
            context.set_trailing_metadata((("problem-code", "too_many_streams"),))
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_streams: "
                                f"{self.settings.max_streams} streams are open")
        self.open_streams += 1
        try:
            async for reply in self._pipelined(requests, caller, context):
                yield reply
        finally:
            self.open_streams -= 1

    async def _pipelined(self, requests: AsyncIterator[bytes], caller: Principal,
                         context: grpc.aio.ServicerContext
                         ) -> AsyncIterator[pb.LocalizeStreamResponse]:
        """The stream's answers in order, up to ``stream_depth`` frames computed at once.

        While frame n is computed, frame n + 1 is read and started (decode, detect...), so a
        client that sends ahead keeps both cores busy; with ``stream_depth`` frames in
        flight, nothing more is read until the oldest is answered (back-pressure).
        """
        pending: deque[asyncio.Task[pb.LocalizeStreamResponse]] = deque()
        reading: asyncio.Task[bytes] | None = None
        idle_since = time.monotonic()
        try:
            while True:
                if reading is None and len(pending) < self.settings.stream_depth:
                    reading = asyncio.ensure_future(anext(requests))
                waits: set[asyncio.Future[Any]] = set(pending)
                if reading is not None:
                    waits.add(reading)
                if not waits:
                    return
                timeout = None if pending else max(
                    0.0, idle_since + self.settings.stream_idle_s - time.monotonic())
                done, _ = await asyncio.wait(waits, timeout=timeout,
                                             return_when=asyncio.FIRST_COMPLETED)
                if not done:  # nothing in flight and no frame for stream_idle_s
                    context.set_trailing_metadata((("problem-code", "stream_idle"),))
                    await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "stream_idle: no "
                                        f"frame for {self.settings.stream_idle_s} s")
                if reading is not None and reading.done():
                    try:
                        data = reading.result()
                    except StopAsyncIteration:
                        while pending:
                            yield await pending.popleft()
                        return
                    reading = None
                    pending.append(asyncio.ensure_future(self._stream_frame(data, caller)))
                while pending and pending[0].done():
                    yield pending.popleft().result()
                    idle_since = time.monotonic()
        finally:
            for task in (*pending, *([reading] if reading is not None else [])):
                task.cancel()

    async def _stream_frame(self, data: bytes, caller: Principal
                            ) -> pb.LocalizeStreamResponse:
        """One frame of a stream: its answer, or its problem (the stream goes on)."""
        start = time.perf_counter()
        try:
            answer = await self._frame(data, caller)
            self._count("LocalizeStream", grpc.StatusCode.OK, start, answer)
            return pb.LocalizeStreamResponse(response=answer)
        except Exception as exc:  # the frame's problem; the stream goes on
            err = _problem(exc, "LocalizeStream")
            self._count("LocalizeStream", GRPC_CODE.get(
                err.status, grpc.StatusCode.INVALID_ARGUMENT), start, problem=err.code)
            return pb.LocalizeStreamResponse(problem=pb.Problem(
                code=err.code, status=err.status, detail=err.detail))

    async def list_scenes(self, data: bytes, caller: Principal,
                          context: grpc.aio.ServicerContext) -> pb.ListScenesResponse:
        """The loaded scenes (those the caller may use)."""
        return pb.ListScenesResponse(scenes=[
            pb.SceneSummary(name=s.name, num_objects=len(s.objects),
                            labels=sorted(set(s.category_id_to_label.values())),
                            has_detector="detector" in s.models,
                            has_predictor="predictor" in s.models)
            for s in self.registry.now.localizer.scenes.values() if caller.may_use(s.name)])

    async def get_scene(self, data: bytes, caller: Principal,
                        context: grpc.aio.ServicerContext) -> pb.SceneMap:
        """One scene map."""
        try:
            request = pb.GetSceneRequest.FromString(data)
        except DecodeError as exc:
            raise ApiError(400, "malformed_message", "the bytes are not a "
                           "reloc.v1.GetSceneRequest") from exc
        localizer = self.registry.now.localizer
        name = caller.scene(request.name or None, localizer.scenes)
        return scene_message(localizer.scene(name))


def _bytes(message: Any) -> bytes:
    return bytes(message.SerializeToString())


def _problem(exc: Exception, method: str) -> ApiError:
    """The problem of a failed call; an unexpected exception is logged and INTERNAL."""
    if isinstance(exc, ApiError):
        return exc
    if isinstance(exc, LocalizeError):
        return ApiError.from_localize(exc)
    log.error("unexpected error in gRPC %s", method, exc_info=exc)
    return INTERNAL


class GrpcServer:
    """A started ``grpc.aio`` server on an event loop thread of its own.

    Attributes:
        port: the bound port.
    """

    def __init__(self, settings: Settings, localizer: Localizer | Registry, address: str,
                 metrics: Metrics, admission: Admission | None = None) -> None:
        self.pool = ThreadPoolExecutor(settings.grpc_workers, thread_name_prefix="grpc-frame")
        admission = admission or Admission(settings.max_concurrency, settings.max_queue,
                                           metrics)
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="grpc-loop",
                                       daemon=True)
        self.thread.start()
        registry = localizer if isinstance(localizer, Registry) else fixed(
            localizer, Keys.load(settings.api_keys_file))
        self.relocalizer = Relocalizer(settings, registry, metrics, self.pool, admission)
        self.port = self._run(self._start(settings, address))

    def _run(self, coroutine: Awaitable[Any], timeout: float = 30.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)  # type: ignore[arg-type]

    async def _start(self, settings: Settings, address: str) -> int:
        limit = settings.max_body_bytes
        self.server = grpc.aio.server(options=[("grpc.max_receive_message_length", limit),
                                               ("grpc.max_send_message_length", limit)])
        self.server.add_generic_rpc_handlers((self.relocalizer.handlers(),))
        self.health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        port = self.server.add_insecure_port(address)
        if port == 0:
            raise OSError(f"could not bind gRPC to {address}")
        await self.server.start()
        for name in ("", SERVICE_NAME):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info("gRPC listening on %s (port %d)", address, port)
        return int(port)

    def enter_graceful_shutdown(self) -> None:
        """Health turns NOT_SERVING (and stays so); calls are still answered."""
        self._run(self.health.enter_graceful_shutdown())

    def stop(self, grace_s: float) -> None:
        """NOT_SERVING, then stop, letting in-flight calls finish within ``grace_s``."""
        self.enter_graceful_shutdown()
        self._run(self.server.stop(grace_s), timeout=grace_s + 30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.pool.shutdown(wait=True)


def create_server(settings: Settings, localizer: Localizer | Registry, address: str,
                  metrics: Metrics | None = None, admission: Admission | None = None
                  ) -> tuple[GrpcServer, int, GrpcServer]:
    """A started server bound to ``address`` (``"127.0.0.1:0"`` picks a free port).

    Returns the server, the bound port and the server again as the health handle
    (``enter_graceful_shutdown()``). ``metrics`` is shared with the REST app in one process
    (its own otherwise).
    """
    server = GrpcServer(settings, localizer, address, metrics or Metrics(), admission)
    return server, server.port, server


def stop_server(server: GrpcServer, health_handle: GrpcServer | None = None,
                grace_s: float = 5.0) -> None:
    """Report NOT_SERVING first, then stop, letting in-flight calls finish."""
    server.stop(grace_s)

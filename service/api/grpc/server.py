"""The gRPC server on ``grpc.aio``: ``Relocalizer`` (reloc.v1), ``grpc.health.v1``, reflection.

Requests are validated by the same request model as REST (the protobuf message is turned into
that model's fields), so both transports accept and reject exactly the same things; REST
problem statuses map to gRPC codes by the one table of :mod:`service.api.errors`, the stable
problem code leads the status message (``"unknown_scene: no scene named ..."``) and is sent
as trailing metadata ``problem-code``. The handlers are adapters over
:class:`service.api.application.Application`, as the REST routes are.

The server runs an asyncio event loop on a thread of its own. Handlers receive raw bytes and
parse them themselves (random bytes are ``INVALID_ARGUMENT malformed_message``, not a logged
``INTERNAL``); repeated fields are measured before they are read, so a message of millions of
numbers costs nothing; the blocking part of a frame runs on a pool of ``grpc_workers``
threads. An open stream costs a coroutine, not a thread: idle streams cannot starve unary
calls, health or reflection. Open streams are limited to ``max_streams``, ``max_streams_per_key``
for any one key, and each ends after ``stream_idle_s`` without a frame. A call whose client
goes away is not computed if it has not started (and keeps its admission while it computes).
Every call is counted in ``reloc_requests_total`` with its final status, failures included.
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
from service.api.access import Principal
from service.api.admission import Admission, Cancelled, Ticket
from service.api.application import (
    Application,
    CancelFlag,
    SessionWindow,
    application_of,
    check_detection_count,
)
from service.api.errors import GRPC_CODE, INTERNAL, ApiError, as_api_error
from service.api.grpc.proto import pb
from service.api.metrics import Metrics
from service.api.registry import Registry
from service.api.schemas import (
    SCENE_NAME_MAX,
    EllipseOut,
    LocalizeFields,
    LocalizeResponse,
    LocalizeSessionFields,
    LocalizeSessionResponse,
    PoseOut,
)
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from service.scene.scene_map import SceneMap

log = logging.getLogger(__name__)
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Relocalizer"].full_name

#: gRPC status of each HTTP problem status.


def status_code(err: ApiError) -> grpc.StatusCode:
    """The gRPC status of a problem (:data:`service.api.errors.GRPC_CODE`)."""
    return getattr(grpc.StatusCode, GRPC_CODE.get(err.status, "INVALID_ARGUMENT"))


def _numbers(values: Any, field: str, most: int) -> list[float]:
    """A repeated number field, measured before it is read (422 beyond ``most``)."""
    if len(values) > most:
        raise ApiError(422, "invalid_request", f"{field}: at most {most} numbers, got "
                       f"{len(values)}")
    return list(values)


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
        fields["camera"] = _camera(msg.camera)
    if msg.HasField("orientation"):
        fields["orientation"] = _quaternion(msg.orientation)
    if len(msg.gravity):
        fields["gravity"] = _numbers(msg.gravity, "gravity", 3)
    if msg.HasField("location_prior"):
        fields["location_prior"] = _location(msg.location_prior)
    if len(msg.detections) or msg.has_detections:
        fields["detections"] = [_detection(det) for det in msg.detections]
    try:
        return LocalizeFields.model_validate(fields)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc


def _camera(c: pb.Camera) -> dict[str, Any]:
    """The REST fields of a protobuf camera (its scalars as sent, zero included)."""
    out: dict[str, Any] = {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy,
                           "cx": c.cx, "cy": c.cy}
    if len(c.distortion):
        out["distortion"] = _numbers(c.distortion, "camera.distortion", 8)
    return out


def _quaternion(q: pb.Quaternion) -> dict[str, float]:
    """The REST fields of a protobuf quaternion."""
    return {"x": q.x, "y": q.y, "z": q.z, "w": q.w}


def _location(prior: pb.LocationPrior) -> dict[str, Any]:
    """The REST fields of a protobuf location prior."""
    return {"position": _numbers(prior.position, "location_prior.position", 3),
            "radius_m": prior.radius_m}


#: The session fields of a ``SessionFrame`` that count from the stream's first message.
SESSION_FIELDS = ("scene", "camera_axes", "session_up", "ellipse_mode", "location_prior",
                  "max_position_std_m", "max_orientation_std_deg")


def session_model(msg: pb.SessionFrame, first: LocalizeSessionFields | None, settings: Settings
                  ) -> LocalizeSessionFields:
    """The REST session model of one stream message, holding its one frame.

    The session's fields come from the stream's ``first`` frame when this message leaves
    them unset; set to another value, they are refused (422 ``session_changed``).
    """
    check_detection_count(len(msg.detections), settings)
    sent = _session_fields(msg)
    fields: dict[str, Any] = {**sent, "frames": [_session_frame(msg)]}
    if msg.HasField("request_id"):
        fields["request_id"] = msg.request_id
    try:
        model = LocalizeSessionFields.model_validate(fields)
    except ValidationError as exc:
        raise ApiError.from_validation(exc) from exc
    if first is None:
        return model
    changed = [k for k in SESSION_FIELDS if k in sent and k != "scene"
               and getattr(model, k) != getattr(first, k)]
    if changed:
        raise ApiError(422, "session_changed", f"{', '.join(changed)}: a session keeps the "
                       "values of its first frame")
    inherited = {k: getattr(first, k) for k in SESSION_FIELDS if k not in sent}
    if "request_id" not in fields:
        inherited["request_id"] = first.request_id
    return model.model_copy(update=inherited)


def _session_fields(msg: pb.SessionFrame) -> dict[str, Any]:
    """The session fields a message sets (proto3: empty strings and lists are unset)."""
    sent: dict[str, Any] = {}
    if msg.HasField("scene"):
        sent["scene"] = msg.scene
    if msg.camera_axes:
        sent["camera_axes"] = msg.camera_axes
    if len(msg.session_up):
        sent["session_up"] = _numbers(msg.session_up, "session_up", 3)
    if msg.ellipse_mode:
        sent["ellipse_mode"] = msg.ellipse_mode
    if msg.HasField("location_prior"):
        sent["location_prior"] = _location(msg.location_prior)
    for limit in ("max_position_std_m", "max_orientation_std_deg"):
        if msg.HasField(limit):
            sent[limit] = getattr(msg, limit)
    return sent


def _session_frame(msg: pb.SessionFrame) -> dict[str, Any]:
    """The REST fields of a message's frame."""
    frame: dict[str, Any] = {}
    if msg.HasField("camera"):
        frame["camera"] = _camera(msg.camera)
    if msg.HasField("session_from_camera"):
        pose = msg.session_from_camera
        frame["session_from_camera"] = {
            "position": _numbers(pose.position, "session_from_camera.position", 3)}
        if pose.HasField("orientation"):
            frame["session_from_camera"]["orientation"] = _quaternion(pose.orientation)
    if len(msg.detections) or msg.has_detections:
        frame["detections"] = [_detection(det) for det in msg.detections]
    if msg.HasField("capture_timestamp"):
        frame["capture_timestamp"] = MessageToDict(msg.capture_timestamp)
    return frame


def _detection(det: pb.Detection) -> dict[str, Any]:
    """The REST fields of one protobuf detection (an empty ``box`` is no box)."""
    out: dict[str, Any] = {"label": det.label}
    if len(det.box):
        out["box"] = _numbers(det.box, "detections.box", 4)
    if det.HasField("ellipse"):
        e = det.ellipse
        out["ellipse"] = {"center": _numbers(e.center, "detections.ellipse.center", 2),
                          "axes": _numbers(e.axes, "detections.ellipse.axes", 2),
                          "angle": e.angle}
    if det.HasField("score"):
        out["score"] = det.score
    return out


def response_message(r: LocalizeResponse) -> pb.LocalizeResponse:
    """The protobuf response of a REST response model."""
    msg = pb.LocalizeResponse(status=r.status, failure_reason=r.failure_reason or "",
                              scene=r.scene, timings_ms=r.timings_ms, warnings=r.warnings,
                              quality=pb.Quality(**r.quality.model_dump(exclude_none=True)),
                              conventions=pb.Conventions(**r.conventions.model_dump()))
    if r.request_id is not None:
        msg.request_id = r.request_id
    if r.capture_timestamp is not None:
        ParseDict(r.capture_timestamp, msg.capture_timestamp)
    if r.pose is not None:
        msg.pose.CopyFrom(_pose_message(r.pose))
    msg.ellipses.extend(_ellipse_results(r.ellipses))
    return msg


def _ellipse_results(items: list[EllipseOut]) -> list[pb.EllipseResult]:
    """The protobuf detections of an answer."""
    out = []
    for e in items:
        item = pb.EllipseResult(label=e.label, box=list(e.box), inlier=e.inlier,
                                ellipse=pb.Ellipse(center=list(e.ellipse.center),
                                                   axes=list(e.ellipse.axes),
                                                   angle=e.ellipse.angle))
        if e.score is not None:
            item.score = e.score
        if e.object_id is not None:
            item.object_id = e.object_id
        out.append(item)
    return out


def _pose_message(p: PoseOut) -> pb.Pose:
    """The protobuf pose of an answer."""
    return pb.Pose(position=list(p.position),
                   orientation=pb.Quaternion(**p.orientation.model_dump()),
                   world_from_cam=[v for row in p.world_from_cam for v in row],
                   cam_from_world=[v for row in p.cam_from_world for v in row])


def session_message(r: LocalizeSessionResponse) -> pb.SessionResponse:
    """The protobuf answer of a REST session response."""
    msg = pb.SessionResponse(status=r.status, failure_reason=r.failure_reason or "",
                             scene=r.scene, timings_ms=r.timings_ms, warnings=r.warnings,
                             quality=pb.SessionQuality(**r.quality.model_dump(exclude_none=True)),
                             conventions=pb.Conventions(**r.conventions.model_dump()))
    if r.request_id is not None:
        msg.request_id = r.request_id
    if r.map_from_session is not None:
        m = r.map_from_session
        msg.map_from_session.CopyFrom(pb.RigidTransform(
            position=list(m.position), orientation=pb.Quaternion(**m.orientation.model_dump()),
            matrix=[v for row in m.matrix for v in row]))
    if r.pose is not None:
        msg.pose.CopyFrom(_pose_message(r.pose))
    for f in r.frames:
        item = pb.SessionFrameResult(ellipses=_ellipse_results(f.ellipses),
                                     num_inliers=f.num_inliers)
        if f.capture_timestamp is not None:
            ParseDict(f.capture_timestamp, item.capture_timestamp)
        msg.frames.append(item)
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
    """The ``reloc.v1.Relocalizer`` handlers: bytes in, the application on the pool, bytes out."""

    def __init__(self, application: Application, pool: ThreadPoolExecutor) -> None:
        self.application, self.pool = application, pool
        self.settings = application.settings
        self.open_streams = 0
        self.streams_of: dict[str | None, int] = {}

    def _caller(self, context: grpc.aio.ServicerContext) -> Principal:
        """The caller named by the call's metadata (``authorization`` or ``x-api-key``)."""
        pairs = [(k, v) for k, v in context.invocation_metadata() or () if isinstance(v, str)]
        return self.application.authenticate(pairs)

    def handlers(self) -> grpc.GenericRpcHandler:
        """The generic handler of the service (raw bytes in, serialized messages out)."""
        out = {"Localize": grpc.unary_unary_rpc_method_handler(
                   self._counted("Localize", self.localize), response_serializer=_bytes),
               "LocalizeStream": grpc.stream_stream_rpc_method_handler(
                   self.localize_stream, response_serializer=_bytes),
               "LocalizeSession": grpc.stream_stream_rpc_method_handler(
                   self.localize_session, response_serializer=_bytes),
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
            caller, failure = None, None
            try:
                caller = self._caller(context)
                reply = await handler(data, caller, context)
            except Cancelled:
                self._count(method, grpc.StatusCode.CANCELLED, start, key=_name(caller))
                return None
            except Exception as exc:  # every failure ends in a status, counted
                failure = _detached(_problem(exc, method))
                _forget(exc)
            if failure is not None:  # aborted outside the handler, so nothing chains to it
                status = status_code(failure)
                self._count(method, status, start, problem=failure.code, key=_name(caller))
                context.set_trailing_metadata((("problem-code", failure.code),))
                await context.abort(status, failure.message)
            self._count(method, grpc.StatusCode.OK, start, reply, key=_name(caller))
            return reply

        return behaviour

    def _count(self, method: str, status: grpc.StatusCode, start: float, reply: Any = None,
               problem: str | None = None, key: str | None = None) -> None:
        """Count the call in the metrics and write its access-log line."""
        seconds = time.perf_counter() - start
        self.application.metrics.request("grpc", method, status.name, seconds)
        answer: dict[str, Any] = {"key": key} if key is not None else {}
        if isinstance(reply, pb.LocalizeResponse):
            answer.update(logs.summary(reply.request_id if reply.HasField("request_id")
                                       else None, reply.scene, reply.status,
                                       reply.quality.solver or None,
                                       reply.quality.num_inliers, dict(reply.timings_ms)))
        logs.access("grpc", method, status.name, seconds, answer or None, problem)

    async def _frame(self, data: bytes, caller: Principal, deadline: float | None = None,
                     cancelled: CancelFlag | None = None) -> pb.LocalizeResponse:
        """One frame: admitted (or refused) at once, then parsed and served on the pool."""
        ticket = self.application.admit("grpc")
        loop = asyncio.get_running_loop()
        job = loop.run_in_executor(self.pool, self._frame_blocking, ticket, data, caller,
                                   deadline, cancelled)
        del data
        try:
            outcome = await job
        finally:
            ticket.abandon()  # a frame still computing keeps its admission until it ends
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    def _frame_blocking(self, ticket: Ticket, data: bytes, caller: Principal,
                        deadline: float | None, cancelled: CancelFlag | None
                        ) -> pb.LocalizeResponse | ApiError | Cancelled:
        """The frame's answer, or its problem returned (not raised) without a traceback.

        A raised exception would keep this frame — and the request's bytes, up to 20 MB —
        alive in its traceback's reference cycle until the garbage collector runs.
        """
        size = len(data)
        try:
            req, image = parse_request(data, self.settings)
            del data
            return response_message(self.application.localize(ticket, caller, req, image,
                                                               deadline, cancelled))
        except Cancelled:
            return Cancelled()
        except Exception as exc:  # answered as a problem; a bug is logged as INTERNAL
            failure = _detached(_problem(exc, "Localize"))
            _forget(exc)
            return failure
        finally:
            self.application.collect_after(size)

    async def localize(self, data: bytes, caller: Principal,
                       context: grpc.aio.ServicerContext) -> pb.LocalizeResponse:
        """One frame (not computed if the client goes away before it starts)."""
        remaining = context.time_remaining()
        deadline = None if remaining is None else time.monotonic() + remaining
        cancelled = CancelFlag()
        context.add_done_callback(cancelled.set)
        return await self._frame(data, caller, deadline, cancelled)

    async def localize_stream(self, requests: AsyncIterator[bytes],
                              context: grpc.aio.ServicerContext
                              ) -> AsyncIterator[pb.LocalizeStreamResponse]:
        """One answer per frame, in order; a bad frame gets its problem, the stream goes on."""
        caller = await self._open_stream("LocalizeStream", context)
        cancelled = CancelFlag()
        context.add_done_callback(cancelled.set)
        try:
            async for reply in self._pipelined(requests, caller, context, cancelled):
                yield reply
        finally:
            self._close_stream(caller)

    async def _open_stream(self, method: str, context: grpc.aio.ServicerContext) -> Principal:
        """The caller of a new stream, within the stream limits (else the call is aborted)."""
        try:
            caller = self._caller(context)
        except ApiError as exc:
            self._count(method, grpc.StatusCode.UNAUTHENTICATED, time.perf_counter())
            context.set_trailing_metadata((("problem-code", exc.code),))
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, exc.message)
        mine = self.streams_of.get(caller.name, 0)
        if (self.open_streams >= self.settings.max_streams
                or mine >= self.settings.max_streams_per_key):
            self._count(method, grpc.StatusCode.RESOURCE_EXHAUSTED, time.perf_counter(),
                        key=caller.name)
            context.set_trailing_metadata((("problem-code", "too_many_streams"),))
            limit = ("" if self.open_streams >= self.settings.max_streams else " for this key")
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_streams: "
                                f"{self.open_streams if not limit else mine} streams are open"
                                f"{limit}")
        self.open_streams += 1
        self.streams_of[caller.name] = mine + 1
        return caller

    def _close_stream(self, caller: Principal) -> None:
        """A stream of ``caller`` ended."""
        self.open_streams -= 1
        self.streams_of[caller.name] -= 1
        if not self.streams_of[caller.name]:
            del self.streams_of[caller.name]

    async def localize_session(self, requests: AsyncIterator[bytes],
                               context: grpc.aio.ServicerContext
                               ) -> AsyncIterator[pb.SessionAnswer]:
        """One answer per frame: the alignment of the stream's window (the last 16 frames).

        Frames are computed one at a time, in order (each answer depends on the frames
        before it); a frame that cannot be used gets its problem and the stream goes on.
        """
        caller = await self._open_stream("LocalizeSession", context)
        window = SessionWindow()
        cancelled = CancelFlag()
        context.add_done_callback(cancelled.set)
        try:
            while True:
                try:
                    data = await asyncio.wait_for(anext(requests),
                                                  timeout=self.settings.stream_idle_s)
                except StopAsyncIteration:
                    return
                except TimeoutError:
                    context.set_trailing_metadata((("problem-code", "stream_idle"),))
                    await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "stream_idle: no "
                                        f"frame for {self.settings.stream_idle_s} s")
                yield await self._session_frame(data, caller, window, cancelled)
        finally:
            self._close_stream(caller)

    async def _session_frame(self, data: bytes, caller: Principal, window: SessionWindow,
                             cancelled: CancelFlag) -> pb.SessionAnswer:
        """One frame of a session stream: the window's alignment, or the frame's problem."""
        start = time.perf_counter()
        ticket: Ticket | None = None
        outcome: pb.SessionResponse | ApiError | Cancelled
        try:
            ticket = self.application.admit("grpc")
            outcome = await asyncio.get_running_loop().run_in_executor(
                self.pool, self._session_blocking, ticket, data, caller, window, cancelled)
        except ApiError as exc:  # refused at admission
            outcome = _detached(exc)
        finally:
            if ticket is not None:
                ticket.abandon()
        if isinstance(outcome, Cancelled):
            self._count("LocalizeSession", grpc.StatusCode.CANCELLED, start, key=caller.name)
            return pb.SessionAnswer()
        if isinstance(outcome, ApiError):
            self._count("LocalizeSession", status_code(outcome), start, problem=outcome.code,
                        key=caller.name)
            return pb.SessionAnswer(problem=pb.Problem(
                code=outcome.code, status=int(outcome.status), detail=outcome.detail))
        self._count("LocalizeSession", grpc.StatusCode.OK, start, key=caller.name)
        return pb.SessionAnswer(response=outcome)

    def _session_blocking(self, ticket: Ticket, data: bytes, caller: Principal,
                          window: SessionWindow, cancelled: CancelFlag
                          ) -> pb.SessionResponse | ApiError | Cancelled:
        """A session frame's answer, or its problem returned (see :meth:`_frame_blocking`)."""
        size = len(data)
        try:
            try:
                msg = pb.SessionFrame.FromString(data)
            except DecodeError as exc:
                raise ApiError(400, "malformed_message", "the bytes are not a "
                               "reloc.v1.SessionFrame") from exc
            del data
            req = session_model(msg, window.fields, self.settings)
            return session_message(self.application.session_frame(
                ticket, caller, req, msg.image or None, window, cancelled))
        except Cancelled:
            return Cancelled()
        except Exception as exc:  # answered as a problem; a bug is logged as INTERNAL
            failure = _detached(_problem(exc, "LocalizeSession"))
            _forget(exc)
            return failure
        finally:
            self.application.collect_after(size)

    async def _pipelined(self, requests: AsyncIterator[bytes], caller: Principal,
                         context: grpc.aio.ServicerContext, cancelled: CancelFlag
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
                    pending.append(asyncio.ensure_future(self._stream_frame(data, caller,
                                                                            cancelled)))
                while pending and pending[0].done():
                    yield pending.popleft().result()
                    idle_since = time.monotonic()
        finally:
            for task in (*pending, *([reading] if reading is not None else [])):
                task.cancel()

    async def _stream_frame(self, data: bytes, caller: Principal, cancelled: CancelFlag
                            ) -> pb.LocalizeStreamResponse:
        """One frame of a stream: its answer, or its problem (the stream goes on)."""
        start = time.perf_counter()
        try:
            answer = await self._frame(data, caller, cancelled=cancelled)
            self._count("LocalizeStream", grpc.StatusCode.OK, start, answer, key=caller.name)
            return pb.LocalizeStreamResponse(response=answer)
        except Cancelled:
            self._count("LocalizeStream", grpc.StatusCode.CANCELLED, start, key=caller.name)
            return pb.LocalizeStreamResponse()
        except Exception as exc:  # the frame's problem; the stream goes on
            err = _problem(exc, "LocalizeStream")
            self._count("LocalizeStream", status_code(err), start, problem=err.code,
                        key=caller.name)
            return pb.LocalizeStreamResponse(problem=pb.Problem(
                code=err.code, status=err.status, detail=err.detail))

    async def list_scenes(self, data: bytes, caller: Principal,
                          context: grpc.aio.ServicerContext) -> pb.ListScenesResponse:
        """The loaded scenes (those the caller may use)."""
        return pb.ListScenesResponse(scenes=[pb.SceneSummary(**s.model_dump())
                                             for s in self.application.scenes(caller)])

    async def get_scene(self, data: bytes, caller: Principal,
                        context: grpc.aio.ServicerContext) -> pb.SceneMap:
        """One scene map (names validated as REST's path is)."""
        try:
            request = pb.GetSceneRequest.FromString(data)
        except DecodeError as exc:
            raise ApiError(400, "malformed_message", "the bytes are not a "
                           "reloc.v1.GetSceneRequest") from exc
        if len(request.name) > SCENE_NAME_MAX:
            raise ApiError(422, "invalid_request", f"name: at most {SCENE_NAME_MAX} "
                           "characters")
        return scene_message(self.application.scene(caller, request.name or None))


def _bytes(message: Any) -> bytes:
    return bytes(message.SerializeToString())


def _problem(exc: Exception, method: str) -> ApiError:
    """The problem of a failed call; an unexpected exception is logged and INTERNAL."""
    err = as_api_error(exc)
    if err is not None:
        return err
    log.error("unexpected error in gRPC %s", method, exc_info=exc)
    return INTERNAL


def _detached(err: ApiError) -> ApiError:
    """The same problem with no traceback or chained exception (nothing to keep alive)."""
    copy = ApiError(err.status, err.code, err.detail, err.errors)
    copy.error_count = err.error_count
    if hasattr(err, "retry_after_s"):
        copy.retry_after_s = err.retry_after_s  # type: ignore[attr-defined]
    return copy


def _forget(exc: BaseException | None) -> None:
    """Drop the tracebacks of an exception and of its chain.

    Their frames hold the request's bytes (20 MB at most), which a failed call must not keep
    after it is answered.
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        exc.__traceback__ = None
        exc = exc.__cause__ or exc.__context__


def _name(caller: Principal | None) -> str | None:
    """The key name of a caller, if known (for the access log)."""
    return None if caller is None else caller.name


class GrpcServer:
    """A started ``grpc.aio`` server on an event loop thread of its own.

    Attributes:
        port: the bound port.
    """

    def __init__(self, settings: Settings, target: Localizer | Registry | Application,
                 address: str, metrics: Metrics, admission: Admission | None = None) -> None:
        self.pool = ThreadPoolExecutor(settings.grpc_workers, thread_name_prefix="grpc-frame")
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="grpc-loop",
                                       daemon=True)
        self.thread.start()
        self.relocalizer = Relocalizer(application_of(settings, target, metrics, admission),
                                       self.pool)
        self.port = self._run(self._start(settings, address))

    def _run(self, coroutine: Awaitable[Any], timeout: float = 30.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)  # type: ignore[arg-type]

    async def _start(self, settings: Settings, address: str) -> int:
        limit = settings.max_body_bytes
        self.server = grpc.aio.server(options=[
            ("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
            # a connection holds at most this many calls, and no call lives forever: a
            # message withheld mid-way is dropped when its connection ages out
            ("grpc.max_concurrent_streams", settings.grpc_max_calls_per_connection),
            ("grpc.max_connection_age_ms", int(1e3 * settings.grpc_max_connection_age_s)),
            ("grpc.max_connection_age_grace_ms", int(1e3 * settings.body_timeout_s)),
            ("grpc.max_connection_idle_ms", int(1e3 * settings.stream_idle_s))])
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


def create_server(settings: Settings, target: Localizer | Registry | Application, address: str,
                  metrics: Metrics | None = None, admission: Admission | None = None
                  ) -> GrpcServer:
    """A started server bound to ``address`` (``"127.0.0.1:0"`` picks a free port: ``.port``).

    ``target`` is the application both transports share in one process (``reloc serve``),
    or a registry or a localizer for a server of its own.
    """
    return GrpcServer(settings, target, address, metrics or Metrics(), admission)


def stop_server(server: GrpcServer, grace_s: float = 5.0) -> None:
    """Report NOT_SERVING first, then stop, letting in-flight calls finish."""
    server.stop(grace_s)

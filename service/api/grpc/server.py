"""The gRPC server: ``Relocalizer`` (reloc.v1), ``grpc.health.v1`` and server reflection.

Requests are validated by the same request model as REST (the protobuf message is turned into
that model's fields), so both transports accept and reject exactly the same things; REST
problem statuses map to gRPC codes (:data:`GRPC_CODE`) and the stable problem code leads the
status message (``"unknown_scene: no scene named ..."``) and is sent as trailing metadata
``problem-code``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from concurrent import futures
from typing import Any

import grpc
from google.protobuf.json_format import MessageToDict, ParseDict
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pydantic import ValidationError

from service.api.common import ApiError, checked_image
from service.api.grpc._generated.reloc.v1 import relocalizer_pb2 as pb
from service.api.grpc._generated.reloc.v1 import relocalizer_pb2_grpc as pb_grpc
from service.api.metrics import Metrics
from service.api.rest.convert import to_query, to_response
from service.api.rest.schemas import LocalizeFields, LocalizeResponse
from service.api.settings import Settings
from service.pipeline.localizer import LocalizeError, Localizer
from service.scene.scene_map import SceneMap

log = logging.getLogger(__name__)
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Relocalizer"].full_name

#: gRPC status of each HTTP problem status.
GRPC_CODE = {400: grpc.StatusCode.INVALID_ARGUMENT, 404: grpc.StatusCode.NOT_FOUND,
             413: grpc.StatusCode.RESOURCE_EXHAUSTED, 415: grpc.StatusCode.INVALID_ARGUMENT,
             422: grpc.StatusCode.INVALID_ARGUMENT, 500: grpc.StatusCode.INTERNAL}


def request_model(msg: pb.LocalizeRequest) -> LocalizeFields:
    """The REST request model of a protobuf request (validated the same way).

    Presence follows ``conventions.md``: non-empty ``detections`` were sent whatever
    ``has_detections`` says (a client that builds the message with ``json_format.ParseDict``
    from the REST JSON never sets it); ``has_detections`` only marks an explicitly empty
    list. The camera's scalars are read as sent, so ``cx = 0`` is a value, not a missing field.
    """
    fields: dict[str, Any] = {"camera_axes": msg.camera_axes or "opencv",
                              "ellipse_mode": msg.ellipse_mode or "predicted"}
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
    if len(msg.detections) or msg.has_detections:
        fields["detections"] = [_detection(det) for det in msg.detections]
    return LocalizeFields.model_validate(fields)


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
    return pb.SceneMap(
        name=scene.name, units=scene.units, up=scene.up.tolist(),
        category_id_to_label=scene.category_id_to_label,
        objects=[pb.SceneObject(object_id=o.object_id, category_id=o.category_id,
                                ellipsoid=pb.Ellipsoid(center=o.ellipsoid.center.tolist(),
                                                       axes=o.ellipsoid.axes.tolist(),
                                                       R=o.ellipsoid.R.ravel().tolist()))
                 for o in scene.objects])


class RelocalizerServicer(pb_grpc.RelocalizerServicer):  # type: ignore[misc]
    """Thin adapter: protobuf in, pipeline, protobuf out."""

    def __init__(self, settings: Settings, localizer: Localizer, metrics: Metrics) -> None:
        self.settings, self.localizer, self.metrics = settings, localizer, metrics

    def _count(self, method: str, status: grpc.StatusCode, start: float) -> None:
        self.metrics.request("grpc", method, status.name, time.perf_counter() - start)

    def _serve_one(self, msg: pb.LocalizeRequest) -> pb.LocalizeResponse:
        """Answer one request or raise :class:`ApiError`."""
        try:
            req = request_model(msg)
        except ValidationError as exc:
            errors = [{"loc": ".".join(str(p) for p in e["loc"]), "msg": e["msg"]}
                      for e in exc.errors(include_url=False, include_input=False)]
            detail = "; ".join(f"{e['loc']}: {e['msg']}" for e in errors)
            raise ApiError(422, "invalid_request", detail, errors) from exc
        image = checked_image(req, msg.image or None, self.settings)
        try:
            result = self.localizer.localize(to_query(req, image))
        except LocalizeError as exc:
            raise ApiError.from_localize(exc) from exc
        self.metrics.localized(result)
        return response_message(to_response(result, req))

    def Localize(self, request: pb.LocalizeRequest,
                 context: grpc.ServicerContext) -> pb.LocalizeResponse:
        """One frame."""
        start = time.perf_counter()
        try:
            reply = self._serve_one(request)
        except ApiError as exc:
            status = GRPC_CODE.get(exc.status, grpc.StatusCode.INVALID_ARGUMENT)
            self._count("Localize", status, start)
            context.set_trailing_metadata((("problem-code", exc.code),))
            context.abort(status, f"{exc.code}: {exc.detail}")
            raise  # unreachable: abort raises
        self._count("Localize", grpc.StatusCode.OK, start)
        return reply

    def LocalizeStream(self, request_iterator: Iterator[pb.LocalizeRequest],
                       context: grpc.ServicerContext) -> Iterator[pb.LocalizeStreamResponse]:
        """One answer per frame, in order; a bad frame gets its problem, the stream goes on."""
        for request in request_iterator:
            start = time.perf_counter()
            try:
                reply = pb.LocalizeStreamResponse(response=self._serve_one(request))
                self._count("LocalizeStream", grpc.StatusCode.OK, start)
            except ApiError as exc:
                reply = pb.LocalizeStreamResponse(problem=pb.Problem(
                    code=exc.code, status=exc.status, detail=exc.detail))
                self._count("LocalizeStream", GRPC_CODE.get(exc.status,
                                                            grpc.StatusCode.INVALID_ARGUMENT),
                            start)
            yield reply

    def ListScenes(self, request: pb.ListScenesRequest,
                   context: grpc.ServicerContext) -> pb.ListScenesResponse:
        """The loaded scenes."""
        return pb.ListScenesResponse(scenes=[
            pb.SceneSummary(name=s.name, num_objects=len(s.objects),
                            labels=sorted(set(s.category_id_to_label.values())),
                            has_detector="detector" in s.models,
                            has_predictor="predictor" in s.models)
            for s in self.localizer.scenes.values()])

    def GetScene(self, request: pb.GetSceneRequest,
                 context: grpc.ServicerContext) -> pb.SceneMap:
        """One scene map."""
        try:
            return scene_message(self.localizer.scene(request.name or None))
        except LocalizeError as exc:
            err = ApiError.from_localize(exc)
            context.set_trailing_metadata((("problem-code", err.code),))
            context.abort(GRPC_CODE[err.status], f"{err.code}: {err.detail}")
            raise


def create_server(settings: Settings, localizer: Localizer, address: str,
                  metrics: Metrics | None = None
                  ) -> tuple[grpc.Server, int, health.HealthServicer]:
    """A started server bound to ``address`` (``"127.0.0.1:0"`` picks a free port).

    Returns the server, the bound port and its health servicer (SERVING once started).
    ``metrics`` is shared with the REST app in one process (its own otherwise).
    """
    limit = settings.max_body_bytes
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=settings.grpc_workers),
                         options=[("grpc.max_receive_message_length", limit),
                                  ("grpc.max_send_message_length", limit)])
    pb_grpc.add_RelocalizerServicer_to_server(
        RelocalizerServicer(settings, localizer, metrics or Metrics()), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    port = server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"could not bind gRPC to {address}")
    server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    log.info("gRPC listening on %s (port %d)", address, port)
    return server, port, health_servicer


def stop_server(server: grpc.Server, health_servicer: health.HealthServicer,
                grace_s: float = 5.0) -> None:
    """Report NOT_SERVING first, then stop, letting in-flight calls finish."""
    health_servicer.enter_graceful_shutdown()
    server.stop(grace_s).wait()

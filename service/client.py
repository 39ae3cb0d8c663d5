"""A small client for the service, over REST (stdlib HTTP) or gRPC, with typed results.

>>> client = RestClient("http://127.0.0.1:8000")          # doctest: +SKIP
>>> answer = client.localize(camera, detections=[...])    # doctest: +SKIP
>>> answer.position, answer.quality.num_inliers            # doctest: +SKIP
>>> session = client.localize_session(frames, session_up=[0, 1, 0])  # doctest: +SKIP
>>> session.map_from_session                               # doctest: +SKIP

Both clients take the request fields of ``docs/conventions.md`` as plain Python values and return
the same :class:`LocalizeAnswer` (one frame) or :class:`SessionAnswer` (an AR session); errors
raise :class:`ServiceError` with the problem code.
"""

from __future__ import annotations

import base64
import json
import urllib.error
import urllib.request
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf.json_format import MessageToDict, ParseDict

from service.api.grpc.proto import pb, pb_grpc


class ServiceError(Exception):
    """The service refused a request: ``status`` (HTTP or gRPC name), stable ``code``."""

    def __init__(self, status: int | str, code: str, detail: str) -> None:
        super().__init__(f"{status} {code}: {detail}")
        self.status, self.code, self.detail = status, code, detail


@dataclass(frozen=True)
class Quality:
    """How well the pose is supported."""

    num_detections: int
    num_inliers: int
    solver: str | None
    mean_iou: float
    position_std_m: float | None = None
    orientation_std_deg: float | None = None


@dataclass(frozen=True)
class LocalizeAnswer:
    """A localization answer (the same whichever transport carried it)."""

    status: str
    failure_reason: str | None
    position: tuple[float, float, float] | None
    orientation: dict[str, float] | None
    world_from_cam: list[list[float]] | None
    ellipses: list[dict[str, Any]]
    quality: Quality
    scene: str
    timings_ms: dict[str, float]

    @property
    def localized(self) -> bool:
        """Whether a pose was found."""
        return self.status == "localized"

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LocalizeAnswer:
        """From the REST response body."""
        pose = d.get("pose")
        q = d["quality"]
        return cls(d["status"], d.get("failure_reason"),
                   tuple(pose["position"]) if pose else None,
                   pose["orientation"] if pose else None, pose["world_from_cam"] if pose else None,
                   d["ellipses"],
                   Quality(q["num_detections"], q["num_inliers"], q["solver"], q["mean_iou"],
                           q.get("position_std_m"), q.get("orientation_std_deg")),
                   d["scene"], d["timings_ms"])


@dataclass(frozen=True)
class SessionAnswer:
    """An AR session's answer (the same whichever transport carried it).

    ``map_from_session`` is the 4×4 row-major ``x_map = R x_session + t``; ``world_from_cam``
    the last frame's camera in the map; ``frames`` each frame's ``{ellipses, num_inliers}``.
    """

    status: str
    failure_reason: str | None
    map_from_session: list[list[float]] | None
    position: tuple[float, float, float] | None
    world_from_cam: list[list[float]] | None
    frames: list[dict[str, Any]]
    quality: dict[str, Any]
    scene: str
    timings_ms: dict[str, float]

    @property
    def localized(self) -> bool:
        """Whether the session was aligned."""
        return self.status == "localized"

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SessionAnswer:
        """From the REST response body."""
        pose, m = d.get("pose"), d.get("map_from_session")
        return cls(d["status"], d.get("failure_reason"), m["matrix"] if m else None,
                   tuple(pose["position"]) if pose else None,
                   pose["world_from_cam"] if pose else None, d["frames"], d["quality"],
                   d["scene"], d["timings_ms"])


def _request_body(camera: dict[str, Any], detections: list[dict[str, Any]] | None,
                  **fields: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"camera": camera}
    if detections is not None:
        body["detections"] = detections
    body.update({k: v for k, v in fields.items() if v is not None})
    return body


class RestClient:
    """``POST /v1/localize`` and ``GET /v1/scenes`` over HTTP (no third-party packages)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", timeout_s: float = 30.0) -> None:
        self.base_url, self.timeout_s = base_url.rstrip("/"), timeout_s

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base_url + path, data=data, method=method,
                                     headers={"content-type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            try:
                problem = json.loads(exc.read())
            except ValueError:
                problem = {"code": "http_error", "detail": str(exc)}
            raise ServiceError(exc.code, problem.get("code", "?"),
                               problem.get("detail", "")) from exc
        except urllib.error.URLError as exc:  # nothing answered: say where we called
            raise OSError(f"no answer from {self.base_url}{path}: {exc.reason} (is "
                          "`reloc serve` running there? --server URL)") from exc

    def localize(self, camera: dict[str, Any], detections: list[dict[str, Any]] | None = None,
                 image: bytes | None = None, **fields: Any) -> LocalizeAnswer:
        """Localize one frame; ``fields`` are the other request fields (scene, orientation...)."""
        body = _request_body(camera, detections, **fields)
        if image is not None:
            body["image"] = base64.b64encode(image).decode()
        return LocalizeAnswer.from_json(self._call("POST", "/v1/localize", body))

    def localize_session(self, frames: list[dict[str, Any]],
                         images: list[bytes | None] | None = None, **fields: Any
                         ) -> SessionAnswer:
        """Align an AR session.

        ``frames``: ``{camera, session_from_camera, detections?}`` each, oldest first;
        ``images``: each frame's JPEG/PNG or None; ``fields``: ``scene``, ``camera_axes``,
        ``session_up``...
        """
        body = {**{k: v for k, v in fields.items() if v is not None}, "frames": [
            {**f, **({"image": base64.b64encode(img).decode()} if img is not None else {})}
            for f, img in zip(frames, images or [None] * len(frames), strict=True)]}
        return SessionAnswer.from_json(self._call("POST", "/v1/localize/session", body))

    def scenes(self) -> list[dict[str, Any]]:
        """The loaded scenes."""
        return list(self._call("GET", "/v1/scenes"))


class GrpcClient:
    """The same calls over gRPC (``reloc.v1.Relocalizer``)."""

    def __init__(self, target: str = "127.0.0.1:50051", timeout_s: float = 30.0) -> None:
        self.channel = grpc.insecure_channel(target)
        self.stub = pb_grpc.RelocalizerStub(self.channel)
        self.timeout_s = timeout_s

    def close(self) -> None:
        """Close the channel."""
        self.channel.close()

    def localize(self, camera: dict[str, Any], detections: list[dict[str, Any]] | None = None,
                 image: bytes | None = None, **fields: Any) -> LocalizeAnswer:
        """Localize one frame (same arguments as :meth:`RestClient.localize`)."""
        msg = pb.LocalizeRequest(camera=pb.Camera(**camera), image=image or b"")
        for key in ("scene", "camera_axes", "ellipse_mode", "request_id"):
            if fields.get(key) is not None:
                setattr(msg, key, fields[key])
        if fields.get("orientation") is not None:
            msg.orientation.CopyFrom(pb.Quaternion(**fields["orientation"]))
        if fields.get("orientation_sigma_deg") is not None:
            msg.orientation_sigma_deg = fields["orientation_sigma_deg"]
        if fields.get("gravity") is not None:
            msg.gravity.extend(fields["gravity"])
        if detections is not None:
            msg.has_detections = True
            for d in detections:
                det = pb.Detection(label=d["label"], box=d.get("box") or [])
                if d.get("ellipse") is not None:
                    det.ellipse.CopyFrom(pb.Ellipse(**d["ellipse"]))
                if d.get("score") is not None:
                    det.score = d["score"]
                msg.detections.append(det)
        try:
            reply = self.stub.Localize(msg, timeout=self.timeout_s)
        except grpc.RpcError as exc:
            detail = exc.details() or ""
            code = detail.split(":", 1)[0] if ":" in detail else "?"
            raise ServiceError(exc.code().name, code, detail) from exc
        return _answer_from_message(reply)


    def localize_session(self, frames: Iterable[dict[str, Any]], **fields: Any
                         ) -> Iterator[SessionAnswer | ServiceError]:
        """An AR session as a stream: one answer per frame sent, the alignment so far.

        ``frames`` as for :meth:`RestClient.localize_session`, each with an optional
        ``image`` (bytes); ``fields`` (``scene``, ``camera_axes``, ``session_up``...) go with
        the first frame. A frame the service cannot use yields its :class:`ServiceError`
        (the stream goes on); a failure of the whole stream raises it.
        """

        def messages() -> Iterator[pb.SessionFrame]:
            for i, frame in enumerate(frames):
                body = {k: v for k, v in frame.items() if k != "image"}
                if i == 0:
                    body.update({k: v for k, v in fields.items() if v is not None})
                msg = ParseDict(body, pb.SessionFrame())
                msg.has_detections = "detections" in body
                msg.image = frame.get("image") or b""
                yield msg

        try:
            for reply in self.stub.LocalizeSession(messages(), timeout=self.timeout_s):
                if reply.WhichOneof("result") == "problem":
                    yield ServiceError(reply.problem.status, reply.problem.code,
                                       reply.problem.detail)
                else:
                    yield _session_from_message(reply.response)
        except grpc.RpcError as exc:
            detail = exc.details() or ""
            code = detail.split(":", 1)[0] if ":" in detail else "?"
            raise ServiceError(exc.code().name, code, detail) from exc


def _session_from_message(r: pb.SessionResponse) -> SessionAnswer:
    """A session answer from its protobuf message."""
    d = MessageToDict(r, preserving_proto_field_name=True,
                      always_print_fields_with_no_presence=True)
    pose = None
    if r.HasField("pose"):
        m = list(r.pose.world_from_cam)
        pose = {"position": list(r.pose.position),
                "world_from_cam": [m[i : i + 4] for i in range(0, 16, 4)]}
    transform = None
    if r.HasField("map_from_session"):
        m = list(r.map_from_session.matrix)
        transform = {"matrix": [m[i : i + 4] for i in range(0, 16, 4)]}
    return SessionAnswer.from_json({
        "status": r.status, "failure_reason": r.failure_reason or None, "pose": pose,
        "map_from_session": transform, "frames": d.get("frames", []), "quality": d["quality"],
        "scene": r.scene, "timings_ms": dict(r.timings_ms)})


def _answer_from_message(r: pb.LocalizeResponse) -> LocalizeAnswer:
    d = MessageToDict(r, preserving_proto_field_name=True,
                      always_print_fields_with_no_presence=True)
    pose = None
    if r.HasField("pose"):
        m = list(r.pose.world_from_cam)
        pose = {"position": list(r.pose.position), "orientation": d["pose"]["orientation"],
                "world_from_cam": [m[i : i + 4] for i in range(0, 16, 4)]}
    q = r.quality
    body = {"status": r.status, "failure_reason": r.failure_reason or None, "pose": pose,
            "ellipses": d.get("ellipses", []), "scene": r.scene,
            "timings_ms": dict(r.timings_ms),
            "quality": {"num_detections": q.num_detections, "num_inliers": q.num_inliers,
                        "solver": q.solver or None, "mean_iou": q.mean_iou,
                        "position_std_m": q.position_std_m if q.HasField("position_std_m")
                        else None,
                        "orientation_std_deg": q.orientation_std_deg
                        if q.HasField("orientation_std_deg") else None}}
    return LocalizeAnswer.from_json(body)

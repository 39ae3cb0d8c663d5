"""gRPC over a real channel (port 0): same answers as REST, error codes, stream order, stubs."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient
from google.protobuf.json_format import ParseDict
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.api.grpc.proto import pb, pb_grpc
from service.api.grpc.server import create_server, stop_server
from service.api.rest.app import create_app
from tests.fixtures.api import SETTINGS, frame, shared_localizer

ROOT = Path(__file__).resolve().parents[2]
#: 25 Mpx on the wire in a few tens of kB: over the default 4096² pixel limit
BIG_PNG = cv2.imencode(".png", np.zeros((5000, 5000), np.uint8))[1].tobytes()


@pytest.fixture(scope="module")
def channel() -> Iterator[grpc.Channel]:
    server = create_server(SETTINGS, shared_localizer(), "127.0.0.1:0")
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        yield ch
    stop_server(server, grace_s=1.0)


def to_message(body: dict[str, Any]) -> pb.LocalizeRequest:
    msg = pb.LocalizeRequest(scene=body["scene"], camera=pb.Camera(**body["camera"]),
                             request_id=body.get("request_id", ""))
    if "detections" in body:
        msg.has_detections = True
        for d in body["detections"]:
            det = pb.Detection(label=d["label"], box=d.get("box", []))
            if "ellipse" in d:
                det.ellipse.CopyFrom(pb.Ellipse(**d["ellipse"]))
            msg.detections.append(det)
    return msg


def test_localize_matches_rest(channel: grpc.Channel) -> None:
    cam, body = frame(4)
    stub = pb_grpc.RelocalizerStub(channel)
    reply = stub.Localize(to_message(body))
    assert reply.status == "localized" and reply.quality.solver == "p3p"
    assert reply.request_id == "abc" and reply.scene == "tabletop"
    rest = TestClient(create_app(SETTINGS, shared_localizer())).post(
        "/v1/localize", json=body).json()
    np.testing.assert_allclose(reply.pose.position, rest["pose"]["position"], atol=1e-12)
    np.testing.assert_allclose(np.reshape(reply.pose.cam_from_world, (4, 4)), cam.matrix(),
                               atol=1e-6)
    assert [e.object_id for e in reply.ellipses] == [e["object_id"] for e in rest["ellipses"]]


@pytest.mark.parametrize(
    ("mutate", "code", "problem"),
    [
        (lambda m: setattr(m, "scene", "nowhere"), grpc.StatusCode.NOT_FOUND, "unknown_scene"),
        (lambda m: m.camera.__setattr__("fx", -1.0), grpc.StatusCode.INVALID_ARGUMENT,
         "invalid_request"),
        (lambda m: (m.ClearField("detections"), m.__setattr__("has_detections", False)),
         grpc.StatusCode.INVALID_ARGUMENT, "image_required"),
        (lambda m: m.detections.extend([pb.Detection(label="mug", box=[0, 0, 1, 1])] * 21),
         grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_detections"),
        (lambda m: setattr(m, "image", b"not an image"), grpc.StatusCode.INVALID_ARGUMENT,
         "not_an_image"),
        (lambda m: setattr(m, "image", BIG_PNG), grpc.StatusCode.RESOURCE_EXHAUSTED,
         "image_too_large"),
        (lambda m: m.ClearField("scene"), grpc.StatusCode.INVALID_ARGUMENT, "scene_required"),
        (lambda m: m.ClearField("detections") or m.detections.append(
            pb.Detection(label="mug", box=[10, 10, 50, 60])), grpc.StatusCode.INVALID_ARGUMENT,
         "no_predictor"),
        (lambda m: m.detections.append(pb.Detection(label="mug", box=[10, 10, 5, 60])),
         grpc.StatusCode.INVALID_ARGUMENT, "invalid_request"),
    ],
)
def test_errors_map_to_status_codes(channel: grpc.Channel, mutate: Any,
                                    code: grpc.StatusCode, problem: str) -> None:
    _, body = frame()
    msg = to_message(body)
    mutate(msg)
    with pytest.raises(grpc.RpcError) as exc:
        pb_grpc.RelocalizerStub(channel).Localize(msg)
    assert exc.value.code() == code
    assert exc.value.details().startswith(problem + ":")
    assert ("problem-code", problem) in tuple(exc.value.trailing_metadata())


def test_stream_answers_in_order_and_survives_a_bad_frame(channel: grpc.Channel) -> None:
    frames = [frame(v) for v in (0, 5, 10, 15, 20)]
    messages = [to_message(b) for _, b in frames]
    for i, m in enumerate(messages):
        m.request_id = f"frame-{i}"
    messages[2].scene = "nowhere"
    replies = list(pb_grpc.RelocalizerStub(channel).LocalizeStream(iter(messages)))
    assert len(replies) == 5
    assert replies[2].WhichOneof("result") == "problem"
    assert replies[2].problem.code == "unknown_scene" and replies[2].problem.status == 404
    for i in (0, 1, 3, 4):
        r = replies[i].response
        assert r.request_id == f"frame-{i}" and r.status == "localized"
        np.testing.assert_allclose(r.pose.position, frames[i][0].origin_of_b_in_a, atol=1e-6)


def test_scenes_health_and_reflection(channel: grpc.Channel) -> None:
    stub = pb_grpc.RelocalizerStub(channel)
    scenes = stub.ListScenes(pb.ListScenesRequest()).scenes
    assert [s.name for s in scenes] == ["demo", "tabletop"]
    assert scenes[1].num_objects == 6 and not scenes[1].has_detector
    assert scenes[0].has_detector and scenes[0].has_predictor
    scene = stub.GetScene(pb.GetSceneRequest(name="tabletop"))
    assert len(scene.objects) == 6 and dict(scene.category_id_to_label)[4] == "mug"
    with pytest.raises(grpc.RpcError) as exc:
        stub.GetScene(pb.GetSceneRequest(name="nowhere"))
    assert exc.value.code() == grpc.StatusCode.NOT_FOUND
    health = health_pb2_grpc.HealthStub(channel)
    for name in ("", "reloc.v1.Relocalizer"):
        reply = health.Check(health_pb2.HealthCheckRequest(service=name))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_graceful_stop_turns_health_not_serving() -> None:
    server = create_server(SETTINGS, shared_localizer(), "127.0.0.1:0")
    server.enter_graceful_shutdown()
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        reply = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
        assert reply.status == health_pb2.HealthCheckResponse.NOT_SERVING
    stop_server(server, grace_s=0.5)


def test_generated_stubs_are_fresh(tmp_path: Path) -> None:
    # The same command as `make proto`, writing under tmp_path.
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc",
                    f"-Iservice/api/grpc/_generated={ROOT / 'proto'}", "--python_out=.",
                    "--pyi_out=.", "--grpc_python_out=.",
                    str(ROOT / "proto/reloc/v1/relocalizer.proto")], check=True, cwd=tmp_path)
    rel = Path("service/api/grpc/_generated/reloc/v1")
    for name in ("relocalizer_pb2.py", "relocalizer_pb2.pyi", "relocalizer_pb2_grpc.py"):
        fresh = (tmp_path / rel / name).read_text()
        assert fresh == (ROOT / rel / name).read_text(), f"{name} is stale: run `make proto`"


def test_grpc_requests_are_counted_in_shared_metrics() -> None:
    from service.api.metrics import Metrics

    metrics = Metrics()
    server = create_server(SETTINGS, shared_localizer(), "127.0.0.1:0", metrics)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
            stub = pb_grpc.RelocalizerStub(ch)
            _, body = frame()
            stub.Localize(to_message(body))
            with pytest.raises(grpc.RpcError):
                stub.Localize(to_message({**body, "scene": "nowhere"}))
            list(stub.LocalizeStream(iter([to_message(body)] * 3)))
    finally:
        stop_server(server, grace_s=1.0)
    text = metrics.render().decode()
    assert 'reloc_requests_total{method="Localize",status="OK",transport="grpc"} 1.0' in text
    assert ('reloc_requests_total{method="Localize",status="NOT_FOUND",transport="grpc"} 1.0'
            in text)
    assert ('reloc_requests_total{method="LocalizeStream",status="OK",transport="grpc"} 3.0'
            in text)


def test_a_pipelined_stream_answers_a_quick_frame_after_the_slow_one_before_it(
        channel: grpc.Channel) -> None:
    """Frames of a stream are computed two at a time (``stream_depth``), answered in order.

    An image frame (detector, predictor, pose: tens of ms) is followed by ready ellipses
    (the pose only: a few ms), which finish first; the answers still come in the order sent.
    """
    demo = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
    heavy = ParseDict(demo, pb.LocalizeRequest())
    heavy.image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
    messages = []
    for i in range(6):
        m = pb.LocalizeRequest()
        m.CopyFrom(heavy if i % 2 == 0 else to_message(frame(3)[1]))
        m.request_id = f"frame-{i}"
        messages.append(m)
    replies = list(pb_grpc.RelocalizerStub(channel).LocalizeStream(iter(messages)))
    assert [r.response.request_id for r in replies] == [f"frame-{i}" for i in range(6)]
    assert all(r.response.status == "localized" for r in replies)
    assert {r.response.scene for r in replies} == {"demo", "tabletop"}

"""End to end on the bundled demo scene: the sample frame through detector, predictor, pose.

Over REST (JSON with base64 and multipart) and gRPC; the pose must be within the accuracy the
model card states (the held-out p90 position error of the full pipeline, ``models/demo/
eval.json``), and both transports must give the same pose.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.grpc.proto import pb, pb_grpc
from service.api.grpc.server import create_server, stop_server
from service.api.rest.app import create_app
from service.api.settings import Settings
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Quaternion, rotation_angle_deg
from tests.fixtures.api import shared_localizer

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1)
IMAGE = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
REQUEST = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
TRUTH = json.loads((ROOT / "examples" / "demo_frame_truth.json").read_text())
STATED = json.loads((ROOT / "models" / "demo" / "eval.json").read_text())["pose"]


@pytest.fixture(scope="module")
def client() -> TestClient:
    return TestClient(create_app(SETTINGS, shared_localizer()))


@pytest.fixture(scope="module")
def stub() -> Iterator[pb_grpc.RelocalizerStub]:
    server = create_server(SETTINGS, shared_localizer(), "127.0.0.1:0")
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        yield pb_grpc.RelocalizerStub(ch)
    stop_server(server, grace_s=1.0)


def multipart(client: TestClient, **extra: Any) -> dict[str, Any]:
    r = client.post("/v1/localize", files={"image": ("frame.jpg", IMAGE, "image/jpeg")},
                    data={"request": json.dumps({**REQUEST, **extra})})
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_the_sample_frame_localizes_within_the_stated_accuracy(client: TestClient) -> None:
    out = multipart(client)
    assert out["status"] == "localized" and out["request_id"] == "demo-frame"
    error_cm = 100 * np.linalg.norm(np.array(out["pose"]["position"]) - TRUTH["position"])
    assert error_cm <= STATED["predicted"]["p90_position_cm"], error_cm
    R_true = np.array(TRUTH["cam_from_world"]["R"]).T
    R_est = Quaternion.from_dict(out["pose"]["orientation"]).as_matrix()
    assert rotation_angle_deg(R_est, R_true) < 5.0
    assert {"detect", "ellipses", "pose"} <= set(out["timings_ms"])
    assert out["quality"]["num_inliers"] >= 3 and out["quality"]["mean_iou"] > 0.5
    assert all(e["score"] is not None for e in out["ellipses"])


def test_json_base64_and_grpc_give_the_same_pose(client: TestClient,
                                                 stub: pb_grpc.RelocalizerStub) -> None:
    first = multipart(client)
    body = {**REQUEST, "image": base64.b64encode(IMAGE).decode()}
    second = client.post("/v1/localize", json=body).json()
    np.testing.assert_allclose(second["pose"]["position"], first["pose"]["position"],
                               atol=1e-9)
    msg = pb.LocalizeRequest(scene=REQUEST["scene"], camera=pb.Camera(**REQUEST["camera"]),
                             image=IMAGE, request_id="g")
    reply = stub.Localize(msg)
    assert reply.status == "localized"
    np.testing.assert_allclose(reply.pose.position, first["pose"]["position"], atol=1e-9)
    assert [e.label for e in reply.ellipses] == [e["label"] for e in first["ellipses"]]


def test_boxes_with_the_image_run_only_the_predictor(client: TestClient) -> None:
    full = multipart(client)
    boxes = [{"label": e["label"], "box": e["box"], "score": e["score"]}
             for e in full["ellipses"]]
    out = multipart(client, detections=boxes)
    assert "detect" not in out["timings_ms"]
    for a, b in zip(out["ellipses"], full["ellipses"], strict=True):
        np.testing.assert_allclose(a["ellipse"]["center"], b["ellipse"]["center"], atol=1e-6)
    np.testing.assert_allclose(out["pose"]["position"], full["pose"]["position"], atol=1e-9)


def test_the_inscribed_baseline_uses_the_same_boxes(client: TestClient) -> None:
    full = multipart(client)
    base = multipart(client, ellipse_mode="inscribed")
    assert [e["box"] for e in base["ellipses"]] == [e["box"] for e in full["ellipses"]]
    e = base["ellipses"][0]
    inscribed = Ellipse.inscribed_in_box(np.array(e["box"]))
    np.testing.assert_allclose(e["ellipse"]["center"], inscribed.center, atol=1e-9)
    np.testing.assert_allclose(sorted(e["ellipse"]["axes"]), sorted(inscribed.axes), atol=1e-9)


def test_an_orientation_prior_selects_p1e(client: TestClient) -> None:
    R_true = np.array(TRUTH["cam_from_world"]["R"]).T
    prior = Quaternion.from_matrix(R_true).as_dict()
    out = multipart(client, orientation=prior)
    assert out["status"] == "localized" and out["quality"]["solver"] == "p1e"
    error_cm = 100 * np.linalg.norm(np.array(out["pose"]["position"]) - TRUTH["position"])
    assert error_cm <= STATED["predicted_prior"]["p90_position_cm"], error_cm


def test_a_frame_of_another_place_is_answered_not_localized_or_far(client: TestClient) -> None:
    import cv2

    grey = cv2.imencode(".png", np.full((480, 640, 3), 128, np.uint8))[1].tobytes()
    r = client.post("/v1/localize", files={"image": ("grey.png", grey, "image/png")},
                    data={"request": json.dumps(REQUEST)})
    assert r.status_code == 200
    out = r.json()
    assert out["status"] == "not_localized"
    assert out["failure_reason"] in ("no_objects_detected", "too_few_correspondences")


@pytest.mark.parametrize("flip", [1, 0], ids=["left-right", "top-bottom"])
def test_the_sample_frame_mirrored_is_not_localized_wrong(client: TestClient,
                                                          flip: int) -> None:
    # A selfie camera or a flipped upload: the mirrored scene has no true pose.
    import cv2

    pixels = cv2.imdecode(np.frombuffer(IMAGE, np.uint8), cv2.IMREAD_COLOR)
    assert pixels is not None
    mirrored = cv2.imencode(".jpg", cv2.flip(pixels, flip))[1].tobytes()
    r = client.post("/v1/localize", files={"image": ("frame.jpg", mirrored, "image/jpeg")},
                    data={"request": json.dumps(REQUEST)})
    assert r.status_code == 200
    out = r.json()
    if out["status"] == "localized":
        error_cm = 100 * np.linalg.norm(np.array(out["pose"]["position"]) - TRUTH["position"])
        assert error_cm <= STATED["predicted"]["p90_position_cm"], error_cm
    else:
        assert out["failure_reason"] in ("implausible_pose", "ambiguous",
                                         "insufficient_evidence"), out


def test_32_concurrent_image_requests_share_the_sessions_safely(client: TestClient) -> None:
    from concurrent.futures import ThreadPoolExecutor

    expected = multipart(client)["pose"]["position"]
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(lambda _: multipart(client), range(32)))
    for out in answers:
        np.testing.assert_allclose(out["pose"]["position"], expected, atol=1e-9)


def test_image_errors_over_grpc(stub: pb_grpc.RelocalizerStub) -> None:
    import cv2

    deep = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint16))[1].tobytes()
    grey = cv2.imencode(".png", np.zeros((480, 640), np.uint8))[1].tobytes()
    cases = [(pb.LocalizeRequest(scene="demo", camera=pb.Camera(**REQUEST["camera"]),
                                 image=deep), "unsupported_image"),
             (pb.LocalizeRequest(scene="tabletop", camera=pb.Camera(**REQUEST["camera"]),
                                 image=grey), "no_detector"),
             (pb.LocalizeRequest(scene="demo", camera=pb.Camera(**{**REQUEST["camera"],
                                                                   "width": 320}),
                                 image=IMAGE), "image_size_mismatch")]
    for msg, code in cases:
        with pytest.raises(grpc.RpcError) as exc:
            stub.Localize(msg)
        assert exc.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert exc.value.details().startswith(code + ":")
    # a grey frame of the right size is a valid request: answered, not localized
    reply = stub.Localize(pb.LocalizeRequest(scene="demo", camera=pb.Camera(**REQUEST["camera"]),
                                             image=grey))
    assert reply.status == "not_localized"


def test_a_stream_of_frames_is_answered_in_order(stub: pb_grpc.RelocalizerStub) -> None:
    import cv2

    grey = cv2.imencode(".png", np.full((480, 640, 3), 90, np.uint8))[1].tobytes()
    camera = pb.Camera(**REQUEST["camera"])
    frames = [pb.LocalizeRequest(scene="demo", camera=camera, image=img, request_id=str(i))
              for i, img in enumerate([IMAGE, grey, b"junk", IMAGE])]
    replies = list(stub.LocalizeStream(iter(frames)))
    assert len(replies) == 4
    assert [r.WhichOneof("result") for r in replies] == ["response", "response", "problem",
                                                          "response"]
    assert [replies[i].response.request_id for i in (0, 1, 3)] == ["0", "1", "3"]
    assert [replies[i].response.status for i in (0, 1, 3)] == ["localized", "not_localized",
                                                               "localized"]
    assert replies[2].problem.code == "not_an_image"
    np.testing.assert_allclose(replies[0].response.pose.position,
                               replies[3].response.pose.position, atol=1e-9)

"""The REST API on the bundled demo scene: localization, conventions, every error path."""

from __future__ import annotations

import base64
import json
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.rest.app import create_app
from service.geometry.rigid import CV_FROM_GL, Quaternion, rotation_angle_deg
from tests.fixtures import tabletop
from tests.fixtures.api import ROOT, SETTINGS, frame, shared_localizer


@pytest.fixture(scope="module")
def client() -> TestClient:
    return TestClient(create_app(SETTINGS, shared_localizer()))


def test_localizes_from_ellipses_with_the_documented_response(client: TestClient) -> None:
    cam, body = frame()
    r = client.post("/v1/localize", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["status"] == "localized" and out["failure_reason"] is None
    assert out["request_id"] == "abc" and out["capture_timestamp"] == 12.5
    assert out["scene"] == "tabletop" and out["quality"]["num_inliers"] == len(body["detections"])
    np.testing.assert_allclose(out["pose"]["position"], cam.origin_of_b_in_a, atol=1e-6)
    q = Quaternion.from_dict(out["pose"]["orientation"])
    assert rotation_angle_deg(q.as_matrix(), cam.R.T) < 1e-4
    np.testing.assert_allclose(np.array(out["pose"]["cam_from_world"]), cam.matrix(), atol=1e-6)
    np.testing.assert_allclose(np.array(out["pose"]["world_from_cam"]) @ cam.matrix(),
                               np.eye(4), atol=1e-6)
    assert all(e["inlier"] and e["object_id"] is not None for e in out["ellipses"])
    assert out["conventions"]["camera_axes"] == "opencv" and set(out["timings_ms"]) == {
        "ellipses", "pose"}


def test_inscribed_baseline_and_the_orientation_prior(client: TestClient) -> None:
    cam, body = frame(5)
    boxes = [{"label": d["label"], "box": d["box"]} for d in body["detections"]]
    r = client.post("/v1/localize", json={**body, "detections": boxes,
                                          "ellipse_mode": "inscribed"})
    assert r.status_code == 200 and r.json()["status"] == "localized"
    assert np.linalg.norm(np.array(r.json()["pose"]["position"]) - cam.origin_of_b_in_a) < 0.1
    prior = Quaternion.from_matrix(cam.R.T).as_dict()
    r = client.post("/v1/localize", json={**body, "orientation": prior})
    assert r.json()["quality"]["solver"] == "p1e"
    np.testing.assert_allclose(r.json()["pose"]["position"], cam.origin_of_b_in_a, atol=1e-6)


def test_opengl_axes_apply_to_the_prior_and_the_pose(client: TestClient) -> None:
    cam, body = frame(7)
    R_wc_gl = cam.R.T @ CV_FROM_GL
    prior = Quaternion.from_matrix(R_wc_gl).as_dict()
    r = client.post("/v1/localize", json={**body, "camera_axes": "opengl", "orientation": prior})
    out = r.json()
    assert out["status"] == "localized" and out["conventions"]["camera_axes"] == "opengl"
    np.testing.assert_allclose(np.array(out["pose"]["world_from_cam"])[:3, :3], R_wc_gl,
                               atol=1e-6)
    np.testing.assert_allclose(out["pose"]["position"], cam.origin_of_b_in_a, atol=1e-6)


def test_not_localized_is_still_200(client: TestClient) -> None:
    _, body = frame()
    r = client.post("/v1/localize", json={**body, "detections": []})
    assert r.status_code == 200
    assert r.json()["status"] == "not_localized"
    assert r.json()["failure_reason"] == "no_objects_detected" and r.json()["pose"] is None
    r = client.post("/v1/localize", json={**body, "detections": body["detections"][:1]})
    assert r.json()["failure_reason"] == "too_few_correspondences"


def png_b64(width: int, height: int, dtype: type = np.uint8) -> str:
    ok, data = cv2.imencode(".png", np.zeros((height, width, 3), dtype))
    assert ok
    return base64.b64encode(data.tobytes()).decode()


@pytest.mark.parametrize(
    ("patch", "status", "code"),
    [
        ({"scene": "nowhere"}, 404, "unknown_scene"),
        ({"camera": {"width": 640, "height": 480, "fx": -1, "fy": 600, "cx": 1, "cy": 1}}, 422,
         "invalid_request"),
        ({"orientation": {"x": 0, "y": 0, "z": 0, "w": 0}}, 422, "invalid_request"),
        ({"detections": [{"label": "mug", "ellipse": {"center": [1, 2], "axes": [3, -1],
                                                      "angle": 0}}]}, 422, "invalid_request"),
        ({"detections": [{"label": "mug"}]}, 422, "invalid_request"),
        ({"detections": [{"label": "mug", "box": [10, 10, 5, 20]}]}, 422, "invalid_request"),
        ({"detections": [{"label": "mug", "box": [10, 10, 50, 60]}]}, 422, "no_predictor"),
        ({"detections": None}, 422, "image_required"),
        ({"detections": None, "image": png_b64(640, 480)}, 422, "no_detector"),
        ({"detections": None, "image": png_b64(640, 480, np.uint16)}, 422,
         "unsupported_image"),
        ({"detections": None, "image": png_b64(64, 48)}, 422, "image_size_mismatch"),
        ({"detections": None, "image": base64.b64encode(b"not an image").decode()}, 415,
         "not_an_image"),
        ({"image": "%%%"}, 400, "malformed_image"),
        ({"colour": "blue"}, 422, "invalid_request"),
        ({"detections": [{"label": "mug", "box": [0, 0, 1, 1]}] * 21}, 413,
         "too_many_detections"),
    ],
)
def test_error_paths_are_problem_documents(client: TestClient, patch: dict[str, Any],
                                           status: int, code: str) -> None:
    _, body = frame()
    r = client.post("/v1/localize", json={**body, **patch})
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert problem["code"] == code and problem["status"] == status and problem["detail"]


def test_transport_level_errors(client: TestClient) -> None:
    r = client.post("/v1/localize", content=b"{not json", headers={"content-type":
                                                                   "application/json"})
    assert r.status_code == 400 and r.json()["code"] == "malformed_json"
    r = client.post("/v1/localize", content=b"hello", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["code"] == "unsupported_media_type"
    big = b"x" * (SETTINGS.max_body_bytes + 1)
    r = client.post("/v1/localize", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "body_too_large"
    assert client.get("/v1/scenes/nowhere").status_code == 404


def test_multipart_with_an_image_part(client: TestClient) -> None:
    _, body = frame()
    body.pop("detections")
    ok, data = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))
    assert ok
    r = client.post("/v1/localize", files={"image": ("f.jpg", data.tobytes(), "image/jpeg")},
                    data={"request": json.dumps(body)})
    # The image decodes and matches the camera; the hand-made tabletop map has no detector.
    assert r.status_code == 422 and r.json()["code"] == "no_detector"
    r = client.post("/v1/localize", files={"image": ("f.jpg", b"garbage", "image/jpeg")},
                    data={"request": json.dumps(body)})
    assert r.status_code == 415
    r = client.post("/v1/localize", files={"image": ("f.jpg", data.tobytes(), "image/jpeg")})
    assert r.status_code == 422 and "request" in r.json()["detail"]


def test_scenes_and_health(client: TestClient) -> None:
    scenes = client.get("/v1/scenes").json()
    assert scenes == [{"name": "demo", "num_objects": 8,
                       "labels": ["ball", "book", "bottle", "bunny", "can", "duck", "lego",
                                  "mug"],
                       "has_detector": True, "has_predictor": True},
                      {"name": "tabletop", "num_objects": 6,
                       "labels": ["book", "bottle", "bowl", "can", "mug"],
                       "has_detector": False, "has_predictor": False}]
    doc = client.get("/v1/scenes/tabletop").json()
    assert len(doc["objects"]) == 6 and "models" not in doc
    assert client.get("/health/live").json() == {"status": "ok"}
    assert client.get("/health/ready").json()["status"] == "ready"
    assert "/v1/localize" in client.get("/openapi.json").json()["paths"]


def test_32_concurrent_requests_are_all_answered_correctly(client: TestClient) -> None:
    frames = [frame(v) for v in range(0, 24, 3)]

    def call(k: int) -> float:
        cam, body = frames[k % len(frames)]
        out = client.post("/v1/localize", json=body).json()
        return float(np.linalg.norm(np.array(out["pose"]["position"]) - cam.origin_of_b_in_a))

    with ThreadPoolExecutor(8) as pool:
        errors = list(pool.map(call, range(32)))
    assert max(errors) < 1e-6


def test_the_readme_example_request_localizes(client: TestClient) -> None:
    body = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
    out = client.post("/v1/localize", json=body).json()
    cam = tabletop.views()[3]
    assert out["status"] == "localized" and out["quality"]["num_inliers"] == 6
    # The example's ellipses are rounded to 1e-3 px, hence a few µm.
    assert np.linalg.norm(np.array(out["pose"]["position"]) - cam.origin_of_b_in_a) < 1e-4


def test_metrics_count_requests_and_outcomes() -> None:
    app = create_app(SETTINGS, shared_localizer())
    client = TestClient(app)
    _, body = frame()
    assert client.post("/v1/localize", json=body).status_code == 200
    assert client.post("/v1/localize", json={**body, "scene": "nowhere"}).status_code == 404
    assert client.post("/v1/localize", json={**body, "scene": "nowhere"}).status_code == 404
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    samples = {}
    for line in r.text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            samples[name] = float(value)
    key = 'reloc_requests_total{method="POST /v1/localize",status="%s",transport="rest"}'
    assert samples[key % "200"] == 1 and samples[key % "404"] == 2
    assert samples['reloc_localizations_total{scene="tabletop",solver="p3p",'
                   'status="localized"}'] == 1
    assert samples['reloc_stage_duration_seconds_count{stage="pose"}'] == 1
    # the answered frame's whole server time, the refusals not in it
    assert samples['reloc_frame_phase_seconds_count{phase="answered"}'] == 1
    assert samples["reloc_scenes_loaded"] == len(shared_localizer().scenes)
    assert samples["reloc_ready"] == 1


def test_readiness_turns_503_while_draining() -> None:
    app = create_app(SETTINGS, shared_localizer())
    client = TestClient(app)
    assert client.get("/health/ready").status_code == 200
    app.state.lifecycle.draining = True
    r = client.get("/health/ready")
    assert r.status_code == 503 and r.json()["code"] == "shutting_down"
    assert client.get("/health/live").status_code == 200

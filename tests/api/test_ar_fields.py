"""Request fields for AR clients (``docs/conventions.md``) and the pose's reported spread.

* ``orientation_sigma_deg``: a compass-noisy prior (uniform ±2° per Euler angle) held exact
  made the pose worse than no prior (the review: 3.96 cm against 1.46 cm); with its spread
  given, the rotation is refined within it and the noisy prior no longer loses to no prior.
* ``gravity``: with two objects in view and the camera rolled, P2E's zero-roll assumption
  gave a 6 cm median (the review); with gravity two objects give the pose whatever the roll.
* ``quality.position_std_m`` / ``orientation_std_deg`` on every localized answer, over both
  transports (their calibration is measured in ``make bench-pose``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from google.protobuf.json_format import ParseDict
from scipy.spatial.transform import Rotation

from service.api.grpc.proto import pb
from service.api.grpc.server import request_model
from service.api.rest.app import create_app
from service.geometry.rigid import CV_FROM_GL, Quaternion
from tests.fixtures.api import SETTINGS, frame, shared_localizer


def test_a_noisy_prior_with_its_spread_does_not_lose_to_no_prior() -> None:
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    rng = np.random.default_rng(7)
    errors: dict[str, list[float]] = {"held": [], "spread": [], "none": []}
    for view in range(24):
        cam, body = frame(view)
        for d in body["detections"]:
            e = d["ellipse"]
            e["center"] = (np.array(e["center"]) + rng.normal(0, 1.0, 2)).tolist()
        tilt = Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()
        prior = Quaternion.from_matrix(cam.R.T @ tilt).as_dict()
        for key, extra in (("held", {"orientation": prior}),
                           ("spread", {"orientation": prior, "orientation_sigma_deg": 3.0}),
                           ("none", {})):
            out = client.post("/v1/localize", json={**body, **extra}).json()
            assert out["status"] == "localized", (key, out["failure_reason"])
            errors[key].append(float(np.linalg.norm(np.array(out["pose"]["position"])
                                                    - cam.origin_of_b_in_a)))
    held, spread, none = (float(np.median(errors[k])) for k in ("held", "spread", "none"))
    assert spread <= 1.05 * none < held  # measured: 0.57, 0.57 and 2.56 cm


def test_the_field_is_the_same_over_grpc() -> None:
    _, body = frame(3)
    body = {**body, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
            "orientation_sigma_deg": 2.5}
    assert request_model(ParseDict(body, pb.LocalizeRequest()), SETTINGS
                         ).orientation_sigma_deg == 2.5
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    r = client.post("/v1/localize", json={**body, "orientation_sigma_deg": -1})
    assert r.status_code == 422 and r.json()["code"] == "invalid_request"


def _two_objects(view: int, roll_deg: float
                 ) -> tuple[np.ndarray, dict[str, Any], np.ndarray] | None:
    """A rolled tabletop frame cut to its first two detections of distinct labels.

    Returns the true camera centre, the request body and gravity in the camera frame (OpenCV).
    """
    cam, body = frame(view, roll_deg)
    seen: dict[str, dict[str, Any]] = {}
    for d in body["detections"]:
        seen.setdefault(d["label"], d)
    if len(seen) < 2:
        return None
    body["detections"] = list(seen.values())[:2]
    return cam.origin_of_b_in_a, body, cam.R @ np.array([0.0, 0.0, -1.0])


def test_gravity_gives_the_pose_from_two_objects_whatever_the_roll() -> None:
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    errors: dict[str, list[float]] = {"gravity": [], "opengl": [], "none": []}
    for view in range(0, 24, 2):
        made = _two_objects(view, roll_deg=25.0 if view % 4 else -25.0)
        if made is None:
            continue
        centre, body, down = made
        for key, extra in (("gravity", {"gravity": (9.81 * down).tolist()}),
                           ("opengl", {"gravity": (CV_FROM_GL @ down).tolist(),
                                       "camera_axes": "opengl"}),
                           ("none", {})):
            out = client.post("/v1/localize", json={**body, **extra}).json()
            if out["status"] != "localized":
                errors[key].append(np.inf)
                continue
            errors[key].append(float(np.linalg.norm(np.array(out["pose"]["position"])
                                                    - centre)))
            if key != "none":
                assert out["quality"]["solver"] == "gravity"
                assert 0 < out["quality"]["position_std_m"] < 0.05  # 0.5° gravity spread
    assert len(errors["gravity"]) >= 8
    assert max(errors["gravity"]) < 1e-4 and max(errors["opengl"]) < 1e-4  # exact outlines
    assert np.median(errors["none"]) > 100 * max(errors["gravity"])  # P2E assumes no roll


def test_gravity_and_the_spread_over_grpc() -> None:
    made = _two_objects(4, 25.0)
    assert made is not None
    _, body, down = made
    body = {**body, "gravity": down.tolist()}
    fields = request_model(ParseDict(body, pb.LocalizeRequest()), SETTINGS)
    assert fields.gravity == tuple(down.tolist())
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    for bad in ([0, 0, 0], [1, 2], [float("1e300"), 0, 0]):
        r = client.post("/v1/localize", json={**body, "gravity": bad})
        assert r.status_code == 422 and r.json()["code"] == "invalid_request", bad


def test_every_localized_answer_reports_its_spread() -> None:
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    cam, body = frame(5)
    prior = Quaternion.from_matrix(cam.R.T).as_dict()
    for extra, rotation_held in (({}, False), ({"orientation": prior}, True),
                                 ({"orientation": prior, "orientation_sigma_deg": 2.0}, False)):
        q = client.post("/v1/localize", json={**body, **extra}).json()["quality"]
        assert q["position_std_m"] is not None and 0 <= q["position_std_m"] < 0.01
        assert (q["orientation_std_deg"] == 0) == rotation_held
    _, lost = frame(5)
    lost["detections"] = lost["detections"][:1]
    lost["detections"][0]["label"] = "no-such-label"
    q = client.post("/v1/localize", json=lost).json()["quality"]
    assert q["position_std_m"] is None and q["orientation_std_deg"] is None

"""Request fields for AR clients: ``orientation_sigma_deg`` (``conventions.md``).

A compass-noisy prior (uniform ±2° per Euler angle) held exact made the pose worse than no
prior (the review: 3.96 cm against 1.46 cm); with its spread given, the rotation is refined
within it and the noisy prior no longer loses to no prior.
"""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient
from google.protobuf.json_format import ParseDict
from scipy.spatial.transform import Rotation

from service.api.grpc._generated.reloc.v1 import relocalizer_pb2 as pb
from service.api.grpc.server import request_model
from service.api.rest.app import create_app
from service.api.serve import build_localizer
from service.geometry.rigid import Quaternion
from tests.api.test_rest import SETTINGS, frame


def test_a_noisy_prior_with_its_spread_does_not_lose_to_no_prior() -> None:
    client = TestClient(create_app(SETTINGS, build_localizer(SETTINGS)))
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
    client = TestClient(create_app(SETTINGS, build_localizer(SETTINGS)))
    r = client.post("/v1/localize", json={**body, "orientation_sigma_deg": -1})
    assert r.status_code == 422 and r.json()["code"] == "invalid_request"

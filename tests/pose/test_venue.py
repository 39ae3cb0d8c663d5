"""A thousand-object venue and the ``location_prior`` (tooling/venue.py).

With 40 instances of each label over 30 × 30 m, a frame's detections have hundreds of
candidate pairs; a location prior keeps only the instances a camera within it could see as
each detection, and no pose outside it is answered.
"""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from google.protobuf.json_format import ParseDict

from service.api.grpc.proto import pb
from service.api.grpc.server import request_model
from service.api.rest.app import create_app
from service.pose.estimate import estimate_pose, pairs_in_reach
from service.pose.scoring import candidate_pairs
from service.pose.types import LocationPrior
from tests.fixtures.api import SETTINGS, frame, shared_localizer
from tooling.venue import VenueFrame, make_venue, venue_frame


@pytest.fixture(scope="module")
def frames() -> list[VenueFrame]:
    rng = np.random.default_rng(3)
    venue = make_venue(rng)
    return [venue_frame(rng, venue) for _ in range(6)]


def test_the_prior_keeps_every_true_pair_and_drops_most_others(frames: list[VenueFrame]) -> None:
    rng = np.random.default_rng(0)
    kept, before = [], []
    for f in frames:
        shift = rng.normal(size=3)
        centre = f.cam_from_world.origin_of_b_in_a + 4.9 * shift / np.linalg.norm(shift)
        pairs = candidate_pairs(f.problem)
        near = pairs_in_reach(f.problem, pairs, LocationPrior(centre, 5.0))
        truth = {(d, int(m)) for d, m in enumerate(f.true_match)}
        assert truth <= {(int(d), int(m)) for d, m in near}
        kept.append(len(near))
        before.append(len(pairs))
    assert np.median(kept) < 0.4 * np.median(before)  # measured: ~95 of ~365


def test_no_pose_outside_the_prior_is_answered(frames: list[VenueFrame]) -> None:
    right = 0
    for f in frames:
        truth = f.cam_from_world.origin_of_b_in_a
        near = estimate_pose(f.problem, location=LocationPrior(truth + [2.0, 0.0, 0.0], 5.0))
        if near.success:
            found = near.cam_from_world.origin_of_b_in_a
            assert np.linalg.norm(found - truth - [2.0, 0.0, 0.0]) <= 5.0
            right += int(np.linalg.norm(found - truth) < 0.1)
        far = estimate_pose(f.problem, location=LocationPrior(truth + [12.0, 0.0, 0.0], 3.0))
        assert not far.success or np.linalg.norm(
            far.cam_from_world.origin_of_b_in_a - truth - [12.0, 0.0, 0.0]) <= 3.0
    assert right >= len(frames) // 2


@pytest.mark.slow
def test_the_field_over_both_transports() -> None:
    cam, body = frame(3)
    centre = cam.origin_of_b_in_a.tolist()
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    out = client.post("/v1/localize", json={**body, "location_prior": {
        "position": centre, "radius_m": 0.5}}).json()
    assert out["status"] == "localized"
    away = client.post("/v1/localize", json={**body, "location_prior": {
        "position": [c + 3.0 for c in centre], "radius_m": 0.5}}).json()
    assert away["status"] == "not_localized"
    bad = client.post("/v1/localize", json={**body, "location_prior": {
        "position": centre, "radius_m": 0}})
    assert bad.status_code == 422 and bad.json()["code"] == "invalid_request"
    prior = {"position": centre, "radius_m": 0.5}
    fields = request_model(ParseDict({**body, "location_prior": prior}, pb.LocalizeRequest()),
                           SETTINGS)
    assert fields.location_prior is not None and fields.location_prior.radius_m == 0.5

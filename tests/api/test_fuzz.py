"""Property-based fuzzing of both transports with requests generated from the served schema.

Schemathesis turns the OpenAPI document of the live server into a hypothesis strategy for
``POST /v1/localize`` (JSON and multipart bodies, every field and bound of the schema); each
request goes over REST as generated and, for JSON bodies, over gRPC after
``json_format.ParseDict`` (the documented way to share one request). Whatever comes back:

* never a 5xx over REST, never ``UNKNOWN`` / ``INTERNAL`` over gRPC;
* never a non-finite number in an answer;
* never "localized" without its evidence (enough inliers for the solver, each at the inlier
  IoU, and an a-contrario score below the threshold).

CI runs it derandomized (``tests/conftest.py``), so a commit always tests the same examples.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import pytest
import schemathesis
from google.protobuf.json_format import MessageToDict, ParseDict, ParseError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.api.grpc.proto import pb, pb_grpc
from service.pose.types import PoseOptions
from tests.fixtures.api import Live

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

MIN_INLIERS = {"p1e": 1, "p2e": 2, "p3p": 3}
FUZZ = settings(max_examples=60, suppress_health_check=list(HealthCheck), deadline=None)


@pytest.fixture(scope="module")
def strategy(live: Live) -> st.SearchStrategy[Any]:
    doc = httpx.get(f"{live.rest}/openapi.json", timeout=10).json()
    return schemathesis.openapi.from_dict(doc)["/v1/localize"]["POST"].as_strategy()


@pytest.fixture(scope="module")
def stub(live: Live) -> Iterator[pb_grpc.RelocalizerStub]:
    with grpc.insecure_channel(live.grpc) as channel:
        yield pb_grpc.RelocalizerStub(channel)


def finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(finite(v) for v in value.values())
    if isinstance(value, list):
        return all(finite(v) for v in value)
    return True


def check_answer(answer: dict[str, Any]) -> None:
    assert finite(answer), answer
    if answer["status"] != "localized":
        assert answer.get("pose") is None
        return
    quality = answer["quality"]
    assert quality["num_inliers"] >= MIN_INLIERS[quality["solver"]], quality
    assert quality["mean_iou"] >= 0.5 and quality["log10_nfa"] <= PoseOptions().max_log10_nfa
    inliers = [e for e in answer["ellipses"] if e["inlier"]]
    assert len(inliers) == quality["num_inliers"] and all(e["object_id"] is not None
                                                         for e in inliers)


def test_rest_never_fails_on_schema_requests(live: Live, strategy: st.SearchStrategy[Any]
                                             ) -> None:
    @FUZZ
    @given(case=strategy)
    def run(case: Any) -> None:
        response = case.call(base_url=live.rest, timeout=60)
        assert response.status_code < 500, response.text[:500]
        if response.status_code == 200:
            check_answer(response.json())
        else:
            ctype = response.headers["content-type"]  # schemathesis: a list of values
            assert ctype == ["application/problem+json"], ctype

    run()


def test_grpc_never_fails_on_the_same_requests(strategy: st.SearchStrategy[Any],
                                               stub: pb_grpc.RelocalizerStub) -> None:
    @FUZZ
    @given(case=strategy)
    def run(case: Any) -> None:
        if case.media_type != "application/json" or not isinstance(case.body, dict):
            return
        try:
            message = ParseDict(case.body, pb.LocalizeRequest())
        except ParseError:
            return  # JSON that protobuf's own mapping refuses never reaches the server
        try:
            reply = stub.Localize(message, timeout=60)
        except grpc.RpcError as exc:
            assert exc.code() not in (grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL), \
                exc.details()
            assert dict(exc.trailing_metadata()).get("problem-code")
            return
        check_answer(MessageToDict(reply, preserving_proto_field_name=True,
                                   always_print_fields_with_no_presence=True))

    run()


def test_perturbed_real_frames_localize_only_with_their_evidence(live: Live) -> None:
    """Frames that can localize: the exact outlines of a tabletop view, some dropped, moved by
    noise, mixed with random ellipses of the scene's labels. Whatever the mix, an answer is
    either not localized or carries its evidence."""
    from tests.fixtures.api import frame

    labels = ["mug", "bowl", "bottle", "book", "can"]
    random_ellipse = st.fixed_dictionaries({
        "label": st.sampled_from(labels),
        "ellipse": st.fixed_dictionaries({
            "center": st.tuples(st.floats(0, 640), st.floats(0, 480)),
            "axes": st.tuples(st.floats(5, 80), st.floats(5, 80)),
            "angle": st.floats(-1.5, 1.5)})})

    @FUZZ
    @given(view=st.integers(0, 23), keep=st.integers(0, 6), noise=st.floats(0, 6),
           spurious=st.lists(random_ellipse, max_size=12), seed=st.integers(0, 2**16))
    def run(view: int, keep: int, noise: float, spurious: list[dict[str, Any]],
            seed: int) -> None:
        import numpy as np

        rng = np.random.default_rng(seed)
        _, body = frame(view)
        dets = body["detections"][:keep]
        for d in dets:
            e = d["ellipse"]
            e["center"] = (np.array(e["center"]) + rng.normal(0, noise, 2)).tolist()
            e["axes"] = np.maximum(np.array(e["axes"]) + rng.normal(0, noise, 2), 1).tolist()
            d.pop("box")
        r = httpx.post(f"{live.rest}/v1/localize", json={**body, "detections": dets + spurious},
                       timeout=60)
        assert r.status_code == 200, r.text
        check_answer(r.json())

    run()

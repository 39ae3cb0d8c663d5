"""A gRPC client that knows nothing of this project: server reflection + ``json_format``.

It builds its message classes from the server's reflection service (no project stubs, a pool
of its own), parses the REST request JSON with ``json_format.ParseDict`` (the documented way to
share one request between transports) and must get the same answer as the same JSON over
REST, in every entry mode: ready ellipses, an image with boxes, an image alone.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from google.protobuf import descriptor_pool, json_format, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

from tests.fixtures.api import Live

ROOT = Path(__file__).resolve().parents[2]
SERVICE = "reloc.v1.Relocalizer"
IMAGE_B64 = base64.b64encode((ROOT / "examples" / "demo_frame.jpg").read_bytes()).decode()
DEMO = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
TABLETOP = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())


class ReflectionClient:
    """Unary and streaming calls of ``reloc.v1.Relocalizer``, typed only by reflection."""

    def __init__(self, channel: grpc.Channel) -> None:
        pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
        self.service = pool.FindServiceByName(SERVICE)
        self.channel = channel

    def _types(self, method: str) -> tuple[Any, Any]:
        m = self.service.methods_by_name[method]
        return (message_factory.GetMessageClass(m.input_type),
                message_factory.GetMessageClass(m.output_type))

    def localize(self, body: dict[str, Any]) -> dict[str, Any]:
        """``Localize`` on the REST JSON; the answer as JSON (proto field names)."""
        request_type, response_type = self._types("Localize")
        call = self.channel.unary_unary(f"/{SERVICE}/Localize",
                                        request_serializer=request_type.SerializeToString,
                                        response_deserializer=response_type.FromString)
        reply = call(json_format.ParseDict(body, request_type()), timeout=60)
        return dict(json_format.MessageToDict(reply, preserving_proto_field_name=True))

    def stream(self, bodies: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """``LocalizeStream`` over the REST JSON bodies, one answer each."""
        request_type, response_type = self._types("LocalizeStream")
        call = self.channel.stream_stream(f"/{SERVICE}/LocalizeStream",
                                          request_serializer=request_type.SerializeToString,
                                          response_deserializer=response_type.FromString)
        messages = [json_format.ParseDict(b, request_type()) for b in bodies]
        return [json_format.MessageToDict(r, preserving_proto_field_name=True)
                for r in call(iter(messages), timeout=60)]


    def session(self, body: dict[str, Any]) -> list[dict[str, Any]]:
        """``LocalizeSession`` over a REST session body: one message a frame, the session's
        fields on the first."""
        request_type, response_type = self._types("LocalizeSession")
        call = self.channel.stream_stream(f"/{SERVICE}/LocalizeSession",
                                          request_serializer=request_type.SerializeToString,
                                          response_deserializer=response_type.FromString)
        fields = {k: v for k, v in body.items() if k != "frames"}
        messages = [json_format.ParseDict({**(fields if i == 0 else {}), **frame},
                                          request_type())
                    for i, frame in enumerate(body["frames"])]
        return [json_format.MessageToDict(r, preserving_proto_field_name=True)
                for r in call(iter(messages), timeout=60)]


@pytest.fixture(scope="module")
def reflection(live: Live) -> Iterator[ReflectionClient]:
    with grpc.insecure_channel(live.grpc) as channel:
        yield ReflectionClient(channel)


def over_rest(live: Live, body: dict[str, Any]) -> dict[str, Any]:
    r = httpx.post(f"{live.rest}/v1/localize", json=body, timeout=60)
    assert r.status_code == 200, r.text
    return dict(r.json())


def demo_boxes(live: Live) -> list[dict[str, Any]]:
    """The demo detector's boxes on the sample frame (as a client with its own detector)."""
    found = over_rest(live, {**DEMO, "image": IMAGE_B64})["ellipses"]
    return [{"label": e["label"], "box": e["box"], "score": e["score"]} for e in found]


def assert_same_answer(rest: dict[str, Any], grpc_json: dict[str, Any]) -> None:
    assert grpc_json["status"] == rest["status"] == "localized"
    np.testing.assert_allclose(grpc_json["pose"]["position"], rest["pose"]["position"],
                               atol=1e-9)
    assert grpc_json["quality"]["solver"] == rest["quality"]["solver"]
    assert grpc_json["quality"]["num_inliers"] == rest["quality"]["num_inliers"]
    assert [int(e["object_id"]) if "object_id" in e else None for e in grpc_json["ellipses"]] \
        == [e["object_id"] for e in rest["ellipses"]]
    assert grpc_json.get("request_id") == rest["request_id"]
    assert grpc_json.get("capture_timestamp") == rest["capture_timestamp"]


def test_parsedict_of_ready_ellipses_is_not_refused(live: Live,
                                                    reflection: ReflectionClient) -> None:
    # The first-contact failure: ParseDict fills `detections` but not `has_detections`, and
    # the server answered `image_required` for a request that carries ellipses.
    body = {**TABLETOP, "capture_timestamp": 12.5}
    assert_same_answer(over_rest(live, body), reflection.localize(body))


def test_parsedict_of_an_image_with_boxes(live: Live, reflection: ReflectionClient) -> None:
    body = {**DEMO, "image": IMAGE_B64, "detections": demo_boxes(live),
            "capture_timestamp": "2026-12-16T10:00:00Z"}
    out = reflection.localize(body)
    assert_same_answer(over_rest(live, body), out)
    assert set(out["timings_ms"]) == {"ellipses", "pose"}  # the detector did not run


def test_parsedict_of_an_image_alone(live: Live, reflection: ReflectionClient) -> None:
    body = {**DEMO, "image": IMAGE_B64}
    out = reflection.localize(body)
    assert_same_answer(over_rest(live, body), out)
    assert "detect" in out["timings_ms"]


def test_an_explicitly_empty_list_and_zero_principal_point(live: Live,
                                                           reflection: ReflectionClient) -> None:
    # REST `"detections": []` means "no detections" (no detector): has_detections carries it.
    body = {**TABLETOP, "detections": []}
    rest = over_rest(live, body)
    out = reflection.localize({**body, "has_detections": True})
    assert rest["status"] == out["status"] == "not_localized"
    assert rest["failure_reason"] == out["failure_reason"]
    # cx = cy = 0 is a value (proto3 drops zeros on the wire), accepted as REST accepts it.
    corner = {**TABLETOP, "camera": {**TABLETOP["camera"], "cx": 0, "cy": 0}}
    rest = over_rest(live, corner)
    assert reflection.localize(corner)["status"] == rest["status"]


def test_a_missing_camera_is_the_same_refusal(live: Live,
                                              reflection: ReflectionClient) -> None:
    body = {k: v for k, v in TABLETOP.items() if k != "camera"}
    r = httpx.post(f"{live.rest}/v1/localize", json=body, timeout=60)
    assert r.status_code == 422 and r.json()["code"] == "invalid_request"
    with pytest.raises(grpc.RpcError) as exc:
        reflection.localize(body)
    assert exc.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert exc.value.details().startswith("invalid_request:")
    assert "camera" in exc.value.details()


def test_the_stream_takes_parsedict_frames(live: Live, reflection: ReflectionClient) -> None:
    bodies = [{**TABLETOP, "request_id": f"f{i}"} for i in range(3)]
    replies = reflection.stream(bodies)
    assert [r["response"]["request_id"] for r in replies] == ["f0", "f1", "f2"]
    assert all(r["response"]["status"] == "localized" for r in replies)


def test_a_session_from_the_rest_json_aligns_as_over_rest(live: Live,
                                                          reflection: ReflectionClient) -> None:
    """The example ARKit session, its frames sent one by one: the last answer is REST's."""
    body = json.loads((ROOT / "examples" / "localize_session_demo.json").read_text())
    answers = reflection.session(body)
    assert len(answers) == len(body["frames"])
    last = answers[-1]["response"]
    rest = httpx.post(f"{live.rest}/v1/localize/session", json=body, timeout=60).json()
    assert last["status"] == rest["status"] == "localized"
    np.testing.assert_allclose(last["map_from_session"]["position"],
                               rest["map_from_session"]["position"], atol=1e-6)
    assert [f["num_inliers"] for f in last["frames"]] == [f["num_inliers"]
                                                          for f in rest["frames"]]

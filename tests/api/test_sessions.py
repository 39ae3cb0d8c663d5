"""AR sessions over REST and gRPC: ``POST /v1/localize/session`` and ``LocalizeSession``.

Sessions of the demo map as an ARKit app sends them (``tooling.sessions``: a y-up session
frame, OpenGL camera axes, one object a frame): the alignment and the last pose must be right
where no frame localizes alone, both transports must answer the same, multipart frames may
carry images (the detector and predictor run on them), and bad input gets its stable code.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fastapi.testclient import TestClient
from google.protobuf.json_format import ParseDict

from service.api.grpc.proto import pb, pb_grpc
from service.api.grpc.server import create_server, stop_server
from service.api.rest.app import create_app
from service.geometry.rigid import Quaternion, Rigid3, rotation_angle_deg
from service.scene.scene_map import load_scene_map
from tests.fixtures.api import SETTINGS, running, shared_localizer
from tooling.sessions import SessionCase, session_case

ROOT = Path(__file__).resolve().parents[2]
SCENE = load_scene_map(ROOT / "scene_maps" / "demo.json")


@pytest.fixture(scope="module")
def client() -> TestClient:
    return TestClient(create_app(SETTINGS, shared_localizer()))


@pytest.fixture(scope="module")
def stub() -> Iterator[pb_grpc.RelocalizerStub]:
    server = create_server(SETTINGS, shared_localizer(), "127.0.0.1:0")
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        yield pb_grpc.RelocalizerStub(channel)
    stop_server(server, grace_s=1.0)


def errors(answer: dict[str, Any], case: SessionCase) -> tuple[float, float]:
    """(m, deg) of the answered last camera (OpenGL axes) against the truth."""
    truth = case.views[-1].cam_from_world.inverse()
    pose = np.array(answer["pose"]["world_from_cam"])
    R = pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV
    return float(np.linalg.norm(pose[:3, 3] - truth.t)), rotation_angle_deg(R, truth.R)


def frame_message(session: dict[str, Any], frame: dict[str, Any], first: bool
                  ) -> pb.SessionFrame:
    """A stream message: the frame, with the session's fields on the first one."""
    fields = {k: v for k, v in session.items() if k != "frames"} if first else {}
    frame = dict(frame)
    if "detections" in frame:
        fields["has_detections"] = True
    message: pb.SessionFrame = ParseDict({**fields, **frame}, pb.SessionFrame())
    return message


@pytest.mark.parametrize("seed", [0, 1])
def test_frames_of_one_object_each_align_over_rest(client: TestClient, seed: int) -> None:
    case = session_case(SCENE, seed)
    for f in case.request["frames"]:  # each frame alone: too little
        single = {"scene": "demo", "camera": f["camera"], "detections": f["detections"]}
        assert client.post("/v1/localize", json=single).json()["status"] == "not_localized"
    answer = client.post("/v1/localize/session", json=case.request)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["status"] == "localized" and body["quality"]["solver"] == "session_up"
    assert body["quality"]["num_frames"] == 3 and body["quality"]["log10_nfa"] <= -2
    position, angle = errors(body, case)
    assert position < 0.03 and angle < 2.0
    m = body["map_from_session"]
    assert np.allclose(np.array(m["matrix"])[:3, 3], m["position"])
    found = Rigid3(Quaternion.from_dict(m["orientation"]).as_matrix(), np.array(m["position"]))
    assert rotation_angle_deg(found.R, case.map_from_session.R) < 2.0
    assert [f["num_inliers"] for f in body["frames"]] == [1, 1, 1]
    assert body["conventions"]["camera_axes"] == "opengl"


def test_the_example_session_aligns(client: TestClient) -> None:
    request = json.loads((ROOT / "examples" / "localize_session_demo.json").read_text())
    body = client.post("/v1/localize/session", json=request).json()
    assert body["status"] == "localized", body
    assert errors(body, session_case(SCENE, 0))[0] < 0.03


def test_grpc_answers_each_frame_with_the_window_so_far(
        client: TestClient, stub: pb_grpc.RelocalizerStub) -> None:
    case = session_case(SCENE, 1)
    frames = case.request["frames"]
    messages = [frame_message(case.request, f, i == 0) for i, f in enumerate(frames)]
    answers = list(stub.LocalizeSession(iter(messages)))
    assert [a.WhichOneof("result") for a in answers] == ["response"] * 3
    assert [len(a.response.frames) for a in answers] == [1, 2, 3]
    assert answers[0].response.status == "not_localized"  # one ellipse, a free yaw
    last = answers[-1].response
    rest = client.post("/v1/localize/session", json=case.request).json()
    assert last.status == rest["status"] == "localized"
    np.testing.assert_allclose(last.map_from_session.position,
                               rest["map_from_session"]["position"], atol=1e-6)
    np.testing.assert_allclose(last.pose.world_from_cam,
                               np.ravel(rest["pose"]["world_from_cam"]), atol=1e-6)
    assert last.quality.solver == "session_up" and last.quality.num_frames == 3


def test_grpc_window_keeps_the_last_16_frames(stub: pb_grpc.RelocalizerStub) -> None:
    case = session_case(SCENE, 2, frames=18)
    messages = [frame_message(case.request, f, i == 0)
                for i, f in enumerate(case.request["frames"])]
    answers = list(stub.LocalizeSession(iter(messages)))
    assert [len(a.response.frames) for a in answers][-3:] == [16, 16, 16]
    assert answers[-1].response.status == "localized"


def test_grpc_bad_frame_gets_its_problem_and_the_stream_goes_on(
        stub: pb_grpc.RelocalizerStub) -> None:
    case = session_case(SCENE, 0)
    frames = case.request["frames"]
    bad_quaternion = dict(frames[1], session_from_camera={
        "position": [0, 0, 0], "orientation": {"x": 0.5, "y": 0.0, "z": 0.0, "w": 0.5}})
    other_scene = frame_message(case.request, frames[1], False)
    other_scene.scene = "tabletop"
    changed_up = frame_message(case.request, frames[1], False)
    changed_up.session_up[:] = [0.0, 0.0, 1.0]
    messages = [frame_message(case.request, frames[0], True),
                frame_message(case.request, bad_quaternion, False), other_scene, changed_up,
                frame_message(case.request, frames[1], False),
                frame_message(case.request, frames[2], False)]
    answers = list(stub.LocalizeSession(iter(messages)))
    problems = [a.problem.code if a.WhichOneof("result") == "problem" else None
                for a in answers]
    assert problems == [None, "invalid_request", "session_changed", "session_changed", None,
                        None]
    assert answers[1].problem.status == 422
    assert answers[-1].response.status == "localized"
    assert len(answers[-1].response.frames) == 3  # the refused frames joined nothing


def test_multipart_frames_carry_images(client: TestClient) -> None:
    """The demo frame (the detector and predictor run on it) and two frames of ellipses."""
    truth = json.loads((ROOT / "examples" / "demo_frame_truth.json").read_text())
    cam_from_world = Rigid3(np.array(truth["cam_from_world"]["R"]),
                            np.array(truth["cam_from_world"]["t"]))
    case = session_case(SCENE, 1, camera_axes="opencv")
    s_from_m = case.map_from_session.inverse()
    image_frame = {"camera": case.request["frames"][0]["camera"], "session_from_camera": {
        "position": list((s_from_m * cam_from_world.inverse()).t),
        "orientation": Quaternion.from_matrix(
            (s_from_m * cam_from_world.inverse()).R).as_dict()}}
    request = dict(case.request, frames=[*case.request["frames"][:2], image_frame])
    image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
    answer = client.post("/v1/localize/session", data={"request": json.dumps(request)},
                         files={"image_2": ("frame.jpg", image, "image/jpeg")})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["status"] == "localized", body
    assert "detect" in body["timings_ms"] and len(body["frames"][2]["ellipses"]) >= 3
    position = np.array(body["pose"]["position"])
    assert np.linalg.norm(position - cam_from_world.inverse().t) < 0.05


def post_session(client: TestClient, body: dict[str, Any]) -> tuple[int, str]:
    """(status, problem code) of a JSON session."""
    answer = client.post("/v1/localize/session", json=body)
    return answer.status_code, answer.json().get("code", "")


def test_bad_sessions_get_clear_errors(client: TestClient) -> None:
    case = session_case(SCENE, 0)
    frames = case.request["frames"]
    assert post_session(client, dict(case.request, frames=frames * 6)) == \
        (413, "too_many_frames")
    no_pose = [dict(frames[0]), *frames[1:]]
    del no_pose[0]["session_from_camera"]
    assert post_session(client, dict(case.request, frames=no_pose)) == \
        (422, "invalid_request")
    tilted = [dict(frames[0], session_from_camera={
        "position": [0, 0, 0], "orientation": {"x": 0.1, "y": 0.0, "z": 0.0, "w": 0.9}})]
    assert post_session(client, dict(case.request, frames=tilted)) == (422, "invalid_request")
    assert post_session(client, dict(case.request, frames=[])) == (422, "invalid_request")
    assert post_session(client, dict(case.request, session_up=[0, 0, 0])) == \
        (422, "invalid_request")
    assert post_session(client, dict(case.request, scene="nowhere")) == (404, "unknown_scene")
    for limit in ({"max_position_std_m": 0}, {"max_orientation_std_deg": -1.0},
                  {"max_position_std_m": "5 cm"}):
        assert post_session(client, dict(case.request, **limit)) == (422, "invalid_request")
    no_image = [{k: v for k, v in frames[0].items() if k != "detections"}]
    assert post_session(client, dict(case.request, frames=no_image)) == \
        (422, "image_required")
    assert post_session(client, dict(case.request, frames=[dict(frames[0], image="%%%")])) \
        == (400, "malformed_image")  # not base64, as for one frame


def test_an_answer_less_precise_than_asked_is_refused_over_rest_and_grpc(
        client: TestClient, stub: pb_grpc.RelocalizerStub) -> None:
    """``max_position_std_m`` below the answer's spread: ``insufficient_evidence`` on both
    transports; the gRPC stream keeps the first frame's limit, and refuses a change."""
    case = session_case(SCENE, 0)
    answer = client.post("/v1/localize/session", json=case.request).json()
    assert answer["status"] == "localized"
    spread = answer["quality"]["position_std_m"]
    assert 0 < spread <= 0.05 and answer["quality"]["orientation_std_deg"] <= 2.0
    strict = dict(case.request, max_position_std_m=spread / 2)
    body = client.post("/v1/localize/session", json=strict).json()
    assert (body["status"], body["failure_reason"]) == ("not_localized",
                                                         "insufficient_evidence")
    assert body["map_from_session"] is None and body["pose"] is None
    frames = strict["frames"]
    changed = frame_message(strict, frames[2], False)
    changed.max_position_std_m = 1.0
    messages = [frame_message(strict, f, i == 0) for i, f in enumerate(frames)] + [changed]
    answers = list(stub.LocalizeSession(iter(messages)))
    assert answers[2].response.failure_reason == "insufficient_evidence"
    assert answers[3].problem.code == "session_changed"


def test_multipart_image_parts_must_match_frames(client: TestClient) -> None:
    case = session_case(SCENE, 0)
    image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
    request = json.dumps(case.request)

    def post(**files: bytes) -> tuple[int, str]:
        answer = client.post("/v1/localize/session", data={"request": request},
                             files={k: ("f.jpg", v, "image/jpeg") for k, v in files.items()})
        return answer.status_code, answer.json().get("code", "")

    assert post(image_3=image) == (422, "image_without_frame")
    assert post(image_01=image) == (400, "malformed_multipart")
    assert post(picture=image) == (400, "malformed_multipart")
    assert post(image_0=b"not an image") == (415, "not_an_image")


def test_a_session_that_contradicts_its_up_is_refused(client: TestClient) -> None:
    """``session_up`` tilted 60° from the truth: the evidence contradicts it."""
    case = session_case(SCENE, 3, frames=4, per_frame=2)
    tilted = dict(case.request, session_up=[0.0, 0.5, 0.866])
    body = client.post("/v1/localize/session", json=tilted).json()
    assert body["status"] == "not_localized" and body["map_from_session"] is None
    assert body["failure_reason"] in {"prior_inconsistent", "implausible_pose",
                                      "insufficient_evidence", "no_consistent_pose"}


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_the_documented_session_command_aligns() -> None:
    """docs/api.md's curl command, as written, against a live server."""
    page = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"^```sh\n(.*?)^```", page, re.MULTILINE | re.DOTALL)
    command = next(b for b in blocks if "/v1/localize/session" in b)
    with running(SETTINGS, shared_localizer()) as live:
        done = subprocess.run(["bash", "-c", command.replace("http://127.0.0.1:8000",
                                                             live.rest)],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    body = json.loads(done.stdout)
    assert body["status"] == "localized" and body["quality"]["solver"] == "session_up"
    assert errors(body, session_case(SCENE, 0))[0] < 0.03


def test_grpc_window_holds_at_most_max_detections(stub: pb_grpc.RelocalizerStub) -> None:
    """Frames of 2 detections each with max_detections 20 (the tests' setting): the window
    keeps the last 10 frames, the bound one REST session has."""
    case = session_case(SCENE, 4, frames=14, per_frame=2)
    messages = [frame_message(case.request, f, i == 0)
                for i, f in enumerate(case.request["frames"])]
    sizes = [len(a.response.frames) for a in stub.LocalizeSession(iter(messages))]
    assert SETTINGS.max_detections == 20 and max(sizes) == 10 and sizes[-1] == 10


def test_sessions_are_counted_in_the_metrics() -> None:
    """``reloc_localizations_total`` with the session's solver, per route and outcome."""
    client = TestClient(create_app(SETTINGS, shared_localizer()))
    case = session_case(SCENE, 0)
    assert client.post("/v1/localize/session", json=case.request).json()["status"] == \
        "localized"
    samples = {}
    for line in client.get("/metrics").text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            samples[name] = float(value)
    assert samples['reloc_localizations_total{scene="demo",solver="session_up",'
                   'status="localized"}'] == 1
    assert samples['reloc_requests_total{method="POST /v1/localize/session",status="200",'
                   'transport="rest"}'] == 1

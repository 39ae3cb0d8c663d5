"""The Python client and ``reloc localize`` against live servers (REST thread, gRPC port 0)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli import main
from service.client import GrpcClient, RestClient, ServiceError
from service.inference.preprocess import read_image
from tests.fixtures.api import Live, frame

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def servers(live: Live) -> tuple[str, str]:
    return live.rest, live.grpc


def test_same_pose_over_both_transports(servers: tuple[str, str]) -> None:
    cam, body = frame(9)
    dets = body["detections"]
    rest = RestClient(servers[0]).localize(body["camera"], dets, scene="tabletop")
    grpc_client = GrpcClient(servers[1])
    over_grpc = grpc_client.localize(body["camera"], dets, scene="tabletop")
    grpc_client.close()
    assert rest.localized and over_grpc.localized
    assert rest.position is not None and over_grpc.position is not None
    np.testing.assert_allclose(rest.position, cam.origin_of_b_in_a, atol=1e-6)
    np.testing.assert_allclose(over_grpc.position, rest.position, atol=1e-12)
    assert rest.quality == over_grpc.quality
    assert [e["object_id"] for e in rest.ellipses] == [int(e["object_id"])
                                                        for e in over_grpc.ellipses]
    assert {s["name"] for s in RestClient(servers[0]).scenes()} == {"demo", "tabletop"}


def test_errors_carry_the_problem_code(servers: tuple[str, str]) -> None:
    _, body = frame()
    with pytest.raises(ServiceError) as exc:
        RestClient(servers[0]).localize(body["camera"], body["detections"], scene="nowhere")
    assert exc.value.status == 404 and exc.value.code == "unknown_scene"
    client = GrpcClient(servers[1])
    with pytest.raises(ServiceError) as exc:
        client.localize(body["camera"], body["detections"], scene="nowhere")
    client.close()
    assert exc.value.status == "NOT_FOUND" and exc.value.code == "unknown_scene"


def test_reloc_localize_prints_and_draws(servers: tuple[str, str], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    cam, body = frame(11)
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((480, 640, 3), 90, np.uint8))
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps(body["detections"]))
    c = body["camera"]
    out = tmp_path / "drawn.png"
    for transport in (["--server", servers[0]], ["--grpc", servers[1]]):
        code = main(["localize", str(image), "--intrinsics", f"{c['fx']},{c['fy']},{c['cx']},"
                     f"{c['cy']}", "--scene", "tabletop", "--detections", str(dets), "--draw",
                     str(out), *transport])
        assert code == 0
        printed = json.loads(capsys.readouterr().out)
        np.testing.assert_allclose(printed["position"], cam.origin_of_b_in_a, atol=1e-6)
    drawn = read_image(out, cv2.IMREAD_COLOR)
    assert drawn is not None and np.count_nonzero(np.any(drawn != 90, axis=2)) > 500
    # Without detections the image is sent: the hand-made tabletop map has no detector...
    code = main(["localize", str(image), "--intrinsics", "600,600,319.5,239.5",
                 "--scene", "tabletop", "--server", servers[0]])
    assert code == 1 and "no_detector" in capsys.readouterr().err
    # ... the demo scene has one, and the README's sample frame localizes over both transports
    root = Path(__file__).resolve().parents[2]
    truth = json.loads((root / "examples" / "demo_frame_truth.json").read_text())
    stated = json.loads((root / "models" / "demo" / "eval.json").read_text())["pose"]
    for transport in (["--server", servers[0]], ["--grpc", servers[1]]):
        code = main(["localize", str(root / "examples" / "demo_frame.jpg"), "--intrinsics",
                     "580,580,319.5,239.5", "--scene", "demo", "--draw", str(out), *transport])
        assert code == 0
        printed = json.loads(capsys.readouterr().out)
        error_cm = 100 * np.linalg.norm(np.array(printed["position"]) - truth["position"])
        assert error_cm <= stated["predicted"]["p90_position_cm"]


def test_a_session_over_both_transports(servers: tuple[str, str]) -> None:
    """The example ARKit session: one REST call, and a gRPC stream answering each frame."""
    example = json.loads((ROOT / "examples" / "localize_session_demo.json").read_text())
    fields = {k: v for k, v in example.items() if k != "frames"}
    rest = RestClient(servers[0]).localize_session(example["frames"], **fields)
    assert rest.localized and rest.quality["solver"] == "session_up"
    grpc_client = GrpcClient(servers[1])
    bad = dict(example["frames"][1], camera=dict(example["frames"][1]["camera"], fx=-1))
    answers = list(grpc_client.localize_session(
        [example["frames"][0], bad, *example["frames"][1:]], **fields))
    grpc_client.close()
    assert isinstance(answers[1], ServiceError) and answers[1].code == "invalid_request"
    last = answers[-1]
    assert not isinstance(last, ServiceError) and last.localized and len(last.frames) == 3
    assert rest.map_from_session is not None and last.map_from_session is not None
    np.testing.assert_allclose(last.map_from_session, rest.map_from_session, atol=1e-6)
    assert last.world_from_cam is not None and rest.world_from_cam is not None
    np.testing.assert_allclose(last.world_from_cam, rest.world_from_cam, atol=1e-6)

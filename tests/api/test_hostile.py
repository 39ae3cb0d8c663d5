"""Hostile and careless input on both transports: each defect of the review, as it was sent.

Every case asserts the specified answer (a stable problem code, or a gRPC status with its
``problem-code``), bounded time, a live event loop, a stream that goes on, and the request
counted in ``/metrics``. The servers run with the default limits (20 MiB bodies, 4096² px,
256 detections, 8 gRPC frame workers).
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.api.grpc.proto import pb, pb_grpc
from service.api.settings import Settings
from service.inference.preprocess import read_image
from tests.fixtures.api import Live, running
from tests.fixtures.server import served

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1)
TABLETOP = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
DEMO = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
JPEG = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
CAMERA = TABLETOP["camera"]


@pytest.fixture(scope="module")
def servers() -> Iterator[Live]:
    with running(SETTINGS) as live:
        yield live


@pytest.fixture(scope="module")
def channel(servers: Live) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(servers.grpc, options=[
            ("grpc.max_send_message_length", 64 << 20)]) as ch:
        yield ch


def post(servers: Live, body: Any = None, **kwargs: Any) -> httpx.Response:
    if body is not None:
        kwargs["json"] = body
    return httpx.post(f"{servers.rest}/v1/localize", timeout=60, **kwargs)


def assert_problem(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"] == "application/problem+json"
    doc = r.json()
    assert doc["code"] == code and doc["status"] == status
    return dict(doc)


def grpc_raw(channel: grpc.Channel, data: bytes, method: str = "Localize") -> bytes:
    call = channel.unary_unary(f"/reloc.v1.Relocalizer/{method}")
    return bytes(call(data, timeout=60))


def assert_status(exc: pytest.ExceptionInfo[grpc.RpcError], code: grpc.StatusCode,
                  problem: str) -> None:
    assert exc.value.code() == code, exc.value.details()
    assert exc.value.details().startswith(problem + ":")
    assert ("problem-code", problem) in tuple(exc.value.trailing_metadata())


def message(body: dict[str, Any]) -> pb.LocalizeRequest:
    from google.protobuf.json_format import ParseDict

    parsed: pb.LocalizeRequest = ParseDict(body, pb.LocalizeRequest())
    return parsed


def counted(servers: Live, transport: str, method: str, status: str) -> float:
    text = httpx.get(f"{servers.rest}/metrics", timeout=10).text
    key = (f'reloc_requests_total{{method="{method}",status="{status}",'
           f'transport="{transport}"}} ')
    for line in text.splitlines():
        if line.startswith(key):
            return float(line.split()[-1])
    return 0.0


# --- resources -----------------------------------------------------------------------------

def million_label_only_detections() -> bytes:
    """A LocalizeRequest of a million ``{label: "mug"}`` detections, ~7 MB on the wire."""
    head = pb.LocalizeRequest(scene="tabletop", camera=pb.Camera(**CAMERA)).SerializeToString()
    one = pb.LocalizeRequest(detections=[pb.Detection(label="mug")]).SerializeToString()
    return bytes(head + one * 1_000_000)


@pytest.mark.slow
def test_a_million_detections_are_refused_before_conversion(servers: Live,
                                                            channel: grpc.Channel) -> None:
    data = million_label_only_detections()
    start = time.perf_counter()
    with pytest.raises(grpc.RpcError) as exc:
        grpc_raw(channel, data)
    assert_status(exc, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_detections")
    assert time.perf_counter() - start < 5  # was 17 s and 3.9 GB
    body = {"scene": "tabletop", "camera": CAMERA, "detections": [{"label": "mug"}] * 1_000_000}
    start = time.perf_counter()
    assert_problem(post(servers, body), 413, "too_many_detections")
    assert time.perf_counter() - start < 5


def jpeg_with_size(width: int, height: int, junk: bool) -> bytes:
    """The sample JPEG with its frame header claiming another size (and a junk byte before
    that header, which libjpeg skips with a warning)."""
    data = bytearray(JPEG)
    i = 2
    while data[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    data[i + 5:i + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    if junk:
        data.insert(i, 0x00)
    return bytes(data)


@pytest.mark.parametrize("junk", [False, True])
def test_a_jpeg_bomb_is_refused_from_its_header(servers: Live, junk: bool) -> None:
    start = time.perf_counter()
    r = post(servers, files={"image": ("f.jpg", jpeg_with_size(20000, 20000, junk))},
             data={"request": json.dumps(DEMO)})
    assert_problem(r, 413, "image_too_large")
    assert time.perf_counter() - start < 2


def other_formats() -> dict[str, bytes]:
    image = np.full((48, 64, 3), 90, np.uint8)
    out = {ext: cv2.imencode(ext, image)[1].tobytes()
           for ext in (".bmp", ".tiff", ".webp", ".jp2", ".ppm", ".sr")}
    # the review's bombs: a WebP and an LZW TIFF that decode to 16000² / 20000² px
    out["webp-bomb"] = (b"RIFF" + (30).to_bytes(4, "little") + b"WEBPVP8L"
                        + (10).to_bytes(4, "little") + b"\x2f" + (16000 - 1 | (16000 - 1) << 14
                                                                  ).to_bytes(4, "little"))
    return out


@pytest.mark.parametrize("kind", sorted(other_formats()))
def test_only_jpeg_and_png_are_decoded(servers: Live, channel: grpc.Channel, kind: str) -> None:
    data = other_formats()[kind]
    r = post(servers, files={"image": ("f", data)}, data={"request": json.dumps(DEMO)})
    assert_problem(r, 415, "not_an_image")
    with pytest.raises(grpc.RpcError) as exc:
        pb_grpc.RelocalizerStub(channel).Localize(message({**DEMO, "image":
                                                           base64.b64encode(data).decode()}))
    assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "not_an_image")


def test_decoding_leaves_the_event_loop_alive(servers: Live) -> None:
    # Large noisy JPEGs (slow to decode) whose size does not match the camera: decoded, then
    # refused. Meanwhile /health/live must keep answering quickly.
    noise = np.random.default_rng(0).integers(0, 255, (3000, 4000, 3), np.uint8)
    big = cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    stop, latencies = threading.Event(), []

    def probe() -> None:
        with httpx.Client(base_url=servers.rest, timeout=10) as client:
            while not stop.is_set():
                start = time.perf_counter()
                assert client.get("/health/live").status_code == 200
                latencies.append(time.perf_counter() - start)
                time.sleep(0.01)

    prober = threading.Thread(target=probe)
    prober.start()
    try:
        for _ in range(3):
            r = post(servers, files={"image": ("big.jpg", big)},
                     data={"request": json.dumps(DEMO)})
            assert_problem(r, 422, "image_size_mismatch")
    finally:
        stop.set()
        prober.join()
    print(f"liveness while decoding: max {max(latencies) * 1e3:.0f} ms over {len(latencies)}")
    assert len(latencies) > 5 and max(latencies) < 0.25, max(latencies)


def test_idle_streams_do_not_starve_unary_calls_or_health(servers: Live,
                                                          channel: grpc.Channel) -> None:
    stub = pb_grpc.RelocalizerStub(channel)
    gates = [threading.Event() for _ in range(2 * SETTINGS.grpc_workers)]

    def idle(gate: threading.Event) -> Iterator[pb.LocalizeRequest]:
        gate.wait(30)
        yield from ()  # a stream that sends nothing

    calls = [stub.LocalizeStream(idle(g)) for g in gates]
    try:
        time.sleep(0.3)
        start = time.perf_counter()
        reply = stub.Localize(message(TABLETOP), timeout=10)
        assert reply.status == "localized"
        health = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=5)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        assert time.perf_counter() - start < 3
    finally:
        for g in gates:
            g.set()
        for c in calls:
            list(c)


@pytest.mark.slow
def test_a_stream_idle_too_long_ends_and_streams_are_capped() -> None:
    settings = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1, stream_idle_s=0.5,
                        max_streams=2)
    with running(settings) as live, grpc.insecure_channel(live.grpc) as ch:
        stub = pb_grpc.RelocalizerStub(ch)
        gate = threading.Event()

        def idle() -> Iterator[pb.LocalizeRequest]:
            yield message(TABLETOP)
            gate.wait(10)

        call = stub.LocalizeStream(idle())
        assert next(call).response.status == "localized"
        with pytest.raises(grpc.RpcError) as exc:
            next(call)
        assert_status(exc, grpc.StatusCode.DEADLINE_EXCEEDED, "stream_idle")
        gate.set()
        holds = [threading.Event() for _ in range(2)]

        def held(e: threading.Event) -> Iterator[pb.LocalizeRequest]:
            e.wait(10)
            yield from ()  # a stream that sends nothing

        open_calls = [stub.LocalizeStream(held(e)) for e in holds]
        time.sleep(0.2)
        with pytest.raises(grpc.RpcError) as exc:
            list(stub.LocalizeStream(iter([message(TABLETOP)])))
        assert_status(exc, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_streams")
        for e in holds:
            e.set()
        for c in open_calls:
            list(c)


def test_problem_documents_are_capped(servers: Live, channel: grpc.Channel) -> None:
    bad = [{"label": "mug", "box": [10, 10, 5, 60]}] * 200
    body = {"scene": "tabletop", "camera": CAMERA, "detections": bad}
    doc = assert_problem(post(servers, body), 422, "invalid_request")
    assert len(doc["errors"]) == 20 and doc["error_count"] == 200
    assert len(json.dumps(doc)) < 10_000
    with pytest.raises(grpc.RpcError) as exc:  # was RESOURCE_EXHAUSTED "Stream removed"
        pb_grpc.RelocalizerStub(channel).Localize(message(body))
    assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "invalid_request")
    assert len(exc.value.details()) <= 1000


def test_answers_stay_smaller_than_the_limits(servers: Live) -> None:
    # The largest echo a valid request can make: every label and id at its maximum length.
    dets = [{"label": "m" * 200, "box": [i, i, i + 20, i + 20]} for i in range(256)]
    body = {"scene": "tabletop", "camera": CAMERA, "detections": dets, "request_id": "r" * 200,
            "ellipse_mode": "inscribed"}
    r = post(servers, body)
    assert r.status_code == 200 and len(r.content) < 200_000
    assert_problem(post(servers, {**body, "request_id": "r" * 201}), 422, "invalid_request")
    dets[0]["label"] = "m" * 201
    assert_problem(post(servers, body), 422, "invalid_request")


# --- 500 / UNKNOWN instead of a clear error ------------------------------------------------

INVALID_VALUES: dict[str, dict[str, Any]] = {
    "orientation 1e200": {"orientation": {"x": 1e200, "y": 0, "z": 0, "w": 1}},
    "k1 -1.5": {"camera": {**CAMERA, "distortion": [-1.5, 0, 0, 0]}},
    "k2 -100": {"camera": {**CAMERA, "distortion": [0, -100, 0, 0]}},
    "k3 -100": {"camera": {**CAMERA, "distortion": [0, 0, 0, 0, -100]}},
    "p1 1": {"camera": {**CAMERA, "distortion": [0, 0, 1, 0]}},
    "p2 -1": {"camera": {**CAMERA, "distortion": [0, 0, 0, -1]}},
    "k1 1e300": {"camera": {**CAMERA, "distortion": [1e300, 0, 0, 0]}},
    "k1 -1e300": {"camera": {**CAMERA, "distortion": [-1e300, 0, 0, 0]}},
    "box overflow": {"ellipse_mode": "inscribed",
                     "detections": [{"label": "mug", "box": [-1e308, 0, 1e308, 1]}]},
    "sub-pixel box": {"detections": [{"label": "mug", "box": [0, 0, 1e-300, 1e-300]}]},
    "huge fx": {"camera": {**CAMERA, "fx": 1e300}},
}


@pytest.mark.parametrize("case", sorted(INVALID_VALUES))
def test_values_the_maths_cannot_use_are_invalid_requests(servers: Live,
                                                          channel: grpc.Channel,
                                                          case: str) -> None:
    body = {**TABLETOP, **INVALID_VALUES[case]}
    assert_problem(post(servers, body), 422, "invalid_request")
    with pytest.raises(grpc.RpcError) as exc:
        pb_grpc.RelocalizerStub(channel).Localize(message(body))
    assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "invalid_request")


def test_a_real_lens_still_localizes(servers: Live) -> None:
    body = {**TABLETOP, "camera": {**CAMERA, "distortion": [-0.28, 0.09, 0.0005, -0.0003,
                                                            -0.01]}}
    r = post(servers, body)
    assert r.status_code == 200 and r.json()["status"] in ("localized", "not_localized")


@pytest.mark.parametrize("box", [[0, 0, 1, 1], [-1e6, -1e6, -999_990, -999_990],
                                 [-1e6, -1e6, 1e6, 1e6], [639, 479, 640, 480]])
def test_boxes_the_predictor_cannot_see_give_finite_answers(servers: Live,
                                                            box: list[float]) -> None:
    body = {**DEMO, "image": base64.b64encode(JPEG).decode(),
            "detections": [{"label": "duck", "box": box}] * 3}
    r = post(servers, body)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "not_localized"


def test_an_outline_the_lens_cannot_undistort_is_not_a_500(servers: Live) -> None:
    det = {"label": "mug", "ellipse": {"center": [300, 200], "axes": [1e6, 0.5], "angle": 0}}
    body = {**TABLETOP, "camera": {**CAMERA, "distortion": [-0.3, 0.1, 0, 0]},
            "detections": [det] * 4}
    r = post(servers, body)
    assert r.status_code == 200 and r.json()["status"] == "not_localized"


def test_a_non_utf8_request_part_is_malformed(servers: Live) -> None:
    r = post(servers, files={"request": ("r.json", b"\xff\xfe{\x00", "application/json"),
                             "image": ("f.jpg", JPEG)})
    assert_problem(r, 400, "malformed_json")


def chunks(size: int) -> Iterator[bytes]:
    yield b'{"camera": {"width": 1, "height": 1, "fx": 1, "fy": 1, "cx": 0, "cy": 0}, "x": "'
    for _ in range(size // 65536):
        yield b"x" * 65536
    yield b'"}'


@pytest.mark.parametrize("ctype", ["application/json", "multipart/form-data; boundary=b"])
def test_a_chunked_body_over_the_limit_is_413(servers: Live, ctype: str) -> None:
    r = post(servers, content=chunks(SETTINGS.max_body_bytes + 200_000),
             headers={"content-type": ctype})
    doc = assert_problem(r, 413, "body_too_large")
    assert "multipart" not in doc["detail"]  # no parser internals


def test_random_bytes_are_a_malformed_message(servers: Live, channel: grpc.Channel,
                                              caplog: pytest.LogCaptureFixture) -> None:
    before = counted(servers, "grpc", "Localize", "INVALID_ARGUMENT")
    with caplog.at_level(logging.WARNING):
        for seed in range(5):
            data = np.random.default_rng(seed).bytes(64)
            with pytest.raises(grpc.RpcError) as exc:
                grpc_raw(channel, b"\xff" + data)
            assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "malformed_message")
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert counted(servers, "grpc", "Localize", "INVALID_ARGUMENT") == before + 5


def test_an_unexpected_failure_says_nothing_of_its_cause(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    with running(SETTINGS) as live, grpc.insecure_channel(live.grpc) as ch:
        def boom(*_: Any) -> None:
            raise RuntimeError("secret internals")

        monkeypatch.setattr(live.localizer, "localize", boom)
        with pytest.raises(grpc.RpcError) as exc:
            pb_grpc.RelocalizerStub(ch).Localize(message(TABLETOP))
        assert_status(exc, grpc.StatusCode.INTERNAL, "internal_error")
        assert "secret" not in exc.value.details()
        frames = [message({**TABLETOP, "request_id": str(i)}) for i in range(3)]
        replies = list(pb_grpc.RelocalizerStub(ch).LocalizeStream(iter(frames)))
        assert [r.problem.code for r in replies] == ["internal_error"] * 3  # the stream went on
        doc = assert_problem(post(live, TABLETOP), 500, "internal_error")
        assert "secret" not in json.dumps(doc)
        assert counted(live, "rest", "POST /v1/localize", "500") == 1
        assert counted(live, "grpc", "Localize", "INTERNAL") == 1
        assert counted(live, "grpc", "LocalizeStream", "INTERNAL") == 3


# --- contract gaps -------------------------------------------------------------------------

def test_a_zero_principal_point_is_a_value_over_grpc(servers: Live,
                                                     channel: grpc.Channel) -> None:
    body = {**TABLETOP, "camera": {**CAMERA, "cx": 0, "cy": 0}}
    rest = post(servers, body)
    assert rest.status_code == 200
    reply = pb_grpc.RelocalizerStub(channel).Localize(message(body))
    assert reply.status == rest.json()["status"]


def test_the_stream_answers_every_frame_whatever_fails(servers: Live,
                                                       channel: grpc.Channel) -> None:
    frames = [message(TABLETOP), message({**TABLETOP, "scene": "nowhere"}),
              message({**TABLETOP, "camera": {**CAMERA, "distortion": [-1.5, 0, 0, 0]}}),
              message(TABLETOP)]
    replies = list(pb_grpc.RelocalizerStub(channel).LocalizeStream(iter(frames)))
    kinds = [r.WhichOneof("result") for r in replies]
    assert kinds == ["response", "problem", "problem", "response"]
    assert [r.problem.code for r in replies[1:3]] == ["unknown_scene", "invalid_request"]


def test_multipart_parts_are_unambiguous(servers: Live) -> None:
    request = json.dumps(DEMO)
    two_images = [("image", ("a.jpg", JPEG)), ("image", ("b.jpg", JPEG))]
    r = post(servers, files=two_images, data={"request": request})
    assert_problem(r, 400, "malformed_multipart")
    r = post(servers, files=[("request", (None, request)), ("request", (None, request)),
                             ("image", ("a.jpg", JPEG))])
    assert_problem(r, 400, "malformed_multipart")
    r = post(servers, files=[("request", (None, request)), ("image", (None, "not a file"))])
    doc = assert_problem(r, 400, "malformed_multipart")
    assert "file part" in doc["detail"]


def test_every_answer_is_counted(servers: Live, channel: grpc.Channel) -> None:
    stub = pb_grpc.RelocalizerStub(channel)
    before = {k: counted(servers, *k) for k in [
        ("rest", "POST /v1/localize", "413"), ("grpc", "ListScenes", "OK"),
        ("grpc", "GetScene", "OK"), ("grpc", "GetScene", "NOT_FOUND"),
        ("rest", "GET unmatched", "404")]}
    r = post(servers, content=b"x" * (SETTINGS.max_body_bytes + 1),
             headers={"content-type": "application/json"})
    assert r.status_code == 413
    stub.ListScenes(pb.ListScenesRequest())
    stub.GetScene(pb.GetSceneRequest(name="tabletop"))
    with pytest.raises(grpc.RpcError):
        stub.GetScene(pb.GetSceneRequest(name="nowhere"))
    httpx.get(f"{servers.rest}/nowhere", timeout=10)
    for key, value in before.items():
        assert counted(servers, *key) == value + 1, key


# --- confident wrong poses -----------------------------------------------------------------

@pytest.mark.parametrize("count", [20, 64, 256])
def test_random_detections_of_the_scene_labels_are_not_localized(servers: Live,
                                                                 count: int) -> None:
    rng = np.random.default_rng(count)
    labels = ["mug", "bowl", "bottle", "book", "can"]
    for _ in range(4):
        dets = [{"label": str(rng.choice(labels)),
                 "ellipse": {"center": rng.uniform([0, 0], [640, 480]).tolist(),
                             "axes": rng.uniform(8, 60, 2).tolist(),
                             "angle": float(rng.uniform(-1.5, 1.5))}} for _ in range(count)]
        out = post(servers, {**TABLETOP, "detections": dets}).json()
        assert out["status"] == "not_localized", out["quality"]
        assert out["failure_reason"] in ("insufficient_evidence", "no_consistent_pose")
    real = post(servers, TABLETOP).json()  # the six exact outlines: overwhelming evidence
    assert real["status"] == "localized" and real["quality"]["log10_nfa"] < -10


# --- the third review -----------------------------------------------------------------------

def rss_mib() -> float:
    """This process's resident memory (the servers run in it)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


@pytest.mark.slow
def test_millions_of_numbers_in_a_repeated_field_cost_nothing(tmp_path: Path) -> None:
    head = pb.LocalizeRequest(scene="tabletop", camera=pb.Camera(**CAMERA),
                              detections=[pb.Detection(label="mug", box=[1, 2, 30, 40])])
    messages = []
    for field in ("gravity", "distortion", "box"):
        msg = pb.LocalizeRequest()
        msg.CopyFrom(head)
        values = [0.0] * 2_500_000
        {"gravity": msg.gravity, "distortion": msg.camera.distortion,
         "box": msg.detections[0].box}[field].extend(values)
        messages.append(msg.SerializeToString())
    with served(env={"RELOC_SCENES_DIR": str(ROOT / "scene_maps"), "RELOC_ONNX_THREADS": "1"},
                output=tmp_path / "log") as server, grpc.insecure_channel(server.grpc, options=[
                    ("grpc.max_send_message_length", 64 << 20)]) as ch:
        before, seen = server.rss_mib, []
        for _ in range(6):
            for data in messages:
                start = time.perf_counter()
                with pytest.raises(grpc.RpcError) as exc:
                    grpc_raw(ch, data)
                assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "invalid_request")
                assert "got 25000" in exc.value.details()
                assert time.perf_counter() - start < 5
            seen.append(server.rss_mib - before)
        # 18 messages of 20 MB, one after the other: the growth levels off (buffers in
        # flight, collected at most a second later), where it was ~140 MB more per message
        # (2.5 GB after these 18). One clean run saw 73 -> 257 MB between rounds 3 and 6 as
        # the collection lagged; a leak of that size per message would be ~1.3 GB there.
        assert max(seen) < 350 and seen[-1] - seen[2] < 200, seen


def test_a_long_scene_name_is_refused_alike(servers: Live, channel: grpc.Channel) -> None:
    name = "s" * 201
    r = httpx.get(f"{servers.rest}/v1/scenes/{name}", timeout=10)
    assert_problem(r, 422, "invalid_request")
    with pytest.raises(grpc.RpcError) as exc:
        pb_grpc.RelocalizerStub(channel).GetScene(pb.GetSceneRequest(name=name))
    assert_status(exc, grpc.StatusCode.INVALID_ARGUMENT, "invalid_request")


def many_scans_jpeg() -> bytes:
    """The sample frame as a progressive JPEG with its last scan repeated 200 times."""
    frame = read_image(ROOT / "examples" / "demo_frame.jpg", cv2.IMREAD_COLOR)
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    data = buf.tobytes()
    last = data.rindex(b"\xff\xda")
    return data[:-2] + data[last:-2] * 200 + data[-2:]


def test_a_jpeg_of_thousands_of_scans_is_refused_before_decoding(
        servers: Live, channel: grpc.Channel, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_decoding(*_: Any) -> None:
        raise AssertionError("decoded")

    data = many_scans_jpeg()
    monkeypatch.setattr("service.api.images.cv2.imdecode", no_decoding)
    r = post(servers, files={"image": ("f.jpg", data)}, data={"request": json.dumps(DEMO)})
    assert_problem(r, 413, "image_too_complex")
    with pytest.raises(grpc.RpcError) as exc:
        grpc_raw(channel, message({**DEMO, "image": base64.b64encode(data).decode()})
                 .SerializeToString())
    assert_status(exc, grpc.StatusCode.RESOURCE_EXHAUSTED, "image_too_complex")
    # the camera is checked from the header too, before a pixel is decoded
    wrong = {**DEMO, "camera": {**DEMO["camera"], "width": 320}}
    r = post(servers, files={"image": ("f.jpg", JPEG)}, data={"request": json.dumps(wrong)})
    assert_problem(r, 422, "image_size_mismatch")


@pytest.mark.slow
def test_streams_are_capped_per_key_and_cancelled_calls_are_not_computed(
        tmp_path: Path) -> None:
    from service.api.access import new_key
    from service.api.serve import build_localizer

    keys = [new_key(name) for name in ("alice", "bob")]
    path = tmp_path / "keys.txt"
    path.write_text("".join(line + "\n" for _, line in keys))
    settings = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1, api_keys_file=path,
                        max_streams_per_key=2, max_concurrency=1)
    localizer = build_localizer(settings)
    computed = []
    original = localizer.localize

    def slow(query: Any) -> Any:
        computed.append(query)
        time.sleep(0.5)
        return original(query)

    localizer.localize = slow  # type: ignore[method-assign]
    with running(settings, localizer) as live, grpc.insecure_channel(live.grpc) as ch:
        stub = pb_grpc.RelocalizerStub(ch)
        alice, bob = ((("x-api-key", k),) for k, _ in keys)
        with pytest.raises(grpc.RpcError) as exc:  # two keys in one call
            stub.ListScenes(pb.ListScenesRequest(), metadata=alice + bob)
        assert exc.value.code() == grpc.StatusCode.UNAUTHENTICATED
        gate = threading.Event()

        def held() -> Iterator[pb.LocalizeRequest]:
            gate.wait(10)
            yield from ()  # a stream that sends nothing

        mine = [stub.LocalizeStream(held(), metadata=alice) for _ in range(2)]
        time.sleep(0.2)
        with pytest.raises(grpc.RpcError) as exc:
            list(stub.LocalizeStream(iter([message(TABLETOP)]), metadata=alice))
        assert_status(exc, grpc.StatusCode.RESOURCE_EXHAUSTED, "too_many_streams")
        assert next(stub.LocalizeStream(iter([message(TABLETOP)]), metadata=bob)
                    ).response.status == "localized"  # another key is not locked out
        gate.set()
        for c in mine:
            list(c)
        computed.clear()
        first = stub.Localize.future(message(TABLETOP), metadata=bob)
        time.sleep(0.1)  # the first holds the only slot
        waiting = [stub.Localize.future(message(TABLETOP), metadata=bob) for _ in range(6)]
        time.sleep(0.1)
        for call in waiting:
            call.cancel()
        assert first.result(timeout=10).status == "localized"
        time.sleep(1.0)
        assert len(computed) == 1  # the cancelled six were never computed

"""Overload, as a load test: three times more clients than the service can hold.

A real ``reloc serve`` process (default admission: as many computing slots as CPUs, four
waiting frames per slot) receives the bundled sample frame (image mode: detector, predictor,
pose) from 3 × (slots + queue) closed-loop clients on loopback for a few seconds, while a
prober asks ``/health/live``. Every request must get an HTTP answer (200, or 503
``overloaded`` with ``Retry-After``), no connection may fail, the answered frames' p99 stays
bounded, and liveness answers within 100 ms (p99, probed from a process of its own). Bounded
in time and count; stops by itself.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.api.settings import Settings
from tests.fixtures.server import served

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

ROOT = Path(__file__).resolve().parents[2]
IMAGE = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
REQUEST = json.dumps(json.loads((ROOT / "examples" / "localize_demo.json").read_text()))
DURATION_S = 6.0
PROBER = """
import json, sys, time, urllib.request
url, duration = sys.argv[1], float(sys.argv[2])
stop, out = time.monotonic() + duration, []
while time.monotonic() < stop:
    start = time.perf_counter()
    with urllib.request.urlopen(url + "/health/live", timeout=10) as r:
        assert r.status == 200
    out.append(time.perf_counter() - start)
    time.sleep(0.05)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    with served() as live:
        yield live.rest


def test_three_times_the_capacity_is_answered_and_liveness_holds(server: str) -> None:
    settings = Settings()
    capacity = settings.max_concurrency + settings.max_queue
    clients = 3 * capacity
    stop = time.monotonic() + DURATION_S
    answered: list[tuple[int, float]] = []
    failures: list[str] = []
    live: list[float] = []
    lock = threading.Lock()

    def client() -> None:
        # The load generator shares the two cores with the server; at nice 10 its threads
        # take what the server leaves, as load from other machines would.
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        with httpx.Client(base_url=server, timeout=30) as http:
            while time.monotonic() < stop:
                start = time.perf_counter()
                try:
                    r = http.post("/v1/localize", files={"image": ("f.jpg", IMAGE)},
                                  data={"request": REQUEST})
                except httpx.HTTPError as exc:  # a reset or hung connection
                    with lock:
                        failures.append(repr(exc))
                    continue
                elapsed = time.perf_counter() - start
                if r.status_code == 503:
                    assert r.json()["code"] == "overloaded" and int(r.headers["retry-after"]) >= 1
                    time.sleep(float(r.headers["retry-after"]))  # as the answer asks
                else:
                    assert r.status_code == 200, r.text[:300]
                with lock:
                    answered.append((r.status_code, elapsed))

    # The prober is a process of its own: in this one it would also wait for the GIL that
    # the thirty client threads share, and measure them rather than the server.
    prober = subprocess.Popen([sys.executable, "-c", PROBER, server, str(DURATION_S)],
                              stdout=subprocess.PIPE, text=True)
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(DURATION_S + 60)
    live.extend(json.loads(prober.communicate(timeout=60)[0]))
    ok = np.array([s for code, s in answered if code == 200])
    shed = sum(code == 503 for code, _ in answered)
    metrics = httpx.get(f"{server}/metrics", timeout=10).text
    print(f"{clients} clients, {DURATION_S:.0f} s: {len(ok)} frames answered "
          f"({len(ok) / DURATION_S:.1f}/s, p50 {np.median(ok) * 1e3:.0f} ms, p99 "
          f"{np.percentile(ok, 99) * 1e3:.0f} ms), {shed} shed "
          f"({shed / max(len(answered), 1):.0%}); liveness p50 {np.median(live) * 1e3:.1f} ms, "
          f"p99 {np.percentile(live, 99) * 1e3:.1f} ms, max {max(live) * 1e3:.1f} ms")
    assert not failures, failures[:5]
    assert len(ok) > 0 and shed > 0  # saturated: some frames had to be refused
    assert np.percentile(ok, 99) < 3.0  # waiting is bounded by the queue, not the crowd
    assert np.percentile(live, 99) < 0.1
    assert "reloc_frames_shed_total" in metrics and 'transport="rest"' in metrics


def test_a_grpc_frame_whose_deadline_passes_while_waiting_is_not_computed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import grpc
    from google.protobuf.json_format import ParseDict

    from service.api.grpc.proto import pb, pb_grpc
    from tests.fixtures.api import running

    tabletop = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
    settings = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1, max_concurrency=1,
                        max_queue=4, warm_up=False)
    with running(settings) as live, grpc.insecure_channel(live.grpc) as channel:
        calls: list[float] = []
        from service.pipeline.localizer import Localizer

        assert isinstance(live.localizer, Localizer)
        original = live.localizer.localize

        def slow(query: object) -> object:
            calls.append(time.monotonic())
            time.sleep(1.0)
            return original(query)  # type: ignore[arg-type]

        monkeypatch.setattr(live.localizer, "localize", slow)
        stub = pb_grpc.RelocalizerStub(channel)
        message = ParseDict(tabletop, pb.LocalizeRequest())
        first = stub.Localize.future(message, timeout=30)  # takes the only slot for 1 s
        time.sleep(0.2)
        with pytest.raises(grpc.RpcError) as exc:
            stub.Localize(message, timeout=0.3)  # waits behind it; its deadline passes
        assert exc.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert first.result().status == "localized"
        time.sleep(0.3)
        assert len(calls) == 1  # the second frame was dropped, never computed
        with pytest.raises(grpc.RpcError) as exc:  # and overload is UNAVAILABLE at once
            futures = [stub.Localize.future(message, timeout=30) for _ in range(8)]
            for f in futures:
                f.result()
        assert exc.value.code() == grpc.StatusCode.UNAVAILABLE
        assert ("problem-code", "overloaded") in tuple(exc.value.trailing_metadata())
        for f in futures:
            try:
                f.result()
            except grpc.RpcError:
                pass


@pytest.mark.slow
def test_forty_stalled_bodies_of_19_mb_hold_little_memory_and_no_one_up(tmp_path: Path) -> None:
    """The third review's slow-body attack: 40 connections each send 19 MB of a larger body
    and stall. RSS stays within 200 MB of rest, and a frame sent meanwhile is answered."""
    import socket

    from tests.fixtures.server import served

    with served(env={"RELOC_SCENES_DIR": str(ROOT / "scene_maps"), "RELOC_ONNX_THREADS": "1"},
                output=tmp_path / "log") as srv:
        host, port = srv.rest.removeprefix("http://").split(":")
        rest = srv.rss_mib
        stop = threading.Event()
        chunk = b" " * (1 << 20)
        statuses: list[str] = []

        def attacker() -> None:
            s = socket.create_connection((host, int(port)), timeout=30)
            try:
                s.sendall(b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: "
                          b"application/json\r\nContent-Length: 20000000\r\n\r\n{")
                for _ in range(19):
                    s.sendall(chunk)
            except OSError:
                pass  # refused mid-way: what the server should do
            stop.wait(15)
            try:
                statuses.append(s.recv(64).split(b" ")[1].decode())
            except (OSError, IndexError):
                statuses.append("closed")
            s.close()

        threads = [threading.Thread(target=attacker) for _ in range(40)]
        for t in threads:
            t.start()
        peak, deadline = rest, time.monotonic() + 4
        start = time.perf_counter()
        r = httpx.post(f"{srv.rest}/v1/localize", files={"image": ("f.jpg", IMAGE)},
                       data={"request": REQUEST}, timeout=30)
        answered = time.perf_counter() - start
        while time.monotonic() < deadline:
            peak = max(peak, srv.rss_mib)
            time.sleep(0.1)
        stop.set()
        for t in threads:
            t.join(30)
        assert r.status_code == 200 and answered < 5
        assert peak - rest < 200, (rest, peak)  # was 537 -> 1248 MB, held for over 64 s
        assert set(statuses) <= {"408", "503", "closed"}, statuses


@pytest.mark.skipif(shutil.which("wrk") is None, reason="wrk not installed (make wrk)")
def test_wrk_frames_from_the_load_benchmark_are_localized(server: str) -> None:
    """``make bench-load``'s wrk points: the C load generator's frames are answered localized.

    wrk (an outside tool) sends the benchmark's multipart body through
    ``bench/wrk_localize.lua`` from 4 connections for 2 s; every answer must be a localized
    frame (no 503 at 4 clients, no socket error), counted by the script itself.
    """
    from bench.load import wrk_summary

    summary = wrk_summary(server, 4, 2.0)
    assert summary["localized"] > 4
    assert summary["localized"] == summary["requests"]
    assert summary["shed"] == summary["other"] == summary["socket_errors"] == 0
    assert 0 < summary["p50_ms"] <= summary["p99_ms"]

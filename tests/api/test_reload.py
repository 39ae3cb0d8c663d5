"""Reload (``docs/conventions.md``, Reload): under load, across add / change / broken / delete.

Frames keep coming over REST and gRPC while scene files are added, changed, broken and
deleted and the registry reloads: not one request to the scene that stays may fail, a broken
file keeps its previous version (error in the log and in ``/metrics``), a deleted file
unloads its scene. And ``reloc serve`` reloads on ``SIGHUP`` (it used to end) and with
``--watch``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from google.protobuf.json_format import ParseDict

from service.api.access import Keys
from service.api.grpc.proto import pb, pb_grpc
from service.api.metrics import Metrics
from service.api.registry import Registry, Serving, build_registry
from service.api.settings import Settings
from service.pipeline.localizer import Localizer
from service.pose.types import PoseOptions
from tests.fixtures.api import running
from tests.fixtures.server import free_port

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

ROOT = Path(__file__).resolve().parents[2]
TABLETOP = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
MAP = json.loads((ROOT / "scene_maps" / "tabletop.json").read_text())


def write_map(path: Path, name: str, scale: float = 1.0) -> None:
    doc = json.loads(json.dumps(MAP))
    doc["name"] = name
    for obj in doc["objects"]:
        obj["ellipsoid"]["axes"] = [a * scale for a in obj["ellipsoid"]["axes"]]
    path.write_text(json.dumps(doc))


@pytest.fixture()
def scenes(tmp_path: Path) -> Path:
    folder = tmp_path / "scenes"
    folder.mkdir()
    write_map(folder / "tabletop.json", "tabletop")
    return folder


def test_reloads_under_load_fail_no_request(scenes: Path,
                                            caplog: pytest.LogCaptureFixture) -> None:
    metrics = Metrics()
    registry = build_registry(scenes, None, PoseOptions(), 1, False, metrics)
    settings = Settings(scenes_dir=scenes, onnx_threads=1, warm_up=False)
    stop, counts = threading.Event(), [0]
    failures: list[tuple[object, ...]] = []
    with running(settings, registry) as live, grpc.insecure_channel(live.grpc) as channel:
        stub = pb_grpc.RelocalizerStub(channel)

        def load() -> None:
            message = ParseDict(TABLETOP, pb.LocalizeRequest())
            with httpx.Client(base_url=live.rest, timeout=30) as http:
                while not stop.is_set():
                    r = http.post("/v1/localize", json=TABLETOP)
                    if r.status_code != 200 or r.json()["status"] != "localized":
                        failures.append(("rest", r.status_code, r.text[:200]))
                    try:
                        if stub.Localize(message, timeout=30).status != "localized":
                            failures.append(("grpc", "not localized"))
                    except grpc.RpcError as exc:
                        failures.append(("grpc", exc.code(), exc.details()))
                    counts[0] += 2

        clients = [threading.Thread(target=load) for _ in range(3)]
        for c in clients:
            c.start()
        try:
            time.sleep(0.3)
            write_map(scenes / "second.json", "second")  # add
            report = registry.reload()
            assert report.loaded == ["second"] and report.unchanged == ["tabletop"]
            second = {**TABLETOP, "scene": "second"}
            assert httpx.post(f"{live.rest}/v1/localize", json=second,
                              timeout=30).json()["status"] == "localized"
            time.sleep(0.3)
            write_map(scenes / "tabletop.json", "tabletop", scale=1.001)  # change
            os.utime(scenes / "tabletop.json", ns=(time.time_ns(), time.time_ns() + 10**9))
            assert registry.reload().loaded == ["tabletop"]
            axes = httpx.get(f"{live.rest}/v1/scenes/tabletop", timeout=10).json()
            assert axes["objects"][0]["ellipsoid"]["axes"][0] == pytest.approx(
                MAP["objects"][0]["ellipsoid"]["axes"][0] * 1.001)
            time.sleep(0.3)
            (scenes / "tabletop.json").write_text("{ broken")  # broken: the previous stays
            report = registry.reload()
            assert "tabletop.json" in report.failed
            assert sorted(registry.now.localizer.scenes) == ["second", "tabletop"]
            time.sleep(0.3)
            (scenes / "second.json").unlink()  # delete
            assert registry.reload().unloaded == ["second"]
            r = httpx.post(f"{live.rest}/v1/localize", json=second, timeout=30)
            assert r.status_code == 404 and r.json()["code"] == "unknown_scene"
            time.sleep(0.3)
        finally:
            stop.set()
            for c in clients:
                c.join(30)
    assert not failures, failures[:5]
    assert counts[0] > 20  # the load ran across every reload
    text = metrics.render().decode()  # the registry's metrics (reloc serve shares them)
    # the broken file failed twice: at the reload that met it and at the next one
    assert 'reloc_reload_errors_total{kind="map"} 2.0' in text  # by kind, never a path
    assert "reloc_scenes_loaded 1.0" in text
    assert any("tabletop.json failed" in r.getMessage() for r in caplog.records)


def wait_for(url: str, check: object, seconds: float = 30) -> dict[str, object]:
    deadline = time.monotonic() + seconds
    last: dict[str, object] = {}
    while time.monotonic() < deadline:
        try:
            last = httpx.get(url, timeout=2).json()
            if check(last):  # type: ignore[operator]
                return last
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.2)
    raise AssertionError(f"{url}: still {last}")


@pytest.mark.parametrize("how", ["sighup", "watch"])
def test_reloc_serve_reloads_on_sighup_and_with_watch(scenes: Path, how: str) -> None:
    port, grpc_port = free_port(), free_port()
    argv = [sys.executable, "-m", "service.cli", "serve", "--scenes", str(scenes), "--port",
            str(port), "--grpc-port", str(grpc_port)] + (["--watch"] if how == "watch" else [])
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ready = f"http://127.0.0.1:{port}/health/ready"
    try:
        wait_for(ready, lambda d: d.get("scenes") == ["tabletop"])
        write_map(scenes / "second.json", "second")
        if how == "sighup":
            proc.send_signal(signal.SIGHUP)  # used to end the server
        wait_for(ready, lambda d: d.get("scenes") == ["second", "tabletop"])
        (scenes / "second.json").unlink()
        if how == "sighup":
            proc.send_signal(signal.SIGHUP)
        wait_for(ready, lambda d: d.get("scenes") == ["tabletop"])
        assert proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_keys_file_is_reread_line_by_line_and_fails_closed(scenes: Path,
                                                               tmp_path: Path) -> None:
    from service.api.access import new_key
    from service.api.errors import ApiError
    from service.api.registry import KEYS_ENTRY

    first, line1 = new_key("first")
    second, line2 = new_key("second")
    keys = tmp_path / "keys.txt"
    keys.write_text(line1 + "\n")
    registry = build_registry(scenes, keys, PoseOptions(), 1, False)
    assert registry.now.keys.authenticate([("x-api-key", first)]).name == "first"
    keys.write_text(f"{line1}\n{line2}\n")
    registry.reload()
    assert registry.now.keys.authenticate([("x-api-key", second)]).name == "second"
    # one edit revokes "first" and adds a line with an upper-case hash: the revocation holds
    keys.write_text(f"{line2}\n{line1.upper()}\n")
    report = registry.reload()
    assert "keys.txt:2" in report.failed[KEYS_ENTRY]
    assert registry.now.keys.authenticate([("x-api-key", second)]).name == "second"
    with pytest.raises(ApiError, match="unknown API key"):
        registry.now.keys.authenticate([("x-api-key", first)])
    keys.unlink()  # a deleted keys file leaves no key valid, not every old one
    registry.reload()
    with pytest.raises(ApiError):
        registry.now.keys.authenticate([("x-api-key", second)])
    assert registry.now.keys.enabled


def test_hostile_map_files_are_refused_and_the_rest_serves(tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    write_map(scenes / "tabletop.json", "tabletop")
    huge_id = json.loads(json.dumps(MAP))
    huge_id["name"], huge_id["objects"][0]["object_id"] = "ids", 2**63
    (scenes / "ids.json").write_text(json.dumps(huge_id))
    far_up = {**MAP, "name": "up", "up": [1e308, 0.0, 0.0]}  # a direction, however written
    (scenes / "up.json").write_text(json.dumps(far_up))
    os.mkfifo(scenes / "fifo.json")  # would block a reader forever
    (scenes / "huge.json").write_bytes(b" " * (17 << 20))
    registry = Registry(Serving(Localizer({}, PoseOptions()), Keys()), scenes, None,
                        PoseOptions(), 1, False)
    start = time.monotonic()
    report = registry.reload()
    assert time.monotonic() - start < 10  # the FIFO was not opened
    assert sorted(registry.now.localizer.scenes) == ["tabletop", "up"]
    assert "2^53" in report.failed["ids.json"]
    assert "regular file" in report.failed["fifo.json"]
    assert "larger than" in report.failed["huge.json"]
    with running(Settings(scenes_dir=scenes, onnx_threads=1, warm_up=False),
                 registry.now.localizer) as live:
        r = httpx.post(f"{live.rest}/v1/localize", json={**TABLETOP, "scene": "up"},
                       timeout=30)
        assert r.status_code == 200, r.text  # was 500
        doc = httpx.get(f"{live.rest}/v1/scenes/up", timeout=10).json()
        assert doc["up"] == [1.0, 0.0, 0.0]


def test_sighups_do_not_pile_up_threads(tmp_path: Path) -> None:
    from tests.fixtures.server import served

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    write_map(scenes / "tabletop.json", "tabletop")
    with served(env={"RELOC_SCENES_DIR": str(scenes), "RELOC_ONNX_THREADS": "1"}) as server:
        before = server.status("Threads")
        for _ in range(50):
            server.proc.send_signal(signal.SIGHUP)
            time.sleep(0.02)
        time.sleep(1.0)
        assert server.proc.poll() is None
        assert server.status("Threads") <= before + 1  # was one more thread per signal

"""``reloc serve`` as a process: it comes up, answers, and ends cleanly on SIGTERM."""

from __future__ import annotations

import json
import shutil
import signal
import urllib.request
from pathlib import Path

import pytest
import uvicorn
from threadpoolctl import threadpool_info, threadpool_limits

from service.api.serve import _Uvicorn, limit_blas_threads
from tests.fixtures.server import served

ROOT = Path(__file__).resolve().parents[2]


def test_a_signal_flips_readiness_before_uvicorn_stops() -> None:
    calls: list[str] = []
    server = _Uvicorn(uvicorn.Config(app=lambda *a: None), lambda: calls.append("drain"))
    assert not server.should_exit
    server.handle_exit(signal.SIGTERM, None)
    assert calls == ["drain"] and server.should_exit


def test_the_blas_of_numpy_and_of_scipy_are_held_to_the_setting() -> None:
    default = max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    try:
        blas = [i for i in limit_blas_threads(1) if i["user_api"] == "blas"]
        assert len({i["filepath"] for i in blas}) >= 2  # numpy's and scipy's OpenBLAS
        assert all(i["num_threads"] == 1 for i in blas)
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
        assert all(i["num_threads"] == 1 for i in limit_blas_threads(0)  # 0: left as it is
                   if i["user_api"] == "blas")
    finally:
        threadpool_limits(limits=default, user_api="blas")


@pytest.mark.slow
def test_serve_answers_then_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copy(ROOT / "scene_maps" / "tabletop.json", scenes)
    log = tmp_path / "serve.log"
    with served(env={"RELOC_SCENES_DIR": str(scenes)}, output=log) as live:
        with urllib.request.urlopen(f"{live.rest}/health/ready") as r:
            assert json.loads(r.read()) == {"status": "ready", "scene_count": 1,
                                            "scenes": ["tabletop"]}
        body = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
        request = urllib.request.Request(
            f"{live.rest}/v1/localize", data=json.dumps(body).encode(),
            headers={"content-type": "application/json"})
        with urllib.request.urlopen(request) as r:
            assert json.loads(r.read())["status"] == "localized"
        live.proc.send_signal(signal.SIGTERM)
        assert live.proc.wait(timeout=20) == 0
    # Structured logs: every line one JSON object, one access line for the request.
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    access = [r for r in records if r["logger"] == "reloc.access"
              and r["method"] == "POST /v1/localize"]
    assert len(access) == 1 and access[0]["status"] == "200"
    assert access[0]["request_id"] == "example-1" and access[0]["scene"] == "tabletop"
    assert access[0]["outcome"] == "localized" and access[0]["solver"] == "p3p"
    assert set(access[0]["timings_ms"]) == {"ellipses", "pose"} and access[0]["ms"] > 0

"""``reloc serve`` as a process: it comes up, answers, and ends cleanly on SIGTERM."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import uvicorn

from service.api.serve import _Uvicorn

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_signal_flips_readiness_before_uvicorn_stops() -> None:
    calls: list[str] = []
    server = _Uvicorn(uvicorn.Config(app=lambda *a: None), lambda: calls.append("drain"))
    assert not server.should_exit
    server.handle_exit(signal.SIGTERM, None)
    assert calls == ["drain"] and server.should_exit


def test_serve_answers_then_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copy(ROOT / "scene_maps" / "tabletop.json", scenes)
    port, grpc_port = free_port(), free_port()
    env = {**os.environ, "RELOC_SCENES_DIR": str(scenes)}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port),
                             "--grpc-port", str(grpc_port)], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline, ready = time.monotonic() + 30, None
        while time.monotonic() < deadline and ready is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health/ready") as r:
                    ready = json.loads(r.read())
            except OSError:
                time.sleep(0.2)
        assert ready == {"status": "ready", "scene_count": 1, "scenes": ["tabletop"]}
        body = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
        request = urllib.request.Request(
            f"http://127.0.0.1:{port}/v1/localize", data=json.dumps(body).encode(),
            headers={"content-type": "application/json"})
        with urllib.request.urlopen(request) as r:
            assert json.loads(r.read())["status"] == "localized"
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0
        # Structured logs: every line one JSON object, one access line for the request.
        records = [json.loads(line) for line in out.decode().splitlines() if line.strip()]
        access = [r for r in records if r["logger"] == "reloc.access"
                  and r["method"] == "POST /v1/localize"]
        assert len(access) == 1 and access[0]["status"] == "200"
        assert access[0]["request_id"] == "example-1" and access[0]["scene"] == "tabletop"
        assert access[0]["outcome"] == "localized" and access[0]["solver"] == "p3p"
        assert set(access[0]["timings_ms"]) == {"ellipses", "pose"} and access[0]["ms"] > 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

"""What the REST intake refuses before a body is read, and how it reads one (a third review).

Slow and stalled bodies end in 408 within their time budget, large ones share a memory budget
that small frames never wait for, the key is checked from the headers before any body byte is
read, and every answer says ``nosniff``; ``HEAD`` works and nothing redirects. Each case goes
over a real socket, as the attack did.
"""

from __future__ import annotations

import json
import select
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.api.access import new_key
from service.api.settings import Settings
from tests.fixtures.api import Live, running

ROOT = Path(__file__).resolve().parents[2]
TABLETOP = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
FAST = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1, body_idle_timeout_s=0.5,
                body_timeout_s=3.0, max_buffered_bytes=3 << 20)


@pytest.fixture(scope="module")
def servers() -> Iterator[Live]:
    with running(FAST) as live:
        yield live


def address(live: Live) -> tuple[str, int]:
    host, port = live.rest.removeprefix("http://").split(":")
    return host, int(port)


def stalled(live: Live, length: int, sent: bytes, headers: str = "") -> socket.socket:
    """A connection that announces ``length`` bytes of JSON, sends ``sent`` and stalls."""
    s = socket.create_connection(address(live), timeout=10)
    s.sendall((f"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
               f"Content-Length: {length}\r\n{headers}\r\n").encode() + sent)
    return s


def answer(s: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """The status, headers and body of the one answer on a raw connection."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    length = int(headers.get("content-length", "0"))
    while len(body) < length:
        chunk = s.recv(65536)
        if not chunk:
            break
        body += chunk
    return int(lines[0].split()[1]), headers, body


def test_a_stalled_body_ends_in_408_and_others_are_served_meanwhile(servers: Live) -> None:
    start = time.monotonic()
    s = stalled(servers, 1_000_000, b"{" + b" " * 10_000)
    r = httpx.post(f"{servers.rest}/v1/localize", json=TABLETOP, timeout=30)
    assert r.status_code == 200 and r.json()["status"] == "localized"
    status, headers, body = answer(s)
    assert status == 408 and json.loads(body)["code"] == "body_timeout"
    assert headers["content-type"] == "application/problem+json"
    assert time.monotonic() - start < 5
    s.close()


@pytest.mark.slow
def test_a_trickled_body_meets_the_whole_body_budget(servers: Live) -> None:
    s = stalled(servers, 1_000_000, b"{")
    start = time.monotonic()
    for _ in range(40):  # one byte every 0.25 s: each chunk in time, the whole not
        if select.select([s], [], [], 0.25)[0]:  # answered
            break
        try:
            s.sendall(b" ")
        except OSError:
            break
    status, _, body = answer(s)
    assert status == 408 and json.loads(body)["code"] == "body_timeout"
    assert time.monotonic() - start < FAST.body_timeout_s + 2
    s.close()


def test_large_bodies_share_a_memory_budget_that_small_ones_skip(servers: Live) -> None:
    first = stalled(servers, 20 << 20, b"{" + b" " * (2 << 20))  # holds 2 MiB, stalls
    time.sleep(0.3)
    second = stalled(servers, 20 << 20, b"{" + b" " * (2 << 20))  # past the 3 MiB budget
    status, headers, body = answer(second)
    assert status == 503 and json.loads(body)["code"] == "overloaded"
    assert headers["retry-after"] == "1"
    # a frame of a normal size is not kept out by the large ones
    r = httpx.post(f"{servers.rest}/v1/localize", json=TABLETOP, timeout=30)
    assert r.status_code == 200
    assert answer(first)[0] == 408
    first.close()
    second.close()


def test_the_key_is_checked_before_the_body_is_read(tmp_path: Path) -> None:
    key, line = new_key("robot")
    keys = tmp_path / "keys.txt"
    keys.write_text(line + "\n")
    with running(Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1,
                          api_keys_file=keys)) as live:
        s = stalled(live, 19 << 20, b"")  # a 19 MB body announced, not a byte sent
        start = time.monotonic()
        status, headers, body = answer(s)
        assert status == 401 and headers["www-authenticate"] == "Bearer"
        assert json.loads(body)["code"] == "unauthorized"
        assert time.monotonic() - start < 2  # at once, not after a body or a timeout
        s.close()
        two = httpx.post(f"{live.rest}/v1/localize", json=TABLETOP, timeout=30,
                         headers=[("x-api-key", key), ("x-api-key", "other")])
        assert two.status_code == 401 and "one API key" in two.json()["detail"]
        ready = httpx.get(f"{live.rest}/health/ready", timeout=10).json()
        assert ready == {"status": "ready", "scene_count": 2, "scenes": []}  # no names
        mine = httpx.get(f"{live.rest}/health/ready", headers={"x-api-key": key},
                         timeout=10).json()
        assert mine["scenes"] == ["demo", "tabletop"]
        ok = httpx.post(f"{live.rest}/v1/localize", json=TABLETOP, timeout=30,
                        headers={"x-api-key": key})
        assert ok.status_code == 200
        metrics = httpx.get(f"{live.rest}/metrics", timeout=10).text
        assert 'scene="tabletop"' not in metrics and 'scene="sha256:' in metrics
        assert str(keys) not in metrics


def test_head_nosniff_and_no_redirects(servers: Live) -> None:
    for path in ("/health/live", "/health/ready", "/v1/scenes", "/v1/scenes/tabletop",
                 "/demo", "/openapi.json"):
        get = httpx.get(f"{servers.rest}{path}", timeout=10)
        head = httpx.head(f"{servers.rest}{path}", timeout=10)
        assert get.status_code == head.status_code == 200, path
        assert head.content == b"" and get.headers["x-content-type-options"] == "nosniff"
    r = httpx.get(f"{servers.rest}/v1/scenes/", timeout=10, follow_redirects=False,
                  headers={"host": "evil.example"})
    assert r.status_code == 404 and "location" not in r.headers
    assert r.headers["content-type"] == "application/problem+json"


def test_the_demo_page_runs_no_inline_code(servers: Live) -> None:
    page = httpx.get(f"{servers.rest}/demo", timeout=10)
    policy = page.headers["content-security-policy"]
    assert "unsafe-inline" not in policy and "script-src 'self'" in policy
    assert "<script>" not in page.text and "<style>" not in page.text
    assert 'style="' not in page.text
    for name, kind in (("demo.js", "javascript"), ("demo.css", "css")):
        r = httpx.get(f"{servers.rest}/demo/{name}", timeout=10)
        assert r.status_code == 200 and kind in r.headers["content-type"]


def test_a_multipart_body_without_its_closing_boundary_is_malformed(servers: Live) -> None:
    image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
    request = json.dumps({**TABLETOP, "detections": None, "scene": "demo"})
    body = (b"--xyz\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n"
            + request.encode() + b"\r\n--xyz\r\nContent-Disposition: form-data; "
            b"name=\"image\"; filename=\"f.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n" + image)
    r = httpx.post(f"{servers.rest}/v1/localize", content=body, timeout=30,
                   headers={"content-type": "multipart/form-data; boundary=xyz"})
    assert r.status_code == 400 and r.json()["code"] == "malformed_multipart"
    whole = body + b"\r\n--xyz--\r\n"
    r = httpx.post(f"{servers.rest}/v1/localize", content=whole, timeout=30,
                   headers={"content-type": "multipart/form-data; boundary=xyz"})
    assert r.status_code in (200, 422), r.text  # the image reached the server

"""API keys (``docs/conventions.md``, Access) on both transports, the keys file and the demo page.

Every path: no key, an unknown key, ``Authorization: Bearer``, ``X-API-Key`` (gRPC metadata
``authorization`` / ``x-api-key``), a key limited to some scenes (others do not exist for it),
the endpoints that stay open, and no key or hash in any log line.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import pytest

from service.api.access import Keys, new_key
from service.api.grpc.proto import pb, pb_grpc
from service.api.serve import _say_who_may_call
from service.api.settings import Settings
from service.cli import main
from tests.fixtures.api import Live, running

ROOT = Path(__file__).resolve().parents[2]
TABLETOP = json.loads((ROOT / "examples" / "localize_tabletop.json").read_text())
ALL_KEY, ALL_LINE = new_key("ops")
TABLE_KEY, TABLE_LINE = new_key("table-app", ["tabletop"])
HEX = re.compile(r"[0-9a-f]{64}")


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    path.write_text(f"# reloc keys\n{ALL_LINE}\n\n{TABLE_LINE}  # the table app\n")
    return path


@pytest.fixture(scope="module")
def servers(keys_file: Path) -> Iterator[Live]:
    with running(Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1,
                          api_keys_file=keys_file)) as live:
        yield live


def post(live: Live, body: dict[str, object], **headers: str) -> httpx.Response:
    return httpx.post(f"{live.rest}/v1/localize", json=body, headers=headers, timeout=60)


def test_the_keys_file_format(tmp_path: Path) -> None:
    keys = Keys.load(None)
    assert not keys.enabled and keys.authenticate([]).name is None
    good = tmp_path / "good.txt"
    good.write_text(f"{ALL_LINE}\n# comment\n{TABLE_LINE}\n")
    loaded = Keys.load(good)
    assert [k.name for k in loaded.keys] == ["ops", "table-app"]
    assert loaded.keys[0].scenes is None and loaded.keys[1].scenes == frozenset({"tabletop"})
    assert ALL_LINE.split(":")[1] == hashlib.sha256(ALL_KEY.encode()).hexdigest()
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{ALL_LINE}\nops2:NOT-A-HASH\n")
    with pytest.raises(ValueError, match=r"bad.txt:2") as exc:
        Keys.load(bad)
    assert "NOT-A-HASH" not in str(exc.value)  # errors name the line, never its content
    bad.write_text(f"{ALL_LINE}\n{ALL_LINE}\n")
    with pytest.raises(ValueError, match="used twice"):
        Keys.load(bad)


def test_reloc_keys_new_prints_a_key_and_its_line(capsys: pytest.CaptureFixture[str],
                                                  tmp_path: Path) -> None:
    assert main(["keys", "new", "robot-7", "--scenes", "demo,tabletop"]) == 0
    out = capsys.readouterr().out
    key = re.search(r"stored anywhere\): (\S+)", out)
    line = out.strip().splitlines()[-1]
    assert key and line.startswith("robot-7:") and line.endswith(":demo,tabletop")
    path = tmp_path / "keys.txt"
    path.write_text(line + "\n")
    assert Keys.load(path).authenticate([("x-api-key", key[1])]).name == "robot-7"


def test_rest_requires_a_known_key(servers: Live) -> None:
    for headers in ({}, {"authorization": "Bearer nope"}, {"x-api-key": "nope"},
                    {"authorization": f"Basic {ALL_KEY}"}):
        r = post(servers, TABLETOP, **headers)
        assert r.status_code == 401 and r.json()["code"] == "unauthorized", headers
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.headers["content-type"] == "application/problem+json"
    assert post(servers, TABLETOP, authorization=f"Bearer {ALL_KEY}").json()["status"] == \
        "localized"
    assert post(servers, TABLETOP, **{"x-api-key": ALL_KEY}).json()["status"] == "localized"
    assert httpx.get(f"{servers.rest}/v1/scenes", timeout=10).status_code == 401


def test_a_key_sees_only_its_scenes(servers: Live) -> None:
    mine = {"x-api-key": TABLE_KEY}
    listed = httpx.get(f"{servers.rest}/v1/scenes", headers=mine, timeout=10).json()
    assert [s["name"] for s in listed] == ["tabletop"]
    every = httpx.get(f"{servers.rest}/v1/scenes", headers={"x-api-key": ALL_KEY}, timeout=10)
    assert [s["name"] for s in every.json()] == ["demo", "tabletop"]
    r = httpx.get(f"{servers.rest}/v1/scenes/demo", headers=mine, timeout=10)
    assert r.status_code == 404 and r.json()["code"] == "unknown_scene"
    r = post(servers, {**TABLETOP, "scene": "demo"}, **mine)
    assert r.status_code == 404 and r.json()["code"] == "unknown_scene"
    absent = post(servers, {**TABLETOP, "scene": "nowhere"}, **mine)  # the very same answer
    assert r.json()["detail"].replace("demo", "?") == absent.json()["detail"].replace(
        "nowhere", "?")
    anonymous = {k: v for k, v in TABLETOP.items() if k != "scene"}  # its only scene is used
    assert post(servers, anonymous, **mine).json()["scene"] == "tabletop"
    r = post(servers, anonymous, **{"x-api-key": ALL_KEY})
    assert r.status_code == 422 and r.json()["code"] == "scene_required"


def test_health_metrics_docs_and_demo_stay_open(servers: Live) -> None:
    for path in ("/health/live", "/health/ready", "/metrics", "/openapi.json", "/docs",
                 "/demo", "/demo/sample.jpg"):
        assert httpx.get(f"{servers.rest}{path}", timeout=10).status_code == 200, path
    doc = httpx.get(f"{servers.rest}/openapi.json", timeout=10).json()
    assert set(doc["components"]["securitySchemes"]) == {"bearer", "apiKey"}
    assert doc["paths"]["/v1/localize"]["post"]["security"]
    assert "401" in doc["paths"]["/v1/localize"]["post"]["responses"]


def test_grpc_requires_a_known_key(servers: Live) -> None:
    from google.protobuf.json_format import ParseDict

    message = ParseDict(TABLETOP, pb.LocalizeRequest())
    with grpc.insecure_channel(servers.grpc) as channel:
        stub = pb_grpc.RelocalizerStub(channel)
        for metadata in ((), (("authorization", "Bearer nope"),), (("x-api-key", "nope"),)):
            with pytest.raises(grpc.RpcError) as exc:
                stub.Localize(message, metadata=metadata)
            assert exc.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert ("problem-code", "unauthorized") in tuple(exc.value.trailing_metadata())
            with pytest.raises(grpc.RpcError) as exc:
                list(stub.LocalizeStream(iter([message]), metadata=metadata))
            assert exc.value.code() == grpc.StatusCode.UNAUTHENTICATED
        ok = stub.Localize(message, metadata=(("authorization", f"Bearer {ALL_KEY}"),))
        assert ok.status == "localized"
        mine = (("x-api-key", TABLE_KEY),)
        assert [s.name for s in stub.ListScenes(pb.ListScenesRequest(), metadata=mine).scenes] \
            == ["tabletop"]
        with pytest.raises(grpc.RpcError) as exc:
            stub.GetScene(pb.GetSceneRequest(name="demo"), metadata=mine)
        assert exc.value.code() == grpc.StatusCode.NOT_FOUND
        replies = list(stub.LocalizeStream(iter([message, ParseDict(
            {**TABLETOP, "scene": "demo"}, pb.LocalizeRequest())]), metadata=mine))
        assert replies[0].response.status == "localized"
        assert replies[1].problem.code == "unknown_scene"


def test_no_key_or_hash_reaches_a_log_line(servers: Live, keys_file: Path,
                                           caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG):
        _say_who_may_call("0.0.0.0", Keys.load(keys_file))
        for key in (ALL_KEY, TABLE_KEY, "wrong-key"):
            post(servers, TABLETOP, authorization=f"Bearer {key}")
            with grpc.insecure_channel(servers.grpc) as channel:
                try:
                    pb_grpc.RelocalizerStub(channel).ListScenes(
                        pb.ListScenesRequest(), metadata=(("x-api-key", key),))
                except grpc.RpcError:
                    pass
        try:
            Keys.load(keys_file.with_name("missing.txt"))
        except OSError:
            pass
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "ops" in text and "table-app" in text  # the names are what the log shows
    for secret in (ALL_KEY, TABLE_KEY, "wrong-key", ALL_LINE.split(":")[1],
                   TABLE_LINE.split(":")[1]):
        assert secret not in text
    assert not HEX.search(text)


def test_an_open_service_beyond_loopback_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        _say_who_may_call("127.0.0.1", Keys.load(None))
        assert not caplog.records
        _say_who_may_call("0.0.0.0", Keys.load(None))
    assert any("no API keys" in r.getMessage() for r in caplog.records)

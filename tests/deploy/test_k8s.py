"""The Kubernetes manifests: valid for the API server (kubernetes-validate, strict, offline)
and in agreement with the server they run (ports, probe paths, settings, keys, limits)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from service.api.rest.app import create_app
from service.api.serve import build_localizer
from service.api.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "deploy" / "k8s"
MANIFESTS = ["deployment.yaml", "service.yaml", "hpa.yaml", "pdb.yaml"]


def load(name: str) -> dict[str, Any]:
    return dict(yaml.safe_load((K8S / name).read_text()))


@pytest.mark.parametrize("name", MANIFESTS)
def test_every_manifest_validates_strictly(name: str) -> None:
    kubernetes_validate.validate(load(name), "1.37.0", strict=True)


def test_the_kustomization_lists_every_manifest() -> None:
    assert sorted(load("kustomization.yaml")["resources"]) == sorted(MANIFESTS)


def container() -> dict[str, Any]:
    spec = load("deployment.yaml")["spec"]["template"]["spec"]
    return dict(spec["containers"][0])


def test_ports_probes_and_settings_match_the_server() -> None:
    c = container()
    env = {e["name"]: e["value"] for e in c["env"]}
    settings = Settings(**{k[len("RELOC_"):].lower(): v for k, v in env.items()
                           if k.startswith("RELOC_")})  # every RELOC_ name is a setting
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": settings.port, "grpc": settings.grpc_port}
    service = load("service.yaml")["spec"]["ports"]
    assert {p["name"]: p["targetPort"] for p in service} == {"http": "http", "grpc": "grpc"}
    app = create_app(settings, build_localizer(Settings(warm_up=False)))
    routes = {getattr(r, "path", None) for r in app.routes}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["httpGet"]["path"] in routes and c[probe]["httpGet"]["port"] == "http"
    assert c["livenessProbe"]["httpGet"]["path"] == "/health/live"
    assert c["readinessProbe"]["httpGet"]["path"] == "/health/ready"
    cpus = c["resources"]["requests"]["cpu"]
    assert cpus == c["resources"]["limits"]["cpu"] == str(settings.onnx_threads) == str(
        settings.max_concurrency)


def test_keys_non_root_read_only_and_the_grace_period() -> None:
    pod = load("deployment.yaml")["spec"]["template"]["spec"]
    c = container()
    keys_arg = c["args"][c["args"].index("--api-keys") + 1]
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    assert keys_arg.startswith(mounts["api-keys"] + "/")
    secret = next(v for v in pod["volumes"] if v["name"] == "api-keys")["secret"]
    assert secret["items"][0]["path"] == Path(keys_arg).name
    assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] > 0
    assert c["securityContext"]["readOnlyRootFilesystem"]
    env = {e["name"]: e["value"] for e in c["env"]}
    assert env["NUMBA_CACHE_DIR"].startswith(mounts["numba-cache"])  # writable paths
    assert env["TMPDIR"] == mounts["tmp"]
    pre_stop = int(c["lifecycle"]["preStop"]["exec"]["command"][1])
    grpc_drain = 5  # service/api/serve.py: stop_server's grace
    assert pod["terminationGracePeriodSeconds"] > pre_stop + grpc_drain + 10

"""The import contract: geometry <- pose <- pipeline <- api; the server never imports tooling.

Walks every module of ``service/``, ``tooling/`` and ``training/`` with ``ast`` and checks
what it imports; and starts ``reloc serve`` to read what its process actually imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "service"

#: For each part of service/, the parts (and outside packages) it must never import.
FORBIDDEN = {
    "geometry": {"service.pose", "service.pipeline", "service.api", "service.inference",
                 "service.scene", "tooling.mapping", "service.cli", "onnxruntime", "cv2",
                 "fastapi", "grpc", "torch", "training"},
    "pose": {"service.pipeline", "service.api", "service.inference", "service.cli", "torch",
             "training"},
    "inference": {"service.pose", "service.pipeline", "service.api", "torch", "training"},
    "scene": {"service.pose", "service.pipeline", "service.api", "torch", "training"},
    "pipeline": {"service.api", "service.cli", "fastapi", "grpc", "torch", "training"},
    "api": {"torch", "training"},
}
#: Nothing of the runtime package imports the offline toolchains (mapping, capture,
#: synthesis, training): they sit beside it, and the serving image does not have them.
OFFLINE = ("tooling", "training", "torch")


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def violations() -> list[str]:
    found = []
    for part, forbidden in FORBIDDEN.items():
        for path in sorted((ROOT / part).rglob("*.py")):
            if "_generated" in path.parts:
                continue
            for name in imported_modules(path):
                if any(name == f or name.startswith(f + ".") for f in forbidden):
                    found.append(f"{path.relative_to(ROOT.parent)} imports {name}")
    return found


def test_layering_is_respected() -> None:
    assert violations() == []


def test_the_runtime_package_imports_no_toolchain() -> None:
    bad = [f"{p.relative_to(ROOT.parent)} imports {n}" for p in sorted(ROOT.rglob("*.py"))
           if "_generated" not in p.parts for n in imported_modules(p)
           if n.split(".")[0] in OFFLINE]
    assert bad == []


def test_the_toolchain_never_imports_the_api() -> None:
    """tooling/ may use the runtime's core (geometry, scene, inference, pipeline), never the
    transports or the composition root."""
    bad = [f"{p.relative_to(ROOT.parent)} imports {n}"
           for p in sorted((ROOT.parent / "tooling").rglob("*.py"))
           for n in imported_modules(p) if n.startswith(("service.api", "service.cli"))]
    assert bad == []


#: Runs ``reloc serve`` in its main thread; a second thread waits until it is ready, then
#: prints every module the process has imported and ends it.
SERVE_AND_LIST = """
import json, os, sys, threading, time, urllib.request
port, grpc_port = sys.argv[1], sys.argv[2]

def report():
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/health/ready", timeout=2)
            break
        except Exception:
            time.sleep(0.2)
    sys.stdout.write(json.dumps(sorted(sys.modules)) + "\\n")
    sys.stdout.flush()
    os._exit(0)

threading.Thread(target=report, daemon=True).start()
from service.cli import main
main(["serve", "--port", port, "--grpc-port", grpc_port])
"""


@pytest.mark.slow
def test_the_server_process_imports_no_toolchain_module() -> None:
    """What ``reloc serve`` has imported once it is ready: nothing of tooling, training, torch."""
    import json
    import subprocess
    import sys

    from tests.fixtures.server import free_port

    out = subprocess.run([sys.executable, "-c", SERVE_AND_LIST, str(free_port()),
                          str(free_port())], cwd=ROOT.parent, capture_output=True, text=True,
                         timeout=900, check=True).stdout
    modules = json.loads(out.strip().splitlines()[-1])
    assert "service.api.rest.app" in modules and "service.api.grpc.server" in modules
    assert [m for m in modules if m.split(".")[0] in OFFLINE] == []


def test_the_check_would_catch_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("from service.pose import ransac\nimport torch\n")
    assert imported_modules(bad) == {"service.pose", "torch"}


def test_training_never_imports_the_api() -> None:
    # The developers' guide: training may use geometry (and, by extension, the offline
    # toolchain: formats, mapping, synthetic data, inference and the pipeline its evaluation
    # runs), never the api or the composition root that wires it.
    forbidden = ("service.api", "service.cli", "service.client")
    bad = []
    for path in sorted((ROOT.parent / "training").rglob("*.py")):
        for name in imported_modules(path):
            if name.startswith(forbidden):
                bad.append(f"{path.relative_to(ROOT.parent)} imports {name}")
    assert bad == []


def test_no_module_of_service_imports_torch() -> None:
    offenders = [str(p) for p in ROOT.rglob("*.py") if any(
        n == "torch" or n.startswith("torch.") for n in imported_modules(p))]
    assert offenders == []

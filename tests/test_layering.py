"""The import contract: geometry <- pose <- pipeline <- api; the server never imports training.

Walks every module of ``service/`` with ``ast`` and checks what it imports.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "service"

#: For each part of service/, the parts (and outside packages) it must never import.
FORBIDDEN = {
    "geometry": {"service.pose", "service.pipeline", "service.api", "service.inference",
                 "service.scene", "service.mapping", "service.cli", "onnxruntime", "cv2",
                 "fastapi", "grpc", "torch", "training"},
    "pose": {"service.pipeline", "service.api", "service.inference", "service.cli", "torch",
             "training"},
    "inference": {"service.pose", "service.pipeline", "service.api", "torch", "training"},
    "scene": {"service.pose", "service.pipeline", "service.api", "torch", "training"},
    "pipeline": {"service.api", "service.cli", "fastapi", "grpc", "torch", "training"},
    "mapping": {"service.api", "torch", "training"},
    "api": {"torch", "training"},
}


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

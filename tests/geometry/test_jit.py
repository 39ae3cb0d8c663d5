"""The kernel decorator: compiled, and still usable where numba cannot cache."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numba
import numpy as np
import pytest

from service.geometry import jit


def _twice(x: np.ndarray) -> np.ndarray:
    return 2 * x


def test_kernels_are_compiled_with_a_cache() -> None:
    compiled = jit.kernel(_twice)
    assert isinstance(compiled, numba.core.registry.CPUDispatcher)
    assert getattr(compiled, "_cache").cache_path  # noqa: B009  (numba's private cache)
    np.testing.assert_array_equal(compiled(np.arange(3.0)), [0.0, 2.0, 4.0])


def test_without_a_writable_cache_location_kernels_compile_uncached(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def no_locator(py_func: Any) -> Any:
        raise RuntimeError("cannot cache function '_twice': no locator available")

    monkeypatch.setattr(jit, "_KernelCache", no_locator)  # as numba raises without one
    compiled = jit.kernel(_twice)
    assert isinstance(getattr(compiled, "_cache"), numba.core.caching.NullCache)  # noqa: B009
    np.testing.assert_array_equal(compiled(np.arange(3.0)), [0.0, 2.0, 4.0])


def test_the_sources_digest_covers_every_kernel_module(tmp_path: Path) -> None:
    """A change to any module of the kernel packages, nested or not, changes the digest;
    one elsewhere does not."""
    for name in ("geometry/small.py", "pose/solvers/p1e.py", "api/app.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x = 1\n")
    before = jit.sources_digest(tmp_path)
    for name in ("geometry/small.py", "pose/solvers/p1e.py"):
        (tmp_path / name).write_text("x = 2\n")
        assert jit.sources_digest(tmp_path) != before
        (tmp_path / name).write_text("x = 1\n")
    (tmp_path / "api/app.py").write_text("x = 2\n")
    assert jit.sources_digest(tmp_path) == before


P1E_RUN = """
import numpy as np
from service.pose.solvers.p1e import p1e_arrays
E, ok = p1e_arrays(np.eye(3), np.array([[0.0, 0.0, 4.0]]), np.eye(3)[None],
                   np.array([[0.1, 0.2, 0.3]]), np.array([[320.0, 240.0, 15.0, 5.0, 0.0]]),
                   np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]))
print(repr(E[0].tolist()))
"""


@pytest.mark.slow
def test_a_kernel_runs_the_new_code_of_a_helper_changed_in_another_module(
        tmp_path: Path) -> None:
    """P1E's kernel inlines ``small.inverse3``; numba keys the kernel's cache by
    ``p1e.py`` alone, so after ``inverse3`` changed the cached P1E ran the old one. A copy
    of the package: P1E run and cached, ``inverse3`` made to return twice the inverse, P1E
    run again in a fresh process: its answer changes."""
    root = Path(__file__).resolve().parents[2]
    shutil.copytree(root / "service", tmp_path / "service",
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "nc")}
    env.pop("NUMBA_DISABLE_JIT", None)

    def run() -> str:
        done = subprocess.run([sys.executable, "-c", P1E_RUN], env=env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=300, check=True)
        return done.stdout.strip()

    first = run()
    assert run() == first  # loaded from the cache: the same machine code
    small = tmp_path / "service" / "geometry" / "small.py"
    source = small.read_text()
    head = source.index("def inverse3(")
    end = source.index("\n    return ", head)
    line_end = source.index("\n", end + 1)
    returned = source[end + len("\n    return "):line_end]
    small.write_text(source[:end] + "\n    return 2.0 * (" + returned + ")" +
                     source[line_end:])
    assert run() != first

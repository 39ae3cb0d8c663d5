"""Compiled kernels: the one place that configures numba.

The pose stage scores hundreds of hypotheses per frame on a handful of tiny matrices, which
numpy's per-call overhead (~1 µs an operation) makes slow however well it is vectorized. The
hot loops (quartic roots, ellipse IoU, P3P, scoring, Levenberg–Marquardt) are therefore plain
scalar Python compiled by numba: each works on one item and a batch wrapper loops over the
batch inside compiled code.

Every kernel is compiled with:

* ``cache=True``: machine code is written next to the module (or under ``NUMBA_CACHE_DIR``,
  which the serving image sets to a writable directory), so only the first process compiles
  (where no location is writable, every process compiles on its first call instead). numba
  stamps a kernel's cache with its own file only, yet a kernel carries the code of every
  kernel it calls or inlines from other modules, and the module constants it reads
  (numba#1833): a working tree whose ``small.py`` changed kept running its callers' old
  machine code. Each kernel's cache entries are therefore also keyed by a digest of every
  module of the kernel packages (:data:`KERNEL_PACKAGES`, :func:`sources_digest`): any
  change there compiles every kernel again, once;
* ``nogil=True``: the server's worker threads run kernels concurrently;
* ``error_model="numpy"``: division by zero gives inf/NaN as in numpy instead of raising.

The kernels stay importable and correct as plain Python (``NUMBA_DISABLE_JIT=1``), only slow.
Compilation happens on first call (a few seconds per module without a cache): the service
warms up by running a pose estimate before it reports ready
(:func:`service.pose.estimate.warm_up`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba
from numba.core.caching import FunctionCache

F = TypeVar("F", bound=Callable[..., Any])

#: The packages (under ``service``) whose modules hold kernels or what kernels read.
KERNEL_PACKAGES = ("geometry", "pose")


def sources_digest(root: Path, packages: tuple[str, ...] = KERNEL_PACKAGES) -> str:
    """SHA-256 (hex) of every ``.py`` file under ``root / package``, paths and contents."""
    digest = hashlib.sha256()
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


_SOURCES = sources_digest(Path(__file__).resolve().parents[1])


class _KernelCache(FunctionCache):
    """numba's cache of one kernel, its entries keyed by the kernel packages' sources too."""

    def __init__(self, py_func: Callable[..., Any]) -> None:
        super().__init__(py_func)  # type: ignore[no-untyped-call]

    def _index_key(self, sig: Any, codegen: Any) -> tuple[Any, ...]:
        key = super()._index_key(sig, codegen)  # type: ignore[no-untyped-call]
        return (*key, _SOURCES)


def _compile(fn: F, **options: Any) -> F:
    compiled = numba.njit(nogil=True, error_model="numpy", **options)(fn)
    if not hasattr(compiled, "py_func"):  # NUMBA_DISABLE_JIT: the plain function
        return cast(F, compiled)
    try:
        cache = _KernelCache(compiled.py_func)
    except RuntimeError:  # no writable cache location (read-only file system): no cache,
        return cast(F, compiled)  # every process compiles
    compiled._cache = cache  # what numba's ``enable_caching`` (``cache=True``) sets
    return cast(F, compiled)


def kernel(fn: F) -> F:
    """Compile ``fn`` with the project's numba settings (see the module docstring)."""
    return _compile(fn)


def inline_kernel(fn: F) -> F:
    """:func:`kernel` for small helpers, inlined into every compiled caller.

    A call between compiled functions that passes arrays costs ~10–20 ns (argument structs,
    reference counts), more than a 3×3 product: helpers called in inner loops are inlined.
    """
    return _compile(fn, inline="always")

"""Compiled kernels: the one place that configures numba.

The pose stage scores hundreds of hypotheses per frame on a handful of tiny matrices, which
numpy's per-call overhead (~1 µs an operation) makes slow however well it is vectorized. The
hot loops (quartic roots, ellipse IoU, P3P, scoring, Levenberg–Marquardt) are therefore plain
scalar Python compiled by numba: each works on one item and a batch wrapper loops over the
batch inside compiled code.

Every kernel is compiled with:

* ``cache=True``: machine code is written next to the module (or under ``NUMBA_CACHE_DIR``,
  which the serving image sets to a writable directory), so only the first process compiles
  (where no location is writable, every process compiles on its first call instead);
* ``nogil=True``: the server's worker threads run kernels concurrently;
* ``error_model="numpy"``: division by zero gives inf/NaN as in numpy instead of raising.

The kernels stay importable and correct as plain Python (``NUMBA_DISABLE_JIT=1``), only slow.
Compilation happens on first call (a few seconds per module without a cache): the service
warms up by running a pose estimate before it reports ready
(:func:`service.pose.estimate.warm_up`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])


def _compile(fn: F, **options: Any) -> F:
    try:
        return cast(F, numba.njit(cache=True, nogil=True, error_model="numpy", **options)(fn))
    except RuntimeError:  # no writable cache location (read-only file system): no cache,
        return cast(F, numba.njit(nogil=True, error_model="numpy", **options)(fn))  # recompile


def kernel(fn: F) -> F:
    """Compile ``fn`` with the project's numba settings (see the module docstring)."""
    return _compile(fn)


def inline_kernel(fn: F) -> F:
    """:func:`kernel` for small helpers, inlined into every compiled caller.

    A call between compiled functions that passes arrays costs ~10–20 ns (argument structs,
    reference counts), more than a 3×3 product: helpers called in inner loops are inlined.
    """
    return _compile(fn, inline="always")

"""The kernel decorator: compiled, and still usable where numba cannot cache."""

from __future__ import annotations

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
    real = numba.njit

    def no_locator(*args: Any, **kwargs: Any) -> Any:
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function '_twice': no locator available")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", no_locator)  # the module jit calls through
    compiled = jit.kernel(_twice)
    np.testing.assert_array_equal(compiled(np.arange(3.0)), [0.0, 2.0, 4.0])

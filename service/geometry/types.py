"""Array type aliases and the cheap shape check shared by the geometry modules."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def as_float_array(
    value: Any, trailing_shape: tuple[int, ...], name: str, *, allow_nan: bool = False
) -> FloatArray:
    """Return ``value`` as a float64 array whose last dimensions equal ``trailing_shape``.

    Leading (batch) dimensions are allowed. Raises ``ValueError`` naming ``name`` when the
    shape does not fit or a value is infinite (or NaN, unless ``allow_nan``).

    >>> as_float_array([1, 2], (2,), "center").dtype
    dtype('float64')
    """
    arr = np.asarray(value, dtype=np.float64)
    n = len(trailing_shape)
    if arr.ndim < n or (n and arr.shape[arr.ndim - n :] != trailing_shape):
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, trailing_shape))}), "
                         f"got {arr.shape}")
    bad = np.isinf(arr) if allow_nan else ~np.isfinite(arr)
    if np.any(bad):
        raise ValueError(f"{name}: values must be finite")
    return arr

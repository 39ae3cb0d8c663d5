"""Rigid alignment of congruent point triplets, batched (the triad method)."""

from __future__ import annotations

import numpy as np

from service.geometry.types import FloatArray


def _triad(x: FloatArray) -> FloatArray:
    """Orthonormal frames (..., 3, 3) (columns) built from the first three points (..., 3, 3)."""
    e1 = x[..., 1, :] - x[..., 0, :]
    with np.errstate(divide="ignore", invalid="ignore"):  # collinear triplets give NaN frames
        e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
        n = np.cross(e1, x[..., 2, :] - x[..., 0, :])
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(n, e1), n], -1)


def rigid_from_triplets(x_in_a: FloatArray, x_in_b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rigid transforms ``b_from_a`` mapping exact point triplets (..., 3, 3) onto each other.

    The triad method: the same orthonormal frame is built on both triplets (first edge,
    plane normal), ``R = F_b F_aᵀ`` and ``t = x_b0 - R x_a0``. Exact when the triplets are
    congruent (as P3P's are); about 20× cheaper than batched SVDs. Triplets must not be
    collinear.
    """
    R = _triad(x_in_b) @ np.swapaxes(_triad(x_in_a), -1, -2)
    t = x_in_b[..., 0, :] - (R @ x_in_a[..., 0, :, None])[..., 0]
    return np.asarray(R), np.asarray(t)

"""Rigid alignment of point triplets/sets, batched (Kabsch / Horn with SVD)."""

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


def rigid_from_points(x_in_a: FloatArray, x_in_b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Least-squares rigid transforms ``b_from_a`` with ``x_b ≈ R x_a + t``.

    Args:
        x_in_a: (..., N, 3) points in frame a, N >= 3 and not collinear.
        x_in_b: (..., N, 3) the same points in frame b.

    Returns:
        R (..., 3, 3) proper rotations and t (..., 3). Minimizes ``Σ‖R x_a + t - x_b‖²``
        (Kabsch 1976): with centred sets, ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ`` where
        ``U Σ Vᵀ = Σ x_a x_bᵀ``.
    """
    ca, cb = x_in_a.mean(-2), x_in_b.mean(-2)
    H = np.swapaxes(x_in_a - ca[..., None, :], -1, -2) @ (x_in_b - cb[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros((*d.shape, 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)
    t = cb - np.einsum("...ij,...j->...i", R, ca)
    return np.asarray(R), np.asarray(t)

"""Rigid alignment of point triplets/sets, batched (Kabsch / Horn with SVD)."""

from __future__ import annotations

import numpy as np

from service.geometry.types import FloatArray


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

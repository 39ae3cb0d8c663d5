"""P1E: camera position from one ellipse–ellipsoid pair and a known orientation (batched).

Gaudillière, Simon, Berger, "Camera Relocalization with Ellipsoidal Abstraction of Objects",
ISMAR 2019; the closed form as derived in ``algorithms.md`` §3.1.

In camera axes centred at the camera, the ellipsoid has shape ``A = R_wcᵀ A_w R_wc``
(``A_w = S₃⁻¹``, known from the orientation) and unknown centre ``δ = R_wcᵀ (c_w - E)``. Its
tangent cone from the camera is ``M(δ) = A δ δᵀ A - (δᵀ A δ - 1) A``; the detected ellipse
``C`` (primal, px) back-projects to the cone ``B = Kᵀ C K``. The pose is consistent iff
``M(δ) = s B``, which implies:

* ``A δ = σ₁ B δ``: δ is a generalized eigenvector of the pencil ``(A, B)``;
* the two other generalized eigenvalues are equal (``σ₂``) and of the sign opposite to σ₁;
* ``δ δᵀ = A⁻¹ - B⁻¹ / σ₂``, hence ``‖δ‖² = tr(A⁻¹) - tr(B⁻¹) / σ₂`` (invariant to B's scale).

So δ is the eigenvector of the odd-signed eigenvalue scaled to that norm, with the sign that
puts the ellipsoid in front (``δ_z > 0``), and the camera centre is ``E = c_w - R_wc δ``. One
solution per pair. With noise the two "equal" eigenvalues differ; their mean is used.

Preconditions: the camera is outside the ellipsoid and the ellipse is a real ellipse.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.types import BoolArray, FloatArray


def p1e(R_world_from_cam: FloatArray, ellipsoids: Ellipsoid, ellipses: Ellipse,
        K: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Camera centres from N pairs (ellipsoid i ↔ ellipse i) and orientations.

    Args:
        R_world_from_cam: (3, 3) or (N, 3, 3) camera orientation(s) ``R_wc``.
        ellipsoids: (N,) world ellipsoids.
        ellipses: (N,) detected image ellipses (px, undistorted).
        K: (3, 3) intrinsics.

    Returns:
        camera centres (N, 3) in the world, and a mask (N,) of the pairs that gave one.
    """
    R_wc = np.broadcast_to(R_world_from_cam, (len(ellipsoids), 3, 3))
    R_cw = np.swapaxes(R_wc, -1, -2)
    # A^(-1/2) in camera axes: R_cw R_e diag(axes) R_eᵀ R_wc (closed form, no factorization).
    Re = R_cw @ ellipsoids.R
    half_inv = (Re * ellipsoids.axes[:, None, :]) @ np.swapaxes(Re, -1, -2)
    A_inv = half_inv @ half_inv
    B = K.T @ ellipses.as_conic() @ K
    mu, w = np.linalg.eigh(half_inv @ B @ half_inv)  # μ = 1/σ, same signs
    positive = mu > 0
    n_pos = positive.sum(-1)
    odd = np.where((n_pos == 1)[:, None], positive, ~positive)  # the eigenvalue alone in its sign
    valid = (n_pos == 1) | (n_pos == 2)
    idx1 = np.argmax(odd, -1)
    sigma = 1.0 / np.where(mu == 0, np.nan, mu)
    sigma2 = (np.sum(sigma, -1) - np.take_along_axis(sigma, idx1[:, None], -1)[:, 0]) / 2
    B_inv = np.linalg.inv(B)
    norm2 = np.trace(A_inv, axis1=-2, axis2=-1) - np.trace(B_inv, axis1=-2, axis2=-1) / sigma2
    valid &= np.isfinite(norm2) & (norm2 > 0)
    v = np.einsum("nij,nj->ni", half_inv, np.take_along_axis(w, idx1[:, None, None], -1)[..., 0])
    delta = v / np.linalg.norm(v, axis=-1, keepdims=True) * np.sqrt(np.abs(norm2))[:, None]
    delta *= np.where(delta[:, 2] < 0, -1.0, 1.0)[:, None]
    centers = ellipsoids.center - np.einsum("nij,nj->ni", R_wc, delta)
    return np.where(valid[:, None], centers, np.nan), valid

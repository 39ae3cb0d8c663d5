"""P1E: camera position from one ellipse–ellipsoid pair and a known orientation (batched).

Gaudillière, Simon, Berger, "Camera Relocalization with Ellipsoidal Abstraction of Objects",
ISMAR 2019; the closed form as derived in ``docs/algorithms.md`` §3.1.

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
Compiled, one pair per kernel call (the 3×3 eigen-decomposition by Jacobi rotations).
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.jit import inline_kernel, kernel
from service.geometry.small import eigh3, inverse3, matmul3_into, matvec3
from service.geometry.types import BoolArray, FloatArray


@inline_kernel
def _half_inverse(R_wc: FloatArray, R_e: FloatArray, axes: FloatArray, Re: FloatArray,
                  half_inv: FloatArray) -> None:
    """``A^(-1/2)`` in camera axes, written to ``half_inv`` (3, 3).

    ``A^(-1/2) = Re diag(axes) Reᵀ`` with ``Re = R_cw R_e``, written to ``Re`` (3, 3).
    """
    matmul3_into(R_wc.T, R_e, Re)
    for i in range(3):
        for j in range(3):
            half_inv[i, j] = (Re[i, 0] * axes[0] * Re[j, 0] + Re[i, 1] * axes[1] * Re[j, 1]
                              + Re[i, 2] * axes[2] * Re[j, 2])


@inline_kernel
def _odd_one(mu: FloatArray) -> int:
    """Index of the eigenvalue alone in its sign among three non-zero ones, or -1."""
    n_pos = np.sum(mu > 0)
    if (n_pos != 1 and n_pos != 2) or np.any(mu == 0):
        return -1
    for k in range(3):
        if (mu[k] > 0) == (n_pos == 1):
            return k
    return -1


@inline_kernel
def _conic(params: FloatArray, C: FloatArray) -> None:
    """The primal conic of ``[cx, cy, a, b, angle]``, written to ``C`` (3, 3).

    ``C = [[D, -D c], [-cᵀ D, cᵀ D c - 1]]``.
    """
    c, s = np.cos(params[4]), np.sin(params[4])
    ia, ib = 1 / params[2] ** 2, 1 / params[3] ** 2
    d11, d12, d22 = c * c * ia + s * s * ib, c * s * (ia - ib), s * s * ia + c * c * ib
    cx, cy = params[0], params[1]
    g1, g2 = d11 * cx + d12 * cy, d12 * cx + d22 * cy
    C[0, 0], C[0, 1], C[1, 1] = d11, d12, d22
    C[1, 0] = d12
    C[0, 2], C[1, 2] = C[2, 0], C[2, 1] = -g1, -g2
    C[2, 2] = cx * g1 + cy * g2 - 1


@kernel
def p1e_one(R_wc: FloatArray, center: FloatArray, R_e: FloatArray, axes: FloatArray,
             params: FloatArray, K: FloatArray, out: FloatArray) -> bool:
    """Camera centre (3,) of one pair into out; returns whether the pair gave one."""
    W = np.empty((4, 3, 3))  # scratch: Re, A^(-1/2), the conic, products
    half_inv, B, T = W[1], W[2], W[3]
    _half_inverse(R_wc, R_e, axes, W[0], half_inv)
    _conic(params, W[0])
    matmul3_into(K.T, W[0], T)
    matmul3_into(T, K, B)
    matmul3_into(half_inv, B, T)
    matmul3_into(T, half_inv, W[0])
    mu, w = eigh3(W[0])  # μ = 1/σ, same signs
    odd = _odd_one(mu)
    if odd < 0:
        return False
    sigma2 = (np.sum(1.0 / mu) - 1.0 / mu[odd]) / 2
    matmul3_into(half_inv, half_inv, T)
    norm2 = np.trace(T) - np.trace(inverse3(B)) / sigma2
    if not (np.isfinite(norm2) and norm2 > 0):
        return False
    v0, v1, v2 = matvec3(half_inv, (w[0, odd], w[1, odd], w[2, odd]))
    n, depth = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2), np.sqrt(norm2)
    d0, d1, d2 = v0 / n * depth, v1 / n * depth, v2 / n * depth
    if d2 < 0:
        d0, d1, d2 = -d0, -d1, -d2
    for i in range(3):
        out[i] = center[i] - (R_wc[i, 0] * d0 + R_wc[i, 1] * d1 + R_wc[i, 2] * d2)
    return True


@kernel
def _p1e_batch(R_wc: FloatArray, centers: FloatArray, R_e: FloatArray, axes: FloatArray,
               params: FloatArray, K: FloatArray) -> tuple[FloatArray, BoolArray]:
    N = centers.shape[0]
    out = np.full((N, 3), np.nan)
    valid = np.zeros(N, np.bool_)
    for k in range(N):
        valid[k] = p1e_one(R_wc[k], centers[k], R_e[k], axes[k], params[k], K, out[k])
        if not valid[k]:
            out[k] = np.nan
    return out, valid


def p1e_arrays(R_world_from_cam: FloatArray, centers: FloatArray, R_e: FloatArray,
               axes: FloatArray, params: FloatArray, K: FloatArray
               ) -> tuple[FloatArray, BoolArray]:
    """:func:`p1e` on plain arrays.

    The N ellipsoids come as centres (N, 3), rotations (N, 3, 3) and semi-axes (N, 3), the
    ellipses as params (N, 5) ``[cx, cy, a, b, angle]``.
    """
    N = len(centers)
    c = np.ascontiguousarray
    # A copy: a broadcast view is read-only, and for N = 1 contiguous too, which would
    # compile the kernel again for read-only arrays.
    R_wc = np.array(np.broadcast_to(R_world_from_cam, (N, 3, 3)), dtype=float, order="C")
    return _p1e_batch(R_wc,
                      c(centers, dtype=float), c(R_e, dtype=float), c(axes, dtype=float),
                      c(params, dtype=float).reshape(N, 5), c(K, dtype=float))


def p1e(R_world_from_cam: FloatArray, ellipsoids: Ellipsoid, ellipses: Ellipse,
        K: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Camera centres from N pairs (ellipsoid i ↔ ellipse i) and orientations.

    Args:
        R_world_from_cam: (3, 3) or (N, 3, 3) camera orientation(s) ``R_wc``.
        ellipsoids: (N,) world ellipsoids.
        ellipses: (N,) detected image ellipses (px, undistorted).
        K: (3, 3) intrinsics.

    Returns:
        camera centres (N, 3) in the world (NaN where none), and a mask (N,) of the pairs
        that gave one.
    """
    return p1e_arrays(R_world_from_cam, ellipsoids.center, ellipsoids.R, ellipsoids.axes,
                      ellipses.as_params(), K)

"""P3P on ellipse centres: camera pose from three point–bearing pairs, batched (Grunert 1841).

The authors' released code takes the centres of the detected ellipses as images of the
ellipsoid centres and runs P3P on every triplet (``algorithms.md`` §5). Under perspective the
ellipse centre is not the image of the ellipsoid centre (a few px for close objects), so this
pose is biased; the refinement removes the bias.

Equations (Grunert's solution as reviewed by Haralick et al., IJCV 1994). With world points
``X₁, X₂, X₃``, unit bearings ``j₁, j₂, j₃`` in the camera frame, side lengths
``a = |X₂X₃|, b = |X₁X₃|, c = |X₁X₂|``, cosines ``cos α = j₂·j₃, cos β = j₁·j₃, cos γ = j₁·j₂``
and depths along the rays ``s₂ = u s₁, s₃ = v s₁``, the law of cosines gives a quartic
``A₄v⁴ + A₃v³ + A₂v² + A₁v + A₀ = 0`` (coefficients in :func:`_grunert_quartic`), then
``u = ((K₁ - 1) v² - 2 K₁ cos β v + 1 + K₁) / (2 (cos γ - v cos α))`` with
``K₁ = (a² - c²)/b²`` and ``s₁² = b² / (1 + v² - 2 v cos β)``. Each positive real root gives the
camera-frame points ``s_i j_i`` and the pose by rigid alignment.

Preconditions: the three world points are not collinear; the bearings are distinct. Up to four
solutions per triplet; invalid slots are flagged. Compiled: one triplet per kernel call
(:func:`p3p_one`), batched by :func:`p3p`.
"""

from __future__ import annotations

import numpy as np

from service.geometry.jit import kernel
from service.geometry.polynomial import quartic_real_roots
from service.geometry.types import BoolArray, FloatArray


@kernel
def _polish_depths(s: FloatArray, a2: float, b2: float, c2: float, ca: float, cb: float,
                   cg: float, steps: int = 3) -> None:
    """Newton steps in place on the three law-of-cosines equations for the depths s (3,).

    Grunert's elimination can lose digits near degenerate triplets (~1e-5 seen); the
    equations themselves are well conditioned there, so a few steps restore full precision.
    The Jacobian ``[[0, p, q], [r, 0, w], [x, y, 0]]`` is solved by Cramer's rule.
    """
    for _ in range(steps):
        s1, s2, s3 = s[0], s[1], s[2]
        f1 = s2 * s2 + s3 * s3 - 2 * s2 * s3 * ca - a2
        f2 = s1 * s1 + s3 * s3 - 2 * s1 * s3 * cb - b2
        f3 = s1 * s1 + s2 * s2 - 2 * s1 * s2 * cg - c2
        p, q = 2 * s2 - 2 * s3 * ca, 2 * s3 - 2 * s2 * ca
        r, w = 2 * s1 - 2 * s3 * cb, 2 * s3 - 2 * s1 * cb
        x, y = 2 * s1 - 2 * s2 * cg, 2 * s2 - 2 * s1 * cg
        det = p * w * x + q * r * y
        if not abs(det) > 1e-12:
            return
        s[0] -= (-w * y * f1 + q * y * f2 + p * w * f3) / det
        s[1] -= (w * x * f1 - q * x * f2 + q * r * f3) / det
        s[2] -= (r * y * f1 + p * x * f2 - p * r * f3) / det


@kernel
def _triad(x: FloatArray) -> FloatArray:
    """Orthonormal frame (3, 3) (columns: first edge, in-plane normal, plane normal) of x."""
    F = np.empty((3, 3))
    e1 = x[1] - x[0]
    e1 /= np.sqrt(e1 @ e1)
    n = np.cross(e1, x[2] - x[0])
    n /= np.sqrt(n @ n)
    F[:, 0], F[:, 1], F[:, 2] = e1, np.cross(n, e1), n
    return F


@kernel
def rigid_from_triplet(x_in_a: FloatArray, x_in_b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``b_from_a`` (R, t) mapping congruent, non-collinear point triplets (3, 3) (rows).

    The triad method: the same orthonormal frame is built on both triplets, ``R = F_b F_aᵀ``,
    ``t = x_b0 - R x_a0``; exact for congruent triplets (as P3P's are).
    """
    Fa, Fb = _triad(x_in_a), _triad(x_in_b)
    R = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                R[i, j] += Fb[i, k] * Fa[j, k]
    t = x_in_b[0] - R @ x_in_a[0]
    return R, t


@kernel
def p3p_one(bearings: FloatArray, X: FloatArray, R_out: FloatArray, t_out: FloatArray,
            valid: BoolArray) -> None:
    """All P3P solutions of one triplet, written into the output slots.

    Args:
        bearings: (3, 3) rays of the three image points (rows), any length.
        X: (3, 3) the three world points (rows).
        R_out: (4, 3, 3) rotations of ``cam_from_world``, one slot per root.
        t_out: (4, 3) their translations.
        valid: (4,) set where a slot holds a solution.
    """
    valid[:] = False
    j = np.empty((3, 3))
    for k in range(3):
        j[k] = bearings[k] / np.sqrt(bearings[k] @ bearings[k])
    a2 = np.sum((X[1] - X[2]) ** 2)
    b2 = np.sum((X[0] - X[2]) ** 2)
    c2 = np.sum((X[0] - X[1]) ** 2)
    ca, cb, cg = j[1] @ j[2], j[0] @ j[2], j[0] @ j[1]
    # Grunert's quartic in v = s3 / s1 (Haralick et al. 1994).
    k1, k2 = (a2 - c2) / b2, (a2 + c2) / b2
    coeffs = np.empty(5)
    coeffs[0] = (k1 - 1) ** 2 - 4 * c2 / b2 * ca**2
    coeffs[1] = 4 * (k1 * (1 - k1) * cb - (1 - k2) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
    coeffs[2] = 2 * (k1**2 - 1 + 2 * k1**2 * cb**2 + 2 * (b2 - c2) / b2 * ca**2
                     - 4 * k2 * ca * cb * cg + 2 * (b2 - a2) / b2 * cg**2)
    coeffs[3] = 4 * (-k1 * (1 + k1) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - k2) * ca * cg)
    coeffs[4] = (1 + k1) ** 2 - 4 * a2 / b2 * cg**2
    if not (np.all(np.isfinite(coeffs)) and abs(coeffs[0]) > 1e-12):
        return
    roots, n = quartic_real_roots(coeffs)
    scale = np.sqrt(max(a2, b2, c2))
    depths = np.empty(3)
    x_cam = np.empty((3, 3))
    for slot in range(n):
        v = roots[slot]
        u = ((k1 - 1) * v**2 - 2 * k1 * cb * v + 1 + k1) / (2 * (cg - v * ca))
        s1 = np.sqrt(b2 / (1 + v**2 - 2 * v * cb))
        if not (v > 0 and u > 0 and np.isfinite(u) and np.isfinite(s1)):
            continue
        depths[0], depths[1], depths[2] = s1, u * s1, v * s1
        _polish_depths(depths, a2, b2, c2, ca, cb, cg)
        for k in range(3):
            x_cam[k] = depths[k] * j[k]
        R, t = rigid_from_triplet(X, x_cam)
        # Alignment of exact depths reproduces the points; drop spurious roots that do not.
        fits = True  # (NaN-safe: collinear triplets give NaN frames)
        for k in range(3):
            d = R @ X[k] + t - x_cam[k]
            fits &= np.sqrt(d @ d) < 1e-6 * scale
        if fits:
            R_out[slot], t_out[slot], valid[slot] = R, t, True


@kernel
def _p3p_batch(bearings: FloatArray, X: FloatArray
               ) -> tuple[FloatArray, FloatArray, BoolArray]:
    T = bearings.shape[0]
    R = np.zeros((T, 4, 3, 3))
    t = np.zeros((T, 4, 3))
    valid = np.zeros((T, 4), np.bool_)
    for k in range(T):
        p3p_one(bearings[k], X[k], R[k], t[k], valid[k])
    return R, t, valid


def p3p(bearings: FloatArray, x_in_world: FloatArray
        ) -> tuple[FloatArray, FloatArray, BoolArray]:
    """All P3P solutions for T triplets.

    Args:
        bearings: (T, 3, 3) rays ``K⁻¹ [u, v, 1]`` of the three image points, any length.
        x_in_world: (T, 3, 3) the three world points (rows).

    Returns:
        R (T, 4, 3, 3) and t (T, 4, 3) of ``cam_from_world`` candidates, and valid (T, 4)
        (invalid slots hold zeros).
    """
    return _p3p_batch(np.ascontiguousarray(bearings, dtype=float),
                      np.ascontiguousarray(x_in_world, dtype=float))

"""P3P on ellipse centres: camera pose from three point–bearing pairs, batched (Grunert 1841).

The authors' released code takes the centres of the detected ellipses as images of the
ellipsoid centres and runs P3P on every triplet (``docs/algorithms.md`` §5). Under perspective the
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

from service.geometry.jit import inline_kernel, kernel
from service.geometry.polynomial import quartic_real_roots
from service.geometry.small import Vec3, cross3, dot3, normalized, sub3
from service.geometry.types import BoolArray, FloatArray


@inline_kernel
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


@inline_kernel
def _triad(x: FloatArray) -> tuple[Vec3, Vec3, Vec3]:
    """Orthonormal frame (columns: first edge, in-plane normal, plane normal) of points x (3, 3)."""
    e1 = normalized(sub3(x[1], x[0]))
    n = normalized(cross3(e1, sub3(x[2], x[0])))
    return e1, cross3(n, e1), n


@kernel
def rigid_from_triplet(x_in_a: FloatArray, x_in_b: FloatArray, R: FloatArray, t: FloatArray
                       ) -> None:
    """``b_from_a`` (R (3, 3), t (3,), written) mapping congruent point triplets (3, 3) (rows).

    The triad method: the same orthonormal frame is built on both triplets, ``R = F_b F_aᵀ``,
    ``t = x_b0 - R x_a0``; exact for congruent, non-collinear triplets (as P3P's are).
    """
    fa, fb = _triad(x_in_a), _triad(x_in_b)
    for i in range(3):
        for j in range(3):
            R[i, j] = fb[0][i] * fa[0][j] + fb[1][i] * fa[1][j] + fb[2][i] * fa[2][j]
    for i in range(3):
        t[i] = x_in_b[0, i] - (R[i, 0] * x_in_a[0, 0] + R[i, 1] * x_in_a[0, 1]
                               + R[i, 2] * x_in_a[0, 2])


@kernel
def p3p_one(bearings: FloatArray, X: FloatArray, R_out: FloatArray, t_out: FloatArray,
            valid: BoolArray, scratch: FloatArray) -> None:
    """All P3P solutions of one triplet, written into the output slots.

    Args:
        bearings: (3, 3) rays of the three image points (rows), any length.
        X: (3, 3) the three world points (rows).
        R_out: (4, 3, 3) rotations of ``cam_from_world``, one slot per root.
        t_out: (4, 3) their translations.
        valid: (4,) set where a slot holds a solution.
        scratch: (4, 3) work space (depths, camera-frame points).
    """
    valid[:] = False
    j0, j1, j2 = normalized(bearings[0]), normalized(bearings[1]), normalized(bearings[2])
    a2 = dot3(sub3(X[1], X[2]), sub3(X[1], X[2]))
    b2 = dot3(sub3(X[0], X[2]), sub3(X[0], X[2]))
    c2 = dot3(sub3(X[0], X[1]), sub3(X[0], X[1]))
    ca, cb, cg = dot3(j1, j2), dot3(j0, j2), dot3(j0, j1)
    # Grunert's quartic in v = s3 / s1 (Haralick et al. 1994).
    k1, k2 = (a2 - c2) / b2, (a2 + c2) / b2
    A4 = (k1 - 1) ** 2 - 4 * c2 / b2 * ca**2
    A3 = 4 * (k1 * (1 - k1) * cb - (1 - k2) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
    A2 = 2 * (k1**2 - 1 + 2 * k1**2 * cb**2 + 2 * (b2 - c2) / b2 * ca**2
              - 4 * k2 * ca * cb * cg + 2 * (b2 - a2) / b2 * cg**2)
    A1 = 4 * (-k1 * (1 + k1) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - k2) * ca * cg)
    A0 = (1 + k1) ** 2 - 4 * a2 / b2 * cg**2
    if not (np.isfinite(A4 + A3 + A2 + A1 + A0) and abs(A4) > 1e-12):
        return
    roots, n = quartic_real_roots((A4, A3, A2, A1, A0))
    scale = np.sqrt(max(a2, b2, c2))
    depths, x_cam = scratch[0], scratch[1:]
    for slot in range(n):
        v = roots[slot]
        u = ((k1 - 1) * v**2 - 2 * k1 * cb * v + 1 + k1) / (2 * (cg - v * ca))
        s1 = np.sqrt(b2 / (1 + v**2 - 2 * v * cb))
        if not (v > 0 and u > 0 and np.isfinite(u) and np.isfinite(s1)):
            continue
        depths[0], depths[1], depths[2] = s1, u * s1, v * s1
        _polish_depths(depths, a2, b2, c2, ca, cb, cg)
        for k in range(3):
            x_cam[0, k], x_cam[1, k], x_cam[2, k] = (depths[0] * j0[k], depths[1] * j1[k],
                                                     depths[2] * j2[k])
        R, t = R_out[slot], t_out[slot]
        rigid_from_triplet(X, x_cam, R, t)
        # Alignment of exact depths reproduces the points; drop spurious roots that do not.
        fits = True  # (NaN-safe: collinear triplets give NaN frames)
        for k in range(3):
            err = 0.0
            for i in range(3):
                e = R[i, 0] * X[k, 0] + R[i, 1] * X[k, 1] + R[i, 2] * X[k, 2] + t[i] - x_cam[k, i]
                err += e * e
            fits &= np.sqrt(err) < 1e-6 * scale
        valid[slot] = fits


@kernel
def _p3p_batch(bearings: FloatArray, X: FloatArray
               ) -> tuple[FloatArray, FloatArray, BoolArray]:
    T = bearings.shape[0]
    R = np.zeros((T, 4, 3, 3))
    t = np.zeros((T, 4, 3))
    valid = np.zeros((T, 4), np.bool_)
    scratch = np.empty((4, 3))
    for k in range(T):
        p3p_one(bearings[k], X[k], R[k], t[k], valid[k], scratch)
    return R, t, valid


@kernel
def _p3p_compact(bearings: FloatArray, X: FloatArray) -> tuple[FloatArray, FloatArray]:
    R, t, valid = _p3p_batch(bearings, X)
    n = 0
    for k in range(R.shape[0]):
        for slot in range(4):
            if valid[k, slot]:
                R[n // 4, n % 4], t[n // 4, n % 4] = R[k, slot], t[k, slot]
                n += 1
    return R.reshape(-1, 3, 3)[:n].copy(), t.reshape(-1, 3)[:n].copy()


def p3p_solutions(bearings: FloatArray, x_in_world: FloatArray
                  ) -> tuple[FloatArray, FloatArray]:
    """:func:`p3p`'s valid solutions only, concatenated: R (V, 3, 3) and t (V, 3)."""
    return _p3p_compact(np.ascontiguousarray(bearings, dtype=float),
                        np.ascontiguousarray(x_in_world, dtype=float))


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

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
solutions per triplet; invalid slots are flagged.
"""

from __future__ import annotations

import numpy as np

from service.geometry.polynomial import quartic_roots
from service.geometry.types import BoolArray, FloatArray
from service.pose.solvers.absolute_orientation import rigid_from_triplets


def _grunert_quartic(a2: FloatArray, b2: FloatArray, c2: FloatArray, ca: FloatArray,
                     cb: FloatArray, cg: FloatArray) -> FloatArray:
    """Coefficients (T, 5), highest first, of Grunert's quartic in ``v``."""
    k1 = (a2 - c2) / b2
    k2 = (a2 + c2) / b2
    A4 = (k1 - 1) ** 2 - 4 * c2 / b2 * ca**2
    A3 = 4 * (k1 * (1 - k1) * cb - (1 - k2) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
    A2 = 2 * (k1**2 - 1 + 2 * k1**2 * cb**2 + 2 * (b2 - c2) / b2 * ca**2
              - 4 * k2 * ca * cb * cg + 2 * (b2 - a2) / b2 * cg**2)
    A1 = 4 * (-k1 * (1 + k1) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - k2) * ca * cg)
    A0 = (1 + k1) ** 2 - 4 * a2 / b2 * cg**2
    return np.stack([A4, A3, A2, A1, A0], -1)


def _polish_depths(s: FloatArray, valid: BoolArray, a2: FloatArray, b2: FloatArray,
                   c2: FloatArray, ca: FloatArray, cb: FloatArray, cg: FloatArray,
                   steps: int = 3) -> FloatArray:
    """Newton steps on the three law-of-cosines equations for the depths (T, 4, 3).

    Grunert's elimination can lose digits near degenerate triplets (~1e-5 seen); the
    equations themselves are well conditioned there, so a few steps restore full precision.
    """
    ca, cb, cg = ca[:, None], cb[:, None], cg[:, None]
    a2, b2, c2 = a2[:, None], b2[:, None], c2[:, None]
    for _ in range(steps):
        s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
        F = np.stack([s2 * s2 + s3 * s3 - 2 * s2 * s3 * ca - a2,
                      s1 * s1 + s3 * s3 - 2 * s1 * s3 * cb - b2,
                      s1 * s1 + s2 * s2 - 2 * s1 * s2 * cg - c2], -1)
        # Jacobian [[0, p, q], [r, 0, w], [x, y, 0]], solved by Cramer's rule (batched
        # np.linalg.solve costs ~10x more on these tiny systems).
        p, q = 2 * s2 - 2 * s3 * ca, 2 * s3 - 2 * s2 * ca
        r, w = 2 * s1 - 2 * s3 * cb, 2 * s3 - 2 * s1 * cb
        x, y = 2 * s1 - 2 * s2 * cg, 2 * s2 - 2 * s1 * cg
        det = p * w * x + q * r * y
        ok = valid & (np.abs(det) > 1e-12)
        safe = np.where(ok, det, 1.0)
        f1, f2, f3 = F[..., 0], F[..., 1], F[..., 2]
        d1 = (-w * y * f1 + q * y * f2 + p * w * f3) / safe
        d2 = (w * x * f1 - q * x * f2 + q * r * f3) / safe
        d3 = (r * y * f1 + p * x * f2 - p * r * f3) / safe
        step = np.stack([d1, d2, d3], -1)
        s = s - np.where(ok[..., None], step, 0.0)
    return s


def p3p(bearings: FloatArray, x_in_world: FloatArray
        ) -> tuple[FloatArray, FloatArray, BoolArray]:
    """All P3P solutions for T triplets.

    Args:
        bearings: (T, 3, 3) rays ``K⁻¹ [u, v, 1]`` of the three image points, any length.
        x_in_world: (T, 3, 3) the three world points (rows).

    Returns:
        R (T, 4, 3, 3) and t (T, 4, 3) of ``cam_from_world`` candidates, and valid (T, 4).
    """
    j = bearings / np.linalg.norm(bearings, axis=-1, keepdims=True)
    X = np.asarray(x_in_world, dtype=float)
    a2 = np.sum((X[:, 1] - X[:, 2]) ** 2, -1)
    b2 = np.sum((X[:, 0] - X[:, 2]) ** 2, -1)
    c2 = np.sum((X[:, 0] - X[:, 1]) ** 2, -1)
    ca = np.sum(j[:, 1] * j[:, 2], -1)
    cb = np.sum(j[:, 0] * j[:, 2], -1)
    cg = np.sum(j[:, 0] * j[:, 1], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        coeffs = _grunert_quartic(a2, b2, c2, ca, cb, cg)
        ok_poly = np.all(np.isfinite(coeffs), -1) & (np.abs(coeffs[:, 0]) > 1e-12)
        safe = np.where(ok_poly[:, None], coeffs, [1.0, 0.0, 0.0, 0.0, -1.0])
        roots = quartic_roots(safe.astype(complex))
        v = roots.real
        real = np.abs(roots.imag) <= 1e-7 * np.maximum(1.0, np.abs(roots))
        k1 = ((a2 - c2) / b2)[:, None]
        u = (((k1 - 1) * v**2 - 2 * k1 * cb[:, None] * v + 1 + k1)
             / (2 * (cg[:, None] - v * ca[:, None])))
        s1 = np.sqrt(b2[:, None] / (1 + v**2 - 2 * v * cb[:, None]))
    valid = ok_poly[:, None] & real & (v > 0) & (u > 0) & np.isfinite(s1) & np.isfinite(u)
    depths = np.stack([s1, u * s1, v * s1], -1)  # (T, 4, 3)
    depths = _polish_depths(depths, valid, a2, b2, c2, ca, cb, cg)
    tri, slot = np.nonzero(valid)
    x_in_cam = depths[tri, slot][..., None] * j[tri]  # (V, 3, 3) for the V valid roots
    R_v, t_v = rigid_from_triplets(X[tri], x_in_cam)
    # Alignment of exact depths reproduces the points; drop spurious roots that do not.
    fit = X[tri] @ np.swapaxes(R_v, -1, -2) + t_v[:, None, :]
    scale = np.sqrt(np.maximum(np.maximum(a2, b2), c2))[tri]
    good = np.max(np.linalg.norm(fit - x_in_cam, axis=-1), -1) < 1e-6 * scale
    R = np.tile(np.eye(3), (*valid.shape, 1, 1))
    t = np.zeros((*valid.shape, 3))
    R[tri, slot], t[tri, slot] = R_v, t_v
    valid[tri, slot] = good
    return R, t, valid

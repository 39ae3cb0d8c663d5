"""Smooth ellipse-to-ellipse distances for least-squares refinement.

An ellipse is read as the 1-σ contour of a Gaussian ``N(c, S)``, ``S = R diag(a², b²) Rᵀ``.

* :func:`wasserstein2_sq` — squared Gaussian Wasserstein-2 distance (px²). For 2×2 matrices
  ``tr((S₁^½ S₂ S₁^½)^½) = sqrt(tr(S₁S₂) + 2 sqrt(det S₁ det S₂))``, so no matrix square root
  of a product is needed.
* :func:`wasserstein_residuals` — the gradient-friendly form for Levenberg–Marquardt: a
  5-vector ``[Δc, vech'(S₁^½ - S₂^½)]`` (px) whose squared norm equals ``W₂²`` when the two
  shape matrices commute (same orientation or a circle) and bounds it from above otherwise;
  it is zero iff the ellipses coincide and smooth everywhere (2×2 SPD square roots have the
  closed form ``(S + sqrt(det S) I) / sqrt(tr S + 2 sqrt(det S))``).
* :func:`bhattacharyya` — dimensionless, scale-invariant.
* :func:`level_set_residuals` — sample points on scaled copies of the observed ellipse and
  compare the two quadratic forms there (Zins et al., IROS 2022): dimensionless and robust
  when the projected ellipse is partly outside the image.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.jit import kernel
from service.geometry.types import FloatArray


def _det2(S: FloatArray) -> FloatArray:
    return np.asarray(S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0])


def sqrtm_spd2(S: FloatArray) -> FloatArray:
    """Square roots (..., 2, 2) of symmetric positive definite 2×2 matrices (closed form).

    >>> sqrtm_spd2(np.diag([4.0, 9.0])).round(12).tolist()
    [[2.0, 0.0], [0.0, 3.0]]
    """
    root_det = np.sqrt(_det2(S))
    tr = S[..., 0, 0] + S[..., 1, 1]
    return np.asarray((S + root_det[..., None, None] * np.eye(2))
                      / np.sqrt(tr + 2 * root_det)[..., None, None])


def wasserstein2_sq(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """Squared Gaussian Wasserstein-2 distance (...) in px², broadcast over the batches."""
    S1, S2 = e1.shape_matrix(), e2.shape_matrix()
    cross = np.sqrt(np.trace(S1 @ S2, axis1=-2, axis2=-1) + 2 * np.sqrt(_det2(S1) * _det2(S2)))
    bures = np.trace(S1, axis1=-2, axis2=-1) + np.trace(S2, axis1=-2, axis2=-1) - 2 * cross
    dc = e1.center - e2.center
    return np.asarray(np.sum(dc**2, -1) + np.maximum(bures, 0.0))


def wasserstein_residuals(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """Residual vectors (..., 5) px for least squares; see the module docstring."""
    d = sqrtm_spd2(e1.shape_matrix()) - sqrtm_spd2(e2.shape_matrix())
    shape = np.stack([d[..., 0, 0], np.sqrt(2) * d[..., 0, 1], d[..., 1, 1]], -1)
    return np.concatenate([e1.center - e2.center, shape], -1)


def bhattacharyya(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """Bhattacharyya distance (...) between the ellipses' Gaussians (dimensionless).

    ``D_B = ⅛ Δcᵀ S̄⁻¹ Δc + ½ ln(det S̄ / sqrt(det S₁ det S₂))``, ``S̄ = (S₁ + S₂) / 2``.
    """
    S1, S2 = e1.shape_matrix(), e2.shape_matrix()
    Sm = (S1 + S2) / 2
    dc = e1.center - e2.center
    maha = np.einsum("...i,...ij,...j->...", dc, np.linalg.inv(Sm), dc)
    return np.asarray(maha / 8 + 0.5 * np.log(_det2(Sm) / np.sqrt(_det2(S1) * _det2(S2))))


def level_set_points(observed: Ellipse, levels: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0),
                     n_azimuths: int = 6) -> tuple[FloatArray, FloatArray]:
    """Sample points on scaled copies of ``observed``: (..., L·A, 2), and their levels (L·A,)."""
    lv = np.repeat(np.asarray(levels, dtype=float), n_azimuths)
    params = np.ascontiguousarray(observed.as_params().reshape(-1, 5))
    pts = level_set_points_kernel(params, lv, n_azimuths)
    return pts.reshape(*observed.shape, len(lv), 2), lv


@kernel
def level_set_points_kernel(params: FloatArray, levels: FloatArray, n_azimuths: int
                            ) -> FloatArray:
    """Points (n, L·A, 2) on ellipses params (n, 5) scaled by levels (L·A,), A azimuths each.

    Point k of ellipse i is ``c + R(θ) diag(a, b) s_k (cos φ_k, sin φ_k)`` with
    ``φ_k = 2π (k mod A) / A``.
    """
    n, N = params.shape[0], levels.shape[0]
    out = np.empty((n, N, 2))
    for i in range(n):
        cx, cy, a, b, angle = params[i, 0], params[i, 1], params[i, 2], params[i, 3], params[i, 4]
        c, s = np.cos(angle), np.sin(angle)
        for k in range(N):
            phi = 2 * np.pi * (k % n_azimuths) / n_azimuths
            u, v = levels[k] * a * np.cos(phi), levels[k] * b * np.sin(phi)
            out[i, k, 0] = cx + c * u - s * v
            out[i, k, 1] = cy + s * u + c * v
    return out


def level_set_residuals(observed: Ellipse, predicted: Ellipse,
                        levels: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0),
                        n_azimuths: int = 6) -> FloatArray:
    """Level-set residuals (..., L·A), 24 by default.

    At points ``p`` on the copies of ``observed`` scaled by each level ``s``, the residual is
    ``q_pred(p) - s²`` with ``q(p) = (p - c)ᵀ S⁻¹ (p - c)``; it vanishes for every point iff
    the two ellipses coincide.
    """
    pts, lv = level_set_points(observed, levels, n_azimuths)
    d = pts - predicted.center[..., None, :]
    q = np.einsum("...pi,...ij,...pj->...p", d, predicted.inverse_shape_matrix(), d)
    return np.asarray(q - lv**2)

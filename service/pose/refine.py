"""Refinement of a pose on all its inliers: nonlinear least squares on level-set residuals.

Objective (``algorithms.md`` §6.1): ``min Σ_inliers ‖r(Ĉ_i, π(Q*_j; K, pose))‖²`` where ``r`` is
the 24-vector of level-set residuals (points on scaled copies of the detected ellipse, the
projected ellipse's quadratic form minus the copy's level). The residuals vanish iff every
projected ellipse coincides with its detection, so with exact ellipses the refined pose is
exact to numerical precision; this also removes the bias of P3P on centres.

Parameters: the camera centre ``E`` and, unless the orientation is held fixed, a rotation
vector ``ω`` acting on the initial orientation in the camera frame,
``R_cw = exp([ω]×) R_cw⁰`` and ``t = -R_cw E``. An optional prior residual
(``sin θ k`` of the rotation from the prior, over σ) keeps the orientation within the prior's
spread. Solved by scipy's Levenberg–Marquardt with
finite-difference Jacobians (6 unknowns).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from service.geometry.distance import level_set_points
from service.geometry.types import FloatArray
from service.pose.types import IntArray, PoseProblem

#: Residual given to an ellipsoid whose projection is not an ellipse under a trial pose.
INVALID_RESIDUAL = 10.0


def rodrigues(omega: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (closed form)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        W = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]],
                      [-omega[1], omega[0], 0]])
        return np.asarray(np.eye(3) + W)
    k = omega / theta
    W = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + np.sin(theta) * W + (1 - np.cos(theta)) * W @ W)


@dataclass(frozen=True)
class RefineResult:
    """Refined ``cam_from_world`` (R, t), final cost and whether LM converged."""

    R: FloatArray
    t: FloatArray
    cost: float
    converged: bool


class _Residuals:
    """Level-set residuals of a set of (detection, ellipsoid) pairs as a function of the pose."""

    def __init__(self, problem: PoseProblem, pairs: IntArray) -> None:
        self.K = problem.K
        self.Q = problem.ellipsoids[pairs[:, 1]].as_dual_quadric()  # (n, 4, 4)
        pts, levels = level_set_points(problem.ellipses[pairs[:, 0]])
        self.points = pts  # (n, 24, 2)
        self.levels_sq = levels**2
        # Dimensionless already; scale by nothing so exact data gives exact zeros.

    def __call__(self, R: FloatArray, t: FloatArray) -> FloatArray:
        P = self.K @ np.concatenate([R, t[:, None]], 1)
        dual = P @ self.Q @ P.T  # (n, 3, 3)
        scale = -dual[:, 2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            Cn = dual / scale[:, None, None]
            c = -Cn[:, :2, 2]
            S = Cn[:, :2, :2] + c[:, :, None] * c[:, None, :]
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2
            ok = (scale > 0) & (det > 0) & (S[:, 0, 0] > 0)
            inv = np.stack([np.stack([S[:, 1, 1], -S[:, 0, 1]], -1),
                            np.stack([-S[:, 0, 1], S[:, 0, 0]], -1)], -2) / det[:, None, None]
            d = self.points - c[:, None, :]
            q = np.einsum("npi,nij,npj->np", d, inv, d)
        r = q - self.levels_sq
        r[~ok] = INVALID_RESIDUAL
        return np.asarray(np.nan_to_num(r, nan=INVALID_RESIDUAL).ravel())


def refine_pose(problem: PoseProblem, pairs: IntArray, R0: FloatArray, t0: FloatArray,
                *, fix_rotation: bool = False, prior_R: FloatArray | None = None,
                prior_sigma_rad: float = 0.0, residual_sigma: float = 0.05,
                max_evaluations: int = 400) -> RefineResult:
    """Refine ``cam_from_world = (R0, t0)`` on the matched pairs (n, 2) ``[det, ellipsoid]``.

    Args:
        problem: the frame.
        pairs: inlier pairs; at least one, and at least two to refine the orientation.
        R0: initial rotation ``R_cw`` (3, 3).
        t0: initial translation (3,).
        fix_rotation: refine the camera centre only (exact orientation prior).
        prior_R: ``R_cw`` of an orientation prior.
        prior_sigma_rad: the prior's spread (radians); 0 disables the prior term.
        residual_sigma: expected noise of one level-set residual (weighs the prior).
        max_evaluations: cap on residual evaluations.
    """
    residuals = _Residuals(problem, pairs)
    E0 = -R0.T @ t0
    use_prior = prior_R is not None and prior_sigma_rad > 0 and not fix_rotation

    def pose(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        R = R0 if fix_rotation else rodrigues(x[3:]) @ R0
        return R, -R @ x[:3]

    def fun(x: FloatArray) -> FloatArray:
        R, t = pose(x)
        r = residuals(R, t)
        if use_prior and prior_R is not None:
            dR = R @ prior_R.T  # sin(θ) k, smooth, ≈ the rotation vector for small θ
            axis = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
            r = np.concatenate([r, axis / prior_sigma_rad * residual_sigma])
        return r

    x0 = np.concatenate([E0, [] if fix_rotation else np.zeros(3)])
    scale = max(float(np.linalg.norm(E0 - problem.ellipsoids.center[pairs[:, 1]].mean(0))), 1e-3)
    result = least_squares(fun, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                           x_scale=np.r_[np.full(3, scale), np.ones(len(x0) - 3)],
                           max_nfev=max_evaluations)
    R, t = pose(result.x)
    return RefineResult(R, t, float(result.cost), bool(result.success))

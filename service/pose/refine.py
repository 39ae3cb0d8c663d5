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
spread. Solved by Levenberg–Marquardt with a forward-difference Jacobian that costs one
batched residual evaluation (the 3 or 6 perturbed poses at once).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.geometry.distance import level_set_points
from service.geometry.types import FloatArray
from service.pose.types import IntArray, PoseProblem

#: Residual given to an ellipsoid whose projection is not an ellipse under a trial pose.
INVALID_RESIDUAL = 10.0


def rodrigues(omega: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (closed form, batched)."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)
    small = theta < 1e-12
    k = omega / np.where(small, 1.0, theta)[..., None]
    W = np.zeros((*theta.shape, 3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    sin = np.where(small, 1.0, np.sin(theta))[..., None, None]
    cos1 = np.where(small, 0.0, 1 - np.cos(theta))[..., None, None]
    # For tiny angles: I + [ω]× (k holds ω itself then, since theta was replaced by 1).
    return np.asarray(np.eye(3) + sin * W + cos1 * (W @ W))


@dataclass(frozen=True)
class RefineResult:
    """Refined ``cam_from_world`` (R, t), final cost ½‖r‖² and the iterations run."""

    R: FloatArray
    t: FloatArray
    cost: float
    iterations: int


class _Residuals:
    """Level-set residuals of (detection, ellipsoid) pairs, batched over trial poses."""

    def __init__(self, problem: PoseProblem, pairs: IntArray) -> None:
        self.K = problem.K
        self.Q = problem.ellipsoids[pairs[:, 1]].as_dual_quadric()  # (n, 4, 4)
        pts, levels = level_set_points(problem.pair_ellipse(pairs))
        self.points = pts  # (n, 24, 2)
        self.levels_sq = levels**2

    def __call__(self, R: FloatArray, t: FloatArray) -> FloatArray:
        """Residuals (B, n·24) for poses R (B, 3, 3), t (B, 3)."""
        P = self.K @ np.concatenate([R, t[:, :, None]], -1)  # (B, 3, 4)
        dual = (P[:, None] @ self.Q[None]) @ np.swapaxes(P, -1, -2)[:, None]  # (B, n, 3, 3)
        scale = -dual[..., 2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            Cn = dual / scale[..., None, None]
            c = -Cn[..., :2, 2]
            S = Cn[..., :2, :2] + c[..., :, None] * c[..., None, :]
            det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] ** 2
            ok = (scale > 0) & (det > 0) & (S[..., 0, 0] > 0)
            d = self.points[None] - c[..., None, :]  # (B, n, 24, 2)
            # (p - c)ᵀ S⁻¹ (p - c) with the 2×2 inverse written out.
            q = (S[..., 1, 1, None] * d[..., 0] ** 2 - 2 * S[..., 0, 1, None] * d[..., 0]
                 * d[..., 1] + S[..., 0, 0, None] * d[..., 1] ** 2) / det[..., None]
        r = np.where(ok[..., None], q - self.levels_sq, INVALID_RESIDUAL)
        r = np.nan_to_num(r, nan=INVALID_RESIDUAL)
        return np.asarray(r.reshape(len(R), -1))


def refine_pose(problem: PoseProblem, pairs: IntArray, R0: FloatArray, t0: FloatArray,
                *, fix_rotation: bool = False, prior_R: FloatArray | None = None,
                prior_sigma_rad: float = 0.0, residual_sigma: float = 0.05,
                max_iterations: int = 50) -> RefineResult:
    """Refine ``cam_from_world = (R0, t0)`` on the matched pairs (n, 2) ``[det, ellipsoid]``.

    Levenberg–Marquardt (Marquardt's diagonal scaling) whose forward-difference Jacobian is
    evaluated for all perturbed poses in one batched residual call.

    Args:
        problem: the frame.
        pairs: inlier pairs; at least one, and at least two to refine the orientation.
        R0: initial rotation ``R_cw`` (3, 3).
        t0: initial translation (3,).
        fix_rotation: refine the camera centre only (exact orientation prior).
        prior_R: ``R_cw`` of an orientation prior.
        prior_sigma_rad: the prior's spread (radians); 0 disables the prior term.
        residual_sigma: expected noise of one level-set residual (weighs the prior).
        max_iterations: cap on LM iterations.
    """
    residuals = _Residuals(problem, pairs)
    E0 = -R0.T @ t0
    use_prior = prior_R is not None and prior_sigma_rad > 0 and not fix_rotation
    n_params = 3 if fix_rotation else 6
    scale = max(float(np.linalg.norm(E0 - problem.ellipsoids.center[pairs[:, 1]].mean(0))), 1e-3)

    def fun(X: FloatArray) -> FloatArray:
        """Residuals (B, N) of parameter rows X (B, n_params): camera centre, rotation vector."""
        R = np.broadcast_to(R0, (len(X), 3, 3)) if fix_rotation else rodrigues(X[:, 3:]) @ R0
        t = -(R @ X[:, :3, None])[..., 0]
        r = residuals(R, t)
        if use_prior and prior_R is not None:
            dR = R @ prior_R.T  # sin(θ) k, smooth, ≈ the rotation vector for small θ
            axis = 0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0],
                                   dR[:, 1, 0] - dR[:, 0, 1]], -1)
            r = np.concatenate([r, axis / prior_sigma_rad * residual_sigma], 1)
        return r

    x, iterations = _levenberg_marquardt(fun, np.r_[E0, np.zeros(n_params - 3)],
                                         np.r_[np.full(3, 1e-7 * scale),
                                               np.full(n_params - 3, 1e-7)], max_iterations)
    R = R0 if fix_rotation else rodrigues(x[3:]) @ R0
    r = fun(x[None])[0]
    return RefineResult(R, -R @ x[:3], 0.5 * float(r @ r), iterations)


def _levenberg_marquardt(fun: Callable[[FloatArray], FloatArray], x: FloatArray,
                         steps: FloatArray, max_iterations: int) -> tuple[FloatArray, int]:
    """Minimize ½‖fun(x)‖²; ``fun`` maps rows (B, n) to residual rows (B, N)."""
    eye = np.eye(len(x))
    lam = 1e-3
    r = fun(x[None])[0]
    cost = r @ r
    for it in range(1, max_iterations + 1):
        F = fun(np.vstack([x, x + eye * steps]))
        r = F[0]
        J = ((F[1:] - r) / steps[:, None]).T  # (N, n)
        JtJ, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            A = JtJ + lam * np.diag(np.diag(JtJ) + 1e-12)
            try:
                dx = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r_new = fun((x + dx)[None])[0]
            cost_new = r_new @ r_new
            if cost_new <= cost:
                converged = cost - cost_new <= 1e-10 * cost or np.all(np.abs(dx) <= steps)
                x, cost, lam, improved = x + dx, cost_new, max(lam / 3, 1e-9), True
                if converged:
                    return x, it
                break
            lam *= 4
        if not improved or cost < 1e-28:
            return x, it
    return x, max_iterations

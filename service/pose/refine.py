"""Refinement of a pose on all its inliers: nonlinear least squares on level-set residuals.

Objective (``docs/algorithms.md`` §6.1): ``min Σ_inliers ‖r(Ĉ_i, π(Q*_j; K, pose))‖²`` where
``r`` is the 24-vector of level-set residuals (points on scaled copies of the detected ellipse, the
projected ellipse's quadratic form minus the copy's level). The residuals vanish iff every
projected ellipse coincides with its detection, so with exact ellipses the refined pose is
exact to numerical precision; this also removes the bias of P3P on centres.

Parameters: the camera centre ``E`` and, unless the orientation is held fixed, a rotation
vector ``ω`` acting on the initial orientation in the camera frame,
``R_cw = exp([ω]×) R_cw⁰`` and ``t = -R_cw E``. An optional prior residual
(``sin θ k`` of the rotation from the prior, over σ) keeps the orientation within the prior's
spread. Solved by Levenberg–Marquardt (Marquardt's diagonal scaling) with a forward-difference
Jacobian, the whole loop in one compiled kernel call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.geometry.distance import level_set_points_kernel
from service.geometry.jit import inline_kernel, kernel
from service.geometry.small import project_dual_quadric
from service.geometry.types import FloatArray
from service.pose.scoring import session_residuals
from service.pose.types import IntArray, PoseCovariance

#: Residual given to an ellipsoid whose projection is not an ellipse under a trial pose.
INVALID_RESIDUAL = 10.0


@inline_kernel
def rodrigues(wx: float, wy: float, wz: float) -> tuple[float, ...]:
    """Row-major entries (9,) of the rotation of vector ω (closed form; ``I + [ω]×`` if tiny).

    ``R = I + sin θ [k]× + (1 - cos θ) [k]×²`` with ``[k]×² = k kᵀ - I``.
    """
    theta = np.sqrt(wx * wx + wy * wy + wz * wz)
    if theta < 1e-12:
        kx, ky, kz, sin, cos1 = wx, wy, wz, 1.0, 0.0
    else:
        kx, ky, kz = wx / theta, wy / theta, wz / theta
        sin, cos1 = np.sin(theta), 1 - np.cos(theta)
    return (1 + cos1 * (kx * kx - 1), cos1 * kx * ky - sin * kz, cos1 * kx * kz + sin * ky,
            cos1 * kx * ky + sin * kz, 1 + cos1 * (ky * ky - 1), cos1 * ky * kz - sin * kx,
            cos1 * kx * kz - sin * ky, cos1 * ky * kz + sin * kx, 1 + cos1 * (kz * kz - 1))


@kernel
def rotation_matrices(v: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (:func:`rodrigues` each)."""
    out = np.empty((v.shape[0], 3, 3))
    for i in range(v.shape[0]):
        r = rodrigues(v[i, 0], v[i, 1], v[i, 2])
        for j in range(9):
            out[i, j // 3, j % 3] = r[j]
    return out


@dataclass(frozen=True)
class RefineResult:
    """Refined ``cam_from_world`` (R, t), final cost ½‖r‖² and the iterations run."""

    R: FloatArray
    t: FloatArray
    cost: float
    iterations: int


@inline_kernel
def _pose(x: FloatArray, R0: FloatArray, fix_rotation: bool, R: FloatArray,
          t: FloatArray) -> None:
    """``cam_from_world`` (R, t), written, of parameters x = [camera centre E, rotation ω]."""
    if fix_rotation:
        R[:, :] = R0
    else:
        W = rodrigues(x[3], x[4], x[5])
        for i in range(3):
            for j in range(3):
                R[i, j] = W[3 * i] * R0[0, j] + W[3 * i + 1] * R0[1, j] + W[3 * i + 2] * R0[2, j]
    for i in range(3):
        t[i] = -(R[i, 0] * x[0] + R[i, 1] * x[1] + R[i, 2] * x[2])


@kernel
def _residuals(x: FloatArray, K: FloatArray, duals: FloatArray, points: FloatArray,
               levels_sq: FloatArray, R0: FloatArray, fix_rotation: bool,
               prior_R: FloatArray, prior_weight: float, down_world: FloatArray,
               down_cam: FloatArray, gravity_weight: float, out: FloatArray,
               R: FloatArray, t: FloatArray, P: FloatArray) -> None:
    """Level-set residuals of parameters x into out: n·L, then 3 prior terms, then 3 gravity terms.

    The prior and gravity terms are present only when weighted (> 0). The gravity term is
    ``(R down_world) × down_cam`` (sin of the angle between the predicted and the measured
    gravity, times its axis), over its spread.

    R (3, 3), t (3,) and P (3, 4) are scratch space (the trial pose and its camera matrix).
    """
    _pose(x, R0, fix_rotation, R, t)
    for i in range(3):
        for j in range(3):
            P[i, j] = K[i, 0] * R[0, j] + K[i, 1] * R[1, j] + K[i, 2] * R[2, j]
        P[i, 3] = K[i, 0] * t[0] + K[i, 1] * t[1] + K[i, 2] * t[2]
    L = levels_sq.shape[0]
    for n in range(duals.shape[0]):
        c00, c01, c02, c11, c12, c22 = project_dual_quadric(P, duals[n])
        scale = -c22
        cx, cy = c02 / -scale, c12 / -scale
        s11 = c00 / scale + cx * cx
        s12 = c01 / scale + cx * cy
        s22 = c11 / scale + cy * cy
        det = s11 * s22 - s12 * s12
        ok = scale > 0 and det > 0 and s11 > 0
        for k in range(L):
            dx, dy = points[n, k, 0] - cx, points[n, k, 1] - cy
            # (p - c)ᵀ S⁻¹ (p - c) with the 2×2 inverse written out.
            r = (s22 * dx * dx - 2 * s12 * dx * dy + s11 * dy * dy) / det - levels_sq[k]
            out[n * L + k] = r if ok and np.isfinite(r) else INVALID_RESIDUAL
    if prior_weight > 0:
        # sin(θ) k of dR = R prior_Rᵀ: smooth, ≈ the rotation vector for small θ.
        def dR(i: int, j: int) -> float:
            return float(R[i, 0] * prior_R[j, 0] + R[i, 1] * prior_R[j, 1]
                         + R[i, 2] * prior_R[j, 2])
        base = duals.shape[0] * L
        out[base] = 0.5 * (dR(2, 1) - dR(1, 2)) * prior_weight
        out[base + 1] = 0.5 * (dR(0, 2) - dR(2, 0)) * prior_weight
        out[base + 2] = 0.5 * (dR(1, 0) - dR(0, 1)) * prior_weight
    if gravity_weight > 0:
        base = duals.shape[0] * L + (3 if prior_weight > 0 else 0)
        g = np.empty(3)
        for i in range(3):
            g[i] = R[i, 0] * down_world[0] + R[i, 1] * down_world[1] + R[i, 2] * down_world[2]
        out[base] = (g[1] * down_cam[2] - g[2] * down_cam[1]) * gravity_weight
        out[base + 1] = (g[2] * down_cam[0] - g[0] * down_cam[2]) * gravity_weight
        out[base + 2] = (g[0] * down_cam[1] - g[1] * down_cam[0]) * gravity_weight


@kernel
def _solve_small(A: FloatArray, b: FloatArray) -> tuple[FloatArray, bool]:
    """``A x = b`` for a small square system by Gaussian elimination with partial pivoting."""
    n = b.shape[0]
    M = np.empty((n, n + 1))
    M[:, :n], M[:, n] = A, b
    for col in range(n):
        pivot = col + np.argmax(np.abs(M[col:, col]))
        if not abs(M[pivot, col]) > 1e-300:
            return b, False
        for j in range(n + 1):
            M[col, j], M[pivot, j] = M[pivot, j], M[col, j]
        for row in range(col + 1, n):  # in place: no temporary row (n = 50 in a session)
            f = M[row, col] / M[col, col]
            for j in range(col, n + 1):
                M[row, j] -= f * M[col, j]
    x = np.empty(n)
    for row in range(n - 1, -1, -1):
        acc = M[row, n]
        for j in range(row + 1, n):
            acc -= M[row, j] * x[j]
        x[row] = acc / M[row, row]
    return x, bool(np.all(np.isfinite(x)))


@inline_kernel
def _marquardt_step(JtJ: FloatArray, g: FloatArray, lam: float) -> tuple[FloatArray, bool]:
    """The damped step ``-(JᵀJ + λ (diag(JᵀJ) + 1e-12))⁻¹ g`` (n,), and whether it is finite."""
    A = JtJ.copy()
    for k in range(JtJ.shape[0]):
        A[k, k] += lam * (JtJ[k, k] + 1e-12)
    return _solve_small(A, -g)


@kernel
def _levenberg_marquardt(x: FloatArray, steps: FloatArray, max_iterations: int,
                         K: FloatArray, duals: FloatArray, points: FloatArray,
                         levels_sq: FloatArray, R0: FloatArray, fix_rotation: bool,
                         prior_R: FloatArray, prior_weight: float, down_world: FloatArray,
                         down_cam: FloatArray, gravity_weight: float
                         ) -> tuple[FloatArray, int, float]:
    """Minimize ½‖r(x)‖² from x (3 or 6,); returns x, the iterations run and the final cost."""
    n = x.shape[0]
    N = _num_residuals(duals.shape[0] * levels_sq.shape[0], prior_weight, gravity_weight)
    r, trial = np.empty(N), np.empty(N)
    J = np.empty((N, n))
    xk = np.empty(n)
    R, t, P = np.empty((3, 3)), np.empty(3), np.empty((3, 4))
    args = (K, duals, points, levels_sq, R0, fix_rotation, prior_R, prior_weight, down_world,
            down_cam, gravity_weight)
    _residuals(x, *args, r, R, t, P)
    cost = float(r @ r)
    lam = 1e-3
    for it in range(1, max_iterations + 1):
        _forward_jacobian(x, steps, r, args, J, xk, trial, R, t, P)
        JtJ, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            dx, ok = _marquardt_step(JtJ, g, lam)
            if not ok:
                lam *= 10
                continue
            xk[:] = x + dx
            _residuals(xk, *args, trial, R, t, P)
            cost_new = float(trial @ trial)
            if cost_new <= cost:
                converged = cost - cost_new <= 1e-10 * cost or np.all(np.abs(dx) <= steps)
                x, cost, lam, improved = xk.copy(), cost_new, max(lam / 3, 1e-9), True
                r[:] = trial
                if converged:
                    return x, it, cost
                break
            lam *= 4
        if not improved or cost < 1e-28:
            return x, it, cost
    return x, max_iterations, cost


@inline_kernel
def _num_residuals(image_rows: int, prior_weight: float, gravity_weight: float) -> int:
    """Rows of r: the level-set rows, then 3 per weighted prior (orientation, gravity)."""
    return image_rows + (3 if prior_weight > 0 else 0) + (3 if gravity_weight > 0 else 0)


@inline_kernel
def _forward_jacobian(x: FloatArray, steps: FloatArray, r: FloatArray, args: tuple[Any, ...],
                      J: FloatArray, xk: FloatArray, trial: FloatArray, R: FloatArray,
                      t: FloatArray, P: FloatArray) -> None:
    """J (N, n) of the residuals r = r(x) by forward differences (xk, trial: scratch)."""
    for k in range(x.shape[0]):
        xk[:] = x
        xk[k] += steps[k]
        _residuals(xk, *args, trial, R, t, P)  # type: ignore[call-arg]
        for i in range(r.shape[0]):
            J[i, k] = (trial[i] - r[i]) / steps[k]


@inline_kernel
def _steps(K: FloatArray, duals: FloatArray, R0: FloatArray, t0: FloatArray,
           fix_rotation: bool) -> tuple[FloatArray, FloatArray]:
    """Start x0 = [E, 0 (ω)] and forward-difference steps, relative to the objects' distance."""
    E0 = np.empty(3)
    for i in range(3):
        E0[i] = -(R0[0, i] * t0[0] + R0[1, i] * t0[1] + R0[2, i] * t0[2])
    mean = np.zeros(3)  # the objects' mean centre (centre = -Q*[:3, 3])
    for n in range(duals.shape[0]):
        mean -= duals[n, :3, 3] / duals.shape[0]
    scale = max(np.sqrt(np.sum((E0 - mean) ** 2)), 1e-3)
    n_params = 3 if fix_rotation else 6
    x0, steps = np.zeros(n_params), np.full(n_params, 1e-7)
    x0[:3], steps[:3] = E0, 1e-7 * scale
    return x0, steps


#: Level-set levels (the squares of the scaled copies' sizes), six points on each.
LEVELS = np.repeat(np.array([0.25, 0.5, 0.75, 1.0]), 6)


@kernel
def _refine(K: FloatArray, duals: FloatArray, observed: FloatArray, R0: FloatArray,
            t0: FloatArray, fix_rotation: bool, prior_R: FloatArray, prior_weight: float,
            down_world: FloatArray, down_cam: FloatArray, gravity_weight: float,
            max_iterations: int) -> tuple[FloatArray, FloatArray, float, int]:
    """The whole refinement in one call (see :func:`refine_pose`)."""
    points = level_set_points_kernel(observed, LEVELS, 6)
    x0, steps = _steps(K, duals, R0, t0, fix_rotation)
    x, iterations, cost = _levenberg_marquardt(x0, steps, max_iterations, K, duals, points,
                                               LEVELS**2, R0, fix_rotation, prior_R,
                                               prior_weight, down_world, down_cam,
                                               gravity_weight)
    full = np.zeros(6)
    full[:x.shape[0]] = x
    R, t = np.empty((3, 3)), np.empty(3)
    _pose(full, R0, fix_rotation, R, t)
    return R, t, 0.5 * cost, iterations


@kernel
def _jacobians(K: FloatArray, duals: FloatArray, observed: FloatArray, R0: FloatArray,
               t0: FloatArray, fix_rotation: bool, prior_R: FloatArray, prior_weight: float,
               down_world: FloatArray, down_cam: FloatArray, gravity_weight: float
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Residuals r (N,), J = ∂r/∂x (N, 3|6) and B = ∂r/∂e (N, 5n) at the pose (R0, t0).

    ``e`` are the observed ellipses' parameters in pixels: ``[cx, cy, a, b, angle·(a+b)/2]``
    per ellipse (the angle scaled to the arc length it moves a point by); B is zero on the
    prior and gravity rows.
    """
    points = level_set_points_kernel(observed, LEVELS, 6)
    x, steps = _steps(K, duals, R0, t0, fix_rotation)
    L = LEVELS.shape[0]
    N = _num_residuals(duals.shape[0] * L, prior_weight, gravity_weight)
    r, trial, xk = np.empty(N), np.empty(N), np.empty(x.shape[0])
    J, B = np.empty((N, x.shape[0])), np.zeros((N, 5 * duals.shape[0]))
    R, t, P = np.empty((3, 3)), np.empty(3), np.empty((3, 4))
    args = (K, duals, points, LEVELS**2, R0, fix_rotation, prior_R, prior_weight, down_world,
            down_cam, gravity_weight)
    _residuals(x, *args, r, R, t, P)
    _forward_jacobian(x, steps, r, args, J, xk, trial, R, t, P)
    h = 1e-5  # px
    for n in range(duals.shape[0]):
        for k in range(5):
            moved = observed[n:n + 1].copy()
            moved[0, k] += h if k < 4 else h / (0.5 * (observed[n, 2] + observed[n, 3]))
            shifted = points.copy()
            shifted[n] = level_set_points_kernel(moved, LEVELS, 6)[0]
            _residuals(x, K, duals, shifted, LEVELS**2, R0, fix_rotation, prior_R,
                       prior_weight, down_world, down_cam, gravity_weight, trial, R, t, P)
            for i in range(n * L, (n + 1) * L):
                B[i, 5 * n + k] = (trial[i] - r[i]) / h
    return r, J, B


@dataclass(frozen=True)
class Priors:
    """What the refinement knows besides the image, each with its spread (radians).

    Attributes:
        rotation: ``R_cw`` of an orientation prior, or None.
        rotation_sigma: its spread; 0 (with a rotation) means the rotation is held.
        down_world, down_cam: gravity in the world (``-up``) and in the camera frame, or
            None for no gravity.
        gravity_sigma: the gravity's spread (> 0 when gravity is given).
        residual_sigma: expected noise of one level-set residual; weighs the priors.
    """

    rotation: FloatArray | None = None
    rotation_sigma: float = 0.0
    down_world: FloatArray | None = None
    down_cam: FloatArray | None = None
    gravity_sigma: float = 0.0
    residual_sigma: float = 0.05

    def kernel_args(self, fix_rotation: bool) -> tuple[FloatArray, float, FloatArray,
                                                       FloatArray, float]:
        """``prior_R, prior_weight, down_world, down_cam, gravity_weight`` of the kernels."""
        use_prior = self.rotation is not None and self.rotation_sigma > 0 and not fix_rotation
        use_gravity = (self.down_world is not None and self.down_cam is not None
                       and self.gravity_sigma > 0 and not fix_rotation)
        c = np.ascontiguousarray
        unit = np.array([0.0, 0.0, -1.0])
        return (c(np.eye(3) if self.rotation is None else self.rotation, dtype=float),
                self.residual_sigma / self.rotation_sigma if use_prior else 0.0,
                c(unit if self.down_world is None else _unit(self.down_world)),
                c(unit if self.down_cam is None else _unit(self.down_cam)),
                self.residual_sigma / self.gravity_sigma if use_gravity else 0.0)


def _unit(v: FloatArray) -> FloatArray:
    """The vector v (3,) over its norm, as floats."""
    v = np.asarray(v, dtype=float)
    return np.asarray(v / np.linalg.norm(v))


def refine_pose(K: FloatArray, duals: FloatArray, observed: FloatArray, R0: FloatArray,
                t0: FloatArray, *, fix_rotation: bool = False, priors: Priors | None = None,
                max_iterations: int = 50) -> RefineResult:
    """Refine ``cam_from_world = (R0, t0)`` on n matched (ellipsoid, ellipse) pairs.

    Args:
        K: (3, 3) intrinsics.
        duals: (n, 4, 4) dual quadrics of the matched ellipsoids, normalized
            (``Q*[3, 3] = -1``, as ``Ellipsoid.as_dual_quadric`` gives).
        observed: (n, 5) the detected ellipses ``[cx, cy, a, b, angle]``; at least one pair,
            and at least two to refine the orientation without priors.
        R0: initial rotation ``R_cw`` (3, 3).
        t0: initial translation (3,).
        fix_rotation: refine the camera centre only (exact orientation prior).
        priors: orientation prior and gravity, if any (see :class:`Priors`).
        max_iterations: cap on LM iterations.
    """
    c = np.ascontiguousarray
    R, t, cost, iterations = _refine(
        c(K, dtype=float), c(duals, dtype=float), c(observed, dtype=float), c(R0, dtype=float),
        c(t0, dtype=float), bool(fix_rotation), *(priors or Priors()).kernel_args(fix_rotation),
        int(max_iterations))
    return RefineResult(R, t, cost, iterations)


#: Least ellipse noise the covariance assumes (px): no detector is better.
MIN_NOISE_PX = 0.1


def pose_covariance(K: FloatArray, duals: FloatArray, observed: FloatArray, R: FloatArray,
                    t: FloatArray, *, fix_rotation: bool = False, priors: Priors | None = None,
                    held_rotation_sigma: float = 0.0) -> PoseCovariance:
    """First-order covariance of the refined pose (R, t) given its n inlier pairs.

    The estimate ``x̂`` minimises ``‖r(x, e)‖²``; to first order its error is
    ``δx = -(JᵀJ)⁻¹ Jᵀ δr`` with ``δr = B δe`` on the image rows (``δe``: the ellipses' noise,
    independent, ``σ²`` per pixel parameter) and the priors' own noise on theirs (spread
    ``residual_sigma`` after weighting). ``σ²`` is what the fit's residuals show: their
    expected square ``σ² tr(M B Bᵀ Mᵀ) + (prior part)``, with ``M = I - J (JᵀJ)⁻¹ Jᵀ``, set
    equal to the observed one (at least :data:`MIN_NOISE_PX`). When the rotation is held
    (``fix_rotation``), its covariance is ``held_rotation_sigma² I`` (0 for an exact prior).

    Args: as :func:`refine_pose`, at the final pose (R, t).
    """
    priors = priors or Priors()
    c = np.ascontiguousarray
    r, J, B = _jacobians(c(K, dtype=float), c(duals, dtype=float), c(observed, dtype=float),
                         c(R, dtype=float), c(t, dtype=float), bool(fix_rotation),
                         *priors.kernel_args(fix_rotation))
    image_rows = len(duals) * len(LEVELS)
    JtJ = J.T @ J
    try:
        pinv = np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        pinv = np.linalg.pinv(JtJ)
    G = pinv @ J.T  # δx = -G δr, (p, N)
    GB = G @ B  # the pose's response to the ellipses' noise, (p, 5n)
    G_prior = G[:, image_rows:]  # ... and to the priors' noise
    # Residuals left after the fit: M δr with M = I - J G; their image rows' expected square.
    MB = B[:image_rows] - J[:image_rows] @ GB
    expected_image = float(np.sum(MB**2))
    expected_prior = priors.residual_sigma ** 2 * float(np.sum((J[:image_rows] @ G_prior) ** 2))
    observed_sq = float(r[:image_rows] @ r[:image_rows])
    sigma2 = (observed_sq - expected_prior) / expected_image if expected_image > 0 else 0.0
    sigma2 = max(sigma2, MIN_NOISE_PX ** 2)
    cov = sigma2 * GB @ GB.T + priors.residual_sigma ** 2 * G_prior @ G_prior.T
    position = cov[:3, :3]
    rotation = (cov[3:, 3:] if not fix_rotation
                else held_rotation_sigma ** 2 * np.eye(3))
    return PoseCovariance(position, rotation, float(np.sqrt(sigma2)))


# ----------------------------------------------------------------- the session's rigid fit
@inline_kernel
def _session_alignment(x: FloatArray, R0: FloatArray, t0: FloatArray, axis: FloatArray,
                       R: FloatArray, t: FloatArray) -> None:
    """``map_from_session`` (R (3, 3), t (3,)), written, of parameters x applied to (R0, t0).

    x (4,) is a yaw about ``axis`` then a shift (m); x (6,) a rotation vector then a shift
    (as :func:`service.pose.session.fit._params_to_alignment`).
    """
    if x.shape[0] == 4:
        W = rodrigues(x[0] * axis[0], x[0] * axis[1], x[0] * axis[2])
        shift = 1
    else:
        W = rodrigues(x[0], x[1], x[2])
        shift = 3
    for i in range(3):
        for j in range(3):
            R[i, j] = W[3 * i] * R0[0, j] + W[3 * i + 1] * R0[1, j] + W[3 * i + 2] * R0[2, j]
        t[i] = t0[i] + x[shift + i]


@kernel
def session_levenberg_marquardt(n: int, R0: FloatArray, t0: FloatArray, axis: FloatArray,
                                row_frame: IntArray, S_R: FloatArray, S_t: FloatArray,
                                K: FloatArray, centers: FloatArray, duals: FloatArray,
                                frames: FloatArray, points: FloatArray, weight: FloatArray,
                                max_iterations: int, ftol: float, xtol: float, step: float
                                ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Minimize ``|r(x)|²`` over the alignment's parameters x (n = 4 or 6,) from 0.

    ``r`` is :func:`~service.pose.scoring.session_residuals` at the alignment
    :func:`_session_alignment` gives (about ``axis`` when n = 4), the other arguments
    theirs. Levenberg–Marquardt with Marquardt's diagonal scaling (damping divided by 3
    after a step that lowers the cost, times 4 after one that does not, 10 tries), the
    Jacobian by forward differences of ``step``; it stops after ``max_iterations``, or once
    a step lowers the cost by less than ``ftol`` (relative) or moves no parameter by more
    than ``xtol``. Returns x, the residuals there (m,) and the last Jacobian (m, n), at
    most one step from x.
    """
    R, t = np.empty((n + 1, 3, 3)), np.empty((n + 1, 3))
    x, xk = np.zeros(n), np.zeros(n)

    def at(xs: FloatArray) -> FloatArray:
        _session_alignment(xs, R0, t0, axis, R[0], t[0])
        out: FloatArray = session_residuals(R[:1], t[:1], row_frame, S_R, S_t, K, centers,
                                            duals, frames, points, weight)[0]
        return out

    r = at(x)
    m = r.shape[0]
    J = np.empty((m, n))
    lam = 1e-3
    for _ in range(max_iterations):
        for k in range(n):
            xk[:] = x
            xk[k] += step
            _session_alignment(xk, R0, t0, axis, R[k + 1], t[k + 1])
        moved = session_residuals(R[1:], t[1:], row_frame, S_R, S_t, K, centers, duals,
                                  frames, points, weight)
        for k in range(n):
            for i in range(m):
                J[i, k] = (moved[k, i] - r[i]) / step
        cost = float(r @ r)
        JtJ, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            dx, ok = _marquardt_step(JtJ, g, lam)
            if not ok:
                lam *= 4
                continue
            xk[:] = x + dx
            trial = at(xk)
            new = float(trial @ trial)
            if new <= cost:
                x, lam, improved = xk.copy(), max(lam / 3, 1e-9), True
                break
            lam *= 4
        if not improved:
            return x, r, J  # no step lowers the cost: a minimum
        r = trial
        if cost - new <= ftol * cost or np.abs(dx).max() <= xtol:
            return x, r, J
    return x, r, J


# --------------------------------------------------------- the session's fit with drift
@inline_kernel
def point_sigma(cost: float, m: int, used: float, correlation: float) -> float:
    """The boundary points' residual spread (px) behind the covariance of a fit.

    ``cost`` is the sum of the m squared point residuals, ``used`` the parameters the fit
    spent on them (the hat matrix's trace). The points carry the ellipses' independent
    noise, ``correlation`` points' worth to a component, and a parameter absorbs a
    component, not a point: ``cost`` is spread over ``m / correlation - used`` components
    (at least one), each worth ``correlation`` points. (Over ``m - used`` points, as before,
    a fit of 4-6 ellipses and 8-10 parameters came out about 1.15 times too narrow.)
    """
    components = max(m / correlation - used, 1.0)
    return float(np.sqrt(cost / components))


@inline_kernel
def singular(JtJ: FloatArray, condition: float) -> bool:
    """Whether a normal matrix (n, n) (symmetric, positive semi-definite) is singular.

    Its condition number, the largest eigenvalue over the smallest (``np.linalg.cond``'s
    for such a matrix, at 3/4 of its cost), reaches ``condition``; NaNs are singular.
    """
    if not np.all(np.isfinite(JtJ)):
        return True
    eig = np.linalg.eigvalsh(JtJ)
    return not (eig[0] > 0 and eig[-1] < condition * eig[0])


@inline_kernel
def _drifted_poses(x: FloatArray, na: int, basis: FloatArray, S_R: FloatArray,
                   S_t: FloatArray, R: FloatArray, t: FloatArray) -> None:
    """The frames' session poses (F, 3, 3), (F, 3), written, corrected at parameters x.

    Frame f's correction is rows ``6f:6f+6`` of ``basis @ x[na:]`` (``basis`` (6F, nc)): a
    rotation vector about the session's axes, then a shift (m), so that
    ``R[f] = exp([ρ]×) S_R[f]`` and ``t[f] = S_t[f] + shift``.
    """
    c = np.zeros(basis.shape[0])
    for i in range(basis.shape[0]):
        for j in range(basis.shape[1]):
            c[i] += basis[i, j] * x[na + j]
    for f in range(S_R.shape[0]):
        W = rodrigues(c[6 * f], c[6 * f + 1], c[6 * f + 2])
        for i in range(3):
            for j in range(3):
                R[f, i, j] = (W[3 * i] * S_R[f, 0, j] + W[3 * i + 1] * S_R[f, 1, j] +
                              W[3 * i + 2] * S_R[f, 2, j])
            t[f, i] = S_t[f, i] + c[6 * f + 3 + i]


@inline_kernel
def _turned(P_R: FloatArray, P_t: FloatArray, k: int, step: float
            ) -> tuple[FloatArray, FloatArray]:
    """Session poses (F, 3, 3), (F, 3) with component k of every frame's correction moved.

    k < 3: each frame turned by ``step`` about session axis k; else shifted by ``step``
    along axis k - 3.
    """
    R, t = P_R.copy(), P_t.copy()
    if k >= 3:
        t[:, k - 3] += step
        return R, t
    a, b = (k + 1) % 3, (k + 2) % 3  # [e_k]× P: row a gets -P[b], row b gets P[a]
    for f in range(P_R.shape[0]):
        for j in range(3):
            R[f, a, j] -= step * P_R[f, b, j]
            R[f, b, j] += step * P_R[f, a, j]
    return R, t


@kernel
def _drift_linearized(x: FloatArray, na: int, fit: Any, S_R: FloatArray, S_t: FloatArray,
                      basis: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    """The ellipses' residuals (m,) at parameters x and their Jacobian (m, na + nc).

    ``fit`` is ``(R0, t0, axis, row_frame, K, centers, duals, frames, points)``
    (:func:`session_drift_fit`'s). Forward differences of ``step``: the alignment's na
    parameters in one residual call, then the k-th component of every frame's correction at
    once in one call each (a correction changes only its frame's residuals), turned about
    the corrected pose (to first order in the correction, which stays small).
    """
    R0, t0, axis, row_frame, K, centers, duals, frames, points = fit
    F, T = S_R.shape[0], points.shape[1]
    m, nc = centers.shape[0] * T, basis.shape[1]
    ones = np.ones(centers.shape[0])
    P_R, P_t = np.empty((F, 3, 3)), np.empty((F, 3))
    _drifted_poses(x, na, basis, S_R, S_t, P_R, P_t)
    A_R, A_t = np.empty((na + 1, 3, 3)), np.empty((na + 1, 3))
    xk = np.empty(na)
    for k in range(na + 1):
        xk[:] = x[:na]
        if k:
            xk[k - 1] += step
        _session_alignment(xk, R0, t0, axis, A_R[k], A_t[k])
    out = session_residuals(A_R, A_t, row_frame, P_R, P_t, K, centers, duals, frames, points,
                            ones)
    r = out[0].copy()
    J = np.zeros((m, na + nc))
    for k in range(na):
        J[:, k] = (out[k + 1] - r) / step
    for k in range(6):
        R_k, t_k = _turned(P_R, P_t, k, step)
        moved = session_residuals(A_R[:1], A_t[:1], row_frame, R_k, t_k, K, centers, duals,
                                  frames, points, ones)[0]
        for i in range(m):
            d, at = (moved[i] - r[i]) / step, 6 * row_frame[i // T] + k
            for j in range(nc):
                J[i, na + j] += d * basis[at, j]
    return r, J


@kernel
def _drift_residuals(x: FloatArray, prior: FloatArray, na: int, fit: Any, S_R: FloatArray,
                     S_t: FloatArray, basis: FloatArray) -> FloatArray:
    """Every residual (m + p,) at parameters x: the ellipses', then ``prior @ x[na:]``."""
    R0, t0, axis, row_frame, K, centers, duals, frames, points = fit
    F, m = S_R.shape[0], centers.shape[0] * points.shape[1]
    P_R, P_t = np.empty((F, 3, 3)), np.empty((F, 3))
    _drifted_poses(x, na, basis, S_R, S_t, P_R, P_t)
    A_R, A_t = np.empty((1, 3, 3)), np.empty((1, 3))
    _session_alignment(x[:na], R0, t0, axis, A_R[0], A_t[0])
    out = np.empty(m + prior.shape[0])
    out[:m] = session_residuals(A_R, A_t, row_frame, P_R, P_t, K, centers, duals, frames,
                                points, np.ones(centers.shape[0]))[0]
    out[m:] = np.dot(prior, x[na:].copy())
    return out


@kernel
def _drift_steps(jac: FloatArray, JtJ: FloatArray, x: FloatArray, r: FloatArray,
                 prior: FloatArray, iterations: int, tolerance: float, na: int, fit: Any,
                 S_R: FloatArray, S_t: FloatArray, basis: FloatArray) -> FloatArray:
    """Damped Gauss-Newton steps on a fixed Jacobian; returns the last parameters (n,).

    ``jac`` (m + p, n) and its normal matrix ``JtJ``; from x (n,), whose residuals are r
    (:func:`_drift_residuals`). At most ``iterations`` steps, until one lowers the cost by
    less than ``tolerance`` (relative); the damping (Marquardt's scaling) ×10 after a step
    that does not lower the cost, ÷10 after one that does, up to 1e6.
    """
    cost, lam = float(r @ r), 1e-3
    for _ in range(iterations):
        g, before = np.dot(jac.T, r), cost
        while lam < 1e6:
            dx, ok = _marquardt_step(JtJ, g, lam)
            trial = _drift_residuals(x + dx, prior, na, fit, S_R, S_t, basis) if ok else r
            if ok and float(trial @ trial) < cost:
                x, r, cost, lam = x + dx, trial, float(trial @ trial), lam / 10
                break
            lam *= 10
        if cost > before * (1 - tolerance):
            break
    return x


@kernel
def session_drift_fit(na: int, R0: FloatArray, t0: FloatArray, axis: FloatArray,
                      row_frame: IntArray, S_R: FloatArray, S_t: FloatArray, K: FloatArray,
                      centers: FloatArray, duals: FloatArray, frames: FloatArray,
                      points: FloatArray, basis: FloatArray, unit_prior: FloatArray,
                      rounds: int, iterations: int, tolerance: float, step: float,
                      correlation: float, condition: float, sigma_tolerance: float
                      ) -> tuple[FloatArray, FloatArray, float]:
    """The alignment and the frames' drift corrections fitted together, in rounds.

    Parameters x (na + nc,): the alignment's (na = 4 about ``axis``, or 6, as
    :func:`session_levenberg_marquardt`'s, applied to (R0, t0)) then the corrections' free
    parameters (``basis`` (6F, nc), :func:`_drifted_poses`). Residuals: the ellipses' (m,
    :func:`~service.pose.scoring.session_residuals`, unweighted) at the alignment and the
    corrected session poses, then the random-walk prior's rows ``σ · unit_prior @ x[na:]``
    (``unit_prior`` (p, nc)), σ the ellipses' spread (:func:`point_sigma`).

    Each of ``rounds`` rounds at most linearizes at the current x (:func:`_drift_linearized`),
    sets σ (the first round: the rigid fit's, over na parameters; later ones: the fit's at
    x, over the hat matrix's trace, and none when JᵀJ is ``singular``, which ends the
    rounds) and takes :func:`_drift_steps` on that Jacobian, until a round finds σ moved by
    less than ``sigma_tolerance`` (relative) and the Gauss-Newton step at its linearization
    would lower the cost by less than ``tolerance`` (relative): x is then the fit, σ its own
    spread. Returns x, the last round's JᵀJ (prior rows included) and σ.
    """
    fit = (R0, t0, axis, row_frame, K, centers, duals, frames, points)
    m, nc, p = centers.shape[0] * points.shape[1], basis.shape[1], unit_prior.shape[0]
    x = np.zeros(na + nc)
    r_e, J_e = _drift_linearized(x, na, fit, S_R, S_t, basis, step)
    sigma = point_sigma(float(r_e @ r_e), m, na, correlation)  # the rigid fit's, to start
    jac = np.zeros((m + p, na + nc))
    JtJ = np.zeros((na + nc, na + nc))
    prior_normal = np.zeros((na + nc, na + nc))  # the prior rows' JᵀJ per unit σ²
    prior_normal[na:, na:] = np.dot(unit_prior.T, unit_prior)
    settled = False
    for round_ in range(rounds):
        if round_:  # linearized again where the last round ended
            r_e, J_e = _drift_linearized(x, na, fit, S_R, S_t, basis, step)
        ellipses_normal = np.dot(J_e.T, J_e)
        jac[:m], jac[m:, na:] = J_e, sigma * unit_prior
        JtJ = ellipses_normal + sigma**2 * prior_normal
        if round_:  # the ellipses' spread again, at the fit with drift, over the degrees
            # of freedom its parameters leave them (m minus the hat matrix's trace)
            if singular(JtJ, condition):
                break  # parameters the ellipses do not fix: no spread, no more rounds
            used = float(np.trace(np.linalg.solve(JtJ, ellipses_normal)))
            before, sigma = sigma, point_sigma(float(r_e @ r_e), m, used, correlation)
            settled = abs(sigma - before) <= sigma_tolerance * before
            jac[m:, na:] = sigma * unit_prior
            JtJ = ellipses_normal + sigma**2 * prior_normal
        prior = sigma * unit_prior
        r = np.concatenate((r_e, np.dot(prior, x[na:].copy())))
        if round_ and settled:
            g = np.dot(jac.T, r)  # the Gauss-Newton step's predicted decrease of the cost
            if float(g @ np.linalg.solve(JtJ, g)) <= tolerance * float(r @ r):
                break  # converged: no step the linearization offers, σ the fit's own
        x = _drift_steps(jac, JtJ, x, r, prior, iterations, tolerance, na, fit, S_R, S_t,
                         basis)
    return x, JtJ, sigma

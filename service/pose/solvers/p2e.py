"""P2E: full camera pose from two ellipse–ellipsoid pairs, assuming zero camera roll.

Gaudillière, Simon, Berger, "Perspective-2-Ellipsoid: Bridging the Gap Between Object
Detections and 3D Camera Poses", RA-L 2020 reduces the pose to one degree of freedom under two
assumptions and solves it by a 1-D search. Its text could not be read here; this is the
reconstruction of ``docs/algorithms.md`` §4, with these assumptions:

* (A1) zero roll: the camera's x axis is horizontal (orthogonal to the scene's ``up``), so
  ``R_wc`` depends on yaw ψ (about ``up``) and pitch φ only;
* (A2) the two ellipse centres are the images of the two ellipsoid centres, so the segment
  ``L = c₂ - c₁`` lies in the plane spanned by the two rays ``d₁, d₂``:
  ``(R_wc(ψ, φ) (d₁ × d₂)) · L = 0``, which for a fixed φ reads ``α cos ψ + β sin ψ + γ = 0``
  (0 or 2 yaws).

For each pitch on a grid and each yaw branch, P1E gives one camera centre per pair; the pose
is consistent where the two centres agree. Local minima of ``‖E₁ - E₂‖`` along φ, refined by
parabolic interpolation, are the candidates (their centre is the mean of ``E₁, E₂``). A2 only
holds approximately (ellipse centres are not projected centres), so candidates are close,
not exact: the caller refines them on all inliers.

Preconditions: ``up`` is the scene's vertical; the camera roll is small; the two ellipsoid
centres are not aligned with the camera.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.jit import inline_kernel, kernel
from service.geometry.rigid import basis_with_last
from service.geometry.small import cross3, inverse3, matvec3, normalized
from service.geometry.types import FloatArray
from service.pose.scoring import camera_matrix, object_arrays, project_params
from service.pose.solvers.p1e import p1e_one

#: Pitch grid of the first scan (radians): -85° to 85° every 2°. Its minima only seed the
#: re-scans; on 4800 generated sessions without up (bench/session.py's, seeds 0-2) and
#: bench-pose's P2E frames, a grid of 0.5° (and ±10° re-scans, 3 of them) gave the same
#: verdicts and refined errors in 4 times the time.
PITCH_GRID = np.radians(np.arange(-85.0, 85.0 + 1e-9, 2.0))
#: The re-scans after a centre correction look ±3° around the candidate's pitch, every 0.25°.
LOCAL_WINDOW = np.radians(np.arange(-3.0, 3.0 + 1e-9, 0.25))


def zero_roll_rotation(yaw: FloatArray, pitch: FloatArray, up: FloatArray) -> FloatArray:
    """``R_wc`` (..., 3, 3) of an OpenCV camera with the given yaw and pitch and zero roll.

    Forward ``z = cos φ (cos ψ e₁ + sin ψ e₂) + sin φ up``; right ``x = (z × up) / |z × up|``;
    down ``y = z × x``. The columns of ``R_wc`` are x, y, z in world coordinates.
    """
    yaw, pitch = np.broadcast_arrays(np.asarray(yaw, dtype=float), np.asarray(pitch, dtype=float))
    out = _zero_roll_batch(np.ascontiguousarray(yaw.ravel()), np.ascontiguousarray(pitch.ravel()),
                           basis_with_last(up))
    return out.reshape(*yaw.shape, 3, 3)


@kernel
def _zero_roll_batch(yaw: FloatArray, pitch: FloatArray, basis: FloatArray) -> FloatArray:
    out = np.empty((yaw.shape[0], 3, 3))
    for k in range(yaw.shape[0]):
        _zero_roll(yaw[k], pitch[k], basis, out[k])
    return out


@inline_kernel
def _zero_roll(yaw: float, pitch: float, basis: FloatArray, out: FloatArray) -> None:
    """:func:`zero_roll_rotation` of one yaw and pitch into out (3, 3).

    ``basis`` is :func:`service.geometry.rigid.basis_with_last` of ``up``. In it, right is
    ``(sin ψ, -cos ψ, 0)``, down ``(sin φ cos ψ, sin φ sin ψ, -cos φ)`` and forward
    ``(cos φ cos ψ, cos φ sin ψ, sin φ)``.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    for i in range(3):
        out[i, 0] = basis[0, i] * s - basis[1, i] * c
        out[i, 1] = basis[0, i] * sp * c + basis[1, i] * sp * s - basis[2, i] * cp
        out[i, 2] = basis[0, i] * cp * c + basis[1, i] * cp * s + basis[2, i] * sp


@kernel
def _scan(grid: FloatArray, basis: FloatArray, normal: FloatArray, segment: FloatArray,
          centers: FloatArray, R_e: FloatArray, axes: FloatArray, params: FloatArray,
          K: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Costs (G, 2), yaws (G, 2) and P1E camera centres (G, 2, 2, 3) along a pitch grid (G,).

    For each pitch φ, A2 reads ``α cos ψ + β sin ψ + γ = 0`` (the two yaw branches
    ``atan2(β, α) ± acos(-γ / hypot(α, β))``, none when ``|γ| > hypot(α, β)``), with the
    camera-frame normal of the rays' plane and the segment between the ellipsoid centres
    written in the world basis; each branch's two P1E centres give the cost ``|E₁ - E₂|``.
    """
    G = grid.shape[0]
    cost, yaw = np.full((G, 2), np.inf), np.full((G, 2), np.nan)
    out = np.full((G, 2, 2, 3), np.nan)
    L = matvec3(basis, segment)
    R = np.empty((3, 3))
    for g in range(G):
        _zero_roll(0.0, grid[g], basis, R)
        n0 = matvec3(basis, matvec3(R, normal))
        alpha = L[0] * n0[0] + L[1] * n0[1]
        beta = L[1] * n0[0] - L[0] * n0[1]
        gamma = L[2] * n0[2]
        amp = np.hypot(alpha, beta)
        if not abs(gamma) <= amp or amp == 0:
            continue
        spread = np.arccos(min(max(-gamma / amp, -1.0), 1.0))
        base = np.arctan2(beta, alpha)
        for b in range(2):
            yaw[g, b] = base + spread if b == 0 else base - spread
            _zero_roll(yaw[g, b], grid[g], basis, R)
            ok = True
            for k in range(2):
                ok &= p1e_one(R, centers[k], R_e[k], axes[k], params[k], K, out[g, b, k])
            if ok:
                d = out[g, b, 0] - out[g, b, 1]
                cost[g, b] = np.sqrt(np.sum(d * d))
    return cost, yaw, out


@kernel
def _minima(cost: FloatArray, yaw: FloatArray, centers: FloatArray, grid: FloatArray,
            basis: FloatArray, max_candidates: int
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Local minima of cost (G, 2) along the pitch grid, refined by parabolic interpolation.

    Returns costs (n,), ``R_wc`` (n, 3, 3) and camera centres (n, 3) of at most
    ``max_candidates`` minima, best first (ties in grid order).
    """
    G = grid.shape[0]
    step = grid[1] - grid[0] if G > 1 else 0.0
    f_cost, f_R, f_C = np.empty(2 * G), np.empty((2 * G, 3, 3)), np.empty((2 * G, 3))
    n = 0
    for b in range(2):
        c = cost[:, b]
        for i in range(1, G - 1):
            if not (np.isfinite(c[i]) and c[i] <= c[i - 1] and c[i] <= c[i + 1]):
                continue
            denom = c[i - 1] - 2 * c[i] + c[i + 1]
            shift = 0.5 * (c[i - 1] - c[i + 1]) / denom if np.isfinite(denom) and denom > 0 \
                else 0.0
            shift = min(max(shift, -1.0), 1.0)
            j = i + 1 if shift > 0 else i - 1
            frac = abs(shift) if np.isfinite(yaw[j, b]) and np.isfinite(c[j]) else 0.0
            mean_i = (centers[i, b, 0] + centers[i, b, 1]) / 2
            if frac == 0.0:
                yaw_i, pitch_i, center = yaw[i, b], grid[i], mean_i
            else:
                d = yaw[j, b] - yaw[i, b]
                yaw_i = yaw[i, b] + frac * np.arctan2(np.sin(d), np.cos(d))
                pitch_i = grid[i] + shift * step
                center = (1 - frac) * mean_i + frac * (centers[j, b, 0] + centers[j, b, 1]) / 2
            _zero_roll(yaw_i, pitch_i, basis, f_R[n])
            f_cost[n], f_C[n] = c[i], center
            n += 1
    order = np.argsort(f_cost[:n], kind="mergesort")[:max_candidates]
    return f_cost[order], f_R[order], f_C[order]


@kernel
def _search(ray_centers: FloatArray, grid: FloatArray, centers: FloatArray, R_e: FloatArray,
            axes: FloatArray, params: FloatArray, K: FloatArray, K_inv: FloatArray,
            basis: FloatArray, max_candidates: int
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One scan over the pitch ``grid`` (G,) with the rays through ``ray_centers`` (2, 2).

    Returns the costs, ``R_wc`` and camera centres of the local minima, best first.
    """
    r0 = matvec3(K_inv, (ray_centers[0, 0], ray_centers[0, 1], 1.0))
    r1 = matvec3(K_inv, (ray_centers[1, 0], ray_centers[1, 1], 1.0))
    normal = np.array(normalized(cross3(r0, r1)))
    cost, yaw, out = _scan(grid, basis, normal, centers[1] - centers[0], centers, R_e, axes,
                           params, K)
    return _minima(cost, yaw, out, grid, basis, max_candidates)


@kernel
def _centre_offsets(R_wc: FloatArray, center: FloatArray, K: FloatArray, centers: FloatArray,
                    duals: FloatArray, frames: FloatArray) -> tuple[FloatArray, bool]:
    """Projected ellipse centres minus projected ellipsoid centres (2, 2) px at a pose.

    Also returns whether both outlines are real ellipses there.
    """
    R = R_wc.T.copy()
    t = np.empty(3)
    for i in range(3):
        t[i] = -(R[i, 0] * center[0] + R[i, 1] * center[1] + R[i, 2] * center[2])
    P = camera_matrix(K, R, t)
    offsets = np.empty((2, 2))
    q = np.empty(7)
    for k in range(2):
        project_params(P, R, t, centers[k], duals[k], frames[k], q)
        if not np.isfinite(q[0]):
            return offsets, False
        x = matvec3(P, centers[k])  # P [X; 1] = P[:, :3] X + P[:, 3]
        z = x[2] + P[2, 3]
        offsets[k, 0] = q[0] - (x[0] + P[0, 3]) / z
        offsets[k, 1] = q[1] - (x[1] + P[1, 3]) / z
    return offsets, True


@kernel
def _p2e(centers: FloatArray, R_e: FloatArray, axes: FloatArray, params: FloatArray,
         K: FloatArray, basis: FloatArray, grid: FloatArray, window: FloatArray,
         max_candidates: int, iterations: int) -> tuple[FloatArray, FloatArray]:
    """The whole solver (see :func:`p2e`); returns ``R_wc`` (C, 3, 3) and centres (C, 3)."""
    K_inv = inverse3(K)
    duals, frames = object_arrays(centers, axes, R_e)
    observed = params[:, :2].copy()
    costs, Rs, Cs = _search(observed, grid, centers, R_e, axes, params, K, K_inv, basis,
                            max_candidates)
    n = costs.shape[0]
    for k in range(n):
        R, C = Rs[k].copy(), Cs[k].copy()
        for _ in range(iterations):
            offsets, ok = _centre_offsets(R, C, K, centers, duals, frames)
            if not ok:
                break
            # Pitch of the forward axis (R's third column) above the horizontal (basis[2] = up).
            sin_pitch = R[0, 2] * basis[2, 0] + R[1, 2] * basis[2, 1] + R[2, 2] * basis[2, 2]
            pitch = np.arcsin(min(max(sin_pitch, -1.0), 1.0))
            c2, R2, C2 = _search(observed - offsets, pitch + window, centers, R_e, axes, params,
                                 K, K_inv, basis, max_candidates)
            if c2.shape[0] == 0:
                break
            best, j = np.inf, 0
            for m in range(c2.shape[0]):
                d = np.sqrt(np.sum((R2[m] - R) ** 2))
                if d < best:
                    best, j = d, m
            costs[k], R, C = c2[j], R2[j].copy(), C2[j].copy()
        Rs[k], Cs[k] = R, C
    order = np.argsort(costs, kind="mergesort")
    return Rs[order], Cs[order]


def p2e(ellipsoids: Ellipsoid, ellipses: Ellipse, K: FloatArray, up: FloatArray,
        max_candidates: int = 4, iterations: int = 2) -> tuple[FloatArray, FloatArray]:
    """Candidate poses from two pairs (ellipsoid i ↔ ellipse i, i = 0, 1).

    A2 is corrected iteratively: at each candidate pose, the offsets between the projected
    ellipse centres and the projected ellipsoid centres are removed from the detected centres
    and the search is run again (±3° around the candidate's pitch), keeping the minimum
    closest to the candidate. At the true pose the corrected centres are exact, so the
    iteration has the truth as a fixed point. Compiled: one kernel call.

    Args:
        ellipsoids: (2,) world ellipsoids.
        ellipses: (2,) their detected ellipses (px, undistorted).
        K: (3, 3) intrinsics.
        up: (3,) the scene's vertical.
        max_candidates: keep at most this many minima, best first.
        iterations: centre-offset corrections per candidate.

    Returns:
        ``R_world_from_cam`` (C, 3, 3) and camera centres (C, 3), C <= ``max_candidates``.
    """
    c = np.ascontiguousarray
    return _p2e(c(ellipsoids.center, dtype=float), c(ellipsoids.R, dtype=float),
                c(ellipsoids.axes, dtype=float), c(ellipses.as_params(), dtype=float),
                c(K, dtype=float), basis_with_last(up), PITCH_GRID, LOCAL_WINDOW,
                int(max_candidates), int(iterations))

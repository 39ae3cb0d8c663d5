"""P2E: full camera pose from two ellipse–ellipsoid pairs, assuming zero camera roll.

Gaudillière, Simon, Berger, "Perspective-2-Ellipsoid: Bridging the Gap Between Object
Detections and 3D Camera Poses", RA-L 2020 reduces the pose to one degree of freedom under two
assumptions and solves it by a 1-D search. Its text could not be read here; this is the
reconstruction of ``algorithms.md`` §4, with these assumptions:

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
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from service.geometry.jit import inline_kernel, kernel
from service.geometry.rigid import Rigid3
from service.geometry.small import matvec3
from service.geometry.types import FloatArray
from service.pose.solvers.p1e import p1e_one

#: Pitch grid of the first scan (radians): -85° to 85° every 0.5°.
PITCH_GRID = np.radians(np.arange(-85.0, 85.0 + 1e-9, 0.5))
#: The re-scans after a centre correction look ±10° around the candidate's pitch, every 0.25°.
LOCAL_WINDOW = np.radians(np.arange(-10.0, 10.0 + 1e-9, 0.25))


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a × b`` over the last axis (3,), written out: ``np.cross`` costs ~20 µs a call."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def _world_basis(up: FloatArray) -> FloatArray:
    """Rows e₁, e₂, up: a right-handed orthonormal basis of the world with ``up`` last."""
    u = np.asarray(up, dtype=float) / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - (helper @ u) * u
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, _cross(u, e1), u])


def zero_roll_rotation(yaw: FloatArray, pitch: FloatArray, up: FloatArray) -> FloatArray:
    """``R_wc`` (..., 3, 3) of an OpenCV camera with the given yaw and pitch and zero roll.

    Forward ``z = cos φ (cos ψ e₁ + sin ψ e₂) + sin φ up``; right ``x = (z × up) / |z × up|``;
    down ``y = z × x``. The columns of ``R_wc`` are x, y, z in world coordinates.
    """
    yaw, pitch = np.broadcast_arrays(np.asarray(yaw, dtype=float), np.asarray(pitch, dtype=float))
    out = np.empty((yaw.size, 3, 3))
    basis = _world_basis(up)
    for k, (psi, phi) in enumerate(zip(yaw.ravel().tolist(), pitch.ravel().tolist(), strict=True)):
        _zero_roll(psi, phi, basis, out[k])
    return out.reshape(*yaw.shape, 3, 3)


@inline_kernel
def _zero_roll(yaw: float, pitch: float, basis: FloatArray, out: FloatArray) -> None:
    """:func:`zero_roll_rotation` of one yaw and pitch into out (3, 3).

    ``basis`` comes from :func:`_world_basis`. In it, right is ``(sin ψ, -cos ψ, 0)``, down
    ``(sin φ cos ψ, sin φ sin ψ, -cos φ)`` and forward ``(cos φ cos ψ, cos φ sin ψ, sin φ)``.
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


def p2e(ellipsoids: Ellipsoid, ellipses: Ellipse, K: FloatArray, up: FloatArray,
        max_candidates: int = 4, iterations: int = 3) -> tuple[FloatArray, FloatArray]:
    """Candidate poses from two pairs (ellipsoid i ↔ ellipse i, i = 0, 1).

    A2 is corrected iteratively: at each candidate pose, the offsets between the projected
    ellipse centres and the projected ellipsoid centres are removed from the detected centres
    and the search is run again, keeping the minimum closest to the candidate. At the true
    pose the corrected centres are exact, so the iteration has the truth as a fixed point.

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
    costs, Rs, Cs = _search(ellipsoids, ellipses, ellipses.center, K, up, max_candidates,
                            PITCH_GRID)
    out = []
    for cost, R, C in zip(costs, Rs, Cs, strict=True):
        for _ in range(iterations):
            offsets = _centre_offsets(ellipsoids, K, R, C)
            if offsets is None:
                break
            pitch = np.arcsin(np.clip(R[:, 2] @ (up / np.linalg.norm(up)), -1.0, 1.0))
            c2, R2, C2 = _search(ellipsoids, ellipses, ellipses.center - offsets, K, up,
                                 max_candidates, pitch + LOCAL_WINDOW)
            if len(R2) == 0:
                break
            j = int(np.argmin(np.linalg.norm(R2 - R, axis=(1, 2))))
            cost, R, C = c2[j], R2[j], C2[j]
        out.append((cost, R, C))
    out.sort(key=lambda f: f[0])
    if not out:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack([f[1] for f in out]), np.stack([f[2] for f in out])


def _centre_offsets(ellipsoids: Ellipsoid, K: FloatArray, R_wc: FloatArray,
                    center: FloatArray) -> FloatArray | None:
    """Projected ellipse centres minus projected ellipsoid centres (2, 2) px at a pose."""
    cam_from_world = Rigid3(R_wc.T, -R_wc.T @ center)
    proj = project_ellipsoids(ellipsoids, K, cam_from_world)
    if not proj.valid.all():
        return None
    x = cam_from_world.apply(ellipsoids.center) @ K.T
    return np.asarray(proj.ellipses.center - x[:, :2] / x[:, 2:])


def _search(ellipsoids: Ellipsoid, ellipses: Ellipse, ray_centers: FloatArray, K: FloatArray,
            up: FloatArray, max_candidates: int, grid: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One scan over the pitch ``grid`` (G,) with the rays through ``ray_centers`` (2, 2).

    Returns the costs, ``R_wc`` and camera centres of the local minima, best first.
    """
    K_inv = np.linalg.inv(K)
    rays = np.c_[ray_centers, np.ones(2)] @ K_inv.T
    normal = _cross(rays[0], rays[1])
    normal /= np.linalg.norm(normal)
    c = np.ascontiguousarray
    cost, yaw, centers = _scan(c(grid, dtype=float), _world_basis(up), c(normal),
                               c(ellipsoids.center[1] - ellipsoids.center[0]),
                               c(ellipsoids.center), c(ellipsoids.R), c(ellipsoids.axes),
                               c(ellipses.as_params()), c(K, dtype=float))
    return _minima(cost, yaw, centers, up, max_candidates, grid)


def _minima(cost: FloatArray, yaw: FloatArray, centers: FloatArray, up: FloatArray,
            max_candidates: int, grid: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Local minima of cost (P, 2) along the pitch grid, refined by parabolic interpolation."""
    found: list[tuple[float, FloatArray, FloatArray]] = []
    step = grid[1] - grid[0]
    for b in range(2):
        c = cost[:, b]
        inner = np.flatnonzero(np.isfinite(c[1:-1]) & (c[1:-1] <= c[:-2]) & (c[1:-1] <= c[2:])) + 1
        for i in inner:
            denom = c[i - 1] - 2 * c[i] + c[i + 1]
            shift = 0.5 * (c[i - 1] - c[i + 1]) / denom if np.isfinite(denom) and denom > 0 else 0.0
            shift = float(np.clip(shift, -1.0, 1.0))
            j = i + (1 if shift > 0 else -1)
            frac = abs(shift) if np.isfinite(yaw[j, b]) and np.isfinite(c[j]) else 0.0
            if frac == 0.0:
                yaw_i, pitch_i, center = yaw[i, b], grid[i], centers[i, b].mean(0)
            else:
                yaw_i = yaw[i, b] + frac * np.angle(np.exp(1j * (yaw[j, b] - yaw[i, b])))
                pitch_i = grid[i] + shift * step
                center = (1 - frac) * centers[i, b].mean(0) + frac * centers[j, b].mean(0)
            R = zero_roll_rotation(np.array(yaw_i), np.array(pitch_i), up)
            found.append((float(c[i]), R, center))
    found.sort(key=lambda f: f[0])
    found = found[:max_candidates]
    if not found:
        return np.zeros(0), np.zeros((0, 3, 3)), np.zeros((0, 3))
    return (np.array([f[0] for f in found]), np.stack([f[1] for f in found]),
            np.stack([f[2] for f in found]))

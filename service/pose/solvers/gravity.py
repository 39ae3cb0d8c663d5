"""Poses with a known gravity direction: roll and pitch known, yaw and position free.

An accelerometer (ARKit, ARCore, any phone) gives the direction of gravity in the camera
frame, ``g`` (unit, pointing down). With the scene's ``up``, every ``cam_from_world``
rotation consistent with it is ``R_cw(ψ) = A Rz(ψ) U``: ``U`` turns the world so that ``up``
is z (:func:`service.geometry.rigid.basis_with_last` of ``up``), ``Rz(ψ)`` is the free yaw
about it and ``A`` is a fixed rotation with ``A (-z) = g``. Four unknowns remain (ψ and the camera
centre ``E``), so:

* **two objects** (:func:`gravity_two_point`): the two ellipse centres taken as the images
  of the two ellipsoid centres (as P3P does) give, with ``λᵢ vᵢ = Rz(ψ) (X'ᵢ - E')`` in the
  gravity-aligned frame (``vᵢ = Aᵀ fᵢ``, ``X' = U X``), the vertical equation
  ``λ₁ v₁z - λ₂ v₂z = (X'₁ - X'₂)z`` (a line in ``(λ₁, λ₂)``) and the horizontal one
  ``|λ₁ v₁h - λ₂ v₂h| = |(X'₁ - X'₂)h|`` (a rotation keeps lengths): a quadratic along the
  line, 0-2 poses whatever the camera roll;
* **one object** (:func:`gravity_one_ellipse`): for each yaw on a grid the rotation is known
  and P1E gives the camera centre; the scoring picks the yaw whose projection fits the
  ellipse's shape, the refinement polishes it.

Both are approximate (ellipse centres are not projected centres; a yaw grid); the caller
refines on all inliers with the gravity kept as a prior.
"""

from __future__ import annotations

import numpy as np

from service.geometry.rigid import basis_with_last
from service.geometry.types import BoolArray, FloatArray
from service.pose.solvers.p1e import p1e_arrays

#: Yaws tried per pair by the one-object solver (radians): every 3°.
YAW_GRID = np.radians(np.arange(0.0, 360.0, 3.0))


def gravity_alignment(down_cam: FloatArray, up: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``A`` and ``U`` (3, 3 each) of the module: ``R_cw(ψ) = A Rz(ψ) U`` maps ``-up`` to g.

    Args:
        down_cam: (3,) gravity in the camera frame (OpenCV axes), any non-zero norm.
        up: (3,) the scene's up in the world frame.
    """
    # Columns of A: images of x, y, z; z goes to -g, x and y complete a right-handed frame.
    A = basis_with_last(-np.asarray(down_cam, dtype=float)).T
    return A, basis_with_last(up)


def yaw_rotations(yaw: FloatArray, A: FloatArray, U: FloatArray) -> FloatArray:
    """``R_cw(ψ) = A Rz(ψ) U`` (..., 3, 3) for yaws (...)."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros((*np.shape(yaw), 3, 3))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1] = c, -s, s, c
    Rz[..., 2, 2] = 1.0
    return A @ Rz @ U


def gravity_two_point(bearings: FloatArray, points: FloatArray, down_cam: FloatArray,
                      up: FloatArray) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Poses from two bearing-point pairs and gravity, for B samples.

    Args:
        bearings: (B, 2, 3) camera-frame rays of the two image points, any length.
        points: (B, 2, 3) the two world points.
        down_cam: (3,) gravity in the camera frame.
        up: (3,) the scene's up.

    Returns:
        R (B, 2, 3, 3), t (B, 2, 3) of ``cam_from_world`` and valid (B, 2) (the two roots of
        the quadratic; a root is valid when real with both depths positive).
    """
    A, U = gravity_alignment(down_cam, up)
    f = bearings / np.linalg.norm(bearings, axis=-1, keepdims=True)
    v = f @ A  # rows vᵢ = Aᵀ fᵢ
    X = points @ U.T
    d = X[:, 0] - X[:, 1]
    v1, v2 = v[:, 0], v[:, 1]
    # The line λ₁ v₁z - λ₂ v₂z = dz: λ = λ0 + s n.
    norm2 = v1[:, 2] ** 2 + v2[:, 2] ** 2
    safe = np.where(norm2 > 1e-18, norm2, 1.0)
    lam0 = d[:, 2, None] * np.stack([v1[:, 2], -v2[:, 2]], axis=1) / safe[:, None]
    n = np.stack([v2[:, 2], v1[:, 2]], axis=1) / np.sqrt(safe)[:, None]
    w0 = lam0[:, :1] * v1[:, :2] - lam0[:, 1:] * v2[:, :2]
    wn = n[:, :1] * v1[:, :2] - n[:, 1:] * v2[:, :2]
    a = np.sum(wn * wn, axis=1)
    b = 2 * np.sum(w0 * wn, axis=1)
    c = np.sum(w0 * w0, axis=1) - np.sum(d[:, :2] ** 2, axis=1)
    disc = b * b - 4 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    a_safe = np.where(a > 1e-18, a, 1.0)
    s = np.stack([(-b + root), (-b - root)], axis=1) / (2 * a_safe[:, None])  # (B, 2)
    lam = lam0[:, None, :] + s[..., None] * n[:, None, :]  # (B, 2 roots, 2 depths)
    w = lam[..., :1] * v1[:, None, :2] - lam[..., 1:] * v2[:, None, :2]  # Rz(ψ) d_h
    dh = d[:, None, :2]
    yaw = np.arctan2(dh[..., 0] * w[..., 1] - dh[..., 1] * w[..., 0],
                     np.sum(dh * w, axis=-1))
    R = yaw_rotations(yaw, A, U)  # (B, 2, 3, 3)
    # E = X₁ - R_cwᵀ λ₁ f₁ (world frame).
    ray = lam[..., :1] * f[:, None, 0]  # (B, 2, 3) camera-frame vector to point 1
    E = points[:, None, 0] - np.einsum("brji,brj->bri", R, ray)
    t = -np.einsum("brij,brj->bri", R, E)
    valid = (((disc >= 0) & (a > 1e-18) & (norm2 > 1e-18))[:, None]
             & (lam > 1e-9).all(axis=-1) & np.isfinite(t).all(axis=-1))
    return R, t, valid


def gravity_one_ellipse(centers: FloatArray, R_e: FloatArray, axes: FloatArray,
                        params: FloatArray, K: FloatArray, down_cam: FloatArray,
                        up: FloatArray, yaws: FloatArray = YAW_GRID
                        ) -> tuple[FloatArray, FloatArray]:
    """Poses of N single pairs over a yaw grid: R (V, 3, 3), t (V, 3) of the valid ones.

    Args:
        centers: (N, 3) the ellipsoids' centres.
        R_e: (N, 3, 3) their rotations (columns = axes).
        axes: (N, 3) their semi-axes.
        params: (N, 5) their observed ellipses ``[cx, cy, a, b, angle]``.
        K: (3, 3) intrinsics.
        down_cam: (3,) gravity in the camera frame.
        up: (3,) the scene's up.
        yaws: (Y,) the yaw grid; each pair gives up to Y poses (P1E at each yaw).
    """
    A, U = gravity_alignment(down_cam, up)
    R_cw = yaw_rotations(np.asarray(yaws, dtype=float), A, U)  # (Y, 3, 3)
    N, Y = len(centers), len(yaws)
    R_wc = np.swapaxes(np.broadcast_to(R_cw, (N, Y, 3, 3)), -1, -2).reshape(-1, 3, 3)
    rep = np.repeat(np.arange(N), Y)
    E, ok = p1e_arrays(R_wc, centers[rep], R_e[rep], axes[rep], params[rep], K)
    R = np.ascontiguousarray(np.swapaxes(R_wc[ok], -1, -2))
    return R, -np.einsum("hij,hj->hi", R, E[ok])

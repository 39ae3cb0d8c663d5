"""3D ellipsoids as dual quadrics, and their projection into a camera.

An ellipsoid is ``center`` (3,) m, semi-axes ``axes`` (3,) m and ``R`` (3, 3) whose columns
are its axes in world coordinates (``x_world = R @ x_local + center``). Its dual quadric is
``Q* = T diag(a², b², c², -1) Tᵀ`` with ``T = [[R, center], [0, 1]]``, i.e.
``Q* = [[S₃ - c cᵀ, -c], [-cᵀ, -1]]``, ``S₃ = R diag(a², b², c²) Rᵀ``.

Through ``P = K [R_cw | t_cw]`` its outline is the ellipse with dual conic ``C* ∝ P Q* Pᵀ``.
That conic is a real ellipse of the image only if the camera centre lies outside the ellipsoid
and the whole ellipsoid lies in front of the camera (the principal plane, third row of ``P``,
misses it and the centre has positive depth). :func:`project_ellipsoids` checks these.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.geometry.camera import projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3, is_rotation
from service.geometry.types import BoolArray, FloatArray, as_float_array


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """A batch of ellipsoids.

    Attributes:
        center: (..., 3) m, world frame.
        axes: (..., 3) semi-axes in m, > 0, in the order of ``R``'s columns.
        R: (..., 3, 3) rotation whose columns are the axes' directions in the world.
    """

    center: FloatArray
    axes: FloatArray
    R: FloatArray

    def __init__(self, center: Any, axes: Any, R: Any) -> None:
        center = as_float_array(center, (3,), "center")
        axes = as_float_array(axes, (3,), "axes")
        R = as_float_array(R, (3, 3), "R")
        shape = np.broadcast_shapes(center.shape[:-1], axes.shape[:-1], R.shape[:-2])
        if np.any(axes <= 0):
            raise ValueError("axes: semi-axes must be > 0")
        if not is_rotation(R):
            raise ValueError("R: must be orthonormal with det +1")
        object.__setattr__(self, "center", np.broadcast_to(center, (*shape, 3)).copy())
        object.__setattr__(self, "axes", np.broadcast_to(axes, (*shape, 3)).copy())
        object.__setattr__(self, "R", np.broadcast_to(R, (*shape, 3, 3)).copy())

    @property
    def shape(self) -> tuple[int, ...]:
        """Batch shape."""
        return tuple(self.center.shape[:-1])

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("a single ellipsoid has no length")
        return self.shape[0]

    def __getitem__(self, index: Any) -> Ellipsoid:
        # Parts of a valid batch are valid: no second check (this is on the pose path).
        out = object.__new__(Ellipsoid)
        for name in ("center", "axes", "R"):
            object.__setattr__(out, name, np.asarray(getattr(self, name)[index]))
        return out

    @classmethod
    def stack(cls, ellipsoids: list[Ellipsoid]) -> Ellipsoid:
        """Stack ellipsoids of one batch shape along a new first axis."""
        return cls(np.stack([e.center for e in ellipsoids]), np.stack([e.axes for e in ellipsoids]),
                   np.stack([e.R for e in ellipsoids]))

    def shape_matrix(self) -> FloatArray:
        """``S₃ = R diag(a², b², c²) Rᵀ`` (..., 3, 3)."""
        return np.asarray((self.R * (self.axes**2)[..., None, :]) @ np.swapaxes(self.R, -1, -2))

    def as_dual_quadric(self) -> FloatArray:
        """Dual quadric ``Q*`` (..., 4, 4), normalized so that ``Q*[3, 3] == -1``."""
        c = self.center
        Q = np.empty((*self.shape, 4, 4))
        Q[..., :3, :3] = self.shape_matrix() - c[..., :, None] * c[..., None, :]
        Q[..., :3, 3] = -c
        Q[..., 3, :3] = -c
        Q[..., 3, 3] = -1.0
        return Q

    @classmethod
    def from_dual_quadric(cls, dual: FloatArray) -> Ellipsoid:
        """Ellipsoids from dual quadrics (..., 4, 4) of any scale and sign.

        The axes come out in ascending order of length; ``R`` is made a proper rotation.
        Raises ``ValueError`` when a matrix is not a real ellipsoid.
        """
        Q = as_float_array(dual, (4, 4), "dual quadric")
        Q = (Q + np.swapaxes(Q, -1, -2)) / 2
        scale = -Q[..., 3, 3]
        if np.any(np.abs(scale) <= 1e-12 * np.abs(Q).max(axis=(-1, -2))):
            raise ValueError("dual quadric: Q*[3, 3] vanishes (not an ellipsoid)")
        Q = Q / scale[..., None, None]
        c = -Q[..., :3, 3]
        S = Q[..., :3, :3] + c[..., :, None] * c[..., None, :]
        lam, V = np.linalg.eigh(S)
        if np.any(lam <= 0):
            raise ValueError("dual quadric: not positive definite (not a real ellipsoid)")
        V[..., :, 2] *= np.sign(np.linalg.det(V))[..., None]
        return cls(c, np.sqrt(lam), V)

    def contains(self, x_in_world: FloatArray) -> BoolArray:
        """Whether points (..., 3) lie strictly inside (broadcast against the batch)."""
        d = np.asarray(x_in_world, dtype=float) - self.center
        local = np.einsum("...ji,...j->...i", self.R, d) / self.axes
        return np.asarray(np.sum(local**2, -1) < 1.0)

    def volume_iou(self, other: Ellipsoid, rng: np.random.Generator,
                   n: int = 200_000) -> float:
        """Monte Carlo volume IoU of two single ellipsoids (n points in their joint box).

        The standard error is about ``sqrt(IoU (1 - IoU) / (n · share))`` with ``share`` the
        union's part of the box: ~0.002 for n = 200 000 and similar ellipsoids.
        """
        reach = max(float(self.axes.max()), float(other.axes.max()))
        lo = np.minimum(self.center, other.center) - reach
        hi = np.maximum(self.center, other.center) + reach
        pts = rng.uniform(lo, hi, (n, 3))
        a, b = self.contains(pts), other.contains(pts)
        union = int(np.sum(a | b))
        return float(np.sum(a & b) / union) if union else 0.0

    def surface_points(self, n_theta: int, n_phi: int) -> FloatArray:
        """Points on the surface (..., n_theta * n_phi, 3) on a latitude-longitude grid."""
        theta = np.linspace(0, np.pi, n_theta)
        phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
        th, ph = (g.ravel() for g in np.meshgrid(theta, phi, indexing="ij"))
        unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
        local = unit * self.axes[..., None, :]
        return np.asarray(local @ np.swapaxes(self.R, -1, -2) + self.center[..., None, :])


@dataclass(frozen=True)
class Projection:
    """Outlines of ellipsoids in one image.

    Attributes:
        ellipses: (N,) ellipses; NaN placeholders where ``valid`` is False.
        valid: (N,) the outline is a real ellipse: camera outside the ellipsoid and the
            whole ellipsoid in front of the camera.
        in_front: (N,) the whole ellipsoid lies in front of the camera (depth > 0).
        camera_outside: (N,) the camera centre lies outside the ellipsoid.
    """

    ellipses: Ellipse
    valid: BoolArray
    in_front: BoolArray
    camera_outside: BoolArray


def project_ellipsoids(ellipsoids: Ellipsoid, K: FloatArray, cam_from_world: Rigid3) -> Projection:
    """Project ellipsoids (...) through ``P = K [R | t]`` (vectorized over the batch).

    ``C* = P Q* Pᵀ``; with ``Q*[3,3] = -1``, ``C*[2,2] = p₃ᵀ Q* p₃`` is negative iff the
    principal plane ``p₃`` (the plane through the camera centre parallel to the image) misses
    the ellipsoid, and the ellipsoid is then entirely on one side of it: the side of its
    centre, whose depth gives the sign.
    """
    P = projection_matrix(K, cam_from_world)
    Q = ellipsoids.as_dual_quadric()
    dual = P @ Q @ P.T
    depth = cam_from_world.apply(ellipsoids.center)[..., 2]
    in_front = (dual[..., 2, 2] < 0) & (depth > 0)
    camera_outside = ~ellipsoids.contains(cam_from_world.origin_of_b_in_a)
    ellipses = Ellipse.from_dual(dual, strict=False)
    valid = in_front & camera_outside & ellipses.valid
    ellipses = Ellipse._canonical(np.where(valid[..., None], ellipses.center, np.nan),
                                  np.where(valid[..., None], ellipses.axes, np.nan),
                                  np.where(valid, ellipses.angle, np.nan))
    return Projection(ellipses, valid, in_front, camera_outside)


@dataclass(frozen=True)
class Visibility:
    """Where ellipsoid outlines fall relative to an image of ``width × height`` px.

    Attributes:
        projected: (N,) the outline is a real ellipse (see :class:`Projection`).
        in_image: (N,) projected and its box overlaps the image.
        truncated: (N,) in the image but its box crosses the image border.
        box: (N, 4) the outline's box (NaN where not projected).
    """

    projected: BoolArray
    in_image: BoolArray
    truncated: BoolArray
    box: FloatArray


def visibility(projection: Projection, width: int, height: int) -> Visibility:
    """Classify projected outlines against the image rectangle.

    The image spans ``[-0.5, width - 0.5] × [-0.5, height - 0.5]`` (pixel centres at
    integers, OpenCV).
    """
    box = projection.ellipses.box()
    lo, hi = -0.5, np.array([width - 0.5, height - 0.5])
    with np.errstate(invalid="ignore"):
        overlaps = (box[..., 2] > lo) & (box[..., 3] > lo) & (box[..., 0] < hi[0]) & (
            box[..., 1] < hi[1])
        inside = (box[..., 0] >= lo) & (box[..., 1] >= lo) & (box[..., 2] <= hi[0]) & (
            box[..., 3] <= hi[1])
    in_image = projection.valid & overlaps
    return Visibility(projection.valid, in_image, in_image & ~inside, box)

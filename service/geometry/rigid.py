"""Rigid transforms and unit quaternions.

Every transform is named ``b_from_a``: ``cam_from_world`` maps world points to camera points,
``x_cam = R @ x_world + t``. Quaternions cross the edges of the program (files, wires) only as
:class:`Quaternion` with named ``x, y, z, w`` fields (scalar last); inside, rotations are 3×3
matrices. scipy's ``Rotation`` does the conversions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.types import FloatArray, as_float_array

#: Rotation taking OpenGL camera axes (x right, y up, z backward: ARKit/ARCore) to OpenCV camera
#: axes (x right, y down, z forward). It is its own inverse.
CV_FROM_GL = np.diag([1.0, -1.0, -1.0])


def basis_with_last(axis: FloatArray) -> FloatArray:
    """Rows e₁, e₂, a: a right-handed orthonormal basis (3, 3) whose last row is ``axis``.

    ``axis`` (3,) any non-zero length, normalized; e₁ is the first of x or y (whichever is
    farther from ``axis``) made orthogonal to it, e₂ = a × e₁.
    """
    x, y, z = (float(v) for v in np.asarray(axis, dtype=float).reshape(3))
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    # e1 = helper - (helper · a) a, helper = x or y; plain floats: this runs per frame and
    # per check, where numpy's per-call overhead on 3-vectors dominated.
    if abs(x) < 0.9:
        u, v, w = 1.0 - x * x, -x * y, -x * z
    else:
        u, v, w = -y * x, 1.0 - y * y, -y * z
    m = math.sqrt(u * u + v * v + w * w)
    u, v, w = u / m, v / m, w / m
    return np.array([[u, v, w], [y * w - z * v, z * u - x * w, x * v - y * u], [x, y, z]])


@dataclass(frozen=True)
class Quaternion:
    """A unit quaternion with named fields, scalar last (``{x, y, z, w}``).

    The only form in which a rotation appears in files and on the wire.
    """

    x: float
    y: float
    z: float
    w: float

    def __post_init__(self) -> None:
        values = np.array([self.x, self.y, self.z, self.w], dtype=float)
        if not np.all(np.isfinite(values)):
            raise ValueError("quaternion components must be finite")
        norm = float(np.linalg.norm(values))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"quaternion must have unit norm (got norm {norm:.6g})")

    @classmethod
    def from_matrix(cls, R: FloatArray) -> Quaternion:
        """Quaternion of a rotation matrix ``R`` (3, 3); the sign is chosen so that ``w >= 0``."""
        x, y, z, w = Rotation.from_matrix(_check_rotation(R)).as_quat(canonical=True)
        return cls(float(x), float(y), float(z), float(w))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Quaternion:
        """Parse ``{"x", "y", "z", "w"}``; renormalizes components within 1e-3 of unit norm."""
        missing = [k for k in "xyzw" if k not in data]
        if missing:
            raise ValueError(f"quaternion is missing field(s) {', '.join(missing)}")
        q = np.array([data["x"], data["y"], data["z"], data["w"]], dtype=float)
        cls(*(float(v) for v in q))  # validates finiteness and norm
        q = q / np.linalg.norm(q)
        return cls(float(q[0]), float(q[1]), float(q[2]), float(q[3]))

    def as_dict(self) -> dict[str, float]:
        """``{"x", "y", "z", "w"}`` as plain floats."""
        return {"x": self.x, "y": self.y, "z": self.z, "w": self.w}

    def as_matrix(self) -> FloatArray:
        """The rotation matrix (3, 3)."""
        return np.asarray(Rotation.from_quat([self.x, self.y, self.z, self.w]).as_matrix())


def is_rotation(R: FloatArray, atol: float = 1e-6) -> bool:
    """Whether every matrix of R (..., 3, 3) is orthonormal (to ``atol``) with det +1.

    The tolerance is ``np.allclose``'s (``atol`` plus 1e-5 on the unit diagonal), written
    out: this runs on every pose and ``np.allclose`` costs ~50 µs.
    """
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3))
    return bool(np.all(err <= atol + 1e-5 * np.eye(3)) and np.all(np.linalg.det(R) > 0))


def _check_rotation(R: FloatArray, atol: float = 1e-6) -> FloatArray:
    """Return ``R`` as a float (3, 3) array after checking it is a proper rotation."""
    R = as_float_array(R, (3, 3), "R")
    if not is_rotation(R, atol):
        raise ValueError("R must be orthonormal with det +1")
    return R


@dataclass(frozen=True)
class Rigid3:
    """A rigid transform ``b_from_a``: ``x_b = R @ x_a + t``.

    Attributes:
        R: rotation (3, 3), det +1.
        t: translation (3,), in the units of frame ``b``.

    Composition reads like the names: ``c_from_b * b_from_a == c_from_a``.

    >>> cam_from_world = Rigid3(np.eye(3), np.array([0.0, 0.0, 2.0]))
    >>> float(cam_from_world.inverse().t[2]), cam_from_world.origin_of_b_in_a.shape
    (-2.0, (3,))
    """

    R: FloatArray
    t: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", _check_rotation(self.R))
        object.__setattr__(self, "t", as_float_array(self.t, (3,), "t"))

    @classmethod
    def trusted(cls, R: FloatArray, t: FloatArray) -> Rigid3:
        """A transform from a rotation known to be one (a solver's output): no checks."""
        out = object.__new__(cls)
        object.__setattr__(out, "R", R)
        object.__setattr__(out, "t", t)
        return out

    @classmethod
    def identity(cls) -> Rigid3:
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T: FloatArray) -> Rigid3:
        """From a homogeneous (4, 4) or (3, 4) matrix ``[R | t]``."""
        T = np.asarray(T, dtype=float)
        if T.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"expected a (4, 4) or (3, 4) matrix, got shape {T.shape}")
        if T.shape == (4, 4) and not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("last row of a rigid (4, 4) matrix must be [0, 0, 0, 1]")
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_quaternion(cls, q: Quaternion, t: FloatArray) -> Rigid3:
        """From a rotation quaternion and a translation (3,)."""
        return cls(q.as_matrix(), t)

    def matrix(self) -> FloatArray:
        """Homogeneous (4, 4) matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def matrix3x4(self) -> FloatArray:
        """The (3, 4) matrix ``[R | t]``."""
        return np.hstack([self.R, self.t[:, None]])

    def inverse(self) -> Rigid3:
        """``a_from_b`` for this ``b_from_a``."""
        return Rigid3(self.R.T, -self.R.T @ self.t)

    def __mul__(self, other: Rigid3) -> Rigid3:
        """Compose: ``(c_from_b * b_from_a)(x) == c_from_b(b_from_a(x))``."""
        return Rigid3(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, x_in_a: FloatArray) -> FloatArray:
        """Map points (..., 3) from frame ``a`` to frame ``b``."""
        x = np.asarray(x_in_a, dtype=float)
        return np.asarray(x @ self.R.T + self.t)

    @property
    def quaternion(self) -> Quaternion:
        """The rotation as a named-field quaternion."""
        return Quaternion.from_matrix(self.R)

    @property
    def origin_of_a_in_b(self) -> FloatArray:
        """Where frame ``a``'s origin lies in frame ``b`` (that is, ``t``)."""
        return self.t.copy()

    @property
    def origin_of_b_in_a(self) -> FloatArray:
        """Where frame ``b``'s origin lies in frame ``a``: ``-R.T @ t``.

        For ``cam_from_world`` this is the camera centre in the world.
        """
        return np.asarray(-self.R.T @ self.t)


def rotation_angle_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    """Geodesic angle (degrees) between rotations (3, 3): ``arccos((tr(R_aᵀ R_b) - 1) / 2)``."""
    cos = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rigid_from_points(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The rotations (..., 3, 3) and translations (..., 3) best taking ``x`` onto ``y``.

    ``x``, ``y`` (..., N, 3), N >= 3 corresponding points: least squares ``y ≈ R x + t``
    (Kabsch; a proper rotation, the reflection removed). Degenerate (collinear) point sets
    give one of the rotations that fit.
    """
    mx, my = x.mean(axis=-2), y.mean(axis=-2)
    H = np.swapaxes(y - my[..., None, :], -1, -2) @ (x - mx[..., None, :])  # (..., 3, 3)
    U, _, Vt = np.linalg.svd(H)
    D = np.ones(H.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    R = (U * D[..., None, :]) @ Vt
    return R, my - np.einsum("...ij,...j->...i", R, mx)

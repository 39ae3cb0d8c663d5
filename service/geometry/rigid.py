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

from service.geometry.jit import inline_kernel, kernel
from service.geometry.small import jacobi_rotate
from service.geometry.types import BoolArray, FloatArray, as_float_array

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

    ``x``, ``y`` (..., N, 3), N >= 3 corresponding points: least squares ``y ≈ R x + t``,
    a proper rotation (a reflection never fits): Horn's closed form, the unit quaternion of
    the largest eigenvalue of a 4×4 symmetric matrix (:func:`_horn_rotations`, compiled; a
    batch of 3×3 SVDs in numpy took four times as long). Degenerate (collinear) point sets
    give one of the rotations that fit.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    mx, my = x.mean(axis=-2), y.mean(axis=-2)
    n = x.shape[-2]
    R = _horn_rotations(np.ascontiguousarray((x - mx[..., None, :]).reshape(-1, n, 3)),
                        np.ascontiguousarray((y - my[..., None, :]).reshape(-1, n, 3)))
    R = R.reshape(*x.shape[:-2], 3, 3)
    return R, my - np.einsum("...ij,...j->...i", R, mx)


def depths_on_rays(origins: FloatArray, rays: FloatArray, points: FloatArray,
                   depths: FloatArray, iterations: int = 8, most_change: float = 0.2
                   ) -> tuple[FloatArray, BoolArray]:
    """Depths along three rays that put three points at their known mutual distances.

    ``origins``, ``rays`` (..., 3, 3): each triple's three rays (unit directions) from their
    centres, in one frame (a generalized camera: the centres may differ); ``points``
    (..., 3, 3): the three points in another frame, of which only the mutual distances
    count; ``depths`` (..., 3): where to start. Newton's method on the three equations
    ``|o_i + λ_i d_i - o_j - λ_j d_j|² = |X_i - X_j|²`` (:func:`_newton_depths`, compiled):
    the generalized P3P's root near a start (its other roots are not sought; a start nearer
    another root, as near a critical configuration, finds that one: of generated triples 1 m
    apart at 5 m with starts ±3 % off, 97 % found their own root, 2 % another). Returned:
    the depths (..., 3), and whether each triple converged (..., bool): every squared
    distance within a relative :data:`DEPTHS_CONVERGED` of the map's, depths positive,
    none more than ``most_change`` of its start away; a triple that did not keeps its start.
    """
    o, d = np.asarray(origins, dtype=float), np.asarray(rays, dtype=float)
    X, lam0 = np.asarray(points, dtype=float), np.asarray(depths, dtype=float)
    shape = lam0.shape[:-1]
    lam, ok = _newton_depths(np.ascontiguousarray(o.reshape(-1, 3, 3)),
                             np.ascontiguousarray(d.reshape(-1, 3, 3)),
                             np.ascontiguousarray(X.reshape(-1, 3, 3)),
                             np.ascontiguousarray(lam0.reshape(-1, 3)), iterations, most_change)
    return lam.reshape(*shape, 3), ok.reshape(shape)


#: Converged: every squared distance of :func:`depths_on_rays` within this share of its
#: target (Newton's quadratic convergence gets there in one step from 1e-5).
DEPTHS_CONVERGED = 1e-10


@inline_kernel
def _distance_residuals(o: FloatArray, d: FloatArray, lam: FloatArray, target: FloatArray,
                        f: FloatArray, J: FloatArray) -> float:
    """One triple's three residuals ``f`` (3,) and their Jacobian ``J`` (3, 3) in place.

    ``o``, ``d`` (3, 3): origins and unit rays; ``lam`` (3,): depths; ``target`` (3,): the
    squared distances of the pairs (0, 1), (0, 2), (1, 2). Equation ``e`` of ``(i, j)``:
    ``|Δ|² - target_e`` with ``Δ = p_i - p_j``, ``p = o + λ d``, of gradient ``2 Δ·d_i`` in
    ``λ_i`` and ``-2 Δ·d_j`` in ``λ_j``. Returned: the largest ``|f_e| / target_e``.
    """
    worst = 0.0
    for e in range(3):
        i, j = (0, 0, 1)[e], (1, 2, 2)[e]
        dx = o[i, 0] + lam[i] * d[i, 0] - o[j, 0] - lam[j] * d[j, 0]
        dy = o[i, 1] + lam[i] * d[i, 1] - o[j, 1] - lam[j] * d[j, 1]
        dz = o[i, 2] + lam[i] * d[i, 2] - o[j, 2] - lam[j] * d[j, 2]
        f[e] = dx * dx + dy * dy + dz * dz - target[e]
        worst = max(worst, abs(f[e]) / target[e])
        J[e, 0] = J[e, 1] = J[e, 2] = 0.0
        J[e, i] = 2.0 * (dx * d[i, 0] + dy * d[i, 1] + dz * d[i, 2])
        J[e, j] = -2.0 * (dx * d[j, 0] + dy * d[j, 1] + dz * d[j, 2])
    return worst


@inline_kernel
def _solve3(J: FloatArray, f: FloatArray, tiny: float, s: FloatArray) -> bool:
    """``s`` (3,) with ``J s = f`` (3, 3), (3,) by Cramer's rule; False if ``|det J| <= tiny``.

    A singular system leaves ``s`` untouched.
    """
    c0 = J[1, 1] * J[2, 2] - J[1, 2] * J[2, 1]
    c1 = J[1, 2] * J[2, 0] - J[1, 0] * J[2, 2]
    c2 = J[1, 0] * J[2, 1] - J[1, 1] * J[2, 0]
    det = J[0, 0] * c0 + J[0, 1] * c1 + J[0, 2] * c2
    if not abs(det) > tiny:
        return False
    s[0] = (f[0] * c0 + J[0, 1] * (J[1, 2] * f[2] - f[1] * J[2, 2]) +
            J[0, 2] * (f[1] * J[2, 1] - J[1, 1] * f[2])) / det
    s[1] = (J[0, 0] * (f[1] * J[2, 2] - J[1, 2] * f[2]) + f[0] * c1 +
            J[0, 2] * (J[1, 0] * f[2] - f[1] * J[2, 0])) / det
    s[2] = (J[0, 0] * (J[1, 1] * f[2] - f[1] * J[2, 1]) +
            J[0, 1] * (f[1] * J[2, 0] - J[1, 0] * f[2]) + f[0] * c2) / det
    return True


@kernel
def _newton_depths(o: FloatArray, d: FloatArray, X: FloatArray, lam0: FloatArray,
                   iterations: int, most_change: float) -> tuple[FloatArray, BoolArray]:
    """:func:`depths_on_rays` on (B, 3, 3) rays and points and (B, 3) starts.

    Newton's steps (:func:`_distance_residuals`, :func:`_solve3`) until every residual is
    within :data:`DEPTHS_CONVERGED`, or ``iterations``, or a near-singular system (rays nearly
    parallel where the depths are) stops them.
    """
    B = o.shape[0]
    lam, ok = lam0.copy(), np.zeros(B, dtype=np.bool_)
    target, f, J, s = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(3)
    for b in range(B):
        for e in range(3):
            i, j = (0, 0, 1)[e], (1, 2, 2)[e]
            target[e] = ((X[b, i, 0] - X[b, j, 0]) ** 2 + (X[b, i, 1] - X[b, j, 1]) ** 2 +
                         (X[b, i, 2] - X[b, j, 2]) ** 2)
        if not min(target[0], target[1], target[2]) > 0.0:
            continue
        tiny = 1e-12 * max(target[0], target[1], target[2]) ** 1.5
        worst = _distance_residuals(o[b], d[b], lam[b], target, f, J)
        for _ in range(iterations):
            if worst <= DEPTHS_CONVERGED or not _solve3(J, f, tiny, s):
                break
            for k in range(3):
                lam[b, k] -= s[k]
            worst = _distance_residuals(o[b], d[b], lam[b], target, f, J)
        good = worst <= DEPTHS_CONVERGED
        for k in range(3):
            good = good and lam[b, k] > 0.0 and \
                abs(lam[b, k] - lam0[b, k]) <= most_change * lam0[b, k]
        ok[b] = good
        if not good:
            lam[b] = lam0[b]
    return lam, ok


@inline_kernel
def _jacobi_eigen(A: FloatArray, V: FloatArray) -> None:
    """Diagonalize a symmetric ``A`` (n, n) in place by cyclic Jacobi rotations.

    Each is :func:`~service.geometry.small.jacobi_rotate` (and
    :func:`~service.geometry.small.eigh3` the sorted 3×3 case). On return ``A``'s diagonal
    holds the eigenvalues and ``V`` (written) the eigenvectors as columns
    (``A_in = V diag Vᵀ``), to machine precision.
    """
    n = A.shape[0]
    V[:] = 0.0
    for i in range(n):
        V[i, i] = 1.0
    scale = np.sum(A * A)
    for _ in range(50):
        off = 0.0
        for p in range(n - 1):
            for q in range(p + 1, n):
                off += A[p, q] * A[p, q]
        if not off > 1e-32 * scale:
            return
        for p in range(n - 1):
            for q in range(p + 1, n):
                if A[p, q] != 0.0:
                    jacobi_rotate(A, V, p, q)


@inline_kernel
def _cofactor4(M: FloatArray, i: int, j: int) -> float:
    """The (i, j) cofactor of a (4, 4) matrix: ``(-1)^(i+j)`` times its minor's determinant."""
    r0, r1, r2 = 0 + (i <= 0), 1 + (i <= 1), 2 + (i <= 2)
    c0, c1, c2 = 0 + (j <= 0), 1 + (j <= 1), 2 + (j <= 2)
    d: float = (M[r0, c0] * (M[r1, c1] * M[r2, c2] - M[r1, c2] * M[r2, c1]) -
         M[r0, c1] * (M[r1, c0] * M[r2, c2] - M[r1, c2] * M[r2, c0]) +
         M[r0, c2] * (M[r1, c0] * M[r2, c1] - M[r1, c1] * M[r2, c0]))
    return d if (i + j) % 2 == 0 else -d


@inline_kernel
def _largest_eigenvector(A: FloatArray, upper: float, q: FloatArray, M: FloatArray) -> None:
    """The unit eigenvector (4,), written to q, of the largest eigenvalue of symmetric ``A``.

    ``A`` is traceless with that eigenvalue at most ``upper`` (Horn's matrix; ``upper`` is
    half the points' summed squared norms). Theobald's QCP (2005): Newton's iteration on
    the characteristic quartic from ``upper`` down to the root, then the eigenvector as
    the largest row of the adjugate of ``A - λI``; where that row vanishes (a repeated
    root: degenerate points) by Jacobi rotations instead (:func:`_jacobi_eigen`). ``M``
    (4, 4): scratch space.
    """
    # det(λI - A) = λ⁴ + c2 λ² + c1 λ + c0 for traceless A: c2 = -tr(A²)/2,
    # c1 = -tr(A³)/3, c0 = det(A) (by cofactors along row 0)
    c2, c1, c0 = 0.0, 0.0, 0.0
    for i in range(4):
        c0 += A[0, i] * _cofactor4(A, 0, i)
        for j in range(4):
            c2 -= 0.5 * A[i, j] * A[j, i]
            a2 = A[i, 0] * A[0, j] + A[i, 1] * A[1, j] + A[i, 2] * A[2, j] + A[i, 3] * A[3, j]
            c1 -= a2 * A[j, i] / 3.0
    lam = upper
    for _ in range(50):
        old = lam
        b = (lam * lam + c2) * lam
        a = b + c1
        lam -= (a * lam + c0) / (2.0 * lam * lam * lam + b + a)
        if abs(lam - old) <= 1e-11 * abs(lam):
            break
    M[:] = A
    for i in range(4):
        M[i, i] -= lam
    norm = -1.0
    for i in range(4):
        r0, r1 = _cofactor4(M, i, 0), _cofactor4(M, i, 1)
        r2, r3 = _cofactor4(M, i, 2), _cofactor4(M, i, 3)
        total = r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3
        if total > norm:
            norm = total
            q[0], q[1], q[2], q[3] = r0, r1, r2, r3
    if upper > 0.0 and norm > 1e-12 * upper ** 6:  # else too close to a repeated root
        q /= np.sqrt(norm)
        return
    V = np.empty((4, 4))
    M[:] = A
    _jacobi_eigen(M, V)
    k = 0
    for j in range(1, 4):
        if M[j, j] > M[k, k]:
            k = j
    q[:] = V[:, k]


@kernel
def _horn_rotations(x: FloatArray, y: FloatArray) -> FloatArray:
    """The proper rotations (B, 3, 3) best taking centred points x onto y (B, N, 3).

    Horn (1987): with ``S = Σ x_i y_iᵀ``, the rotation's unit quaternion ``(w, x, y, z)``
    is the eigenvector of the largest eigenvalue of the symmetric 4×4 matrix below
    (:func:`_largest_eigenvector`).
    """
    B, N = x.shape[0], x.shape[1]
    out = np.empty((B, 3, 3))
    S, A, M, q = np.empty((3, 3)), np.empty((4, 4)), np.empty((4, 4)), np.empty(4)
    for b in range(B):
        S[:] = 0.0
        upper = 0.0
        for i in range(N):
            for r in range(3):
                upper += 0.5 * (x[b, i, r] * x[b, i, r] + y[b, i, r] * y[b, i, r])
                for c in range(3):
                    S[r, c] += x[b, i, r] * y[b, i, c]
        A[0, 0] = S[0, 0] + S[1, 1] + S[2, 2]
        A[1, 1] = S[0, 0] - S[1, 1] - S[2, 2]
        A[2, 2] = -S[0, 0] + S[1, 1] - S[2, 2]
        A[3, 3] = -S[0, 0] - S[1, 1] + S[2, 2]
        A[0, 1] = A[1, 0] = S[1, 2] - S[2, 1]
        A[0, 2] = A[2, 0] = S[2, 0] - S[0, 2]
        A[0, 3] = A[3, 0] = S[0, 1] - S[1, 0]
        A[1, 2] = A[2, 1] = S[0, 1] + S[1, 0]
        A[1, 3] = A[3, 1] = S[2, 0] + S[0, 2]
        A[2, 3] = A[3, 2] = S[1, 2] + S[2, 1]
        _largest_eigenvector(A, upper, q, M)
        w, qx, qy, qz = q[0], q[1], q[2], q[3]
        out[b, 0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
        out[b, 0, 1] = 2.0 * (qx * qy - w * qz)
        out[b, 0, 2] = 2.0 * (qx * qz + w * qy)
        out[b, 1, 0] = 2.0 * (qx * qy + w * qz)
        out[b, 1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
        out[b, 1, 2] = 2.0 * (qy * qz - w * qx)
        out[b, 2, 0] = 2.0 * (qx * qz - w * qy)
        out[b, 2, 1] = 2.0 * (qy * qz + w * qx)
        out[b, 2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    return out

"""Image ellipses: parameters, primal and dual conics, boxes and projective transforms.

Conventions (``docs/conventions.md``): pixel coordinates x right, y down; an ellipse is
``center (cx, cy)``, semi-axes ``a >= b > 0`` and ``angle`` of the a-axis from +x towards +y
(clockwise on screen), canonical range ``[-pi/2, pi/2)``.

With ``R(θ) = [[cos θ, -sin θ], [sin θ, cos θ]]`` the shape matrix is ``S = R diag(a², b²) Rᵀ``:

* primal conic ``C = [[D, -D c], [-cᵀD, cᵀD c - 1]]`` with ``D = S⁻¹`` (``xᵀ C x < 0`` inside);
* dual conic ``C* = [[S - c cᵀ, -c], [-cᵀ, -1]]`` (tangent lines ``l`` satisfy ``lᵀ C* l = 0``).

Conics are defined up to scale and sign; every ``from_*`` accepts any scale. The type keeps
primal and dual apart: ``from_conic``/``as_conic`` are primal, ``from_dual``/``as_dual`` dual.

Parameters are the canonical representation. A conic matrix in pixel coordinates of a small
ellipse far from the origin is ill-conditioned (entries grow like ``(|c| / b)²``, so about
``2 log10(|c| / b)`` digits are lost): use conics for transforms, not for storage.

Every :class:`Ellipse` holds a batch of ellipses (possibly of shape ``()``); all methods are
vectorized over it. An ellipse whose parameters are all NaN marks "no ellipse" (for example the
projection of an ellipsoid behind the camera); :attr:`Ellipse.valid` tells which are real.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.geometry.types import BoolArray, FloatArray, as_float_array

HALF_PI = np.pi / 2


def wrap_half_pi(angle: FloatArray) -> FloatArray:
    """Wrap angles (radians, any shape) into the canonical ellipse range ``[-pi/2, pi/2)``.

    >>> float(wrap_half_pi(np.array(np.pi / 2)))
    -1.5707963267948966
    """
    angle = np.asarray(angle, dtype=float)
    return np.asarray(angle - np.pi * np.floor((angle + HALF_PI) / np.pi))


def rotation_2d(angle: FloatArray) -> FloatArray:
    """Rotation matrices (..., 2, 2) for angles (...), ``[[cos, -sin], [sin, cos]]``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def params_from_shape(S: FloatArray) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Semi-axes and canonical angle of shape matrices ``S = R diag(a², b²) Rᵀ`` (..., 2, 2).

    Closed form for symmetric 2×2 matrices (no eigen-solver).

    Returns:
        axes (..., 2) with ``a >= b``, angle (...) in ``[-pi/2, pi/2)``, and a mask (...) of
        the matrices that are positive definite (NaN axes and angle elsewhere).
    """
    s11, s12, s22 = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    mean = (s11 + s22) / 2
    disc = np.hypot((s11 - s22) / 2, s12)
    lam1, lam2 = mean + disc, mean - disc
    ok = np.isfinite(lam2) & (lam2 > 1e-300 + 1e-14 * np.abs(lam1))
    with np.errstate(invalid="ignore"):
        axes = np.stack([np.sqrt(lam1), np.sqrt(lam2)], -1)
    angle = wrap_half_pi(0.5 * np.arctan2(2 * s12, s11 - s22))
    axes = np.where(ok[..., None], axes, np.nan)
    angle = np.where(ok, angle, np.nan)
    return axes, angle, ok


def params_box(params: FloatArray) -> FloatArray:
    """Boxes ``[x1, y1, x2, y2]`` (..., 4) of ellipses given as rows ``[cx, cy, a, b, angle]``.

    The half-widths are ``sqrt(S₁₁) = sqrt(a² cos²θ + b² sin²θ)`` and
    ``sqrt(S₂₂) = sqrt(a² sin²θ + b² cos²θ)``.
    """
    c, s = np.cos(params[..., 4]), np.sin(params[..., 4])
    a2, b2 = params[..., 2] ** 2, params[..., 3] ** 2
    hw = np.sqrt(a2 * c * c + b2 * s * s)
    hh = np.sqrt(a2 * s * s + b2 * c * c)
    cx, cy = params[..., 0], params[..., 1]
    return np.stack([cx - hw, cy - hh, cx + hw, cy + hh], -1)


def _raise_if_invalid(ok: BoolArray, what: str) -> None:
    if not np.all(ok):
        bad = np.argwhere(~np.atleast_1d(ok)).ravel()[:5].tolist()
        raise ValueError(f"{what} at batch index {bad} is not a real, non-degenerate ellipse")


def _inverse_or_nan(M: FloatArray) -> FloatArray:
    """Inverses of (..., n, n) matrices; NaN for the exactly singular ones."""
    try:
        return np.asarray(np.linalg.inv(M))
    except np.linalg.LinAlgError:
        flat = M.reshape(-1, *M.shape[-2:])
        out = np.full(flat.shape, np.nan)
        for i, m in enumerate(flat):
            if np.all(np.isfinite(m)) and np.linalg.matrix_rank(m) == m.shape[0]:
                out[i] = np.linalg.inv(m)
        return out.reshape(M.shape)


@dataclass(frozen=True, eq=False)
class Ellipse:
    """A batch of ellipses in canonical form.

    Attributes:
        center: (..., 2) px.
        axes: (..., 2) semi-axes px, ``a >= b > 0``.
        angle: (...) radians of the a-axis from +x towards +y, in ``[-pi/2, pi/2)``.

    The constructor canonicalizes: it swaps the axes (and turns the angle by pi/2) when
    ``b > a`` and wraps the angle.

    >>> e = Ellipse([10.0, 20.0], [2.0, 5.0], 0.0)
    >>> e.axes.tolist(), round(float(e.angle), 6)
    ([5.0, 2.0], -1.570796)
    """

    center: FloatArray
    axes: FloatArray
    angle: FloatArray

    def __init__(self, center: Any, axes: Any, angle: Any) -> None:
        center = as_float_array(center, (2,), "center", allow_nan=True)
        axes = as_float_array(axes, (2,), "axes", allow_nan=True)
        angle = as_float_array(angle, (), "angle", allow_nan=True)
        shape = np.broadcast_shapes(center.shape[:-1], axes.shape[:-1], angle.shape)
        center = np.broadcast_to(center, (*shape, 2)).copy()
        axes = np.broadcast_to(axes, (*shape, 2)).copy()
        angle = np.broadcast_to(angle, shape).copy()
        finite = np.isfinite(axes).all(-1) & np.isfinite(center).all(-1) & np.isfinite(angle)
        if np.any(axes[finite] <= 0):
            raise ValueError("axes: semi-axes must be > 0")
        swap = axes[..., 1] > axes[..., 0]
        axes = np.where(swap[..., None], axes[..., ::-1], axes)
        angle = wrap_half_pi(np.where(swap, angle + HALF_PI, angle))
        nan = ~finite
        center[nan], axes[nan], angle[nan] = np.nan, np.nan, np.nan
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "angle", angle)

    @classmethod
    def _canonical(cls, center: FloatArray, axes: FloatArray, angle: FloatArray) -> Ellipse:
        """Trusted constructor for arrays that are already canonical and consistent.

        For results computed here (``a >= b``, angle wrapped, whole rows NaN for
        placeholders, matching batch shapes); skips the ~100 µs of checks of ``__init__``.
        """
        out = object.__new__(cls)
        object.__setattr__(out, "center", center)
        object.__setattr__(out, "axes", axes)
        object.__setattr__(out, "angle", angle)
        return out

    # ----------------------------------------------------------------- batch handling
    @property
    def shape(self) -> tuple[int, ...]:
        """Batch shape."""
        return tuple(self.angle.shape)

    def __len__(self) -> int:
        if not self.shape:
            raise TypeError("a single ellipse has no length")
        return self.shape[0]

    def __getitem__(self, index: Any) -> Ellipse:
        if isinstance(index, tuple) and any(i is None or i is Ellipsis for i in index):
            return Ellipse(self.center[index], self.axes[index], self.angle[index])
        return Ellipse._canonical(self.center[index], self.axes[index], self.angle[index])

    def __repr__(self) -> str:
        if not self.shape:
            return (f"Ellipse(center={self.center.tolist()}, axes={self.axes.tolist()}, "
                    f"angle={float(self.angle):.6g})")
        return f"Ellipse(batch shape {self.shape})"

    @classmethod
    def stack(cls, ellipses: Sequence[Ellipse]) -> Ellipse:
        """Stack ellipses (each of the same batch shape) along a new first axis."""
        return cls._canonical(np.stack([e.center for e in ellipses]),
                              np.stack([e.axes for e in ellipses]),
                              np.stack([e.angle for e in ellipses]))

    @classmethod
    def concatenate(cls, ellipses: Sequence[Ellipse]) -> Ellipse:
        """Join batches of ellipses (each (N_i,)) along their first axis."""
        return cls._canonical(np.concatenate([e.center for e in ellipses]),
                              np.concatenate([e.axes for e in ellipses]),
                              np.concatenate([e.angle for e in ellipses]))

    @classmethod
    def from_params(cls, params: FloatArray) -> Ellipse:
        """From rows ``[cx, cy, a, b, angle]`` (..., 5)."""
        p = as_float_array(params, (5,), "params", allow_nan=True)
        return cls(p[..., 0:2], p[..., 2:4], p[..., 4])

    def as_params(self) -> FloatArray:
        """Rows ``[cx, cy, a, b, angle]`` (..., 5)."""
        return np.concatenate([self.center, self.axes, self.angle[..., None]], -1)

    @property
    def valid(self) -> BoolArray:
        """Mask (...) of the entries that are real ellipses (not NaN placeholders)."""
        return np.asarray(np.isfinite(self.angle))

    # ----------------------------------------------------------------- matrices
    def rotation(self) -> FloatArray:
        """``R(angle)`` (..., 2, 2): its first column is the a-axis direction."""
        return rotation_2d(self.angle)

    def shape_matrix(self) -> FloatArray:
        """``S = R diag(a², b²) Rᵀ`` (..., 2, 2): the covariance of the ellipse's Gaussian."""
        R = self.rotation()
        return np.asarray((R * (self.axes**2)[..., None, :]) @ np.swapaxes(R, -1, -2))

    def inverse_shape_matrix(self) -> FloatArray:
        """``D = S⁻¹ = R diag(a⁻², b⁻²) Rᵀ`` (..., 2, 2)."""
        R = self.rotation()
        return np.asarray((R * (self.axes**-2.0)[..., None, :]) @ np.swapaxes(R, -1, -2))

    def as_conic(self) -> FloatArray:
        """Primal conic (..., 3, 3), scaled so that it is -1 at the centre."""
        D = self.inverse_shape_matrix()
        Dc = np.einsum("...ij,...j->...i", D, self.center)
        C = np.empty((*self.shape, 3, 3))
        C[..., :2, :2] = D
        C[..., :2, 2] = -Dc
        C[..., 2, :2] = -Dc
        C[..., 2, 2] = np.einsum("...i,...i->...", self.center, Dc) - 1.0
        return C

    def as_dual(self) -> FloatArray:
        """Dual conic (..., 3, 3), normalized so that ``C*[2, 2] == -1``."""
        c = self.center
        C = np.empty((*self.shape, 3, 3))
        C[..., :2, :2] = self.shape_matrix() - c[..., :, None] * c[..., None, :]
        C[..., :2, 2] = -c
        C[..., 2, :2] = -c
        C[..., 2, 2] = -1.0
        return C

    @classmethod
    def from_dual(cls, dual: FloatArray, *, strict: bool = True) -> Ellipse:
        """Ellipses from dual conics (..., 3, 3) of any scale and sign.

        Args:
            dual: dual conic matrices ``C*``.
            strict: raise ``ValueError`` if one is not a real ellipse; otherwise that entry
                becomes the NaN placeholder.
        """
        Cs = as_float_array(dual, (3, 3), "dual conic", allow_nan=True)
        Cs = (Cs + np.swapaxes(Cs, -1, -2)) / 2
        scale = -Cs[..., 2, 2]
        ok = np.abs(scale) > 1e-12 * np.abs(Cs).max(axis=(-1, -2))
        with np.errstate(divide="ignore", invalid="ignore"):
            Cs = Cs / np.where(ok, scale, np.nan)[..., None, None]
        c = -Cs[..., :2, 2]
        S = Cs[..., :2, :2] + c[..., :, None] * c[..., None, :]
        axes, angle, pd = params_from_shape(S)
        ok &= pd
        if strict:
            _raise_if_invalid(ok, "dual conic")
        nan = ~ok
        return cls._canonical(np.where(ok[..., None], c, np.nan),
                              np.where(nan[..., None], np.nan, axes), np.where(nan, np.nan, angle))

    @classmethod
    def from_conic(cls, conic: FloatArray, *, strict: bool = True) -> Ellipse:
        """Ellipses from primal conics (..., 3, 3) of any scale and sign (see ``from_dual``).

        Goes through the dual (an LU inverse): solving for the centre with pivoting keeps
        thin ellipses far from the origin accurate, where an adjugate formula loses ~5 digits.
        """
        C = as_float_array(conic, (3, 3), "conic", allow_nan=True)
        C = (C + np.swapaxes(C, -1, -2)) / 2
        out = cls.from_dual(_inverse_or_nan(C), strict=False)
        if strict:
            _raise_if_invalid(out.valid, "conic")
        return out

    # ----------------------------------------------------------------- boxes
    def box(self) -> FloatArray:
        """Axis-aligned bounding boxes ``[x1, y1, x2, y2]`` (..., 4); see :func:`params_box`."""
        return params_box(self.as_params())

    @classmethod
    def inscribed_in_box(cls, box: FloatArray) -> Ellipse:
        """The axis-aligned ellipse inscribed in boxes ``[x1, y1, x2, y2]`` (..., 4).

        This is the paper's baseline ("ellipses fitted to the detection boxes").
        """
        box = as_float_array(box, (4,), "box")
        size = box[..., 2:] - box[..., :2]
        if np.any(size <= 0):
            raise ValueError("box: need x2 > x1 and y2 > y1")
        return cls((box[..., :2] + box[..., 2:]) / 2, size / 2, np.zeros(box.shape[:-1]))

    # ----------------------------------------------------------------- points and areas
    def area(self) -> FloatArray:
        """Areas ``pi a b`` (...) in px²."""
        return np.asarray(np.pi * self.axes[..., 0] * self.axes[..., 1])

    def points(self, t: FloatArray) -> FloatArray:
        """Boundary points (..., T, 2) at parameters ``t`` (T,).

        ``p(t) = c + R diag(a, b) [cos t, sin t]``, counter-clockwise in x-y axes.
        """
        t = np.asarray(t, dtype=float)
        unit = np.stack([np.cos(t), np.sin(t)], -1) * self.axes[..., None, :]
        return np.asarray(unit @ np.swapaxes(self.rotation(), -1, -2) + self.center[..., None, :])

    def sample(self, n: int) -> FloatArray:
        """``n`` boundary points (..., n, 2) evenly spaced in the parameter."""
        return self.points(np.linspace(0.0, 2 * np.pi, n, endpoint=False))

    def normalized_radius(self, points: FloatArray) -> FloatArray:
        """``sqrt((p - c)ᵀ S⁻¹ (p - c))`` for points (..., P, 2): 1 on the ellipse, < 1 inside."""
        d = np.asarray(points, dtype=float) - self.center[..., None, :]
        D = self.inverse_shape_matrix()
        return np.asarray(np.sqrt(np.einsum("...pi,...ij,...pj->...p", d, D, d)))

    # ----------------------------------------------------------------- transforms
    def mirrored_x(self, cx: float) -> Ellipse:
        """The ellipses flipped left-right about the column ``cx`` (px): a mirrored image.

        >>> e = Ellipse([10.0, 5.0], [4.0, 2.0], 0.3).mirrored_x(0.0)
        >>> e.center.tolist(), round(float(e.angle), 6)
        ([-10.0, 5.0], -0.3)
        """
        center = self.center.copy()
        center[..., 0] = 2.0 * cx - center[..., 0]
        return Ellipse(center, self.axes, -self.angle)

    def transform(self, H: FloatArray, *, strict: bool = True) -> Ellipse:
        """The exact image of these ellipses under a homography or an affine map.

        Args:
            H: (..., 3, 3) homography or (..., 2, 3) affine map acting on pixels
                ``x' ~ H x``; broadcast against the batch.
            strict: raise if an image is not an ellipse (the homography sends a point of the
                ellipse to infinity); otherwise that entry becomes the NaN placeholder.

        The dual conic transforms as ``C*' = H C* Hᵀ``.
        """
        H = np.asarray(H, dtype=float)
        if H.shape[-2:] == (2, 3):
            bottom = np.broadcast_to([0.0, 0.0, 1.0], (*H.shape[:-2], 1, 3))
            H = np.concatenate([H, bottom], -2)
        H = as_float_array(H, (3, 3), "H")
        dual = H @ self.as_dual() @ np.swapaxes(H, -1, -2)
        # C*'[2,2] = lᵀ C* l with l = H[2]: negative iff that line (the pre-image of the line
        # at infinity) misses the ellipse; otherwise the image is a hyperbola or parabola.
        missed = dual[..., 2, 2] < 0
        out = Ellipse.from_dual(dual, strict=False)
        ok = missed & out.valid
        if strict:
            _raise_if_invalid(ok | ~self.valid, "transformed ellipse")
        return Ellipse._canonical(np.where(ok[..., None], out.center, np.nan),
                                  np.where(ok[..., None], out.axes, np.nan),
                                  np.where(ok, out.angle, np.nan))


def fit_ellipse(points: FloatArray) -> Ellipse:
    """Least-squares algebraic conic fit to boundary points (P, 2), P >= 5, as an ellipse.

    Points are first normalized (centred, mean distance sqrt 2), then the conic is the right
    singular vector of the design matrix with the smallest singular value. Meant for points
    close to an ellipse (e.g. the undistorted boundary of one); raises ``ValueError`` if the
    fitted conic is not an ellipse.
    """
    p = as_float_array(points, (2,), "points")
    if p.ndim != 2 or len(p) < 5:
        raise ValueError("points: need at least 5 points of shape (P, 2)")
    mean = p.mean(0)
    scale = np.sqrt(2) / np.mean(np.linalg.norm(p - mean, axis=1))
    T = np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1]])
    x, y = ((p - mean) * scale).T
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
    a, b, c, d, e, f = (float(v) for v in np.linalg.svd(design)[2][-1])
    C_norm = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    return Ellipse.from_conic(T.T @ C_norm @ T)

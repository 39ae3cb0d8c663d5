"""Exact, vectorized intersection-over-union of ellipses (and of boxes).

Method (exact up to root finding):

1. IoU is invariant under affine maps, so each pair is mapped by the affinity that sends the
   "rounder" ellipse (smaller a/b, for conditioning) to the unit circle; the other becomes
   ellipse ``E``.
2. Points of the circle are written with the half-angle ``u = tan(t/2)``; ``E``'s conic there
   is a real quartic in u (:mod:`service.geometry.polynomial`) whose real roots are the
   boundary crossings (0 to 4).
3. The intersection's boundary alternates between arcs of the circle and arcs of ``E``. Each
   arc between consecutive crossings belongs to it iff its midpoint lies inside the other
   curve; Green's theorem gives each arc's share of the area in closed form. With fewer than
   two crossings the ellipses are nested or disjoint, decided from their centres.

Each pair is one call of the compiled scalar kernel :func:`iou_one` (which the pose scoring
calls directly); :func:`params_iou` is the batched front. Accuracy against a polygon-clipping
reference is in the tests, the cost in ``bench/results/geometry.md``.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.jit import inline_kernel, kernel
from service.geometry.polynomial import quartic_real_roots
from service.geometry.small import sort_prefix
from service.geometry.types import FloatArray

# Cosines and sines of k π/4, k = 0..7: the candidate offsets of the crossing search.
_COS8 = (1.0, np.sqrt(0.5), 0.0, -np.sqrt(0.5), -1.0, -np.sqrt(0.5), 0.0, np.sqrt(0.5))
_SIN8 = (0.0, np.sqrt(0.5), 1.0, np.sqrt(0.5), 0.0, -np.sqrt(0.5), -1.0, -np.sqrt(0.5))


def box_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """IoU of boxes ``[x1, y1, x2, y2]`` (..., 4), broadcast against each other."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    lo = np.maximum(a[..., :2], b[..., :2])
    hi = np.minimum(a[..., 2:], b[..., 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), -1)
    area_a = np.prod(a[..., 2:] - a[..., :2], -1)
    area_b = np.prod(b[..., 2:] - b[..., :2], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(np.nan_to_num(inter / (area_a + area_b - inter)))


def ellipse_iou(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """Exact IoU of ellipses, broadcast over the two batches (shapes as numpy broadcasting).

    Pairs involving a NaN placeholder get IoU 0. Pairs whose boxes do not overlap are 0
    without further work.

    >>> e = Ellipse([0.0, 0.0], [2.0, 1.0], 0.0)
    >>> round(float(ellipse_iou(e, Ellipse([0.0, 0.0], [2.0, 1.0], np.pi / 2))), 6)
    0.418776
    """
    return params_iou(e1.as_params(), e2.as_params())


def params_iou(params1: FloatArray, params2: FloatArray) -> FloatArray:
    """:func:`ellipse_iou` on rows ``[cx, cy, a, b, angle]`` (..., 5), broadcast together.

    Rows must be canonical ellipses or all-NaN placeholders (as ``Ellipse.as_params`` gives).
    """
    shape = np.broadcast_shapes(params1.shape[:-1], params2.shape[:-1])
    p1 = np.ascontiguousarray(np.broadcast_to(params1, (*shape, 5)).reshape(-1, 5), float)
    p2 = np.ascontiguousarray(np.broadcast_to(params2, (*shape, 5)).reshape(-1, 5), float)
    return _iou_batch(p1, p2).reshape(shape)


def ellipse_iou_matrix(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """IoU of every ellipse of ``e1`` (N,) with every ellipse of ``e2`` (M,): (N, M)."""
    return ellipse_iou(e1[:, None], e2[None, :])


@kernel
def _iou_batch(p1: FloatArray, p2: FloatArray) -> FloatArray:
    out = np.empty(p1.shape[0])
    for k in range(p1.shape[0]):
        out[k] = iou_one(p1[k], p2[k])
    return out


@inline_kernel
def half_extents(a: float, b: float, angle: float) -> tuple[float, float]:
    """Half width and height of the box of an ellipse (see ``ellipse.params_box``)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.sqrt(a * a * c * c + b * b * s * s), np.sqrt(a * a * s * s + b * b * c * c)


@inline_kernel
def shape_params(s11: float, s12: float, s22: float) -> tuple[float, float, float]:
    """Semi-axes ``a >= b`` and canonical angle of ``S = [[s11, s12], [s12, s22]]``.

    The scalar twin of ``ellipse.params_from_shape``; NaNs when S is not positive definite.
    """
    mean = (s11 + s22) / 2
    disc = np.hypot((s11 - s22) / 2, s12)
    lam1, lam2 = mean + disc, mean - disc
    if not (np.isfinite(lam2) and lam2 > 1e-300 + 1e-14 * abs(lam1)):
        return np.nan, np.nan, np.nan
    angle = 0.5 * np.arctan2(2 * s12, s11 - s22)
    angle -= np.pi * np.floor((angle + np.pi / 2) / np.pi)
    return np.sqrt(lam1), np.sqrt(lam2), angle


@kernel
def iou_one(p1: FloatArray, p2: FloatArray) -> float:
    """Exact IoU of two ellipses given as rows ``[cx, cy, a, b, angle]`` (0 for NaN rows)."""
    w1, h1 = half_extents(p1[2], p1[3], p1[4])
    w2, h2 = half_extents(p2[2], p2[3], p2[4])
    # NaN boxes of placeholders never overlap.
    if not (abs(p1[0] - p2[0]) < w1 + w2 and abs(p1[1] - p2[1]) < h1 + h2):
        return 0.0
    ref, other = (p2, p1) if p1[2] / p1[3] > p2[2] / p2[3] else (p1, p2)  # rounder = circle
    # Map p' = L (p - c_ref), L = diag(1/a, 1/b) R(θ)ᵀ, sending ref to the unit circle.
    cr, sr = np.cos(ref[4]), np.sin(ref[4])
    l11, l12, l21, l22 = cr / ref[2], sr / ref[2], -sr / ref[3], cr / ref[3]
    dx, dy = other[0] - ref[0], other[1] - ref[1]
    cx, cy = l11 * dx + l12 * dy, l21 * dx + l22 * dy
    # Shape of `other` there: L S Lᵀ with S = R diag(a², b²) Rᵀ, i.e. (L R) diag(a², b²) (L R)ᵀ.
    co, so = np.cos(other[4]), np.sin(other[4])
    g11, g12 = (l11 * co + l12 * so) * other[2], (-l11 * so + l12 * co) * other[3]
    g21, g22 = (l21 * co + l22 * so) * other[2], (-l21 * so + l22 * co) * other[3]
    a, b, angle = shape_params(g11 * g11 + g12 * g12, g11 * g21 + g12 * g22,
                               g21 * g21 + g22 * g22)
    inter = _disc_intersection(cx, cy, a, b, angle)
    return min(max(inter / (np.pi + np.pi * a * b - inter), 0.0), 1.0)


@kernel
def _disc_intersection(cx: float, cy: float, a: float, b: float, angle: float) -> float:
    """Area of the unit disc ∩ the ellipse with centre (cx, cy), semi-axes a, b, angle."""
    c, s = np.cos(angle), np.sin(angle)
    # Inverse shape matrix D = R diag(1/a², 1/b²) Rᵀ.
    d11 = c * c / a**2 + s * s / b**2
    d22 = s * s / a**2 + c * c / b**2
    d12 = c * s * (1 / a**2 - 1 / b**2)
    t, n = _circle_crossings(cx, cy, d11, d12, d22)
    if n < 2:  # nested or disjoint: decided from the centres
        area_e = np.pi * a * b
        if area_e <= np.pi and cx * cx + cy * cy < 1.0:
            return area_e
        inside = d11 * cx * cx + 2 * d12 * cx * cy + d22 * cy * cy < 1.0  # origin in E
        return np.pi if area_e >= np.pi and inside else 0.0
    return _arcs_area(t, n, cx, cy, a, b, c, s, d11, d12, d22)


@kernel
def _circle_crossings(cx: float, cy: float, d11: float, d12: float, d22: float
                      ) -> tuple[FloatArray, int]:
    """Sorted parameters t (4,) of the unit circle's crossings with ellipse (c, D), and n.

    Unused slots hold +inf. The conic of the ellipse, ``F(x, y) = d11 x² + 2 d12 x y +
    d22 y² + 2 m1 x + 2 m2 y + f`` with ``m = -D c`` and ``f = cᵀ D c - 1``, is evaluated on
    the circle point ``e^{i(t + ψ)}`` written with ``u = tan(t / 2)``; times ``(1 + u²)²`` it
    is a real quartic in u whose leading coefficient is ``F`` at the point ``t = π``. The
    offset ψ is the one of eight directions where ``|F|`` is largest, so that no crossing is
    near ``t = π`` (``u`` infinite) and the quartic keeps its degree.
    """
    m1, m2 = -(d11 * cx + d12 * cy), -(d12 * cx + d22 * cy)
    f = -(cx * m1 + cy * m2) - 1.0
    t = np.full(4, np.inf)
    best, pick = -1.0, 0
    for k in range(8):  # F at the circle point opposite to the offset ψ = k π/4
        x, y = -_COS8[k], -_SIN8[k]
        value = abs(d11 * x * x + 2 * d12 * x * y + d22 * y * y + 2 * m1 * x + 2 * m2 * y + f)
        if value > best:
            best, pick = value, k
    # The conic in coordinates rotated by ψ (the circle point at t maps to angle t + ψ).
    psi, cp, sp = pick * np.pi / 4, _COS8[pick], _SIN8[pick]
    e11 = d11 * cp * cp + 2 * d12 * cp * sp + d22 * sp * sp
    e22 = d11 * sp * sp - 2 * d12 * cp * sp + d22 * cp * cp
    e12 = (d22 - d11) * cp * sp + d12 * (cp * cp - sp * sp)
    n1, n2 = m1 * cp + m2 * sp, -m1 * sp + m2 * cp
    coeffs = np.empty(5)
    coeffs[0] = e11 - 2 * n1 + f
    coeffs[1] = 4 * (n2 - e12)
    coeffs[2] = 4 * e22 - 2 * e11 + 2 * f
    coeffs[3] = 4 * (e12 + n2)
    coeffs[4] = e11 + 2 * n1 + f
    size = np.abs(coeffs).max()
    if size < 1e-12 or abs(coeffs[0]) < 1e-9 * size:  # identical to the circle: "nested"
        return t, 0
    u, n = quartic_real_roots(coeffs)
    for k in range(n):
        t[k] = 2 * np.arctan(u[k]) + psi
        t[k] -= 2 * np.pi * np.floor((t[k] + np.pi) / (2 * np.pi))
    sort_prefix(t, n)
    return t, n


@kernel
def _arcs_area(t: FloatArray, n: int, cx: float, cy: float, a: float, b: float, c: float,
               s: float, d11: float, d12: float, d22: float) -> float:
    """Green's-theorem area of disc ∩ ellipse from the n sorted circle crossings t (4,).

    The boundary alternates between arcs of the circle and arcs of the ellipse; an arc belongs
    to it iff its midpoint lies inside the other curve. A circle arc contributes ½ Δt; an
    ellipse arc [s0, s1] contributes ½ [a b Δs + c × (u(s1) - u(s0))], u(s) = p(s) - c.
    """
    area = 0.0
    for k in range(n):
        dt = (t[k + 1] if k + 1 < n else t[0] + 2 * np.pi) - t[k]
        mx, my = np.cos(t[k] + dt / 2) - cx, np.sin(t[k] + dt / 2) - cy
        if d11 * mx * mx + 2 * d12 * mx * my + d22 * my * my < 1.0:
            area += 0.5 * dt
    # The same crossings as parameters of the ellipse c + R diag(a, b) (cos σ, sin σ).
    sig = np.full(4, np.inf)
    for k in range(n):
        px, py = np.cos(t[k]) - cx, np.sin(t[k]) - cy
        sig[k] = np.arctan2((-s * px + c * py) / b, (c * px + s * py) / a)
    sort_prefix(sig, n)
    for k in range(n):
        ds = (sig[k + 1] if k + 1 < n else sig[0] + 2 * np.pi) - sig[k]
        mid = sig[k] + ds / 2
        ux, uy = a * np.cos(mid), b * np.sin(mid)
        qx, qy = cx + c * ux - s * uy, cy + s * ux + c * uy
        if qx * qx + qy * qy < 1.0:
            u0x, u0y = a * np.cos(sig[k]), b * np.sin(sig[k])
            u1x, u1y = a * np.cos(sig[k] + ds), b * np.sin(sig[k] + ds)
            dux = c * (u1x - u0x) - s * (u1y - u0y)
            duy = s * (u1x - u0x) + c * (u1y - u0y)
            area += 0.5 * (a * b * ds + cx * duy - cy * dux)
    return area


def concentric_iou(params1: FloatArray, params2: FloatArray) -> FloatArray:
    """IoU of ellipses moved to a common centre (the best a translation allows), closed form.

    Rows ``[cx, cy, a, b, angle]`` (..., 5), broadcast together; the centres are ignored.
    The affinity sending the first ellipse to the unit circle sends the second to a centred
    ellipse of semi-axes ``s1 >= s2``; with ``s2 < 1 < s1`` the boundaries cross at the polar
    angle ``tan² θ0 = (1 - 1/s1²) / (1/s2² - 1)``, and the intersection is four times the
    circle's sector below ``θ0`` plus the ellipse's sector above it.
    """
    p1, p2 = np.broadcast_arrays(np.asarray(params1, float), np.asarray(params2, float))
    a1, b1, t1 = p1[..., 2], p1[..., 3], p1[..., 4]
    a2, b2, t2 = p2[..., 2], p2[..., 3], p2[..., 4]
    d = t2 - t1  # the second ellipse in the first one's axes, then scaled by 1/a1, 1/b1
    c, s = np.cos(d), np.sin(d)
    m11 = (a2 * a2 * c * c + b2 * b2 * s * s) / (a1 * a1)
    m22 = (a2 * a2 * s * s + b2 * b2 * c * c) / (b1 * b1)
    m12 = (a2 * a2 - b2 * b2) * c * s / (a1 * b1)
    half, diff = (m11 + m22) / 2, np.sqrt(((m11 - m22) / 2) ** 2 + m12 * m12)
    s1 = np.sqrt(half + diff)
    s2 = np.sqrt(np.maximum(half - diff, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        tan0 = np.sqrt(np.clip((1 - 1 / (s1 * s1)) / (1 / (s2 * s2) - 1), 0.0, None))
        crossing = 2 * np.arctan(tan0) + 2 * s1 * s2 * (np.pi / 2 - np.arctan(s1 / s2 * tan0))
    inter = np.where(s2 >= 1, np.pi, np.where(s1 <= 1, np.pi * s1 * s2, crossing))  # unit disc
    inter = inter * a1 * b1
    union = np.pi * a1 * b1 + np.pi * a2 * b2 - inter
    return np.asarray(inter / union)

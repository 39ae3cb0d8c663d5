"""Exact, vectorized intersection-over-union of ellipses (and of boxes).

Method (exact up to root finding):

1. IoU is invariant under affine maps, so each pair is mapped by the affinity that sends the
   "rounder" ellipse (smaller a/b, for conditioning) to the unit circle; the other becomes
   ellipse ``E``.
2. Points of the circle are ``w = e^{it}``; substituting ``cos t = (w + 1/w)/2`` and
   ``sin t = (w - 1/w)/2i`` into ``E``'s conic gives a complex quartic in ``w``, solved for all
   pairs at once as eigenvalues of (N, 4, 4) companion matrices. Roots on the unit circle are
   the boundary crossings (0 to 4).
3. The intersection's boundary alternates between arcs of the circle and arcs of ``E``. Each
   arc between consecutive crossings belongs to it iff its midpoint lies inside the other
   curve; Green's theorem gives each arc's share of the area in closed form. With fewer than
   two crossings the ellipses are nested or disjoint, decided from their centres.

Accuracy against a 4096-gon polygon clipping reference and its cost are in the tests and in
``bench/``.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse, params_box, params_from_shape, rotation_2d
from service.geometry.polynomial import polish_roots, quartic_roots
from service.geometry.types import BoolArray, ComplexArray, FloatArray

_ROOT_TOL = 1e-6  # |w| within this of 1 counts as a crossing of the unit circle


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
    p1 = np.broadcast_to(params1, (*shape, 5)).reshape(-1, 5)
    p2 = np.broadcast_to(params2, (*shape, 5)).reshape(-1, 5)
    out = np.zeros(len(p1))
    b1, b2 = params_box(p1), params_box(p2)  # NaN boxes of placeholders never overlap
    overlap = np.all((b1[:, :2] < b2[:, 2:]) & (b2[:, :2] < b1[:, 2:]), 1)
    idx = np.flatnonzero(overlap)
    out[idx] = _iou_pairs(p1[idx], p2[idx])
    return out.reshape(shape)


def ellipse_iou_matrix(e1: Ellipse, e2: Ellipse) -> FloatArray:
    """IoU of every ellipse of ``e1`` (N,) with every ellipse of ``e2`` (M,): (N, M)."""
    return ellipse_iou(e1[:, None], e2[None, :])


def _iou_pairs(p1: FloatArray, p2: FloatArray) -> FloatArray:
    """IoU of K pairs of valid ellipses given as params rows (K, 5)."""
    # The rounder ellipse becomes the unit circle.
    swap = p1[:, 2] / p1[:, 3] > p2[:, 2] / p2[:, 3]
    ref = np.where(swap[:, None], p2, p1)
    other = np.where(swap[:, None], p1, p2)
    center, S = _to_unit_circle_frame(ref, other)
    axes, angle, _ = params_from_shape(S)
    inter = _intersection_area(center, axes, angle)
    area_other = np.pi * axes[:, 0] * axes[:, 1]
    return np.asarray(np.clip(inter / (np.pi + area_other - inter), 0.0, 1.0))


def _to_unit_circle_frame(ref: FloatArray, other: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Centre (K, 2) and shape (K, 2, 2) of ``other`` where ``ref`` becomes the unit circle.

    The map is ``p' = L (p - c_ref)`` with ``L = diag(1/a, 1/b) R(θ)ᵀ``.
    """
    L = rotation_2d(ref[:, 4]).transpose(0, 2, 1) / ref[:, 2:4, None]
    center = np.einsum("kij,kj->ki", L, other[:, :2] - ref[:, :2])
    R = rotation_2d(other[:, 4])
    S = (R * (other[:, None, 2:4] ** 2)) @ R.transpose(0, 2, 1)
    return center, L @ S @ L.transpose(0, 2, 1)


def _intersection_area(center: FloatArray, axes: FloatArray, angle: FloatArray) -> FloatArray:
    """Area (K,) of the unit disc ∩ the ellipse ``(center, axes, angle)`` (K, ·)."""
    R = rotation_2d(angle)
    D = (R / axes[:, None, :] ** 2) @ R.transpose(0, 2, 1)  # inverse shape matrix
    t, n_cross = _circle_crossings(center, D)
    area = np.empty(len(center))
    nested = n_cross < 2
    area[nested] = _nested_area(center[nested], axes[nested], D[nested])
    cut = ~nested
    if np.any(cut):
        area[cut] = _arcs_area(t[cut], n_cross[cut], center[cut], axes[cut], R[cut], D[cut])
    return area


def _circle_crossings(center: FloatArray, D: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Parameters t (K, 4) of the unit circle's crossings with ellipse (center, D), sorted.

    Unused slots hold +inf; also returns the number of crossings (K,).
    """
    # Conic of the ellipse: pᵀ D p - 2 (D c)ᵀ p + cᵀ D c - 1 = 0, written as
    # M11 x² + 2 M12 x y + M22 y² + 2 m1 x + 2 m2 y + f = 0.
    m = -np.einsum("kij,kj->ki", D, center)
    f = np.einsum("ki,ki->k", center, -m) - 1.0
    d11, d12, d22 = D[:, 0, 0], D[:, 0, 1], D[:, 1, 1]
    # 4 w² × conic(cos t, sin t) = c4 w⁴ + c3 w³ + c2 w² + c1 w + c0 (self-inversive).
    c4 = (d11 - d22) - 2j * d12
    c3 = 4 * (m[:, 0] - 1j * m[:, 1])
    c2 = (2 * (d11 + d22) + 4 * f).astype(complex)
    coeffs: ComplexArray = np.stack([c4, c3, c2, np.conj(c3), np.conj(c4)], 1).astype(complex)
    scale = np.abs(coeffs).max(1)
    identical = scale < 1e-12
    coeffs = coeffs / np.where(identical, 1.0, scale)[:, None]
    # A vanishing leading term (ellipse also a circle here) drops the degree; perturbing c4
    # and c0 equally moves the lost roots to ~0 and ~inf, far from the unit circle, and the
    # polishing below runs on the unperturbed polynomial.
    stable = coeffs.copy()
    tiny = np.abs(stable[:, 0]) < 1e-9
    stable[tiny, 0] = stable[tiny, 4] = 1e-9
    roots = quartic_roots(stable)
    if np.any(tiny):
        roots[tiny] = polish_roots(coeffs[tiny], roots[tiny])
    on_circle = (np.abs(np.abs(roots) - 1.0) < _ROOT_TOL) & ~identical[:, None]
    t = np.where(on_circle, np.angle(roots), np.inf)
    t.sort(1)
    # Identical ellipses: mark as "nested" (n < 2) and let _nested_area return the full disc.
    return t, on_circle.sum(1)


def _inside(points: FloatArray, center: FloatArray, D: FloatArray) -> BoolArray:
    """Whether points (K, P, 2) lie inside ellipses (center (K, 2), D (K, 2, 2))."""
    d = points - center[:, None, :]
    return np.asarray(np.einsum("kpi,kij,kpj->kp", d, D, d) < 1.0)


def _nested_area(center: FloatArray, axes: FloatArray, D: FloatArray) -> FloatArray:
    """Intersection area of the unit disc and an ellipse whose boundaries do not cross.

    They are nested (the smaller one's centre lies inside the larger) or disjoint.
    """
    area_e = np.pi * axes[:, 0] * axes[:, 1]
    e_in_disc = (area_e <= np.pi) & (np.sum(center**2, 1) < 1.0)
    origin = np.zeros((len(center), 1, 2))
    disc_in_e = (area_e >= np.pi) & _inside(origin, center, D)[:, 0]
    return np.where(e_in_disc, area_e, np.where(disc_in_e, np.pi, 0.0))


def _next_cyclic(t: FloatArray, n: FloatArray) -> FloatArray:
    """For sorted parameters t (K, 4) with n valid (K,), the next one cyclically (+2π wrap)."""
    k = np.arange(4)[None, :]
    nxt = np.take_along_axis(t, np.minimum(k + 1, 3).repeat(len(t), 0), 1)
    first = t[:, :1] + 2 * np.pi
    return np.where(k + 1 < n[:, None], nxt, first)


def _arcs_area(t: FloatArray, n: FloatArray, center: FloatArray, axes: FloatArray,
               R: FloatArray, D: FloatArray) -> FloatArray:
    """Green's-theorem area of disc ∩ ellipse from the sorted circle crossings t (K, 4)."""
    used = np.arange(4)[None, :] < n[:, None]
    t = np.where(used, t, 0.0)
    # Arcs of the unit circle (area term ½ Δt about the origin).
    dt = np.where(used, _next_cyclic(t, n) - t, 0.0)
    mid = t + dt / 2
    mid_in = _inside(np.stack([np.cos(mid), np.sin(mid)], -1), center, D)
    area = 0.5 * np.sum(np.where(used & mid_in, dt, 0.0), 1)
    # The same crossings as parameters s of the ellipse c + R diag(a, b) (cos s, sin s).
    pts = np.stack([np.cos(t), np.sin(t)], -1)
    local = np.einsum("kji,kpj->kpi", R, pts - center[:, None, :]) / axes[:, None, :]
    s = np.where(used, np.arctan2(local[..., 1], local[..., 0]), np.inf)
    s.sort(1)
    s = np.where(used, s, 0.0)
    ds = np.where(used, _next_cyclic(s, n) - s, 0.0)
    s_mid = s + ds / 2
    mid_pts = _ellipse_points(s_mid, center, axes, R)
    in_disc = np.sum(mid_pts**2, -1) < 1.0
    # Arc [s0, s1] contributes ½ [a b Δs + c × (u(s1) - u(s0))], u(s) = p(s) - c.
    du = _ellipse_points(s + ds, center, axes, R) - _ellipse_points(s, center, axes, R)
    cross = center[:, None, 0] * du[..., 1] - center[:, None, 1] * du[..., 0]
    ab = axes[:, 0] * axes[:, 1]
    area += 0.5 * np.sum(np.where(used & in_disc, ab[:, None] * ds + cross, 0.0), 1)
    return np.asarray(area)


def _ellipse_points(s: FloatArray, center: FloatArray, axes: FloatArray,
                    R: FloatArray) -> FloatArray:
    """Points (K, P, 2) of ellipses at parameters s (K, P)."""
    unit = np.stack([np.cos(s), np.sin(s)], -1) * axes[:, None, :]
    return np.asarray(np.einsum("kij,kpj->kpi", R, unit) + center[:, None, :])

"""Vectorized roots of complex quartics (Ferrari's closed form, polished by Newton steps).

LAPACK's eigen-solver on companion matrices costs ~12 µs per 4×4 matrix here, which dominates
the ellipse IoU of large batches. Ferrari's method costs a few dozen array operations for any
number of quartics (small batches go to the eigen-solver directly); each root is then
polished by Newton steps on the original polynomial, and the few rows where the result is
still poor (clustered roots, cancellations) are recomputed with the eigen-solver, so the
answer is as accurate as ``numpy.roots`` in every case.

Ferrari (for the depressed quartic ``y⁴ + p y² + q y + r``, ``w = y - a/4``): with ``m`` a
root of the resolvent cubic ``m³ + p m² + (p²/4 - r) m - q²/8 = 0`` and ``s = sqrt(2m)``,
the quartic factors as ``(y² - s y + p/2 + m + q/(2s)) (y² + s y + p/2 + m - q/(2s))``.
"""

from __future__ import annotations

import numpy as np

from service.geometry.types import BoolArray, ComplexArray

_CUBE_ROOTS_OF_UNITY = np.exp(2j * np.pi * np.arange(3) / 3)
#: Below this many quartics the eigen-solver's per-matrix cost is smaller than Ferrari's
#: fixed cost of ~60 array operations (measured with ``make bench-geometry``'s machine).
_EIGEN_BELOW = 24


def _cubic_largest_root(b: ComplexArray, c: ComplexArray, d: ComplexArray) -> ComplexArray:
    """The root of largest modulus of ``m³ + b m² + c m + d`` (K,) by Cardano."""
    P = c - b * b / 3
    Q = 2 * b**3 / 27 - b * c / 3 + d
    disc = np.sqrt(Q * Q / 4 + P**3 / 27)
    # The sign that avoids cancellation in u³.
    u3 = np.where(np.abs(-Q / 2 + disc) >= np.abs(-Q / 2 - disc), -Q / 2 + disc, -Q / 2 - disc)
    u = u3 ** (1 / 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        us = u[:, None] * _CUBE_ROOTS_OF_UNITY
        xs = np.where(np.abs(us) > 0, us - P[:, None] / (3 * us), 0.0)
    ms = xs - b[:, None] / 3
    return np.asarray(np.take_along_axis(ms, np.argmax(np.abs(ms), 1)[:, None], 1)[:, 0])


def _ferrari(coeffs: ComplexArray) -> ComplexArray:
    """Roots (K, 4) of monic-normalized quartics given as (K, 5) coefficients, highest first."""
    a, b, c, d = (coeffs[:, k] / coeffs[:, 0] for k in range(1, 5))
    p = b - 3 * a * a / 8
    q = c - a * b / 2 + a**3 / 8
    r = d - a * c / 4 + a * a * b / 16 - 3 * a**4 / 256
    m = _cubic_largest_root(p, p * p / 4 - r, -q * q / 8)
    s = np.sqrt(2 * m)
    with np.errstate(divide="ignore", invalid="ignore"):
        half_q_over_s = np.where(np.abs(s) > 0, q / (2 * s), 0.0)
    roots = []
    for sign in (1.0, -1.0):  # y² ∓ s y + (p/2 + m ± q/(2s)) = 0
        lin = -sign * s
        const = p / 2 + m + sign * half_q_over_s
        root_disc = np.sqrt(lin * lin - 4 * const)
        roots += [(-lin + root_disc) / 2, (-lin - root_disc) / 2]
    return np.stack(roots, 1) - a[:, None] / 4


def _evaluate(coeffs: ComplexArray, w: ComplexArray) -> tuple[ComplexArray, ComplexArray]:
    """Values and derivatives (K, R) of quartics (K, 5) at points w (K, R) by Horner."""
    p = np.broadcast_to(coeffs[:, :1], w.shape).astype(complex)
    dp = np.zeros_like(p)
    for k in range(1, 5):
        dp = dp * w + p
        p = p * w + coeffs[:, k : k + 1]
    return p, dp


def polish_roots(coeffs: ComplexArray, roots: ComplexArray, steps: int = 2) -> ComplexArray:
    """Newton steps on roots (K, R) of quartics (K, 5), kept only where they lower ``|p(w)|``."""
    for _ in range(steps):
        p, dp = _evaluate(coeffs, roots)
        with np.errstate(divide="ignore", invalid="ignore"):
            candidate = roots - p / dp
        p_new, _ = _evaluate(coeffs, candidate)
        better = np.isfinite(candidate) & (np.abs(p_new) < np.abs(p))
        roots = np.where(better, candidate, roots)
    return roots


def _poor(coeffs: ComplexArray, roots: ComplexArray, tol: float) -> BoolArray:
    """Rows whose roots do not reproduce the polynomial (backward error above ``tol``)."""
    p, _ = _evaluate(coeffs, roots)
    powers = np.abs(roots)[..., None] ** np.arange(4, -1, -1)
    size = np.sum(np.abs(coeffs)[:, None, :] * powers, -1)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(p) <= tol * size)
    # Vieta: the roots must also sum to -c3/c4 (catches a root found twice, another missed).
    total = -coeffs[:, 1] / coeffs[:, 0]
    scale = np.maximum(np.abs(roots).max(1), 1.0)
    return np.asarray(bad.any(1) | ~(np.abs(roots.sum(1) - total) <= 1e3 * tol * 4 * scale))


def quartic_roots(coeffs: ComplexArray, polish_steps: int = 2, tol: float = 1e-12) -> ComplexArray:
    """All four complex roots of each quartic ``c4 w⁴ + c3 w³ + c2 w² + c1 w + c0``.

    Args:
        coeffs: (K, 5) complex coefficients, highest degree first, ``c4 != 0``.
        polish_steps: Newton steps applied to every root.
        tol: backward-error bound; rows above it are recomputed by the eigen-solver.

    Returns:
        (K, 4) roots, in no particular order.

    >>> r = quartic_roots(np.array([[1, 0, -5, 0, 4]], dtype=complex))  # (w²-1)(w²-4)
    >>> np.sort(r.real).round(12).tolist()
    [[-2.0, -1.0, 1.0, 2.0]]
    """
    coeffs = np.asarray(coeffs, dtype=complex)
    if len(coeffs) <= _EIGEN_BELOW:
        return _companion_roots(coeffs, polish_steps)
    with np.errstate(all="ignore"):
        roots = polish_roots(coeffs, _ferrari(coeffs), polish_steps)
        poor = _poor(coeffs, roots, tol)
    if np.any(poor):
        roots[poor] = _companion_roots(coeffs[poor], polish_steps)
    return roots


def _companion_roots(coeffs: ComplexArray, polish_steps: int) -> ComplexArray:
    """Roots (K, 4) as eigenvalues of companion matrices, polished."""
    companion = np.zeros((len(coeffs), 4, 4), dtype=complex)
    companion[:, 1:, :3] = np.eye(3)
    companion[:, :, 3] = -coeffs[:, :0:-1] / coeffs[:, :1]
    return polish_roots(coeffs, np.linalg.eigvals(companion).astype(complex), polish_steps)

"""Real roots of real quartics and cubics (Ferrari and Cardano in real arithmetic, compiled).

Both the exact ellipse IoU (circle crossings, in the half-angle parameter) and P3P (Grunert's
quartic) need only the *real* roots of a real quartic, a few hundred times per frame, so this
solver avoids complex arithmetic altogether:

1. normalize and depress: ``w = y - a/4`` gives ``y⁴ + p y² + q y + r``;
2. the resolvent cubic ``m³ + p m² + (p²/4 - r) m - q²/8 = 0`` always has a real root
   ``m >= 0`` (its value is ``-q²/8 <= 0`` at 0); with its largest real root and
   ``s = sqrt(2m)`` the quartic factors into ``(y² - s y + p/2 + m + q/(2s))
   (y² + s y + p/2 + m - q/(2s))`` (for ``q = 0`` it is a quadratic in ``y²``);
3. each quadratic contributes its real roots; a discriminant within rounding of zero counts as
   a double root (tangency);
4. every root is polished by Newton steps on the original polynomial while they lower
   ``|p(w)|`` (Ferrari alone loses the small roots of a quartic whose roots span many orders
   of magnitude; Newton restores them in a few steps).

Roots that fail a check (backward error, two starts polished onto one root, a mean much
larger than the smallest root) are recomputed from the companion matrix's eigenvalues.
The largest root of the cubic comes from Cardano's formula (one real root) or the
trigonometric form (three), polished by Newton steps. Callers must keep the leading
coefficient away from zero (the IoU kernel rotates its problem so that it is).
"""

from __future__ import annotations

import numpy as np

from service.geometry.jit import inline_kernel, kernel
from service.geometry.small import sort_prefix
from service.geometry.types import FloatArray

#: Quartic coefficients (5,), highest degree first: an array or a tuple (kernels pass tuples).
Coeffs = FloatArray | tuple[float, ...]


@inline_kernel
def _eval_quartic(c: Coeffs, w: float) -> tuple[float, float]:
    """Value and derivative of the quartic ``c`` (5,, highest first) at ``w`` (Horner)."""
    p, dp = c[0], 0.0
    for k in range(1, 5):
        dp = dp * w + p
        p = p * w + c[k]
    return p, dp


@kernel
def cubic_largest_root(b: float, c: float, d: float) -> float:
    """The largest real root of ``m³ + b m² + c m + d``."""
    shift = b / 3
    P = c - b * shift
    Q = 2 * shift**3 - shift * c + d
    disc = Q * Q / 4 + P**3 / 27
    if disc > 0:  # one real root; the sign choice avoids cancellation in u³
        u = np.cbrt(-Q / 2 - np.copysign(np.sqrt(disc), Q))
        x = u - P / (3 * u) if u != 0 else 0.0
    elif P < 0:  # three real roots, the largest at k = 0
        rho = np.sqrt(-P / 3)
        cos3 = min(max(-Q / (2 * rho**3), -1.0), 1.0)
        x = 2 * rho * np.cos(np.arccos(cos3) / 3)
    else:  # P = Q = 0: a triple root
        x = 0.0
    m = x - shift
    for _ in range(2):  # Newton polish on the cubic itself
        f = ((m + b) * m + c) * m + d
        df = (3 * m + 2 * b) * m + c
        if df == 0:
            break
        step = f / df
        if not np.isfinite(step):
            break
        m -= step
    return m


@inline_kernel
def _quadratic_real_roots(b: float, c: float, out: FloatArray, n: int, tol: float) -> int:
    """Append the real roots of ``y² + b y + c`` to ``out`` from index n; returns the new n."""
    disc = b * b - 4 * c
    if disc < 0:
        if disc < -tol * (b * b + 4 * abs(c)):
            return n
        disc = 0.0
    root = np.sqrt(disc)
    # Stable form: the root of larger modulus first, the other by Vieta.
    big = -(b + np.copysign(root, b)) / 2
    out[n] = big
    out[n + 1] = c / big if big != 0 else 0.0
    return n + 2


@inline_kernel
def _newton(c: Coeffs, w: float, max_steps: int) -> float:
    """Newton steps on the quartic ``c`` from ``w`` while they lower ``|p(w)|``."""
    f, df = _eval_quartic(c, w)
    for _ in range(max_steps):
        if df == 0:
            break
        candidate = w - f / df
        f_new, df_new = _eval_quartic(c, candidate)
        if not abs(f_new) < abs(f):  # also stops on NaN
            break
        done = abs(candidate - w) <= 1e-14 * abs(w)
        w, f, df = candidate, f_new, df_new
        if done:
            break
    return w


@kernel
def _trustworthy(c: Coeffs, roots: FloatArray, n: int, tol: float) -> bool:
    """Whether n polished roots are distinct roots of ``c`` (backward error below ``tol``)."""
    for i in range(n):
        w = roots[i]
        size, power = 0.0, 1.0
        for k in range(4, -1, -1):
            size += abs(c[k]) * power
            power *= abs(w)
        if not abs(_eval_quartic(c, w)[0]) <= tol * size:
            return False
        for j in range(i):  # two starts polished onto one root: one of them was not real
            if abs(roots[j] - w) <= 1e-9 * max(1.0, abs(w)):
                return False
    return True


@kernel
def _companion_real_roots(c: Coeffs, roots: FloatArray, max_polish: int) -> int:
    """Real roots of ``c`` from the companion matrix's eigenvalues (the slow, sure path)."""
    companion = np.zeros((4, 4), np.complex128)
    for i in range(3):
        companion[i + 1, i] = 1.0
    for i in range(4):
        companion[i, 3] = -c[4 - i] / c[0]
    n = 0
    for z in np.linalg.eigvals(companion):
        if abs(z.imag) <= 1e-7 * max(1.0, abs(z)):
            roots[n] = _newton(c, z.real, max_polish)
            n += 1
    return n


@kernel
def quartic_real_roots(c: Coeffs, max_polish: int = 8) -> tuple[FloatArray, int]:
    """Real roots of ``c[0] w⁴ + c[1] w³ + c[2] w² + c[3] w + c[4]`` (``c[0] != 0``).

    Returns:
        roots (4,) whose first n are the real roots in ascending order (the rest NaN), and n.
    """
    roots = np.full(4, np.nan)
    a, b, cc, d = c[1] / c[0], c[2] / c[0], c[3] / c[0], c[4] / c[0]
    p = b - 3 * a * a / 8
    q = cc - a * b / 2 + a**3 / 8
    r = d - a * cc / 4 + a * a * b / 16 - 3 * a**4 / 256
    tol = 1e-10
    scale = max(abs(p), np.sqrt(abs(r)), np.cbrt(q * q), 1e-300)
    m = cubic_largest_root(p, p * p / 4 - r, -q * q / 8)
    n = 0
    if m > 1e-14 * scale:
        s = np.sqrt(2 * m)
        n = _quadratic_real_roots(-s, p / 2 + m + q / (2 * s), roots, n, tol)
        n = _quadratic_real_roots(s, p / 2 + m - q / (2 * s), roots, n, tol)
    else:  # q ≈ 0: y⁴ + p y² + r, a quadratic in z = y²
        z = np.full(2, np.nan)
        nz = _quadratic_real_roots(p, r, z, 0, tol)
        for k in range(nz):
            if z[k] >= 0:
                roots[n], roots[n + 1] = np.sqrt(z[k]), -np.sqrt(z[k])
                n += 2
    for k in range(n):
        roots[k] = _newton(c, roots[k] - a / 4, max_polish)
    # Depressing by a/4 cancels digits of roots much smaller than the roots' mean (and can
    # turn a complex pair into two spurious real roots): then ask the eigen-solver.
    smallest = np.inf
    for k in range(n):
        smallest = min(smallest, abs(roots[k]))
    if abs(a) / 4 > 1e4 * max(smallest, 1e-300) or not _trustworthy(c, roots, n, 1e-12):
        roots[:] = np.nan
        n = _companion_real_roots(c, roots, max_polish)
    sort_prefix(roots, n)
    return roots, n


@kernel
def _quartic_real_roots_batch(coeffs: FloatArray, max_polish: int) -> FloatArray:
    out = np.empty((coeffs.shape[0], 4))
    for k in range(coeffs.shape[0]):
        out[k] = quartic_real_roots(coeffs[k], max_polish)[0]
    return out


def real_roots(coeffs: FloatArray, max_polish: int = 8) -> FloatArray:
    """Real roots (K, 4) of K real quartics (K, 5) (highest degree first), ascending, NaN-padded.

    >>> real_roots(np.array([[1.0, 0.0, -5.0, 0.0, 4.0]]))  # (w²-1)(w²-4)
    array([[-2., -1.,  1.,  2.]])
    """
    coeffs = np.ascontiguousarray(coeffs, dtype=np.float64).reshape(-1, 5)
    return _quartic_real_roots_batch(coeffs, max_polish)

"""Vectorized quartic roots against numpy.roots, including clustered and degenerate cases."""

from __future__ import annotations

import numpy as np

from service.geometry.polynomial import quartic_roots


def match_roots(found: np.ndarray, expected: np.ndarray) -> float:
    """Largest distance after pairing each expected root with its nearest unused found one."""
    remaining = list(found)
    worst = 0.0
    for r in expected:
        d = [abs(r - f) for f in remaining]
        worst = max(worst, min(d))
        remaining.pop(int(np.argmin(d)))
    return worst


def test_random_quartics_match_numpy_roots(rng: np.random.Generator) -> None:
    coeffs = rng.normal(size=(500, 5)) + 1j * rng.normal(size=(500, 5))
    roots = quartic_roots(coeffs)
    for c, r in zip(coeffs, roots, strict=True):
        ref = np.roots(c)
        assert match_roots(r, ref) < 1e-9 * max(1.0, np.abs(ref).max())


def test_quartics_built_from_known_roots() -> None:
    cases = [
        [1.0, 2.0, 3.0, 4.0],
        [1.0, 1.0, 2.0, 2.0],                                 # two double roots
        [0.5j, 0.5j, 0.5j, -1.0],                             # a triple root
        [np.exp(1j * t) for t in (0.1, 0.1 + 1e-7, 2.0, 4.0)],  # on the unit circle, clustered
        [1e-3, 1.0, 1e3, -2.0],                               # widely spread magnitudes
        [0.0, 1.0, -1.0, 2.0],                                # a zero root (q = 0 paths)
        [1.0, -1.0, 1j, -1j],                                 # biquadratic
    ]
    coeffs = np.array([np.poly(r) for r in cases], dtype=complex)
    small = quartic_roots(coeffs)  # few rows: the eigen-solver path
    large = quartic_roots(np.tile(coeffs, (10, 1)))[: len(cases)]  # Ferrari's path
    for r, expected, c in zip(np.concatenate([small, large]), cases * 2, np.tile(coeffs, (2, 1)),
                              strict=True):
        # A root of multiplicity k is only determined to ~eps^(1/k) of its size.
        mult = max(np.sum(np.isclose(expected, e, atol=1e-6)) for e in expected)
        tol = {1: 1e-9, 2: 1e-6, 3: 1e-4}[int(mult)] * max(1.0, np.abs(expected).max())
        assert match_roots(r, np.array(expected)) < tol, (expected, r)
        size = np.abs(c).sum() * max(1, np.abs(r).max()) ** 4
        assert np.allclose(np.polyval(c, r), 0, atol=1e-9 * size)

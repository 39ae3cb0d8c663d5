"""Real roots of real quartics against numpy.roots, including clustered and degenerate cases."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.polynomial import cubic_largest_root, real_roots


def reference_real_roots(c: np.ndarray) -> np.ndarray:
    """numpy.roots' real roots (imaginary part below 1e-7 of their size), ascending."""
    r = np.roots(c)
    return np.sort(r[np.abs(r.imag) <= 1e-7 * np.maximum(1.0, np.abs(r))].real)


def test_random_quartics_match_numpy_roots(rng: np.random.Generator) -> None:
    coeffs = rng.normal(size=(2000, 5)) * rng.choice([1e-2, 1.0, 1e2], size=(2000, 5))
    roots = real_roots(coeffs)
    counts = []
    for c, r in zip(coeffs, roots, strict=True):
        ref = reference_real_roots(c)
        found = r[np.isfinite(r)]
        assert len(found) == len(ref), (c, found, ref)
        assert np.allclose(found, ref, rtol=1e-8, atol=1e-9), (c, found, ref)
        counts.append(len(ref))
    assert set(counts) == {0, 2, 4}  # the draw exercises every case


@pytest.mark.parametrize("expected", [
    [1.0, 2.0, 3.0, 4.0],
    [-3.0, -1.0, 0.5, 7.0],
    [1e-3, 1.0, 1e3, -2.0],      # widely spread magnitudes
    [0.0, 1.0, -1.0, 2.0],       # a zero root (q = 0 paths)
    [-2.0, -1.0, 1.0, 2.0],      # biquadratic
    [1.0, 1.0, 2.0, 2.0],        # two double roots (tangencies)
    [0.3, 0.3 + 1e-7, 2.0, 4.0],  # clustered
])
def test_quartics_built_from_known_real_roots(expected: list[float]) -> None:
    c = np.asarray(np.poly(expected), np.float64)
    found = real_roots(c[None])[0]
    found = found[np.isfinite(found)]
    assert len(found) == 4
    # A root of multiplicity k is only determined to ~eps^(1/k) of its size.
    mult = max(np.sum(np.isclose(expected, e, atol=1e-6)) for e in expected)
    tol = {1: 1e-9, 2: 1e-6}[int(mult)] * max(1.0, np.abs(expected).max())
    assert np.allclose(found, np.sort(expected), atol=tol), (expected, found)


def test_quartics_with_complex_roots_keep_only_the_real_ones() -> None:
    c = np.real(np.poly([1 + 2j, 1 - 2j, -0.5, 3.0]))
    found = real_roots(c[None])[0]
    assert np.allclose(found[:2], [-0.5, 3.0]) and np.all(np.isnan(found[2:]))
    assert np.all(np.isnan(real_roots(np.real(np.poly([1j, -1j, 2 + 1j, 2 - 1j]))[None])))


@pytest.mark.parametrize("roots", [[1.0, 2.0, 3.0], [-5.0, 0.1, 0.2], [4.0, 4.0, 4.0],
                                   [0.0, 0.0, -1.0]])
def test_cubic_largest_root(roots: list[float]) -> None:
    _, b, c, d = np.poly(roots)
    assert cubic_largest_root(b, c, d) == pytest.approx(max(roots), abs=1e-6)
    # One real root (the other two complex): x³ - x² + x - 1 = (x - 1)(x² + 1).
    assert cubic_largest_root(-1.0, 1.0, -1.0) == pytest.approx(1.0, abs=1e-12)

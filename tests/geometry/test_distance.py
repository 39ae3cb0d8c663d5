"""Ellipse distances: zero at identity, closed forms against definitions, smoothness."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import sqrtm

from service.geometry.distance import (
    bhattacharyya,
    level_set_residuals,
    sqrtm_spd2,
    wasserstein2_sq,
    wasserstein_residuals,
)
from service.geometry.ellipse import Ellipse
from tooling.cameras import random_ellipses


def test_wasserstein_closed_form_matches_matrix_square_roots(rng: np.random.Generator) -> None:
    a, b = random_ellipses(rng, 20), random_ellipses(rng, 20)
    w = wasserstein2_sq(a, b)
    for i in range(20):
        S1, S2 = a[i].shape_matrix(), b[i].shape_matrix()
        r1 = sqrtm(S1)
        cross = np.trace(sqrtm(r1 @ S2 @ r1)).real
        expected = np.sum((a[i].center - b[i].center) ** 2) + np.trace(S1 + S2) - 2 * cross
        assert w[i] == pytest.approx(expected, rel=1e-9, abs=1e-6)


def test_residual_forms(rng: np.random.Generator) -> None:
    a, b = random_ellipses(rng, 30), random_ellipses(rng, 30)
    w = wasserstein2_sq(a, b)
    r = wasserstein_residuals(a, b)
    assert r.shape == (30, 5)
    assert np.all(np.sum(r**2, 1) >= w - 1e-6)  # an upper bound in general ...
    same_angle = Ellipse(b.center, b.axes, a.angle)
    np.testing.assert_allclose(np.sum(wasserstein_residuals(a, same_angle) ** 2, 1),
                               wasserstein2_sq(a, same_angle), rtol=1e-9)  # ... exact when aligned
    np.testing.assert_allclose(wasserstein_residuals(a, a), 0.0, atol=1e-9)
    np.testing.assert_allclose(level_set_residuals(a, a), 0.0, atol=1e-9)
    assert level_set_residuals(a, b).shape == (30, 24)
    assert np.all(np.abs(level_set_residuals(a, b)).max(1) > 1e-3)


def test_distances_grow_with_the_offset() -> None:
    e = Ellipse([100.0, 100.0], [30.0, 10.0], 0.2)
    shifts = [0.0, 1.0, 2.0, 5.0, 10.0]
    moved = [Ellipse([100.0 + s, 100.0], [30.0, 10.0], 0.2) for s in shifts]
    w = [float(wasserstein2_sq(e, m)) for m in moved]
    np.testing.assert_allclose(w, np.square(shifts), atol=1e-9)  # same shape: |Δc|²
    bh = [float(bhattacharyya(e, m)) for m in moved]
    ls = [float(np.sum(level_set_residuals(e, m) ** 2)) for m in moved]
    assert np.all(np.diff(bh) > 0) and np.all(np.diff(ls) > 0) and bh[0] == pytest.approx(0.0)


def test_bhattacharyya_is_scale_invariant() -> None:
    a = Ellipse([0.0, 0.0], [3.0, 1.0], 0.3)
    b = Ellipse([1.0, 0.5], [2.0, 1.5], -0.4)
    scaled = [Ellipse(e.center * 10, e.axes * 10, e.angle) for e in (a, b)]
    assert float(bhattacharyya(a, b)) == pytest.approx(float(bhattacharyya(*scaled)))


def test_sqrtm_spd2() -> None:
    S = np.array([[5.0, 2.0], [2.0, 3.0]])
    r = sqrtm_spd2(S)
    np.testing.assert_allclose(r @ r, S)
    np.testing.assert_allclose(r, sqrtm(S).real)

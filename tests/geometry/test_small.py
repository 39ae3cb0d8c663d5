"""The fixed-size kernels of service.geometry.small against numpy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.geometry.small import argsort_descending, eigh3, inverse3, sort_prefix


@pytest.mark.slow
def test_eigh3_matches_lapack_on_random_and_near_degenerate_matrices(
        rng: np.random.Generator) -> None:
    A = rng.normal(size=(300, 3, 3))
    Q = Rotation.random(300, random_state=rng).as_matrix()
    # Two eigenvalues equal to 1e-9, as in P1E's pencil, at scales from 1e-3 to 1e3.
    d = np.stack([rng.normal(size=300), np.ones(300), 1 + 1e-9 * rng.normal(size=300)], 1)
    near = np.einsum("nij,nj,nkj->nik", Q, d * rng.uniform(1e-3, 1e3, (300, 1)), Q)
    for S in np.concatenate([A + np.swapaxes(A, 1, 2), near]):
        values, vectors = eigh3(S)
        ref = np.linalg.eigvalsh(S)
        scale = np.abs(ref).max()
        np.testing.assert_allclose(values, ref, atol=1e-13 * scale)
        np.testing.assert_allclose(S @ vectors, vectors * values, atol=1e-13 * scale)
        np.testing.assert_allclose(vectors.T @ vectors, np.eye(3), atol=1e-13)


def test_inverse3(rng: np.random.Generator) -> None:
    for M in rng.normal(size=(50, 3, 3)):
        np.testing.assert_allclose(inverse3(M) @ M, np.eye(3), atol=1e-9)


def test_sorts_match_numpy_with_ties_and_nan(rng: np.random.Generator) -> None:
    for _ in range(50):
        x = rng.integers(0, 5, 13).astype(float)  # many ties
        x[rng.random(13) < 0.2] = np.nan
        order = np.empty(13, np.int64)
        argsort_descending(x, order)
        finite = np.isfinite(x)
        expected = np.r_[np.flatnonzero(finite)[np.argsort(-x[finite], kind="stable")],
                         np.flatnonzero(~finite)]
        np.testing.assert_array_equal(order, expected)
        y = rng.normal(size=6)
        head = y.copy()
        sort_prefix(head, 4)
        np.testing.assert_array_equal(head, np.r_[np.sort(y[:4]), y[4:]])

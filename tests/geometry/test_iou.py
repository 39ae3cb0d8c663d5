"""Ellipse IoU: exact method against a polygon-clipping reference and analytic cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.geometry.ellipse import Ellipse
from service.geometry.iou import box_iou, ellipse_iou, ellipse_iou_matrix
from tests.fixtures.geometry import polygon_iou_reference
from tooling.cameras import random_ellipses

#: Largest |exact - reference| measured: 3e-10 over 40 random pairs and the cases below
#: (reference: area-matched 2048-gon clipping, tests/fixtures/geometry.py).
REFERENCE_TOL = 1e-8


def iou(e1: Ellipse, e2: Ellipse) -> float:
    return float(ellipse_iou(e1, e2))


def check_against_reference(e1: Ellipse, e2: Ellipse) -> None:
    ref = polygon_iou_reference(e1, e2)
    assert iou(e1, e2) == pytest.approx(ref, abs=REFERENCE_TOL)
    assert iou(e2, e1) == pytest.approx(ref, abs=REFERENCE_TOL)


@pytest.mark.slow
def test_random_pairs_match_the_reference(rng: np.random.Generator) -> None:
    a, b = random_ellipses(rng, 12, spread=40), random_ellipses(rng, 12, spread=40)
    exact = ellipse_iou(a, b)
    ref = np.array([polygon_iou_reference(a[i], b[i]) for i in range(12)])
    assert np.max(np.abs(exact - ref)) < REFERENCE_TOL
    assert np.count_nonzero(ref > 0.05) >= 6  # the draw really exercises overlaps


@pytest.mark.parametrize(
    ("e1", "e2"),
    [
        # nested, off-centre
        (Ellipse([0.0, 0.0], [10.0, 6.0], 0.3), Ellipse([2.0, 1.0], [3.0, 1.0], -1.0)),
        # crossing at four points
        (Ellipse([0.0, 0.0], [10.0, 2.0], 0.0), Ellipse([0.5, 0.2], [9.0, 2.5], np.pi / 2 - 0.2)),
        # disjoint although their boxes overlap
        (Ellipse([0.0, 0.0], [10.0, 1.0], np.pi / 4), Ellipse([4.0, -4.0], [10.0, 1.0], np.pi / 4)),
        # same shape and orientation, shifted (the quartic's degree drops)
        (Ellipse([0.0, 0.0], [8.0, 3.0], 0.6), Ellipse([2.0, 1.0], [8.0, 3.0], 0.6)),
        # extremely elongated, crossing
        (Ellipse([0.0, 0.0], [1000.0, 1.0], 0.0), Ellipse([0.0, 0.0], [1000.0, 1.0], 0.01)),
        # extremely elongated, almost parallel and overlapping along their length
        (Ellipse([0.0, 0.0], [1000.0, 1.0], 0.0), Ellipse([3.0, 0.3], [900.0, 1.5], 1e-4)),
        # tiny against large
        (Ellipse([100.0, 50.0], [400.0, 300.0], 0.1), Ellipse([380.0, 60.0], [5.0, 2.0], 1.0)),
    ],
    ids=["nested", "four-crossings", "disjoint", "translated-same-shape", "needles-crossing",
         "needles-parallel", "tiny-at-the-border"],
)
def test_special_configurations_match_the_reference(e1: Ellipse, e2: Ellipse) -> None:
    check_against_reference(e1, e2)


def test_analytic_values() -> None:
    circle = Ellipse([0.0, 0.0], [1.0, 1.0], 0.0)
    assert iou(circle, circle) == 1.0
    e = Ellipse([3.0, 4.0], [5.0, 2.0], 0.7)
    assert iou(e, e) == pytest.approx(1.0, abs=1e-12)
    assert iou(circle, Ellipse([0.0, 0.0], [2.0, 2.0], 0.0)) == pytest.approx(0.25, abs=1e-12)
    # Two unit circles at distance d: lens area 2 acos(d/2) - (d/2) sqrt(4 - d²).
    for d in (0.1, 0.7, 1.0, 1.9):
        lens = 2 * np.arccos(d / 2) - d / 2 * np.sqrt(4 - d * d)
        shifted = Ellipse([d, 0.0], [1.0, 1.0], 0.0)
        assert iou(circle, shifted) == pytest.approx(lens / (2 * np.pi - lens), abs=1e-10)
    # A 2:1 ellipse and its 90° rotation cross at x = y = ±2/√5; the intersection is eight
    # elliptic sectors of area (a b / 2)·atan(1/2) with a b = 2.
    cross = Ellipse([0.0, 0.0], [2.0, 1.0], np.pi / 2)
    inter = 8 * np.arctan(0.5)
    assert iou(Ellipse([0.0, 0.0], [2.0, 1.0], 0.0), cross) == pytest.approx(
        inter / (4 * np.pi - inter), abs=1e-12)


def test_tangent_ellipses() -> None:
    unit = Ellipse([0.0, 0.0], [1.0, 1.0], 0.0)
    # Externally tangent.
    assert iou(unit, Ellipse([2.0, 0.0], [1.0, 1.0], 0.0)) == pytest.approx(0.0, abs=1e-12)
    assert iou(Ellipse([0.0, 0.0], [2.0, 1.0], 0.0),
               Ellipse([3.0, 0.0], [1.0, 1.0], 0.0)) == pytest.approx(0.0, abs=1e-9)
    # Internally tangent at one point, and at two points. A tangency is a double root of the
    # quartic, known only to ~sqrt(machine epsilon), hence the looser bound.
    assert iou(unit, Ellipse([0.5, 0.0], [0.5, 0.5], 0.0)) == pytest.approx(0.25, abs=1e-7)
    assert iou(Ellipse([0.0, 0.0], [2.0, 1.0], 0.0), unit) == pytest.approx(0.5, abs=1e-7)
    # Almost tangent, from both sides.
    for gap in (1e-6, -1e-6):
        other = Ellipse([2.0 + gap, 0.0], [1.0, 1.0], 0.0)
        check_against_reference(unit, other)


@given(st.integers(0, 2**32 - 1))
@settings(max_examples=50)
def test_iou_is_invariant_under_affine_maps_and_symmetric(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pair = random_ellipses(rng, 2, spread=50)
    a, b = pair[0], pair[1]
    A = np.hstack([rng.normal(size=(2, 2)), rng.normal(scale=100, size=(2, 1))])
    if abs(np.linalg.det(A[:, :2])) < 0.05:
        return
    base = iou(a, b)
    assert iou(b, a) == pytest.approx(base, abs=1e-9)
    assert iou(a.transform(A), b.transform(A)) == pytest.approx(base, abs=1e-7)


@pytest.mark.slow
def test_batching_broadcasting_and_placeholders(rng: np.random.Generator) -> None:
    a, b = random_ellipses(rng, 6), random_ellipses(rng, 4)
    M = ellipse_iou_matrix(a, b)
    assert M.shape == (6, 4)
    for i in range(6):
        for j in range(4):
            assert M[i, j] == pytest.approx(iou(a[i], b[j]), abs=1e-12)
    placeholder = Ellipse([np.nan, np.nan], [np.nan, np.nan], np.nan)
    assert ellipse_iou(a, placeholder).tolist() == [0.0] * 6
    assert ellipse_iou(a[0], a[0]).shape == ()


def test_box_iou() -> None:
    one, other = np.array([0.0, 0, 2, 2]), np.array([1.0, 1, 3, 3])
    assert float(box_iou(one, other)) == pytest.approx(1 / 7)
    assert float(box_iou(np.array([0.0, 0, 1, 1]), np.array([2.0, 2, 3, 3]))) == 0.0
    unit = np.array([0.0, 0.0, 1.0, 1.0])
    assert box_iou(np.tile(unit, (3, 1, 1)), np.tile(unit, (5, 1))).shape == (3, 5)


def test_monte_carlo_reference(rng: np.random.Generator) -> None:
    # An independent check that shares no code with the exact method or the polygon
    # reference: uniform samples in the union box, 4 standard errors of tolerance.
    a = Ellipse([0.0, 0.0], [30.0, 8.0], 0.4)
    b = Ellipse([6.0, 3.0], [20.0, 12.0], -0.9)
    n = 400_000
    lo = np.minimum(a.box()[:2], b.box()[:2])
    hi = np.maximum(a.box()[2:], b.box()[2:])
    pts = rng.uniform(lo, hi, (n, 2))
    in_a, in_b = a.normalized_radius(pts) < 1, b.normalized_radius(pts) < 1
    p_inter, p_union = np.mean(in_a & in_b), np.mean(in_a | in_b)
    estimate = p_inter / p_union
    stderr = np.sqrt(estimate * (1 - estimate) / (n * p_union))
    assert abs(iou(a, b) - estimate) < 4 * stderr

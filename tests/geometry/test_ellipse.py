"""Ellipse parameters, conics, boxes and transforms: round trips, conventions, exceptions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.geometry.ellipse import Ellipse, fit_ellipse, wrap_half_pi


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi], neither NaN nor infinite."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


centers = st.tuples(finite(-2000, 2000), finite(-2000, 2000))
angles = finite(-10, 10)


@st.composite
def ellipses(draw: st.DrawFn, max_ratio: float = 1e3) -> Ellipse:
    b = draw(finite(0.5, 500))
    a = b * draw(finite(1.0, max_ratio))
    return Ellipse(draw(centers), [a, b], draw(angles))


def assert_same_ellipse(e1: Ellipse, e2: Ellipse, rtol: float = 1e-7) -> None:
    """Same centre, axes and shape matrix (which carries the angle without its wrap ambiguity).

    A conic in pixel coordinates of a small ellipse far from the origin is ill-conditioned:
    its entries grow like (|c| / b)², so about 2·log10(|c| / b) digits are lost. The
    tolerance grows with that condition number.
    """
    scale = float(np.max(e1.axes))
    cond = (1 + float(np.abs(e1.center).max() / e1.axes[1])) ** 2
    tol = max(rtol, 1e-12 * cond)
    np.testing.assert_allclose(e1.center, e2.center, atol=tol * (scale + np.abs(e1.center).max()))
    np.testing.assert_allclose(e1.axes, e2.axes, rtol=tol * 10, atol=tol * scale)
    np.testing.assert_allclose(e1.shape_matrix(), e2.shape_matrix(), atol=10 * tol * scale**2)


# ------------------------------------------------------------------ feature / round trips
@given(ellipses())
def test_params_conic_params_round_trip(e: Ellipse) -> None:
    assert_same_ellipse(e, Ellipse.from_conic(e.as_conic()))


@given(ellipses())
def test_params_dual_params_round_trip(e: Ellipse) -> None:
    assert_same_ellipse(e, Ellipse.from_dual(e.as_dual()))


@given(ellipses(max_ratio=50), finite(-1e3, 1e3).filter(lambda s: abs(s) > 1e-3))
def test_conic_scale_and_sign_do_not_matter(e: Ellipse, s: float) -> None:
    assert_same_ellipse(e, Ellipse.from_conic(s * e.as_conic()))
    assert_same_ellipse(e, Ellipse.from_dual(s * e.as_dual()))


def assert_proportional(M1: np.ndarray, M2: np.ndarray, tol: float = 1e-7) -> None:
    """M1 = s M2 for some scalar s (of either sign), to a relative tolerance."""
    s = np.sum(M1 * M2) / np.sum(M2 * M2)
    assert np.linalg.norm(M1 - s * M2) <= tol * np.linalg.norm(M1)


@given(ellipses(max_ratio=100))
def test_dual_of_dual_is_the_primal(e: Ellipse) -> None:
    C, Cs = e.as_conic(), e.as_dual()
    assert_proportional(np.linalg.inv(Cs), C)
    assert_proportional(np.linalg.inv(C), Cs)


@given(ellipses())
def test_boundary_points_satisfy_both_conics(e: Ellipse) -> None:
    p = e.sample(16)
    h = np.concatenate([p, np.ones((16, 1))], 1)
    C = e.as_conic()
    # xᵀ C x scaled by the size of the terms it sums.
    assert np.all(np.abs(np.einsum("pi,ij,pj->p", h, C, h)) < 1e-9 * (1 + np.abs(h).max() ** 2
                                                                      * np.abs(C).max()))
    np.testing.assert_allclose(e.normalized_radius(p), 1.0, atol=1e-9)


def test_batched_conversions_match_single_ones(rng: np.random.Generator) -> None:
    n = 50
    batch = Ellipse(rng.uniform(0, 640, (n, 2)), rng.uniform(1, 100, (n, 2)),
                    rng.uniform(-3, 3, n))
    back = Ellipse.from_dual(batch.as_dual())
    assert back.shape == (n,)
    for i in range(n):
        np.testing.assert_allclose(back[i].as_params(), Ellipse.from_dual(batch[i].as_dual())
                                   .as_params(), atol=1e-9)
    np.testing.assert_allclose(Ellipse.from_conic(batch.as_conic()).shape_matrix(),
                               batch.shape_matrix(), rtol=1e-9, atol=1e-6)


# ------------------------------------------------------------------ boxes
@given(ellipses())
def test_box_is_the_bounding_box_of_the_boundary(e: Ellipse) -> None:
    p = e.sample(20000)
    box = e.box()
    size = float(e.axes[0])
    np.testing.assert_allclose(box[:2], p.min(0), atol=1e-6 * size + 1e-9)
    np.testing.assert_allclose(box[2:], p.max(0), atol=1e-6 * size + 1e-9)
    assert np.all(box[:2] <= p.min(0) + 1e-9 * size) and np.all(box[2:] >= p.max(0) - 1e-9 * size)


def test_inscribed_ellipse_of_a_box_touches_its_four_sides() -> None:
    box = np.array([10.0, 20.0, 110.0, 60.0])
    e = Ellipse.inscribed_in_box(box)
    np.testing.assert_allclose(e.center, [60.0, 40.0])
    np.testing.assert_allclose(e.axes, [50.0, 20.0])
    assert float(e.angle) == 0.0
    np.testing.assert_allclose(e.box(), box)
    tall = Ellipse.inscribed_in_box(np.array([0.0, 0.0, 10.0, 30.0]))
    np.testing.assert_allclose(tall.axes, [15.0, 5.0])
    assert float(tall.angle) == pytest.approx(-np.pi / 2)
    np.testing.assert_allclose(tall.box(), [0, 0, 10, 30], atol=1e-12)


# ------------------------------------------------------------------ transforms
def _apply_h(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    h = np.concatenate([p, np.ones((*p.shape[:-1], 1))], -1) @ H.T
    return np.asarray(h[..., :2] / h[..., 2:])


@given(ellipses(max_ratio=20), st.integers(0, 2**32 - 1))
@settings(max_examples=200)
def test_homography_transform_agrees_with_transformed_points(e: Ellipse, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # A random homography whose perspective part, relative to the ellipse's extent, sends
    # the ellipse through infinity in some draws and not in others.
    extent = float(np.abs(e.center).max() + e.axes[0])
    H = np.eye(3) + rng.normal(scale=0.2, size=(3, 3))
    H[2, :2] = rng.normal(scale=1.0 / extent, size=2)
    H[2, 2] = 1.0
    if np.linalg.cond(H) > 1e4:
        return
    out = e.transform(H, strict=False)
    # The image is an ellipse iff the line H[2] (the pre-image of the line at infinity) misses
    # the ellipse, i.e. its homogeneous weight keeps one sign along the boundary.
    boundary = np.concatenate([e.sample(4096), np.ones((4096, 1))], 1)
    w = boundary @ H[2]
    if np.min(np.abs(w)) < 1e-3 * np.max(np.abs(w)):
        return  # too close to tangency to call
    assert bool(out.valid) == bool(np.all(w > 0) or np.all(w < 0))
    if out.valid:
        mapped = _apply_h(H, e.sample(64))
        np.testing.assert_allclose(out.normalized_radius(mapped), 1.0, atol=1e-6)


def test_affine_transform_and_batching() -> None:
    e = Ellipse([[10.0, 5.0], [0.0, 0.0]], [[4.0, 2.0], [3.0, 1.0]], [0.3, -1.0])
    A = np.array([[2.0, 0.5, 3.0], [-0.2, 1.5, -7.0]])
    out = e.transform(A)
    assert out.shape == (2,)
    mapped = e.sample(32) @ A[:, :2].T + A[:, 2]
    np.testing.assert_allclose(out.normalized_radius(mapped), 1.0, atol=1e-12)
    # Area scales by |det A|.
    np.testing.assert_allclose(out.area(), e.area() * abs(np.linalg.det(A[:, :2])))


def test_crop_and_resize_maps_the_centre_like_a_point() -> None:
    e = Ellipse([300.0, 200.0], [40.0, 10.0], 0.4)
    crop_from_img = np.array([[0.5, 0, -100], [0, 0.5, -50]])  # crop at (200, 100), scale 0.5
    out = e.transform(crop_from_img)
    np.testing.assert_allclose(out.center, [50.0, 50.0])
    np.testing.assert_allclose(out.axes, [20.0, 5.0])
    assert float(out.angle) == pytest.approx(0.4)


def test_homography_sending_the_ellipse_through_infinity_is_an_error() -> None:
    e = Ellipse([0.0, 0.0], [2.0, 1.0], 0.0)
    H = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, 0]])  # sends the line x = 0 to infinity
    with pytest.raises(ValueError, match="not a real"):
        e.transform(H)
    assert not e.transform(H, strict=False).valid


# ------------------------------------------------------------------ fitting
def test_fit_ellipse_recovers_an_ellipse_from_its_points(rng: np.random.Generator) -> None:
    e = Ellipse([320.0, 240.0], [80.0, 30.0], 0.7)
    fitted = fit_ellipse(e.points(rng.uniform(0, 2 * np.pi, 40)))
    assert_same_ellipse(e, fitted, rtol=1e-9)
    with pytest.raises(ValueError, match="at least 5"):
        fit_ellipse(e.sample(4))


# ------------------------------------------------------------------ conventions
def test_angle_is_measured_from_x_towards_y() -> None:
    e = Ellipse([0.0, 0.0], [2.0, 1.0], np.pi / 4)
    # The a-axis end point lies at +x and +y: down-right on screen (y points down).
    np.testing.assert_allclose(e.points(np.array([0.0]))[0], [np.sqrt(2), np.sqrt(2)])


@given(angles)
def test_canonical_angle_range(angle: float) -> None:
    e = Ellipse([0.0, 0.0], [3.0, 1.0], angle)
    assert -np.pi / 2 <= float(e.angle) < np.pi / 2
    assert float(e.axes[0]) >= float(e.axes[1])


def test_canonical_form_swaps_axes_and_wraps() -> None:
    assert float(Ellipse([0, 0], [2.0, 1.0], np.pi / 2).angle) == pytest.approx(-np.pi / 2)
    swapped = Ellipse([0, 0], [1.0, 2.0], 0.1)
    np.testing.assert_allclose(swapped.axes, [2.0, 1.0])
    assert float(swapped.angle) == pytest.approx(0.1 + np.pi / 2 - np.pi)
    np.testing.assert_allclose(wrap_half_pi(np.array([-np.pi / 2, 3 * np.pi / 2, 0.2 + np.pi])),
                               [-np.pi / 2, -np.pi / 2, 0.2])


def test_dual_normalization_and_sign_inside() -> None:
    e = Ellipse([5.0, -3.0], [2.0, 1.0], 0.2)
    assert e.as_dual()[2, 2] == -1.0
    C = e.as_conic()
    inside, outside = np.array([5.0, -3.0, 1.0]), np.array([50.0, 0.0, 1.0])
    assert inside @ C @ inside < 0 < outside @ C @ outside


# ------------------------------------------------------------------ exceptions and shapes
def test_invalid_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="axes"):
        Ellipse([0, 0], [1.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="center"):
        Ellipse([0, 0, 0], [1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="finite"):
        Ellipse([np.inf, 0], [1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="box"):
        Ellipse.inscribed_in_box(np.array([10.0, 0, 5, 5]))
    hyperbola = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(ValueError, match="not a real"):
        Ellipse.from_conic(hyperbola)
    with pytest.raises(ValueError, match="not a real"):
        Ellipse.from_dual(hyperbola)
    imaginary = np.eye(3)
    with pytest.raises(ValueError, match="not a real"):
        Ellipse.from_dual(imaginary)
    assert not Ellipse.from_conic(np.stack([hyperbola, np.eye(3)]), strict=False).valid.any()


def test_placeholders_and_shapes() -> None:
    e = Ellipse([[0.0, 0.0], [np.nan, np.nan]], [[2.0, 1.0], [np.nan, np.nan]], [0.0, np.nan])
    assert e.valid.tolist() == [True, False]
    assert e.as_params().shape == (2, 5) and e.box().shape == (2, 4)
    assert e.as_conic().shape == (2, 3, 3) and e.sample(7).shape == (2, 7, 2)
    assert len(e) == 2 and e[0].shape == ()
    with pytest.raises(TypeError):
        len(e[0])
    assert Ellipse.from_params(e.as_params()).valid.tolist() == [True, False]

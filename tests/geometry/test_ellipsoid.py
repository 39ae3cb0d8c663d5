"""Ellipsoids, dual quadrics and their projection: silhouettes, boxes, visibility, conventions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids, visibility
from service.geometry.rigid import Rigid3
from tooling.cameras import VGA, look_at, random_camera_looking_at, random_ellipsoids


def contour_generator(ellipsoid: Ellipsoid, camera_center: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points (T, 3) of the ellipsoid where rays from ``camera_center`` graze it.

    In the ellipsoid's unit-sphere frame the camera is at ``e``; the tangent points form the
    circle ``x·e = 1, |x| = 1``: centre ``e/|e|²``, radius ``sqrt(1 - 1/|e|²)``.
    """
    e = (ellipsoid.R.T @ (camera_center - ellipsoid.center)) / ellipsoid.axes
    n2 = e @ e
    u = np.cross(e, [1.0, 0.0, 0.0] if abs(e[0]) < 0.9 * np.sqrt(n2) else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(e / np.sqrt(n2), u)
    r = np.sqrt(1 - 1 / n2)
    x = e / n2 + r * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    return np.asarray((x * ellipsoid.axes) @ ellipsoid.R.T + ellipsoid.center)


def pixels(cam_from_world: Rigid3, x_in_world: np.ndarray) -> np.ndarray:
    return VGA.project(cam_from_world.apply(x_in_world))


seeds = st.integers(0, 2**32 - 1)


# ------------------------------------------------------------------ dual quadric
@given(seeds)
def test_dual_quadric_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    e = random_ellipsoids(rng, 1)[0]
    back = Ellipsoid.from_dual_quadric(-3.7 * e.as_dual_quadric())
    np.testing.assert_allclose(back.center, e.center, atol=1e-12)
    np.testing.assert_allclose(back.shape_matrix(), e.shape_matrix(), atol=1e-12)
    assert np.linalg.det(back.R) == pytest.approx(1.0)
    assert np.all(np.diff(back.axes) >= 0)


def test_dual_quadric_is_the_inverse_of_the_primal(rng: np.random.Generator) -> None:
    e = random_ellipsoids(rng, 1)[0]
    Q = e.as_dual_quadric()
    Q_primal = np.linalg.inv(Q)
    X = e.surface_points(5, 7)
    h = np.concatenate([X, np.ones((len(X), 1))], 1)
    np.testing.assert_allclose(np.einsum("pi,ij,pj->p", h, Q_primal, h), 0.0, atol=1e-9)


# ------------------------------------------------------------------ projection
@given(seeds)
@settings(max_examples=60)
def test_projection_is_the_silhouette_of_the_surface(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ellipsoid = random_ellipsoids(rng, 1, extent=0.3)[0]
    cam_from_world = random_camera_looking_at(rng, ellipsoid.center, (0.5, 3.0))
    proj = project_ellipsoids(ellipsoid, VGA.K, cam_from_world)
    assert proj.valid
    center = cam_from_world.origin_of_b_in_a
    # Grazing points lie exactly on the outline ...
    rim = pixels(cam_from_world, contour_generator(ellipsoid, center, np.linspace(0, 6.28, 50)))
    np.testing.assert_allclose(proj.ellipses.normalized_radius(rim), 1.0, atol=1e-6)
    # ... and every other surface point projects inside it.
    surface = pixels(cam_from_world, ellipsoid.surface_points(40, 80))
    assert np.max(proj.ellipses.normalized_radius(surface)) <= 1.0 + 1e-6


@given(seeds)
@settings(max_examples=40)
def test_box_of_projection_is_the_box_of_the_silhouette(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ellipsoid = random_ellipsoids(rng, 1, extent=0.3)[0]
    cam_from_world = random_camera_looking_at(rng, ellipsoid.center, (0.5, 3.0))
    box = project_ellipsoids(ellipsoid, VGA.K, cam_from_world).ellipses.box()
    center = cam_from_world.origin_of_b_in_a

    def coord(t: float, k: int, sign: float) -> float:
        return sign * float(pixels(cam_from_world, contour_generator(ellipsoid, center,
                                                                     np.array([t])))[0, k])

    grid = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    rim = pixels(cam_from_world, contour_generator(ellipsoid, center, grid))
    extremes = []
    for k, sign in ((0, 1.0), (1, 1.0), (0, -1.0), (1, -1.0)):
        t0 = grid[np.argmin(sign * rim[:, k])]
        res = minimize_scalar(coord, bounds=(t0 - 0.01, t0 + 0.01), args=(k, sign),
                              method="bounded", options={"xatol": 1e-10})
        extremes.append(sign * res.fun)
    np.testing.assert_allclose(box, extremes, atol=1e-6)


def test_sphere_in_front_projects_to_the_known_circle() -> None:
    # Sphere of radius r at distance d on the optical axis: image radius f r / sqrt(d² - r²).
    r, d = 0.2, 2.0
    sphere = Ellipsoid([0.0, 0.0, 0.0], [r, r, r], np.eye(3))
    # the camera at (0, 0, -d), looking at +z
    cam_from_world = Rigid3(np.eye(3), np.array([0.0, 0.0, d]))
    e = project_ellipsoids(sphere, VGA.K, cam_from_world).ellipses
    np.testing.assert_allclose(e.center, [VGA.cx, VGA.cy], atol=1e-9)
    np.testing.assert_allclose(e.axes, VGA.fx * r / np.sqrt(d**2 - r**2), rtol=1e-12)


def test_batched_projection_matches_one_by_one(rng: np.random.Generator) -> None:
    ellipsoids = random_ellipsoids(rng, 30, extent=0.5)
    cam_from_world = look_at(np.array([3.0, 0.5, 1.0]), np.zeros(3))
    batch = project_ellipsoids(ellipsoids, VGA.K, cam_from_world)
    assert batch.ellipses.shape == (30,) and batch.valid.all()
    for i in range(30):
        single = project_ellipsoids(ellipsoids[i], VGA.K, cam_from_world).ellipses
        np.testing.assert_allclose(batch.ellipses[i].as_params(), single.as_params(), atol=1e-9)


# ------------------------------------------------------------------ visibility
def test_visibility_flags() -> None:
    unit = np.eye(3)
    ellipsoids = Ellipsoid(
        [[0.0, 0.0, 3.0],    # in front, centred: visible
         [0.0, 0.0, -3.0],   # behind the camera
         [0.0, 0.0, 0.1],    # contains the camera
         [0.5, 0.0, 0.1],    # straddles the principal plane (z = 0) without containing it
         [1.5, 0.0, 3.0],    # in front, cut by the right image border
         [30.0, 0.0, 3.0]],  # in front but far outside the field of view
        [[0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [0.5, 0.5, 0.5], [0.3, 0.3, 0.3], [0.2, 0.2, 0.2],
         [0.2, 0.2, 0.2]],
        unit)
    cam_from_world = Rigid3.identity()
    proj = project_ellipsoids(ellipsoids, VGA.K, cam_from_world)
    assert proj.valid.tolist() == [True, False, False, False, True, True]
    assert proj.in_front.tolist() == [True, False, False, False, True, True]
    assert proj.camera_outside.tolist() == [True, True, False, True, True, True]
    assert not proj.ellipses.valid[1:4].any()
    vis = visibility(proj, VGA.width, VGA.height)
    assert vis.in_image.tolist() == [True, False, False, False, True, False]
    assert vis.truncated.tolist() == [False, False, False, False, True, False]


# ------------------------------------------------------------------ conventions
def test_cam_from_world_convention() -> None:
    # A camera at world (0, 0, -2) with identity rotation looks along +z at the origin.
    cam_from_world = Rigid3(np.eye(3), np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(cam_from_world.origin_of_b_in_a, [0.0, 0.0, -2.0])
    np.testing.assert_allclose(cam_from_world.apply(np.zeros(3)), np.array([0.0, 0.0, 2.0]))
    # A point at +x in the world appears right of the principal point; +y appears below it.
    np.testing.assert_array_less([VGA.cx, VGA.cy], pixels(cam_from_world, np.array([0.1, 0.1, 0])))


def test_ellipsoid_axes_are_the_columns_of_R() -> None:
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    e = Ellipsoid([0.0, 0.0, 0.0], [3.0, 1.0, 1.0], R)  # long local x-axis, turned to world y
    assert e.contains(np.array([0.0, 2.5, 0.0])) and not e.contains(np.array([2.5, 0.0, 0.0]))
    np.testing.assert_allclose(e.shape_matrix(), np.diag([1.0, 9.0, 1.0]), atol=1e-12)


def test_invalid_ellipsoids_raise() -> None:
    with pytest.raises(ValueError, match="axes"):
        Ellipsoid([0, 0, 0], [1.0, -1.0, 1.0], np.eye(3))
    with pytest.raises(ValueError, match="R"):
        Ellipsoid([0, 0, 0], [1.0, 1.0, 1.0], np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="positive definite"):
        Ellipsoid.from_dual_quadric(np.diag([1.0, -1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="vanishes"):
        Ellipsoid.from_dual_quadric(np.diag([1.0, 1.0, 1.0, 0.0]))


def test_projection_is_an_ellipse_type() -> None:
    sphere = Ellipsoid([0.0, 0.0, 5.0], [1.0, 1.0, 1.0], np.eye(3))
    out = project_ellipsoids(sphere, VGA.K, Rigid3.identity()).ellipses
    assert isinstance(out, Ellipse) and out.shape == ()

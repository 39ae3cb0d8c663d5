"""Minimal solvers on ground truth the tests generate: P1E, P3P, P2E, gravity, rigid alignment."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import project_ellipsoids
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.pose.solvers.gravity import gravity_one_ellipse, gravity_two_point
from service.pose.solvers.p1e import p1e
from service.pose.solvers.p2e import p2e, zero_roll_rotation
from service.pose.solvers.p3p import p3p, rigid_from_triplet
from tooling.cameras import VGA, random_camera_looking_at, random_ellipsoids
from tooling.problems import SceneOptions, make_ellipsoid_scene

seeds = st.integers(0, 2**32 - 1)


@given(seeds)
@settings(max_examples=50)
def test_p1e_is_exact_on_exact_ellipses(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ellipsoids = random_ellipsoids(rng, 5, extent=0.3)
    cams = [random_camera_looking_at(rng, ellipsoids.center[i], (0.6, 3.0)) for i in range(5)]
    for i, cam in enumerate(cams):
        proj = project_ellipsoids(ellipsoids[i : i + 1], VGA.K, cam)
        centers, ok = p1e(cam.R.T, ellipsoids[i : i + 1], proj.ellipses, VGA.K)
        assert ok[0]
        np.testing.assert_allclose(centers[0], cam.origin_of_b_in_a, atol=1e-9)


def test_p1e_batched_with_one_orientation_per_pair(rng: np.random.Generator) -> None:
    ellipsoids = random_ellipsoids(rng, 20, extent=0.3)
    cams = [random_camera_looking_at(rng, ellipsoids.center[i]) for i in range(20)]
    ellipses = Ellipse.stack([project_ellipsoids(ellipsoids[i], VGA.K, c).ellipses
                              for i, c in enumerate(cams)])
    R_wc = np.stack([c.R.T for c in cams])
    centers, ok = p1e(R_wc, ellipsoids, ellipses, VGA.K)
    assert ok.all()
    np.testing.assert_allclose(centers, [c.origin_of_b_in_a for c in cams], atol=1e-9)


def test_p1e_flags_an_ellipse_that_no_ellipsoid_projection_explains() -> None:
    # A sphere seen head-on must project to a circle; a 10:1 ellipse cannot come from it.
    sphere = random_ellipsoids(np.random.default_rng(0), 1)
    sphere = type(sphere)(sphere.center, [[0.1, 0.1, 0.1]], np.eye(3)[None])
    thin = Ellipse([[320.0, 240.0]], [[100.0, 10.0]], [0.0])
    centers, ok = p1e(np.eye(3), sphere, thin, VGA.K)
    # Either rejected, or a position whose projection is still not that ellipse.
    if ok[0]:
        cam = Rigid3(np.eye(3), -centers[0])
        e = project_ellipsoids(sphere, VGA.K, cam).ellipses
        assert abs(float(e.axes[0, 0]) / float(e.axes[0, 1]) - 10.0) > 1.0


@given(seeds)
@settings(max_examples=50)
def test_p3p_returns_the_true_pose_among_its_solutions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (1, 3, 3))
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([0.0, 0.0, 4.0]) + rng.uniform(-0.5, 0.5, 3)
    bearings = X @ R.T + t
    Rs, ts, valid = p3p(bearings * rng.uniform(0.5, 2.0, (1, 3, 1)), X)  # any ray length
    assert valid[0].any()
    errors = [np.linalg.norm(Rs[0, k] - R) + np.linalg.norm(ts[0, k] - t)
              for k in range(4) if valid[0, k]]
    # Grunert's elimination alone lost up to ~2e-5 near degenerate triplets; with the Newton
    # polish of the depths the worst of 5000 random triplets was 1e-10.
    assert min(errors) < 1e-8
    # Every returned solution reproduces the bearings.
    for k in np.flatnonzero(valid[0]):
        x_cam = X[0] @ Rs[0, k].T + ts[0, k]
        rays = x_cam / np.linalg.norm(x_cam, axis=1, keepdims=True)
        expected = bearings[0] / np.linalg.norm(bearings[0], axis=1, keepdims=True)
        np.testing.assert_allclose(rays, expected, atol=1e-6)


def test_p3p_degenerate_triplets_give_no_solution_and_no_error() -> None:
    collinear = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    same_ray = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]])
    for X, rays in ((collinear, collinear + [0, 0, 3.0]), (collinear + [0, 1, 0], same_ray)):
        _, _, valid = p3p(rays, X)
        assert valid.shape == (1, 4)
        assert not valid.any()


def test_rigid_alignment_recovers_transforms(rng: np.random.Generator) -> None:
    R = Rotation.random(10, random_state=rng).as_matrix()
    t = rng.normal(size=(10, 3))
    x_a = rng.normal(size=(10, 5, 3))
    x_b = x_a @ np.swapaxes(R, -1, -2) + t[:, None]
    for k in range(10):
        R_tri, t_tri = np.empty((3, 3)), np.empty(3)
        rigid_from_triplet(x_a[k, :3].copy(), x_b[k, :3].copy(), R_tri, t_tri)
        np.testing.assert_allclose(R_tri, R[k], atol=1e-10)
        np.testing.assert_allclose(t_tri, t[k], atol=1e-10)


def test_zero_roll_rotation_convention() -> None:
    R_wc = zero_roll_rotation(np.array(0.0), np.array(0.0), np.array([0.0, 0.0, 1.0]))
    # Looking along world +x, image right is world -y and image down is world -z.
    np.testing.assert_allclose(R_wc[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R_wc[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R_wc[:, 1], [0, 0, -1], atol=1e-12)
    assert np.linalg.det(R_wc) > 0


def test_p2e_finds_a_close_pose_for_a_level_camera(rng: np.random.Generator) -> None:
    found, close = 0, 0
    for _ in range(12):
        ellipsoids = random_ellipsoids(rng, 2, extent=0.4)
        yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.3)
        R_wc = zero_roll_rotation(np.array(yaw), np.array(pitch), np.array([0.0, 0.0, 1.0]))
        center = ellipsoids.center.mean(0) - R_wc[:, 2] * rng.uniform(1.5, 3.0)
        cam = Rigid3(R_wc.T, -R_wc.T @ center)
        proj = project_ellipsoids(ellipsoids, VGA.K, cam)
        if not proj.valid.all():
            continue
        Rs, Cs = p2e(ellipsoids, proj.ellipses, VGA.K, np.array([0.0, 0.0, 1.0]))
        # With the centre-offset iterations the candidate is close (median ~0.3 mm over 200
        # draws, 90 % within 8 mm); rare two-object geometries stay ambiguous.
        best = min(range(len(Cs)), key=lambda k: np.linalg.norm(Cs[k] - center))
        found += 1
        close += bool(np.linalg.norm(Cs[best] - center) < 0.02
                      and rotation_angle_deg(Rs[best], R_wc) < 1.0)
    assert found >= 6 and close >= found - 1


@pytest.mark.parametrize("seed", range(3))
def test_gravity_two_point_is_exact_whatever_the_roll_and_the_up(seed: int) -> None:
    rng = np.random.default_rng(seed)
    up = rng.normal(size=3)
    found = 0
    for _ in range(40):
        R_cw = Rotation.random(random_state=rng).as_matrix()  # any roll
        E = rng.normal(size=3) * 2
        X = rng.normal(size=(2, 3)) * 0.5
        in_cam = (X - E) @ R_cw.T
        if (in_cam[:, 2] < 0.1).any():
            continue
        down = R_cw @ (-up / np.linalg.norm(up))
        R, t, ok = gravity_two_point((in_cam * rng.uniform(0.5, 2, (2, 1)))[None], X[None],
                                     7 * down, up)
        errors = [np.abs(R[0, i] - R_cw).max() + np.abs(t[0, i] + R_cw @ E).max()
                  for i in range(2) if ok[0, i]]
        assert min(errors) < 1e-9
        found += 1
    assert found >= 10


def test_gravity_one_ellipse_scans_the_yaw_to_the_true_pose(rng: np.random.Generator) -> None:
    scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=30))
    i = int(np.flatnonzero(scene.true_match >= 0)[0])
    m = scene.true_match[i]
    ell, truth = scene.problem.ellipsoids, scene.cam_from_world
    yaws = np.radians(np.arange(0.0, 360.0, 3.0))
    down = truth.R @ np.array([0.0, 0.0, -1.0])
    R, t = gravity_one_ellipse(ell.center[[m]], ell.R[[m]], ell.axes[[m]],
                               scene.problem.ellipses.as_params()[[i]], scene.problem.K, down,
                               np.array([0.0, 0.0, 1.0]), yaws)
    assert len(R) >= 0.9 * len(yaws)  # P1E finds a centre at (almost) every yaw
    angles = np.array([rotation_angle_deg(r, truth.R) for r in R])
    assert angles.min() <= 1.5 + 1e-9  # half the grid step: only the yaw is off
    best = int(np.argmin(angles))
    assert np.linalg.norm(-R[best].T @ t[best] - truth.origin_of_b_in_a) < 0.1

"""Rigid transforms and quaternions: conventions (order, direction) and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import root
from scipy.spatial.transform import Rotation

from service.geometry.rigid import (
    CV_FROM_GL,
    Quaternion,
    Rigid3,
    depths_on_rays,
    rigid_from_points,
    rotation_angle_deg,
)


def random_rigid(seed: int) -> Rigid3:
    rng = np.random.default_rng(seed)
    return Rigid3(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


seeds = st.integers(0, 2**32 - 1)


def test_quaternion_fields_are_scalar_last() -> None:
    half = np.sin(np.pi / 4)
    q = Quaternion(x=half, y=0.0, z=0.0, w=np.cos(np.pi / 4))  # 90° about +x
    np.testing.assert_allclose(q.as_matrix() @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
    assert Quaternion.from_matrix(np.eye(3)).as_dict() == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


@given(seeds)
def test_quaternion_matrix_round_trip_and_sign(seed: int) -> None:
    R = Rotation.random(random_state=np.random.default_rng(seed)).as_matrix()
    q = Quaternion.from_matrix(R)
    assert q.w >= 0
    np.testing.assert_allclose(q.as_matrix(), R, atol=1e-12)
    np.testing.assert_allclose(Quaternion.from_dict(q.as_dict()).as_matrix(), R, atol=1e-12)


def test_quaternion_validation() -> None:
    with pytest.raises(ValueError, match="unit norm"):
        Quaternion(0.0, 0.0, 0.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        Quaternion(0.0, 0.0, float("nan"), 1.0)
    with pytest.raises(ValueError, match="missing"):
        Quaternion.from_dict({"x": 0.0, "y": 0.0, "w": 1.0})
    q = Quaternion.from_dict({"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0004})  # renormalized
    assert q.w == 1.0


@given(seeds, seeds)
def test_composition_and_inverse(seed_a: int, seed_b: int) -> None:
    c_from_b, b_from_a = random_rigid(seed_a), random_rigid(seed_b)
    x_in_a = np.random.default_rng(seed_a ^ seed_b).normal(size=(5, 3))
    c_from_a = c_from_b * b_from_a
    np.testing.assert_allclose(c_from_a.apply(x_in_a), c_from_b.apply(b_from_a.apply(x_in_a)),
                               atol=1e-12)
    np.testing.assert_allclose((b_from_a.inverse() * b_from_a).matrix(), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Rigid3.from_matrix(b_from_a.matrix()).matrix(), b_from_a.matrix())


def test_camera_centre_of_cam_from_world() -> None:
    R = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    center = np.array([1.0, 2.0, 3.0])
    cam_from_world = Rigid3(R, -R @ center)
    np.testing.assert_allclose(cam_from_world.origin_of_b_in_a, center)
    np.testing.assert_allclose(cam_from_world.inverse().t, center)  # world_from_cam.t
    np.testing.assert_allclose(cam_from_world.apply(center), 0.0, atol=1e-12)


def test_opengl_axes() -> None:
    # OpenGL looks down -z with y up; OpenCV looks down +z with y down.
    np.testing.assert_allclose(CV_FROM_GL @ [0.0, 1.0, -1.0], [0.0, -1.0, 1.0])
    np.testing.assert_allclose(CV_FROM_GL @ CV_FROM_GL, np.eye(3))


def test_rigid_validation_and_angles() -> None:
    with pytest.raises(ValueError, match="orthonormal"):
        Rigid3(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="t"):
        Rigid3(np.eye(3), np.zeros(2))
    with pytest.raises(ValueError, match="last row"):
        Rigid3.from_matrix(np.ones((4, 4)))
    R = Rotation.from_euler("z", 12.5, degrees=True).as_matrix()
    assert rotation_angle_deg(np.eye(3), R) == pytest.approx(12.5)


@given(seeds)
def test_rigid_from_points_recovers_the_transform_and_never_reflects(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = [random_rigid(seed + k) for k in range(4)]
    x = rng.normal(size=(4, 5, 3))
    y = np.stack([p @ T.R.T + T.t for p, T in zip(x, truth, strict=True)])
    R, t = rigid_from_points(x, y)
    for k, T in enumerate(truth):
        assert np.allclose(R[k], T.R, atol=1e-9) and np.allclose(t[k], T.t, atol=1e-9)
    mirrored = y * np.array([1.0, 1.0, -1.0])  # no rotation fits: the best proper one
    R_m, _ = rigid_from_points(x, mirrored)
    assert np.allclose(np.linalg.det(R_m), 1.0)


@given(seeds, st.integers(3, 6), st.sampled_from([0.0, 0.05, 1.0]))
def test_rigid_from_points_is_scipys_kabsch_on_noisy_and_mirrored_points(
        seed: int, n: int, noise: float) -> None:
    """Against scipy's own Kabsch (``Rotation.align_vectors`` on the centred points): the
    same rotation where it is unique, and never a worse fit (noisy, or mirrored points
    that no rotation fits)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    T = random_rigid(seed)
    y = x @ T.R.T + T.t + noise * rng.normal(size=(n, 3))
    if seed % 2:
        y = y * np.array([1.0, -1.0, 1.0])
    R, t = rigid_from_points(x, y)
    xc, yc = x - x.mean(axis=0), y - y.mean(axis=0)
    theirs = Rotation.align_vectors(yc, xc)[0].as_matrix()

    def cost(rotation: np.ndarray) -> float:
        return float(np.sum((yc - xc @ rotation.T) ** 2))

    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    assert cost(R) <= cost(theirs) + 1e-9 * (1 + cost(theirs))
    assert np.allclose(t, y.mean(axis=0) - R @ x.mean(axis=0), atol=1e-12)
    s = np.linalg.svd(xc.T @ yc, compute_uv=False)
    if s[1] - s[2] > 1e-3 * s[0] and s[2] > 1e-3 * s[0]:  # a unique optimum
        assert rotation_angle_deg(R, theirs) < 1e-5


def test_rigid_from_points_on_collinear_points_fits_them() -> None:
    """Collinear points: many rotations fit; the one returned is one of them."""
    x = np.outer(np.arange(4.0), [1.0, 2.0, 0.5])
    T = random_rigid(3)
    R, t = rigid_from_points(x, x @ T.R.T + T.t)
    assert np.allclose(x @ R.T + t, x @ T.R.T + T.t, atol=1e-9)


def _triples_on_rays(seed: int, count: int) -> tuple[np.ndarray, ...]:
    """``count`` generalized cameras' three rays (origins, unit rays (count, 3, 3)) through
    three points each, about 4 m away; the points moved rigidly (the map's copy); the true
    depths (count, 3)."""
    rng = np.random.default_rng(seed)
    origins = 0.5 * rng.normal(size=(count, 3, 3))
    points = rng.normal(size=(count, 3, 3)) + [0.0, 0.0, 4.0]
    depth = np.linalg.norm(points - origins, axis=-1)
    turn = Rotation.random(count, random_state=rng).as_matrix()
    moved = np.einsum("bij,bkj->bki", turn, points) + rng.normal(size=(count, 1, 3))
    return origins, (points - origins) / depth[..., None], moved, depth


def test_depths_on_rays_finds_the_root_near_a_start_as_scipys_solver_does() -> None:
    """From starts 3 % off, the depths that place the points at the map's distances: the
    true ones for nearly every triple, and wherever both converge, scipy's MINPACK solver
    (``optimize.root``) from the same start finds the same."""
    origins, rays, moved, depth = _triples_on_rays(5, 300)
    start = depth * (1 + np.random.default_rng(6).uniform(-0.03, 0.03, size=depth.shape))
    found, ok = depths_on_rays(origins, rays, moved, start)
    assert np.mean(ok & np.all(np.isclose(found, depth, rtol=1e-8), axis=-1)) > 0.9

    def equations(lam: np.ndarray, o: np.ndarray, d: np.ndarray, x: np.ndarray) -> list[float]:
        """The relative residuals of the three squared distances."""
        p = o + lam[:, None] * d
        return [float(np.sum((p[i] - p[j]) ** 2) / np.sum((x[i] - x[j]) ** 2) - 1.0)
                for i, j in [(0, 1), (0, 2), (1, 2)]]

    same = []
    for o, d, x, s, f, k in zip(origins, rays, moved, start, found, ok, strict=True):
        theirs = root(equations, s, args=(o, d, x))
        if k:  # what is returned as converged satisfies the equations
            assert np.allclose(equations(f, o, d, x), 0.0, atol=1e-9)
        if k and theirs.success and np.all(np.abs(theirs.x - s) <= 0.2 * s):
            same.append(np.allclose(f, theirs.x, rtol=1e-6))
    assert len(same) > 250 and np.mean(same) > 0.97


def test_depths_on_rays_keeps_the_start_where_no_root_is_near() -> None:
    """No root near: the start back, flagged. One ray for all three points (no depths
    spread them), points that coincide, and a start far from the root (past
    ``most_change``)."""
    origins, rays, moved, depth = _triples_on_rays(7, 3)
    rays[0] = rays[0, 0]
    origins[0] = 0.0
    moved[1] = moved[1, 0]
    start = depth.copy()
    start[2] *= 0.5
    found, ok = depths_on_rays(origins, rays, moved, start, most_change=0.2)
    assert not ok.any()
    assert np.array_equal(found, start)

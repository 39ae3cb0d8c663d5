"""Intrinsics and OpenCV distortion, checked against OpenCV itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics, projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3

DISTORTED = CameraIntrinsics(640, 480, 520.0, 515.0, 322.0, 241.0,
                             (-0.28, 0.09, 1e-3, -5e-4, -0.01))


def test_K_and_from_K() -> None:
    cam = CameraIntrinsics.from_K(DISTORTED.K, 640, 480, DISTORTED.distortion)
    assert cam == DISTORTED
    with pytest.raises(ValueError, match="K must"):
        CameraIntrinsics.from_K(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), 10, 10)


def test_distortion_matches_opencv(rng: np.random.Generator) -> None:
    x_in_cam = np.column_stack([rng.uniform(-0.5, 0.5, (200, 2)), np.ones(200)])
    ideal = DISTORTED.project(x_in_cam)
    expected, _ = cv2.projectPoints(x_in_cam, np.zeros(3), np.zeros(3), DISTORTED.K,
                                    np.array(DISTORTED.distortion))
    np.testing.assert_allclose(DISTORTED.distort_points(ideal), expected[:, 0], atol=1e-9)


def test_undistortion_inverts_distortion_and_matches_opencv(rng: np.random.Generator) -> None:
    observed = np.column_stack([rng.uniform(0, 640, 300), rng.uniform(0, 480, 300)])
    ideal = DISTORTED.undistort_points(observed)
    np.testing.assert_allclose(DISTORTED.distort_points(ideal), observed, atol=1e-9)
    # OpenCV's default is a fixed 5 iterations; ask it to converge for the comparison.
    cv_ideal = cv2.undistortPoints(
        observed[:, None], DISTORTED.K, np.array(DISTORTED.distortion), R=None, P=DISTORTED.K,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14))[:, 0]
    np.testing.assert_allclose(ideal, cv_ideal, atol=1e-6)


def test_pinhole_passes_points_through() -> None:
    cam = CameraIntrinsics(100, 100, 50.0, 50.0, 50.0, 50.0)
    p = np.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(cam.undistort_points(p), p)
    e = Ellipse([10.0, 10.0], [3.0, 2.0], 0.1)
    assert cam.undistort_ellipse(e) is e


def test_undistorted_ellipse_fits_the_undistorted_boundary() -> None:
    observed = Ellipse([[560.0, 80.0], [320.0, 240.0]], [[50.0, 20.0], [40.0, 30.0]], [0.5, -0.2])
    ideal = DISTORTED.undistort_ellipse(observed)
    assert ideal.shape == (2,)
    for i in range(2):
        boundary = DISTORTED.undistort_points(observed[i].sample(360))
        radius = ideal[i].normalized_radius(boundary)
        # Near the corner, distortion bends the outline; the fit stays within 1 % of the radius.
        assert np.max(np.abs(radius - 1.0)) < 0.01
    # Near the centre distortion is weak and the ellipse barely moves.
    np.testing.assert_allclose(ideal[1].center, observed[1].center, atol=0.5)


def test_projection_matrix() -> None:
    cam_from_world = Rigid3(np.eye(3), np.array([0.1, -0.2, 2.0]))
    P = projection_matrix(DISTORTED.K, cam_from_world)
    X = np.array([0.3, 0.4, 1.0, 1.0])
    x = P @ X
    np.testing.assert_allclose(x[:2] / x[2], DISTORTED.project(cam_from_world.apply(X[:3])))


def test_invalid_cameras() -> None:
    with pytest.raises(ValueError, match="width"):
        CameraIntrinsics(0, 480, 500.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError, match="fx"):
        CameraIntrinsics(640, 480, -1.0, 500.0, 320.0, 240.0)
    with pytest.raises(ValueError, match="distortion"):
        CameraIntrinsics(640, 480, 500.0, 500.0, 320.0, 240.0, (0.1, 0.2))

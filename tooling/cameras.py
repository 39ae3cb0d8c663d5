"""Cameras and random geometry with ground truth, for tests and benchmarks alike."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.rigid import Rigid3


def random_ellipses(rng: np.random.Generator, n: int, spread: float = 100.0,
                    max_axis: float = 80.0) -> Ellipse:
    """``n`` ellipses with centres in ``[0, spread]²`` and semi-axes in ``[2, max_axis]``."""
    return Ellipse(rng.uniform(0, spread, (n, 2)), rng.uniform(2, max_axis, (n, 2)),
                   rng.uniform(-np.pi, np.pi, n))


def random_ellipsoids(rng: np.random.Generator, n: int, extent: float = 1.0) -> Ellipsoid:
    """``n`` ellipsoids with centres in ``[-extent, extent]³``, semi-axes 3–25 cm."""
    return Ellipsoid(rng.uniform(-extent, extent, (n, 3)), rng.uniform(0.03, 0.25, (n, 3)),
                     Rotation.random(n, random_state=rng).as_matrix())


def look_at(camera_center: np.ndarray, target: np.ndarray, up: tuple[float, ...] = (0, 0, 1)
            ) -> Rigid3:
    """``cam_from_world`` of an OpenCV camera at ``camera_center`` looking at ``target``."""
    z = target - camera_center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R_cw = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return Rigid3(R_cw, -R_cw @ camera_center)


def random_camera_looking_at(rng: np.random.Generator, target: np.ndarray,
                             distance: tuple[float, float] = (1.5, 3.0)) -> Rigid3:
    """A camera at a random direction and distance from ``target``, looking at it."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return look_at(target + rng.uniform(*distance) * direction, target)


VGA = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)

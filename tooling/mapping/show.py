"""``reloc map show``: a PNG a person can read — the map in 3D, and its outlines over an image.

The 3D panel is a rendering through a virtual camera that looks at the objects from above and
aside: each ellipsoid is drawn as its exact outline (the same projection the service uses),
labelled, with the world axes (x red, y green, z blue) and the dataset's cameras as small
frusta. The optional second panel draws the projected ellipses over one dataset image.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from service.drawing import SHIFT as _SHIFT
from service.drawing import draw_ellipses
from service.drawing import point as _point
from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipsoid import project_ellipsoids
from service.geometry.rigid import Rigid3
from service.geometry.types import FloatArray
from service.inference.preprocess import read_image
from service.scene.dataset import PosedImage
from service.scene.scene_map import SceneMap

_COLORS = [(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (0, 114, 178),
           (213, 94, 0), (204, 121, 167), (120, 120, 120)]  # Okabe–Ito, as BGR-ish tuples


def _viewer(scene: SceneMap, width: int, height: int, extra_points: FloatArray
            ) -> tuple[CameraIntrinsics, Rigid3]:
    """A virtual camera above and aside the objects that frames them and ``extra_points``."""
    centers = scene.ellipsoids.center
    target = np.r_[centers, extra_points].mean(0) if len(extra_points) else centers.mean(0)
    reach = np.linalg.norm(centers - target, axis=1) + scene.ellipsoids.axes.max(1)
    if len(extra_points):
        reach = np.r_[reach, np.linalg.norm(extra_points - target, axis=1)]
    radius = float(np.max(reach))
    up = scene.up
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    direction = 0.8 * side + 0.6 * up
    eye = target + direction / np.linalg.norm(direction) * max(2.2 * radius, 0.5)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    f = 0.85 * width
    return CameraIntrinsics(width, height, f, f, width / 2, height / 2), Rigid3(R, -R @ eye)


def _segment(canvas: np.ndarray, camera: CameraIntrinsics, pose: Rigid3, a: FloatArray,
             b: FloatArray, color: tuple[int, int, int]) -> None:
    pa, pb = pose.apply(np.stack([a, b]))
    if pa[2] <= 1e-3 or pb[2] <= 1e-3:
        return
    ua, ub = camera.project(np.stack([pa, pb]))
    cv2.line(canvas, _point(ua), _point(ub), color, 1, cv2.LINE_AA, _SHIFT)


def render_map(scene: SceneMap, cameras: list[PosedImage] | None = None,
               size: tuple[int, int] = (900, 700)) -> np.ndarray:
    """The 3D panel as a BGR image (height, width, 3)."""
    width, height = size
    centers = np.array([im.cam_from_world.origin_of_b_in_a for im in cameras or []])
    viewer, pose = _viewer(scene, width, height, centers.reshape(-1, 3))
    canvas = np.full((height, width, 3), 255, np.uint8)
    origin = np.zeros(3)
    length = float(scene.ellipsoids.axes.max()) * 2
    for axis, color in zip(np.eye(3), [(0, 0, 255), (0, 160, 0), (255, 0, 0)], strict=True):
        _segment(canvas, viewer, pose, origin, axis * length, color)
    for im in cameras or []:
        _draw_frustum(canvas, viewer, pose, im, 0.4 * length)
    proj = project_ellipsoids(scene.ellipsoids, viewer.K, pose)
    labels = [f"{scene.label(o.category_id)} #{o.object_id}" for o in scene.objects]
    colors = [_COLORS[o.category_id % len(_COLORS)] for o in scene.objects]
    draw_ellipses(canvas, proj.ellipses, labels, colors)
    cv2.putText(canvas, f"scene '{scene.name}': {len(scene.objects)} objects", (12, 24),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 40), 1, cv2.LINE_AA)
    return canvas


def _draw_frustum(canvas: np.ndarray, viewer: CameraIntrinsics, pose: Rigid3, im: PosedImage,
                  depth: float) -> None:
    cam = im.camera
    corners_px = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height]])
    rays = np.c_[corners_px, np.ones(4)] @ np.linalg.inv(cam.K).T * depth
    world = im.cam_from_world.inverse().apply(rays)
    center = im.cam_from_world.origin_of_b_in_a
    gray = (90, 90, 90)
    for k in range(4):
        _segment(canvas, viewer, pose, center, world[k], gray)
        _segment(canvas, viewer, pose, world[k], world[(k + 1) % 4], gray)


def render_overlay(scene: SceneMap, image: PosedImage) -> np.ndarray:
    """The dataset image with the map's outlines drawn over it (BGR)."""
    canvas = read_image(image.path, cv2.IMREAD_COLOR)
    proj = project_ellipsoids(scene.ellipsoids, image.camera.K, image.cam_from_world)
    labels = [f"{scene.label(o.category_id)} #{o.object_id}" for o in scene.objects]
    colors = [_COLORS[o.category_id % len(_COLORS)] for o in scene.objects]
    draw_ellipses(canvas, proj.ellipses, labels, colors)
    return np.asarray(canvas)


def show_map(scene: SceneMap, output: str | Path, cameras: list[PosedImage] | None = None,
             overlay: PosedImage | None = None) -> Path:
    """Write the PNG (3D panel, and the overlay panel beside it when asked)."""
    panel = render_map(scene, cameras)
    if overlay is not None:
        extra = render_overlay(scene, overlay)
        scale = panel.shape[0] / extra.shape[0]
        extra = cv2.resize(extra, (int(extra.shape[1] * scale), panel.shape[0]))
        panel = np.concatenate([panel, extra], 1)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(output), panel):
        raise OSError(f"could not write {output}")
    return output

"""The headless renderer against the geometry core: silhouettes, ids, depth, determinism."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pytest
import trimesh

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from tooling.cameras import look_at
from tooling.synth.renderer import Light, Renderer

CAMERA = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)


@pytest.fixture(scope="module")
def renderer() -> Iterator[Renderer]:
    r = Renderer(CAMERA.width, CAMERA.height)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    r.add_mesh(sphere.vertices, sphere.faces, 1, color=(0.8, 0.2, 0.2))
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    box.apply_translation((0.05, -0.3, 0.0))  # in front of the sphere for the camera below
    r.add_mesh(box.vertices, box.faces, 2, color=(0.2, 0.2, 0.8))
    yield r
    r.release()


def test_sphere_mask_is_the_projected_outline(renderer: Renderer) -> None:
    cam = look_at(np.array([0.6, 0.4, 0.5]), np.zeros(3))  # the box is out of this view
    frame = renderer.render(CAMERA, cam)
    outline = project_ellipsoids(Ellipsoid([0, 0, 0], [0.1, 0.1, 0.1], np.eye(3)), CAMERA.K,
                                 cam).ellipses
    v, u = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
    inside = outline.normalized_radius(np.stack([u.ravel(), v.ravel()], 1)).reshape(u.shape) < 1
    mask = frame.ids == 1
    iou = np.sum(mask & inside) / np.sum(mask | inside)
    # The icosphere (10242 vertices) is inscribed in the sphere: slightly smaller outline.
    assert iou > 0.985
    assert np.sum(mask & ~inside) < 0.002 * np.sum(inside)


def test_ids_depth_and_occlusion(renderer: Renderer) -> None:
    cam = look_at(np.array([0.0, -1.2, 0.0]), np.zeros(3))  # box between camera and sphere
    frame = renderer.render(CAMERA, cam)
    assert set(np.unique(frame.ids)) == {0, 1, 2}
    assert np.all(np.isinf(frame.depth[frame.ids == 0]))
    assert np.all(np.isfinite(frame.depth[frame.ids > 0]))
    centre = frame.ids[CAMERA.height // 2, CAMERA.width // 2 + 8]
    assert centre == 2  # the nearer box hides the sphere there
    # Depth is camera z: the box's front face is at distance 1.2 - 0.3 - 0.05 = 0.85 m.
    assert frame.depth[CAMERA.height // 2, CAMERA.width // 2 + 8] == pytest.approx(0.85, abs=1e-4)


def test_vertices_project_inside_their_mask(renderer: Renderer) -> None:
    cam = look_at(np.array([-0.5, 0.7, 0.3]), np.zeros(3))
    frame = renderer.render(CAMERA, cam)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    uv = CAMERA.project(cam.apply(sphere.vertices))
    cols, rows = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    # A vertex on the limb can round onto a pixel whose centre is just outside: allow 1 px.
    near_mask = cv2.dilate((frame.ids == 1).astype(np.uint8), np.ones((3, 3), np.uint8))
    assert np.all(near_mask[rows, cols] == 1)


def test_rendering_is_deterministic_and_lit(renderer: Renderer) -> None:
    cam = look_at(np.array([0.6, 0.4, 0.5]), np.zeros(3))
    a = renderer.render(CAMERA, cam, Light(direction=(1.0, 0.5, 1.0)))
    b = renderer.render(CAMERA, cam, Light(direction=(1.0, 0.5, 1.0)))
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.ids.tobytes() == b.ids.tobytes()
    dark = renderer.render(CAMERA, cam, Light(direction=(-1.0, -0.5, -1.0), ambient=0.1))
    lit_mean = a.rgb[a.ids == 1].mean()
    assert dark.rgb[dark.ids == 1].mean() < 0.7 * lit_mean


def test_bad_inputs() -> None:
    r = Renderer(32, 24)
    with pytest.raises(ValueError, match="instance_id"):
        r.add_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), 0)
    with pytest.raises(ValueError, match="size"):
        r.render(CAMERA, look_at(np.array([1.0, 0, 0]), np.zeros(3)))
    r.release()

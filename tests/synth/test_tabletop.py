"""The tabletop generator: ground truth consistent with the images, deterministic output."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from service.geometry.rigid import Rigid3
from service.scene.dataset import load_dataset
from service.synth.tabletop import TabletopOptions, generate

OPTIONS = TabletopOptions(num_views=4, num_objects=5, width=240, height=180, focal=220.0,
                          depth=True, seed=11)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tabletop")
    generate(OPTIONS, out, progress=False)
    return out


def test_dataset_loads_and_boxes_contain_their_masks(rendered: Path) -> None:
    images = load_dataset(rendered / "dataset.json")
    assert len(images) == 4
    world = json.loads((rendered / "world.json").read_text())
    assert len(world["objects"]) == 5
    for k, im in enumerate(images):
        assert cv2.imread(str(im.path)).shape == (180, 240, 3)
        ids = cv2.imread(str(rendered / f"masks/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert ids.dtype == np.uint16
        assert {a.object_id for a in im.annotations} == {int(i) - 1 for i in np.unique(ids) if i}
        for a in im.annotations:
            assert a.object_id is not None
            ys, xs = np.nonzero(ids == a.object_id + 1)
            x1, y1, x2, y2 = a.bbox
            assert x1 < xs.min() and xs.max() < x2 and y1 < ys.min() and ys.max() < y2
            assert a.extra["mask_pixels"] == len(xs)
            label = world["objects"][a.object_id]["label"]
            assert world["category_id_to_label"][str(a.category_id)] == label


def test_visible_mesh_vertices_project_onto_their_mask(rendered: Path) -> None:
    images = load_dataset(rendered / "dataset.json")
    world = json.loads((rendered / "world.json").read_text())
    checked = 0
    for k, im in enumerate(images):
        ids = cv2.imread(str(rendered / f"masks/{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(str(rendered / f"depth/{k:06d}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        for obj in world["objects"]:
            mesh = trimesh.load(rendered / obj["mesh"], force="mesh", process=False)
            pose = Rigid3.from_matrix(np.array(obj["world_from_object"]))
            x_cam = im.cam_from_world.apply(pose.apply(np.asarray(mesh.vertices)))
            uv = im.camera.project(x_cam)
            cols, rows = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (cols >= 1) & (cols < 239) & (rows >= 1) & (rows < 179) & (x_cam[:, 2] > 0)
            rows, cols, z = rows[inside], cols[inside], x_cam[inside, 2]
            # Visible vertices: not behind what the depth map saw at their pixel.
            seen = depth[rows, cols]
            visible = (seen > 0) & (z <= seen + 0.003)
            near = cv2.dilate((ids == obj["object_id"] + 1).astype(np.uint8),
                              np.ones((3, 3), np.uint8))
            if visible.sum():
                assert np.mean(near[rows[visible], cols[visible]]) > 0.98
                checked += int(visible.sum())
    assert checked > 1000


def test_same_seed_same_bytes(rendered: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate(OPTIONS, again, progress=False)
    for rel in ("dataset.json", "world.json", "images/000002.jpg", "masks/000002.png",
                "depth/000003.png"):
        assert (again / rel).read_bytes() == (rendered / rel).read_bytes(), rel
    other = tmp_path / "other"
    generate(TabletopOptions(**{**OPTIONS.__dict__, "seed": 12}), other, progress=False)
    first = "images/000000.jpg"
    assert (other / first).read_bytes() != (rendered / first).read_bytes()

"""The synthetic worlds: ground truth consistent with the images, determinism, sequences."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.inference.preprocess import read_image
from service.scene.dataset import load_dataset
from tooling.synth import room, tabletop
from tooling.synth.world import RenderOptions, generate

TABLE = tabletop.TabletopOptions(num_views=4, num_objects=5, seed=11)
RENDER = RenderOptions(width=240, height=180, focal=220.0, depth=True, seed=11)


def render_tabletop(out: Path, options: tabletop.TabletopOptions = TABLE,
                    render: RenderOptions = RENDER) -> Path:
    return generate(tabletop.build_world(options), tabletop.views(options), render, out,
                    progress=False)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tabletop")
    render_tabletop(out)
    return out


def test_dataset_loads_and_boxes_contain_their_masks(rendered: Path) -> None:
    images = load_dataset(rendered / "dataset.json")
    assert len(images) == 4
    world = json.loads((rendered / "world.json").read_text())
    assert len(world["objects"]) == 5
    for k, im in enumerate(images):
        assert read_image(im.path, cv2.IMREAD_COLOR).shape == (180, 240, 3)
        ids = read_image(rendered / f"masks/{k:06d}.png", cv2.IMREAD_UNCHANGED)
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
        ids = read_image(rendered / f"masks/{k:06d}.png", cv2.IMREAD_UNCHANGED)
        depth = read_image(rendered / f"depth/{k:06d}.png", cv2.IMREAD_UNCHANGED) / 1000.0
        for obj in world["objects"]:
            mesh = trimesh.load(rendered / obj["mesh"], force="mesh", process=False)
            pose = Rigid3.from_matrix(np.array(obj["world_from_object"]))
            vertices = np.asarray(getattr(mesh, "vertices"))  # noqa: B009  (force="mesh")
            x_cam = im.cam_from_world.apply(pose.apply(vertices))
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


@pytest.mark.slow
def test_same_seed_same_bytes_whatever_the_workers(rendered: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    render_tabletop(again, render=RenderOptions(**{**RENDER.__dict__, "workers": 2}))
    for rel in ("dataset.json", "world.json", "images/000002.jpg", "masks/000002.png",
                "depth/000003.png", "images/000001.jpg"):
        assert (again / rel).read_bytes() == (rendered / rel).read_bytes(), rel
    other = tmp_path / "other"
    render_tabletop(other, tabletop.TabletopOptions(**{**TABLE.__dict__, "seed": 12}))
    first = "images/000000.jpg"
    assert (other / first).read_bytes() != (rendered / first).read_bytes()


def steps(cams: list[Rigid3]) -> tuple[np.ndarray, np.ndarray]:
    """Camera-centre steps (m) and rotation steps (deg) between consecutive frames."""
    centres = np.array([c.origin_of_b_in_a for c in cams])
    moves = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    turns = np.array([rotation_angle_deg(a.R, b.R) for a, b in itertools.pairwise(cams)])
    return moves, turns


def test_sequences_are_smooth() -> None:
    orbit = tabletop.views(tabletop.TabletopOptions(num_views=120, sequence=True, seed=3))
    moves, turns = steps(orbit)
    assert moves.max() < 0.06 and turns.max() < 4.0  # 120 frames around a ~0.75 m orbit
    assert np.abs(np.diff(moves)).max() < 0.01  # no jumps in speed either
    random_views = tabletop.views(tabletop.TabletopOptions(num_views=120, seed=3))
    assert steps(random_views)[0].max() > 0.3  # the non-sequence views are not a path
    options = room.RoomOptions(num_views=240, num_objects=8, capture="near", seed=5)
    world = room.build_world(options)
    walk = room.views(world, options)
    moves, turns = steps(walk)
    assert moves.max() < 0.15 and turns.max() < 10.0
    heights = np.array([c.origin_of_b_in_a[2] for c in walk])
    assert heights.min() > 1.3 > max(size[2] for _, size, _ in room.FURNITURE)


def test_room_near_and_far_captures(tmp_path: Path) -> None:
    distances = {}
    for capture in ("near", "far"):
        options = room.RoomOptions(num_views=60, num_objects=8, capture=capture, seed=2)
        world = room.build_world(options)
        cams = room.views(world, options)
        centres = np.array([o.world_from_object.t for o in world.objects])
        eye = np.array([c.origin_of_b_in_a for c in cams])
        distances[capture] = np.median(np.linalg.norm(eye[:, None] - centres[None], axis=2)
                                       .min(1))
        if capture == "near":
            render = RenderOptions(width=160, height=120, focal=140.0, seed=2)
            dataset = generate(world, cams[::20], render, tmp_path / capture, progress=False)
            images = load_dataset(dataset)
            assert sum(len(im.annotations) for im in images) >= 3  # objects are in view
    # Distances to the nearest object (other objects can be closer than the aimed one).
    assert distances["near"] < 1.6 and distances["far"] > 1.5 * distances["near"]


@pytest.mark.slow
def test_boxes_of_well_seen_views_build_a_map(tmp_path: Path) -> None:
    from service.cli import main
    from service.scene.scene_map import load_scene_map

    options = tabletop.TabletopOptions(num_views=16, num_objects=4, seed=5)
    dataset = render_tabletop(tmp_path / "t", options,
                              RenderOptions(width=320, height=240, focal=290.0, seed=5))
    boxes, scene = tmp_path / "boxes.json", tmp_path / "map.json"
    assert main(["synth", "boxes", "--dataset", str(dataset), "--output", str(boxes),
                 "--jitter", "0.5"]) == 0
    picked = json.loads(boxes.read_text())
    per_object: dict[int, int] = {}
    for b in picked:
        per_object[b["object_id"]] = per_object.get(b["object_id"], 0) + 1
        x1, y1, x2, y2 = b["box"]
        assert 0 < x1 < x2 < 319 and 0 < y1 < y2 < 239
    assert len(per_object) == 4 and min(per_object.values()) >= 3
    assert main(["map", "build", "--dataset", str(dataset), "--boxes", str(boxes),
                 "--output", str(scene), "--report", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert min(o["mean_box_iou"] for o in report["objects"]) > 0.85
    built = load_scene_map(scene)
    world = json.loads((tmp_path / "t" / "world.json").read_text())
    truth = {o["object_id"]: np.array(o["world_from_object"])[:3, 3] for o in world["objects"]}
    for o in built.objects:  # each ellipsoid sits on its object (centre within 5 cm of the base)
        assert np.linalg.norm(o.ellipsoid.center[:2] - truth[o.object_id][:2]) < 0.05

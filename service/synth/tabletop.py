"""The *tabletop* world (T-LESS / LINEMOD-like) and ``reloc synth tabletop``.

5–8 objects stand on a textured board inside a textured room; cameras lie on a hemisphere of
0.5–1.0 m around the board and look at it (small random roll and aim offsets). Per frame the
lighting (direction, intensity, colour), exposure, sensor noise and, sometimes, motion blur
change. Everything follows from the seed: the same seed gives the same bytes.

Output folder (a posed-image dataset of ``conventions.md`` plus ground truth)::

    dataset.json        posed images; annotations = boxes of the instance masks
    world.json          the objects: id, label, category, mesh file, world_from_object
    images/NNNNNN.jpg   colour (JPEG, quality 95)
    masks/NNNNNN.png    uint16 instance ids (object_id + 1; 0 = board, room, nothing)
    depth/NNNNNN.png    uint16 camera depth in mm (0 = nothing), with ``--depth``
    meshes/<id>_<label>.obj   each object's mesh in its object frame (for ADD)
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.camera import CameraIntrinsics
from service.geometry.rigid import Rigid3
from service.scene.dataset import Annotation, PosedImage, save_dataset
from service.synth.assets import (
    GREY_PHOTOS,
    KINDS,
    PHOTOS,
    Mesh,
    make_mesh,
    photo,
    procedural_texture,
    tinted,
)
from service.synth.renderer import Frame, Light, Renderer

BOARD = (0.8, 0.6)  # m


@dataclass(frozen=True)
class TabletopOptions:
    """What to generate.

    Attributes:
        num_views: frames to render.
        num_objects: objects on the board (None: 5–8 at random).
        width, height, focal: the camera (px); principal point at the image centre.
        radius: range (m) of the camera distance to the board centre.
        depth: also write depth maps.
        seed: everything random follows from it.
    """

    num_views: int = 200
    num_objects: int | None = None
    width: int = 640
    height: int = 480
    focal: float = 580.0
    radius: tuple[float, float] = (0.5, 1.0)
    depth: bool = False
    seed: int = 0

    def camera(self) -> CameraIntrinsics:
        """The intrinsics of every view."""
        return CameraIntrinsics(self.width, self.height, self.focal, self.focal,
                                (self.width - 1) / 2, (self.height - 1) / 2)


@dataclass(frozen=True)
class PlacedObject:
    """An object of the world: its mesh (object frame) and where it stands."""

    object_id: int
    mesh: Mesh
    world_from_object: Rigid3


@dataclass
class World:
    """Objects on a board in a room, ready to render."""

    objects: list[PlacedObject]
    labels: list[str]
    extras: list[Mesh] = field(default_factory=list)  # board and room (id 0)


def _place(rng: np.random.Generator, meshes: list[Mesh]) -> list[Rigid3]:
    """Non-overlapping positions on the board (rejection sampling on bounding circles)."""
    poses: list[Rigid3] = []
    taken: list[tuple[np.ndarray, float]] = []
    for m in meshes:
        r = float(np.linalg.norm(m.vertices[:, :2], axis=1).max())
        for _ in range(500):
            xy = rng.uniform([-BOARD[0] / 2 + r, -BOARD[1] / 2 + r],
                             [BOARD[0] / 2 - r, BOARD[1] / 2 - r])
            if all(np.linalg.norm(xy - c) > r + rc + 0.01 for c, rc in taken):
                break
        else:
            raise RuntimeError("could not place the objects on the board without overlap")
        taken.append((xy, r))
        R = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
        poses.append(Rigid3(R, np.r_[xy, 0.0]))
    return poses


def build_world(options: TabletopOptions) -> World:
    """The objects, board and room of a seed."""
    rng = np.random.default_rng(options.seed)
    n = options.num_objects or int(rng.integers(5, 9))
    kinds = list(KINDS)
    labels = [str(k) for k in rng.choice(kinds, size=n, replace=n > len(kinds))]
    meshes = [make_mesh(label, rng) for label in labels]
    objects = [PlacedObject(i, m, pose) for i, (m, pose) in enumerate(zip(meshes, _place(
        rng, meshes), strict=True))]
    return World(objects, sorted(set(labels)), _board_and_room(rng))


def _board_and_room(rng: np.random.Generator) -> list[Mesh]:
    """A textured board at z = 0 (1 mm thick) and a 4 x 4 x 2.5 m room around it."""
    import trimesh

    board = trimesh.creation.box(extents=(*BOARD, 0.001))
    board.apply_translation((0, 0, -0.0006))
    bv = np.asarray(board.vertices)
    board_uv = (bv[:, :2] - bv[:, :2].min(0)) / np.ptp(bv[:, :2], axis=0)
    room = trimesh.creation.box(extents=(4.0, 4.0, 2.5))
    room.apply_translation((0, 0, 1.25 - 0.75))  # floor 0.75 m below the table top
    rv = np.asarray(room.vertices)
    room_uv = np.c_[(rv[:, 0] + rv[:, 1]) / 8 + 0.5, (rv[:, 2] + 0.75) / 2.5]
    board_texture = (tinted(photo(str(rng.choice(PHOTOS))), rng) if rng.random() < 0.7
                     else procedural_texture(rng))
    return [Mesh("board", bv, np.asarray(board.faces), board_uv, board_texture),
            Mesh("room", rv, np.asarray(room.faces)[:, ::-1], room_uv,  # facing inwards
                 tinted(photo(str(rng.choice(GREY_PHOTOS))), rng))]


def views(options: TabletopOptions) -> list[Rigid3]:
    """Cameras on the hemisphere, looking at the board (deterministic for the seed)."""
    rng = np.random.default_rng(options.seed + 1)
    out = []
    for _ in range(options.num_views):
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(20, 70))
        r = rng.uniform(*options.radius)
        eye = r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = np.r_[rng.uniform(-0.08, 0.08, 2), 0.03]
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        roll = Rotation.from_euler("z", rng.normal(scale=4.0), degrees=True).as_matrix()
        R = roll @ R
        out.append(Rigid3(R, -R @ eye))
    return out


def _renderer(world: World, options: TabletopOptions) -> Renderer:
    r = Renderer(options.width, options.height, near=0.02, far=10.0)
    for o in world.objects:
        v = o.world_from_object.apply(o.mesh.vertices)
        r.add_mesh(v, o.mesh.faces, o.object_id + 1, uv=o.mesh.uv, texture=o.mesh.texture,
                   color=o.mesh.color)
    for k, m in enumerate(world.extras):
        r.add_mesh(m.vertices, m.faces, 1_000_000 + k, uv=m.uv, texture=m.texture,
                   color=m.color)  # ids above the objects': masked out below
    return r


def _photometric(frame: Frame, rng: np.random.Generator) -> np.ndarray:
    """Exposure, sensor noise and sometimes motion blur, as a camera would add them (BGR)."""
    img: Any = frame.rgb.astype(np.float32) * rng.uniform(0.75, 1.25)
    if rng.random() < 0.3:
        length = int(rng.integers(3, 9))
        kernel: Any = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        rot = cv2.getRotationMatrix2D((length / 2 - 0.5, length / 2 - 0.5),
                                      float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (length, length))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    img += rng.normal(scale=rng.uniform(1.0, 4.0), size=img.shape)
    return np.asarray(np.clip(img, 0, 255).astype(np.uint8)[:, :, ::-1])


def _light(rng: np.random.Generator) -> Light:
    d = np.r_[rng.normal(size=2), rng.uniform(0.5, 2.0)]
    color = tuple(float(c) for c in rng.uniform(0.55, 1.0) * rng.uniform(0.85, 1.0, 3))
    return Light(tuple(float(x) for x in d), color, float(rng.uniform(0.2, 0.5)))  # type: ignore[arg-type]


def _annotations(ids: np.ndarray, world: World, category: dict[str, int]) -> list[Annotation]:
    """Boxes of the instance masks (pixel-centre extents widened by half a pixel)."""
    out = []
    for o in world.objects:
        ys, xs = np.nonzero(ids == o.object_id + 1)
        if len(xs) == 0:
            continue
        box = (xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5)
        out.append(Annotation(category[o.mesh.label], tuple(float(v) for v in box),  # type: ignore[arg-type]
                              o.object_id, None, {"mask_pixels": len(xs)}))
    return out


def generate(options: TabletopOptions, output: Path, progress: bool = True) -> Path:
    """Render the dataset into ``output``; returns the dataset file."""
    world = build_world(options)
    category = {label: i for i, label in enumerate(world.labels)}
    camera = options.camera()
    for sub in ("images", "masks", "meshes") + (("depth",) if options.depth else ()):
        (output / sub).mkdir(parents=True, exist_ok=True)
    renderer = _renderer(world, options)
    images = []
    for k, cam in enumerate(views(options)):
        rng = np.random.default_rng([options.seed, k])
        frame = renderer.render(camera, cam, _light(rng))
        ids = np.where(frame.ids >= 1_000_000, 0, frame.ids)
        name = f"images/{k:06d}.jpg"
        cv2.imwrite(str(output / name), _photometric(frame, rng), [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(output / f"masks/{k:06d}.png"), ids.astype(np.uint16))
        if options.depth:
            depth_mm = np.where(np.isfinite(frame.depth) & (ids > 0), frame.depth * 1000, 0)
            cv2.imwrite(str(output / f"depth/{k:06d}.png"),
                        np.clip(depth_mm, 0, 65535).astype(np.uint16))
        images.append(PosedImage(name, output / name, camera, cam,
                                 tuple(_annotations(ids, world, category))))
        if progress:
            sys.stderr.write(f"\rrendered {k + 1}/{options.num_views}")
    if progress:
        sys.stderr.write("\n")
    renderer.release()
    _write_world(world, category, output)
    return save_dataset(images, output / "dataset.json")


def _write_world(world: World, category: dict[str, int], output: Path) -> None:
    import trimesh

    objects: list[dict[str, Any]] = []
    for o in world.objects:
        mesh_file = f"meshes/{o.object_id:02d}_{o.mesh.label}.obj"
        trimesh.Trimesh(o.mesh.vertices, o.mesh.faces, process=False).export(output / mesh_file)
        objects.append({"object_id": o.object_id, "label": o.mesh.label,
                        "category_id": category[o.mesh.label], "mesh": mesh_file,
                        "world_from_object": o.world_from_object.matrix().tolist()})
    doc = {"world": "tabletop", "units": "m", "up": [0, 0, 1],
           "category_id_to_label": {str(i): label for label, i in category.items()},
           "objects": objects}
    (output / "world.json").write_text(json.dumps(doc, indent=1) + "\n")

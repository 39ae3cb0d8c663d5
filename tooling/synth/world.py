"""What every synthetic world shares: placed objects, placement on surfaces, cameras, output.

A world is objects (meshes with an id and a pose) plus untracked scenery (board, room,
furniture); :func:`generate` renders it from a list of cameras into a posed dataset folder::

    dataset.json        posed images; annotations = boxes of the instance masks
    world.json          the objects: id, label, category, mesh file, world_from_object
    images/NNNNNN.jpg   colour (JPEG, quality 95)
    masks/NNNNNN.png    uint16 instance ids (object_id + 1; 0 = scenery or nothing)
    depth/NNNNNN.png    uint16 camera depth of the objects in mm (0 = none), if asked
    meshes/<id>_<label>.obj   each object's mesh in its object frame (for ADD)

Per frame the lighting (direction, intensity, colour), exposure, sensor noise and sometimes a
motion blur change, drawn from a generator seeded by ``(seed, frame index)``: the bytes do not
depend on how frames are split across worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.rigid import Rigid3
from service.geometry.types import FloatArray
from service.scene.dataset import Annotation, PosedImage, save_dataset
from tooling.synth.assets import Mesh
from tooling.synth.renderer import Frame, Light, Renderer

SCENERY_ID = 1_000_000  # ids of scenery meshes start here; masked out of the id images


@dataclass(frozen=True)
class PlacedObject:
    """An object of the world: its mesh (object frame) and where it stands."""

    object_id: int
    mesh: Mesh
    world_from_object: Rigid3


@dataclass
class World:
    """Objects and scenery, ready to render."""

    name: str
    objects: list[PlacedObject]
    scenery: list[Mesh] = field(default_factory=list)

    @property
    def labels(self) -> list[str]:
        """Sorted distinct labels (their index is the category id)."""
        return sorted({o.mesh.label for o in self.objects})


@dataclass(frozen=True)
class RenderOptions:
    """Camera and output of a render run.

    Attributes:
        width, height, focal: the camera (px); principal point at the image centre.
        depth: also write depth maps.
        workers: processes rendering in parallel (1: in this process).
        seed: seeds the per-frame photometric variation.
    """

    width: int = 640
    height: int = 480
    focal: float = 580.0
    depth: bool = False
    workers: int = 1
    seed: int = 0

    def camera(self) -> CameraIntrinsics:
        """The intrinsics of every view."""
        return CameraIntrinsics(self.width, self.height, self.focal, self.focal,
                                (self.width - 1) / 2, (self.height - 1) / 2)


def place_on_surfaces(rng: np.random.Generator, meshes: list[Mesh],
                      surfaces: list[tuple[np.ndarray, np.ndarray, float]]) -> list[Rigid3]:
    """Non-overlapping standing poses on horizontal rectangles ``(centre xy, half size, z)``.

    Rejection sampling on bounding circles; each object picks a surface at random.
    """
    poses: list[Rigid3] = []
    taken: list[tuple[np.ndarray, float, int]] = []
    for m in meshes:
        r = float(np.linalg.norm(m.vertices[:, :2], axis=1).max())
        for _ in range(1000):
            s = int(rng.integers(len(surfaces)))
            centre, half, _z = surfaces[s]
            if np.any(half <= r):
                continue
            xy = centre + rng.uniform(-(half - r), half - r)
            if all(ts != s or np.linalg.norm(xy - c) > r + rc + 0.01 for c, rc, ts in taken):
                break
        else:
            raise RuntimeError("could not place the objects without overlap")
        taken.append((xy, r, s))
        R = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
        poses.append(Rigid3(R, np.r_[xy, surfaces[s][2]]))
    return poses


def look_from(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> Rigid3:
    """``cam_from_world`` of an OpenCV camera at ``eye`` aiming at ``target`` (z up), rolled."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    R = Rotation.from_euler("z", roll_deg, degrees=True).as_matrix() @ R
    return Rigid3(R, -R @ eye)


def textured_box(extents: tuple[float, float, float], centre: tuple[float, float, float],
                 texture: np.ndarray, label: str, inward: bool = False) -> Mesh:
    """A box mesh (scenery) with UVs that wrap a texture around it."""
    import trimesh

    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    v = np.asarray(box.vertices)
    span = max(extents)
    uv = np.c_[((v[:, 0] + v[:, 1]) / (2 * span)) % 1.0, (v[:, 2] - v[:, 2].min()) / span]
    faces = np.asarray(box.faces)
    return Mesh(label, v, faces[:, ::-1] if inward else faces, uv, texture)


def _renderer(world: World, options: RenderOptions) -> Renderer:
    r = Renderer(options.width, options.height, near=0.02, far=10.0)
    for o in world.objects:
        v = o.world_from_object.apply(o.mesh.vertices)
        r.add_mesh(v, o.mesh.faces, o.object_id + 1, uv=o.mesh.uv, texture=o.mesh.texture,
                   color=o.mesh.color)
    for k, m in enumerate(world.scenery):
        r.add_mesh(m.vertices, m.faces, SCENERY_ID + k, uv=m.uv, texture=m.texture,
                   color=m.color)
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


def _render_frames(renderer: Renderer, world: World, cameras: list[Rigid3],
                   options: RenderOptions, output: Path, frames: list[int]
                   ) -> dict[int, tuple[Annotation, ...]]:
    """Render and write the given frames; returns their annotations by index."""
    category = {label: i for i, label in enumerate(world.labels)}
    camera = options.camera()
    out = {}
    for k in frames:
        rng = np.random.default_rng([options.seed, k])
        frame = renderer.render(camera, cameras[k], _light(rng))
        ids = np.where(frame.ids >= SCENERY_ID, 0, frame.ids)
        cv2.imwrite(str(output / f"images/{k:06d}.jpg"), _photometric(frame, rng),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(output / f"masks/{k:06d}.png"), ids.astype(np.uint16))
        if options.depth:
            depth_mm = np.where(np.isfinite(frame.depth) & (ids > 0), frame.depth * 1000, 0)
            cv2.imwrite(str(output / f"depth/{k:06d}.png"),
                        np.clip(depth_mm, 0, 65535).astype(np.uint16))
        out[k] = tuple(_annotations(ids, world, category))
    return out


# Per-process state of the worker pool: each process builds its renderer (GL context, meshes)
# once, then renders the chunks it is given.
_WORKER: dict[str, Any] = {}


def _init_worker(world: World, cameras: list[Rigid3], options: RenderOptions,
                 output: Path) -> None:
    _WORKER.update(renderer=_renderer(world, options), world=world, cameras=cameras,
                   options=options, output=output)


def _work(frames: list[int]) -> dict[int, tuple[Annotation, ...]]:
    w = _WORKER
    return _render_frames(w["renderer"], w["world"], w["cameras"], w["options"], w["output"],
                          frames)


def _report(done: int, total: int, progress: bool) -> None:
    if progress:
        sys.stderr.write(f"\rrendered {done}/{total}" + ("\n" if done == total else ""))


def generate(world: World, cameras: list[Rigid3], options: RenderOptions, output: Path,
             progress: bool = True) -> Path:
    """Render ``world`` from ``cameras`` (``cam_from_world``) into ``output``; the dataset file.

    With ``workers > 1`` the frames are split across processes, each with its own GL context.
    """
    for sub in ("images", "masks", "meshes") + (("depth",) if options.depth else ()):
        (output / sub).mkdir(parents=True, exist_ok=True)
    frames = list(range(len(cameras)))
    chunks = [frames[i : i + 8] for i in range(0, len(frames), 8)]
    annotations: dict[int, tuple[Annotation, ...]] = {}
    if options.workers <= 1:
        renderer = _renderer(world, options)
        for chunk in chunks:
            annotations.update(_render_frames(renderer, world, cameras, options, output, chunk))
            _report(len(annotations), len(frames), progress)
        renderer.release()
    else:
        ctx = multiprocessing.get_context("spawn")  # a fresh GL context per process
        with ctx.Pool(options.workers, _init_worker, (world, cameras, options, output)) as pool:
            for part in pool.imap_unordered(_work, chunks):
                annotations.update(part)
                _report(len(annotations), len(frames), progress)
    camera = options.camera()
    images = [PosedImage(f"images/{k:06d}.jpg", output / f"images/{k:06d}.jpg", camera,
                         cameras[k], annotations[k]) for k in frames]
    _write_world(world, output)
    return save_dataset(images, output / "dataset.json")


def world_vertices(render: Path, world: dict[str, Any] | None = None
                   ) -> dict[int, FloatArray]:
    """Each object's mesh vertices (V, 3) in the world frame, from a render's ``world.json``.

    ``world`` is that document when the caller has read it already.
    """
    import trimesh

    doc = world if world is not None else json.loads((render / "world.json").read_text())
    load: Any = trimesh.load  # trimesh's stubs return a generic Geometry
    out = {}
    for o in doc["objects"]:
        vertices = np.asarray(load(render / o["mesh"], force="mesh", process=False).vertices)
        pose = Rigid3.from_matrix(np.array(o["world_from_object"]))
        out[int(o["object_id"])] = pose.apply(vertices)
    return out


def _write_world(world: World, output: Path) -> None:
    import trimesh

    category = {label: i for i, label in enumerate(world.labels)}
    objects: list[dict[str, Any]] = []
    for o in world.objects:
        mesh_file = f"meshes/{o.object_id:02d}_{o.mesh.label}.obj"
        trimesh.Trimesh(o.mesh.vertices, o.mesh.faces, process=False).export(output / mesh_file)
        objects.append({"object_id": o.object_id, "label": o.mesh.label,
                        "category_id": category[o.mesh.label], "mesh": mesh_file,
                        "world_from_object": o.world_from_object.matrix().tolist()})
    doc = {"world": world.name, "units": "m", "up": [0, 0, 1],
           "category_id_to_label": {str(i): label for label, i in category.items()},
           "objects": objects}
    (output / "world.json").write_text(json.dumps(doc, indent=1) + "\n")


def hull_ellipsoid(vertices: np.ndarray) -> Ellipsoid:
    """Centre, axes directions and ratios of the convex hull's solid second moments.

    A solid ellipsoid of semi-axes a has variances a²/5 along its axes, so the axes are
    ``sqrt(5 λ)`` of the covariance's eigenvalues (exact for an ellipsoidal mesh).
    """
    import trimesh

    hull = trimesh.Trimesh(vertices).convex_hull
    centre = np.asarray(hull.center_mass)
    inertia = np.asarray(hull.moment_inertia)  # density 1: mass = volume
    second = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    lam, V = np.linalg.eigh(second / hull.volume)
    V[:, 2] *= np.sign(np.linalg.det(V))
    return Ellipsoid(centre, np.sqrt(5 * np.maximum(lam, 1e-12)), V)

"""Meshes and textures for synthetic worlds, from what the package registries ship.

* Meshes: ``pybullet_data`` (the pybullet wheel) carries real textured models — a duck and a
  soccer ball with their photos, a mug, the Stanford bunny, a lego brick — that trimesh loads
  with their UVs; composed primitives (a can, a bottle, a book, a bowl) complete the set.
  None of them is an ellipsoid, which is the point: the map approximates them.
* Textures: scikit-image's bundled photos (astronaut, coffee, chelsea, rocket, ...) and
  procedural ones (checker, noise), tinted at random.

Every mesh is scaled to a target size and placed with its base at z = 0 of its own frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.types import FloatArray

#: scikit-image photos that are bundled in the wheel (no download).
PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "colorwheel", "immunohistochemistry")
GREY_PHOTOS = ("brick", "grass", "gravel", "camera", "moon")


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in its object frame (m), base at z = 0, with optional texture."""

    label: str
    vertices: FloatArray
    faces: np.ndarray
    uv: FloatArray | None = None
    texture: np.ndarray | None = None
    color: tuple[float, float, float] = (0.7, 0.7, 0.7)


def photo(name: str) -> np.ndarray:
    """A bundled scikit-image photo as (H, W, 3) uint8 RGB."""
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, 2)
    return np.asarray(np.ascontiguousarray(img[..., :3].astype(np.uint8)))


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A checker or smooth-noise texture with random colours, (size, size, 3) uint8."""
    a, b = rng.uniform(30, 225, 3), rng.uniform(30, 225, 3)
    mask: Any
    if rng.random() < 0.5:
        n = int(rng.integers(4, 12))
        y, x = np.mgrid[0:size, 0:size] * n // size
        mask = ((x + y) % 2)[..., None]
    else:
        coarse = rng.random((8, 8))
        import cv2

        mask = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)[..., None]
    return np.asarray(np.clip(a * (1 - mask) + b * mask, 0, 255).astype(np.uint8))


def tinted(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image with a random colour tint and brightness."""
    gain = rng.uniform(0.6, 1.2) * rng.uniform(0.7, 1.0, 3)
    return np.clip(img * gain, 0, 255).astype(np.uint8)


def _normalized(label: str, vertices: FloatArray, faces: np.ndarray, size: float,
                **visual: object) -> Mesh:
    """Centre in x-y, base at z = 0, largest extent = ``size`` m."""
    v = np.asarray(vertices, float)
    v = v - [(v[:, 0].max() + v[:, 0].min()) / 2, (v[:, 1].max() + v[:, 1].min()) / 2,
             v[:, 2].min()]
    v *= size / float(np.ptp(v, axis=0).max())
    return Mesh(label, v, np.asarray(faces, np.int32), **visual)  # type: ignore[arg-type]


def _pybullet(rel: str, label: str, size: float, rng: np.random.Generator,
              up_axis: str = "z") -> Mesh:
    import pybullet_data
    import trimesh

    m: Any = trimesh.load(Path(pybullet_data.getDataPath()) / rel, force="mesh", process=False)
    v = np.asarray(m.vertices, dtype=np.float64)
    if up_axis == "y":  # models authored y-up
        v = v[:, [0, 2, 1]] * [1, -1, 1]
    uv = getattr(m.visual, "uv", None)
    image = None
    material = getattr(m.visual, "material", None)
    if uv is not None and material is not None and getattr(material, "image", None) is not None:
        image = np.asarray(material.image.convert("RGB"))
    faces = np.asarray(m.faces)
    if up_axis == "y":
        faces = faces[:, ::-1]  # the axis swap mirrors: keep outward windings
    color = tuple(float(c) for c in rng.uniform(0.2, 0.9, 3))
    return _normalized(label, v, faces, size, uv=None if image is None else np.asarray(uv),
                       texture=image, color=color)


def _primitive(label: str, rng: np.random.Generator, size: float) -> Mesh:
    import trimesh

    if label == "can":
        m = trimesh.creation.cylinder(radius=0.35, height=1.0, sections=48)
    elif label == "bottle":
        body = trimesh.creation.cylinder(radius=0.3, height=0.7, sections=48)
        neck = trimesh.creation.cone(radius=0.3, height=0.5, sections=48)
        neck.apply_translation((0, 0, 0.35))
        m = trimesh.util.concatenate([body, neck])
    elif label == "book":
        m = trimesh.creation.box(extents=(1.0, 0.75, 0.18))
    else:  # bowl: a flattened sphere
        m = trimesh.creation.icosphere(subdivisions=3)
        m.apply_scale((1.0, 1.0, 0.45))
    v = np.asarray(m.vertices, float)
    if label in ("can", "bottle"):  # cylindrical UVs: the photo wraps around like a label
        uv = np.c_[np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5,
                   (v[:, 2] - v[:, 2].min()) / np.ptp(v[:, 2])]
    else:  # planar UVs from x-y
        uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    texture = tinted(photo(str(rng.choice(PHOTOS))), rng)
    return _normalized(label, v, m.faces, size, uv=uv, texture=texture)


#: Object kinds: label -> (builder, size range in m).
KINDS: dict[str, tuple[Callable[[np.random.Generator, float], Mesh], tuple[float, float]]] = {
    "duck": (lambda r, s: _pybullet("duck.obj", "duck", s, r, up_axis="y"), (0.10, 0.16)),
    "ball": (lambda r, s: _pybullet("soccerball.obj", "ball", s, r), (0.09, 0.14)),
    "mug": (lambda r, s: _pybullet("urdf/mug.obj", "mug", s, r), (0.09, 0.13)),
    "bunny": (lambda r, s: _pybullet("bunny.obj", "bunny", s, r, up_axis="y"), (0.10, 0.16)),
    "lego": (lambda r, s: _pybullet("lego/lego.obj", "lego", s, r, up_axis="y"), (0.06, 0.10)),
    "can": (lambda r, s: _primitive("can", r, s), (0.08, 0.12)),
    "bottle": (lambda r, s: _primitive("bottle", r, s), (0.14, 0.22)),
    "book": (lambda r, s: _primitive("book", r, s), (0.15, 0.22)),
    "bowl": (lambda r, s: _primitive("bowl", r, s), (0.10, 0.16)),
}


def make_mesh(label: str, rng: np.random.Generator) -> Mesh:
    """One object of a kind, at a random size of that kind's range."""
    build, (lo, hi) = KINDS[label]
    return build(rng, float(rng.uniform(lo, hi)))

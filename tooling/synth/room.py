"""The *room* world (7-Scenes / WatchPose-like) with hand-held trajectories.

A 6 × 5 × 2.6 m room with textured walls and furniture (a table, a desk, a shelf, a cabinet,
all below 1.3 m), 8–12 objects on the furniture tops. The camera walks: eye height 1.35–1.7 m
(always above the furniture), keyframes aim at the objects in turn from a distance of
0.5–1.5 m (``near`` capture) or 2–4 m (``far``), and the frames in between follow a smooth
Catmull–Rom interpolation of positions and aim points, with a little smoothed hand shake —
the paper's WatchPose experiment trains on a near capture and tests on a far one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from service.geometry.rigid import Rigid3
from tooling.synth.assets import GREY_PHOTOS, KINDS, PHOTOS, make_mesh, photo, tinted
from tooling.synth.world import PlacedObject, World, look_from, place_on_surfaces, textured_box

ROOM = (6.0, 5.0, 2.6)  # m; the floor is z = 0
#: (name, size x y z, centre x y of the footprint)
FURNITURE = [("table", (1.2, 0.8, 0.75), (0.3, 0.2)), ("desk", (1.0, 0.6, 0.72), (-2.2, 1.6)),
             ("shelf", (1.6, 0.35, 1.2), (1.8, -2.2)), ("cabinet", (0.8, 0.45, 0.5), (-2.4, -1.9))]


@dataclass(frozen=True)
class RoomOptions:
    """The world and its trajectory.

    Attributes:
        num_views: frames along the trajectory.
        num_objects: objects on the furniture (None: 8–12 at random).
        capture: ``near`` (0.5–1.5 m from the aimed object) or ``far`` (2–4 m).
        keyframes: aim changes along the trajectory (None: one per 60 frames, at least 3).
        seed: the world follows from it; the trajectory from it and the capture.
        distance_m: (lo, hi) horizontal distance of the eye from the aimed object (None:
            the capture's range).
        tour: aim at every object in turn (one random order, repeated) rather than at
            objects drawn at random — every object is then seen up close.
    """

    num_views: int = 300
    num_objects: int | None = None
    capture: Literal["near", "far"] = "near"
    keyframes: int | None = None
    seed: int = 0
    distance_m: tuple[float, float] | None = None
    tour: bool = False


def build_world(options: RoomOptions) -> World:
    """Furniture, walls and the objects on the furniture of a seed."""
    rng = np.random.default_rng(options.seed)
    n = options.num_objects or int(rng.integers(8, 13))
    labels = [str(k) for k in rng.choice(list(KINDS), size=n, replace=n > len(KINDS))]
    meshes = [make_mesh(label, rng) for label in labels]
    surfaces = [(np.array(xy), np.array(size[:2]) / 2 - 0.03, size[2])
                for _, size, xy in FURNITURE]
    poses = place_on_surfaces(rng, meshes, surfaces)
    objects = [PlacedObject(i, m, p) for i, (m, p) in enumerate(zip(meshes, poses, strict=True))]
    scenery = [textured_box(ROOM, (0.0, 0.0, ROOM[2] / 2), tinted(photo(str(rng.choice(
        GREY_PHOTOS))), rng), "walls", inward=True)]
    for name, size, xy in FURNITURE:
        scenery.append(textured_box(size, (xy[0], xy[1], size[2] / 2),
                                    tinted(photo(str(rng.choice(PHOTOS))), rng), name))
    return World("room", objects, scenery)


def _catmull_rom(keys: np.ndarray, n: int) -> np.ndarray:
    """``n`` points (n, d) along a Catmull–Rom spline through the keys (K, d), ends clamped."""
    k = len(keys)
    padded = np.vstack([keys[:1], keys, keys[-1:]])
    s = np.linspace(0, k - 1, n)
    i = np.minimum(s.astype(int), k - 2)
    u = (s - i)[:, None]
    p0, p1, p2, p3 = padded[i], padded[i + 1], padded[i + 2], padded[i + 3]
    return np.asarray(0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                             + (3 * p1 - p0 - 3 * p2 + p3) * u**3))


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, scale: float) -> np.ndarray:
    """Low-frequency noise (n, dims): random keys every ~15 frames, splined."""
    keys = rng.normal(scale=scale, size=(max(n // 15, 2) + 1, dims))
    return _catmull_rom(keys, n)


def views(world: World, options: RoomOptions) -> list[Rigid3]:
    """The hand-held trajectory (``cam_from_world`` per frame)."""
    rng = np.random.default_rng([options.seed, 0 if options.capture == "near" else 1])
    lo, hi = options.distance_m or ((0.5, 1.5) if options.capture == "near" else (2.0, 4.0))
    centres = np.array([o.world_from_object.t + [0, 0, 0.06] for o in world.objects])
    targets, eyes = [], []
    half = np.array(ROOM[:2]) / 2 - 0.25
    order = rng.permutation(len(centres)) if options.tour else None
    for key in range(options.keyframes or max(3, options.num_views // 60)):
        target = centres[order[key % len(order)] if order is not None
                         else rng.integers(len(centres))]
        for _ in range(200):
            ang = rng.uniform(0, 2 * np.pi)
            eye = np.r_[target[:2] + rng.uniform(lo, hi) * np.array([np.cos(ang), np.sin(ang)]),
                        rng.uniform(1.35, 1.7)]
            if np.all(np.abs(eye[:2]) < half) and np.linalg.norm(eye - target) >= lo:
                break
        targets.append(target)
        eyes.append(eye)
    n = options.num_views
    eye_path = _catmull_rom(np.array(eyes), n) + _smooth_noise(rng, n, 3, 0.01)
    aim_path = _catmull_rom(np.array(targets), n) + _smooth_noise(rng, n, 3, 0.02)
    eye_path[:, :2] = np.clip(eye_path[:, :2], -half, half)
    roll = _smooth_noise(rng, n, 1, 3.0)[:, 0]
    return [look_from(eye_path[k], aim_path[k], float(roll[k])) for k in range(n)]

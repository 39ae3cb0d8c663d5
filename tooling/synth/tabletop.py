"""The *tabletop* world (T-LESS / LINEMOD-like).

5–8 objects stand on a textured board (0.8 × 0.6 m) inside a textured room. Cameras lie on a
hemisphere of 0.5–1.0 m around the board and look at it with small aim offsets and roll — at
random, or along a smooth orbit (``sequence``) whose radius and elevation drift slowly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry.rigid import Rigid3
from tooling.synth.assets import (
    GREY_PHOTOS,
    KINDS,
    PHOTOS,
    Mesh,
    make_mesh,
    photo,
    procedural_texture,
    tinted,
)
from tooling.synth.world import PlacedObject, World, look_from, place_on_surfaces, textured_box

BOARD = (0.8, 0.6)  # m


@dataclass(frozen=True)
class TabletopOptions:
    """The world and its views.

    Attributes:
        num_views: frames.
        num_objects: objects on the board (None: 5–8 at random).
        radius: range (m) of the camera distance to the board centre.
        sequence: a smooth orbit instead of independent random views.
        seed: the world and the views follow from it.
    """

    num_views: int = 200
    num_objects: int | None = None
    radius: tuple[float, float] = (0.5, 1.0)
    sequence: bool = False
    seed: int = 0


def build_world(options: TabletopOptions) -> World:
    """The objects on the board, the board and the room of a seed."""
    rng = np.random.default_rng(options.seed)
    n = options.num_objects or int(rng.integers(5, 9))
    kinds = list(KINDS)
    labels = [str(k) for k in rng.choice(kinds, size=n, replace=n > len(kinds))]
    meshes = [make_mesh(label, rng) for label in labels]
    board = [(np.zeros(2), np.array(BOARD) / 2, 0.0)]
    poses = place_on_surfaces(rng, meshes, board)
    objects = [PlacedObject(i, m, p) for i, (m, p) in enumerate(zip(meshes, poses, strict=True))]
    return World("tabletop", objects, _scenery(rng))


def _scenery(rng: np.random.Generator) -> list[Mesh]:
    """A textured board at z = 0 (1 mm thick) and a 4 × 4 × 2.5 m room around it."""
    board_texture = (tinted(photo(str(rng.choice(PHOTOS))), rng) if rng.random() < 0.7
                     else procedural_texture(rng))
    board = textured_box((*BOARD, 0.001), (0.0, 0.0, -0.0006), board_texture, "board")
    # Planar UVs on the board top: the photo lies flat.
    uv = (board.vertices[:, :2] - board.vertices[:, :2].min(0)) / np.array(BOARD)
    board = Mesh("board", board.vertices, board.faces, uv, board_texture)
    room = textured_box((4.0, 4.0, 2.5), (0.0, 0.0, 0.5), tinted(photo(str(rng.choice(
        GREY_PHOTOS))), rng), "room", inward=True)
    return [board, room]


def views(options: TabletopOptions) -> list[Rigid3]:
    """Cameras on the hemisphere looking at the board (deterministic for the seed)."""
    rng = np.random.default_rng(options.seed + 1)
    n = options.num_views
    if options.sequence:  # one slow orbit, radius and elevation drifting smoothly
        t = np.linspace(0.0, 1.0, n, endpoint=False)
        phase = rng.uniform(0, 2 * np.pi, 2)
        az = rng.uniform(0, 2 * np.pi) + 2 * np.pi * t
        el = np.radians(45 + 20 * np.sin(2 * np.pi * t + phase[0]))
        lo, hi = options.radius
        r = (lo + hi) / 2 + (hi - lo) / 2 * np.sin(4 * np.pi * t + phase[1])
        target = np.tile([0.0, 0.0, 0.03], (n, 1))
        roll = 3.0 * np.sin(6 * np.pi * t)
    else:
        az, el = rng.uniform(0, 2 * np.pi, n), np.radians(rng.uniform(20, 70, n))
        r = rng.uniform(*options.radius, n)
        target = np.c_[rng.uniform(-0.08, 0.08, (n, 2)), np.full(n, 0.03)]
        roll = rng.normal(scale=4.0, size=n)
    eye = r[:, None] * np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    return [look_from(eye[k], target[k], float(roll[k])) for k in range(n)]

"""Views of a map as its mapping cameras saw it, with ground truth (tests and benchmarks).

Cameras above the objects' support, 0.35–0.9 m from the objects' centre, 25–70° of
elevation, roll within ±20°, VGA at f = 580 px; the ellipses are the exact projections of the
map's ellipsoids for every object seen whole, with 1 px of noise on centres and axes.
:func:`mirrored` gives the same frame flipped, as a selfie camera takes it.
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import project_ellipsoids, visibility
from service.geometry.rigid import Rigid3
from service.pose.types import PoseProblem
from service.scene.scene_map import SceneMap
from tooling.synth.world import look_from

WIDTH, HEIGHT, FOCAL = 640, 480, 580.0
K = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1.0]])


class Frame:
    """One view of a map: the truth and the ellipses of the objects it shows whole."""

    def __init__(self, scene: SceneMap, cam_from_world: Rigid3, ellipses: Ellipse,
                 objects: np.ndarray) -> None:
        self.scene, self.cam_from_world = scene, cam_from_world
        self.ellipses, self.objects = ellipses, objects

    @property
    def labels(self) -> np.ndarray:
        """(D,) the category ids of the objects seen."""
        return np.asarray(self.scene.category_ids[self.objects])

    @property
    def gravity(self) -> np.ndarray:
        """Gravity (toward the ground) in the camera frame."""
        return self.cam_from_world.R @ (-self.scene.up)

    def problem(self, ellipses: Ellipse | None = None, labels: np.ndarray | None = None
                ) -> PoseProblem:
        """The frame's pose problem, with other ellipses or labels if given."""
        s = self.scene
        return PoseProblem(self.ellipses if ellipses is None else ellipses,
                           self.labels if labels is None else labels, s.ellipsoids,
                           s.category_ids, K, s.up, image_size=(WIDTH, HEIGHT), floor=s.floor,
                           ceiling=s.ceiling)


def frames_of(scene: SceneMap, n: int, rng: np.random.Generator, min_objects: int = 3
              ) -> list[Frame]:
    """``n`` views from above with at least ``min_objects`` objects seen whole, 1 px noise."""
    centre = scene.ellipsoids.center.mean(axis=0)
    out: list[Frame] = []
    while len(out) < n:
        azimuth, elevation = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(25, 70))
        distance = rng.uniform(0.35, 0.9)
        direction = np.array([np.cos(azimuth) * np.cos(elevation),
                              np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        target = centre + rng.uniform(-0.05, 0.05, 3)
        pose = look_from(target + distance * direction, target, rng.uniform(-20, 20))
        proj = project_ellipsoids(scene.ellipsoids, K, pose)
        vis = visibility(proj, WIDTH, HEIGHT)
        seen = np.flatnonzero(vis.in_image & ~vis.truncated & proj.valid)
        if len(seen) < min_objects:
            continue
        e = proj.ellipses[seen]
        noisy = Ellipse(e.center + rng.normal(0, 1.0, (len(seen), 2)),
                        np.maximum(e.axes + rng.normal(0, 1.0, (len(seen), 2)), 1.0),
                        e.angle + rng.normal(0, 1.0, len(seen)) / e.axes[:, 0])
        out.append(Frame(scene, pose, noisy, seen))
    return out


def mirrored(e: Ellipse, horizontal: bool) -> Ellipse:
    """The ellipses of the frame flipped left-right (or top-bottom)."""
    if horizontal:
        return e.mirrored_x((WIDTH - 1) / 2)
    c = e.center.copy()
    c[:, 1] = HEIGHT - 1 - c[:, 1]
    return Ellipse(c, e.axes, -e.angle)

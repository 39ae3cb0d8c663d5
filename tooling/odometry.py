"""A tracker's poses for generated AR sessions: the true motion, off by a drift each frame.

An AR tracker (ARKit, ARCore, a robot's odometry) integrates its motion, so that its error
grows as a random walk *from frame to frame*: the relative pose of two consecutive frames is
off by one small step, and a turn it got wrong carries on into every later frame's
position. :class:`Odometry` builds such poses; the step is drawn by :func:`drift_step`.
(Until 2026-12-23 the generators composed the accumulated drift in each camera's own axes
instead, which let consecutive frames seen from different directions disagree by up to
5.4 cm and 2.8° where the contract says 1 cm and 0.5° a frame.)
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.rigid import Rigid3


def unit_vector(rng: np.random.Generator) -> np.ndarray:
    """A random unit vector (3,), uniform on the sphere."""
    v = rng.normal(size=3)
    return np.asarray(v / np.linalg.norm(v))


def drift_step(rng: np.random.Generator, drift_m: float, drift_deg: float) -> Rigid3:
    """One frame's drift: a turn of up to ``drift_deg`` and a shift of up to ``drift_m``.

    Each of uniform length in a random direction (the turn's axis drawn first); its spread per
    axis is a third of the bound.
    """
    turn = Rotation.from_rotvec(np.radians(rng.uniform(0, drift_deg)) * unit_vector(rng))
    return Rigid3(turn.as_matrix(), rng.uniform(0, drift_m) * unit_vector(rng))


class Odometry:
    """The tracker's ``session_from_cam`` of each frame, in turn.

    ``session_from_map``: where the session frame truly is. :meth:`next` takes the frame's
    true ``cam_from_world`` (world = map) and its drift step (in the camera's axes), and
    returns the previous frame's tracker pose moved by the true motion since then, then by
    the step (the first frame: the true pose, then the step).
    """

    def __init__(self, session_from_map: Rigid3) -> None:
        self._tracker = session_from_map
        self._previous = Rigid3.identity()  # the previous frame's cam_from_world

    def next(self, cam_from_world: Rigid3, step: Rigid3) -> Rigid3:
        """This frame's ``session_from_cam`` as the tracker reports it."""
        self._tracker = self._tracker * self._previous * cam_from_world.inverse() * step
        self._previous = cam_from_world
        return self._tracker

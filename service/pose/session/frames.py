"""A session's frames as the searches and fits take them, and the answer's report.

The request's frames (:class:`SessionFrame`), the answer (:class:`SessionReport`), and
:class:`_Frames`: every frame's candidate pairs, scorer and session pose, stacked
(:class:`_Stacked`) for the compiled kernels that score and fit all frames at once.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.rigid import (
    Rigid3,
)
from service.geometry.types import FloatArray
from service.pose.estimate import (
    candidates_only,
    pairs_in_reach,
)
from service.pose.refine import (
    rotation_matrices,
)
from service.pose.scoring import (
    FrameScorer,
    candidate_pairs,
)
from service.pose.types import (
    FailureReason,
    IntArray,
    LocationPrior,
    PoseProblem,
)

#: Frames a session may hold (the contract's window).
MAX_FRAMES = 16


#: Boundary points per ellipse in the joint refinement's residuals.
BOUNDARY_POINTS = 16


@dataclass(frozen=True, eq=False)
class SessionFrame:
    """One frame of a session: its correspondence problem and the tracker's camera pose.

    Attributes:
        problem: the frame's detections (undistorted ellipses, labels) and the map.
        session_from_cam: ``x_session = R x_cam + t`` (OpenCV camera axes).
    """

    problem: PoseProblem
    session_from_cam: Rigid3


@dataclass(frozen=True)
class SessionReport:
    """The alignment of a session, or why there is none.

    Attributes:
        success: whether ``map_from_session`` is answered.
        map_from_session: ``x_map = R x_session + t``; None when not successful.
        failure_reason: why not, else None.
        solver: ``session_up`` (4 degrees of freedom) or ``frame_lifted`` (6).
        matches: per frame, the ellipsoid matched to each detection (-1: none).
        ious: per frame, each detection's IoU with its match.
        num_inliers: inliers over all frames.
        mean_iou: their mean IoU.
        log10_nfa: the session's significance (:func:`session_log10_nfa`); NaN where the
            options turn the test off (``max_log10_nfa`` infinite).
        num_hypotheses: alignments scored.
        last_cam_from_map: the last frame's ``cam_from_map``: the alignment composed with
            its ``session_from_cam`` (the reference of the drift refinement), with
            ``session_up`` turned about its centre by the tilt the refinement fitted.
        position_std_m: 1-sigma radius of the last frame's camera centre in the map.
        orientation_std_deg: the same for the last camera's rotation (the alignment's,
            and with ``session_up`` the last frame's fitted tilt).
        position_covariance: (3, 3) the covariance of the last frame's camera centre in
            the map (m²; its trace is ``position_std_m`` squared).
    """

    success: bool
    map_from_session: Rigid3 | None
    failure_reason: FailureReason | None
    solver: str | None = None
    matches: list[IntArray] = field(default_factory=list)
    ious: list[FloatArray] = field(default_factory=list)
    num_inliers: int = 0
    mean_iou: float = 0.0
    log10_nfa: float = math.nan
    num_hypotheses: int = 0
    last_cam_from_map: Rigid3 | None = None
    position_std_m: float | None = None
    orientation_std_deg: float | None = None
    position_covariance: FloatArray | None = None

    @classmethod
    def failure(cls, reason: FailureReason, tried: int = 0,
                log10_nfa: float = math.nan) -> SessionReport:
        """A report that does not align."""
        return cls(False, None, reason, num_hypotheses=tried, log10_nfa=log10_nfa)


@dataclass(frozen=True, eq=False)
class _Stacked:
    """A session's frames joined, frame after frame, for the compiled kernels.

    Frame i's detections are ``det_base[i]:det_base[i+1]`` of the N, its ellipsoids
    ``obj_base[i]:obj_base[i+1]`` and its candidate pairs ``pair_base[i]:pair_base[i+1]``
    (each (F + 1,)).

    Attributes:
        det_frame: (N,) the frame of each detection, ``det_index`` (N,) its index there.
        pairs: (P, 2) the candidate pairs ``[detection, ellipsoid]``, indices within their
            frame; ``pair_params`` (P, 5) and ``pair_box`` (P, 4) their observed ellipse and
            its box, ``points`` (P, T, 2) its boundary points (:data:`BOUNDARY_POINTS`).
        lookup_base: (F,) where frame i's (D_i, M_i) block starts in ``pair_of``, which
            holds the row in ``pairs`` of each (detection, ellipsoid) (row-major), -1 for a
            pair that is not a candidate.
        centers: (M, 3), ``duals`` (M, 4, 4), ``frames`` (M, 3, 3): the frames' ellipsoids
            as their scorers hold them.
    """

    det_base: IntArray
    obj_base: IntArray
    pair_base: IntArray
    det_frame: IntArray
    det_index: IntArray
    pairs: IntArray
    pair_params: FloatArray
    pair_box: FloatArray
    points: FloatArray
    lookup_base: IntArray
    pair_of: IntArray
    centers: FloatArray
    duals: FloatArray
    frames: FloatArray

    def num_objects(self, frame: IntArray) -> IntArray:
        """M_i of each frame index (...)."""
        return np.asarray(self.obj_base[frame + 1] - self.obj_base[frame])


@dataclass(frozen=True, eq=False)
class _Frames:
    """What scoring needs of each frame, prepared once."""

    frames: list[SessionFrame]
    pairs: list[IntArray]
    scorers: list[FrameScorer]
    reach: list[LocationPrior | None]
    objects: list[IntArray]  # per frame, the map index of each object of its problem

    @classmethod
    def of(cls, frames: list[SessionFrame], location: LocationPrior | None = None) -> _Frames:
        """The frames' candidate pairs and scorers; with ``location``, only pairs in reach.

        The prior holds the last camera; frame ``i``'s camera is then within the prior's
        radius plus its distance to the last camera in the session (a rigid alignment keeps
        distances), and only the objects such a camera could see are its candidates
        (:meth:`within`).
        """
        reach: list[LocationPrior | None] = [None] * len(frames)
        if location is not None:
            last = frames[-1].session_from_cam.t
            reach = [LocationPrior(location.position, location.radius_m + float(
                np.linalg.norm(f.session_from_cam.t - last))) for f in frames]
        return cls.within(frames, reach)

    @classmethod
    def within(cls, frames: list[SessionFrame], reach: list[LocationPrior | None]) -> _Frames:
        """The frames' candidate pairs and scorers, each frame's within its ``reach``.

        ``reach``: per frame, the ball its camera lies in (map frame), or None. Only the
        objects a camera there could see are a frame's candidates
        (:func:`~service.pose.estimate.pairs_in_reach`): what keeps a venue tractable. Each
        frame's problem keeps only the objects of its candidate pairs
        (:func:`~service.pose.estimate.candidates_only`): scoring projects those alone.
        """
        kept, pairs, objects = [], [], []
        for f, r in zip(frames, reach, strict=True):
            p = candidate_pairs(f.problem)
            if r is not None:
                p = pairs_in_reach(f.problem, p, r)
            if len(p):
                problem, p, index = candidates_only(f.problem, p)
            else:
                problem, index = f.problem, np.arange(len(f.problem.ellipsoids))
            kept.append(SessionFrame(problem, f.session_from_cam))
            pairs.append(p)
            objects.append(index)
        return cls(kept, pairs, [FrameScorer.for_problem(f.problem, p)
                                 for f, p in zip(kept, pairs, strict=True)], list(reach),
                   objects)

    @functools.cached_property
    def session_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The frames' ``session_from_cam`` (F, 3, 3), (F, 3) and intrinsics (F, 3, 3)."""
        return (np.ascontiguousarray([f.session_from_cam.R for f in self.frames], float),
                np.ascontiguousarray([f.session_from_cam.t for f in self.frames], float),
                np.ascontiguousarray([f.problem.K for f in self.frames], float))

    @functools.cached_property
    def stacked(self) -> _Stacked:
        """Every frame's detections, objects and candidate pairs, joined (:class:`_Stacked`).

        It does not depend on the session poses: :meth:`drifted` copies keep it.
        """
        angles = np.linspace(0.0, 2 * np.pi, BOUNDARY_POINTS, endpoint=False)
        D = np.array([f.problem.num_detections for f in self.frames], np.int64)
        M = np.array([len(f.problem.ellipsoids) for f in self.frames], np.int64)
        P = np.array([len(p) for p in self.pairs], np.int64)
        pair_of = [np.where(sc.pair_row >= 0, sc.pair_row + base, -1).ravel()
                   for sc, base in zip(self.scorers, np.r_[0, np.cumsum(P)[:-1]], strict=True)]

        def joined(arrays: list[np.ndarray], dtype: type = float) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate(arrays), dtype=dtype)

        def scorers(name: str) -> FloatArray:
            return joined([getattr(sc, name) for sc in self.scorers])

        params = scorers("det_params")
        return _Stacked(
            np.r_[0, np.cumsum(D)], np.r_[0, np.cumsum(M)], np.r_[0, np.cumsum(P)],
            np.repeat(np.arange(len(self.frames)), D),
            np.concatenate([np.arange(d) for d in D]),
            joined([p.reshape(-1, 2) for p in self.pairs], np.int64), params,
            scorers("det_box"),
            np.ascontiguousarray(Ellipse.from_params(params).points(angles), dtype=float),
            np.r_[0, np.cumsum(D * M)[:-1]], np.concatenate(pair_of), scorers("centers"),
            scorers("duals"), scorers("frames"))

    def in_map(self, matches: list[IntArray]) -> list[IntArray]:
        """Per-frame matches (indices of the frames' problems) as indices of the map."""
        return [np.where(m >= 0, index[np.maximum(m, 0)], -1)
                for m, index in zip(matches, self.objects, strict=True)]

    def drifted(self, corrections: FloatArray) -> _Frames:
        """The frames with their session poses corrected (:func:`_refine_with_drift`).

        ``corrections`` (F, 6): per frame a rotation vector (about the session's axes, about
        the camera's centre) and a shift (m) of its ``session_from_cam``.
        """
        turns = _rotations(corrections[:, :3])
        frames = [SessionFrame(f.problem, Rigid3.trusted(turn @ f.session_from_cam.R,
                                                         f.session_from_cam.t + c[3:]))
                  for f, turn, c in zip(self.frames, turns, corrections, strict=True)]
        moved = replace(self, frames=frames)
        if "stacked" in self.__dict__:  # the problems' (cached_property's own storage)
            moved.__dict__["stacked"] = self.stacked
        return moved

    def cameras(self, R: FloatArray, t: FloatArray, i: int) -> tuple[FloatArray, FloatArray]:
        """``cam_from_map`` (H, 3, 3), (H, 3) of frame ``i`` under alignments (R, t)."""
        S = self.frames[i].session_from_cam
        R_mc = R @ S.R
        t_mc = R @ S.t + t
        R_cm = np.swapaxes(R_mc, -1, -2)
        return R_cm, -(R_cm @ t_mc[..., None])[..., 0]


def _rotations(v: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (Rodrigues' formula, compiled)."""
    return np.asarray(rotation_matrices(np.ascontiguousarray(v, dtype=float)))

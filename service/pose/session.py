"""AR sessions: one alignment of a tracker's session frame to the map, from several frames.

An AR app tracks its camera in a *session* frame of its own (ARKit, ARCore, odometry): frame
``i`` comes with ``session_from_cam_i`` (``x_session = R x_cam + t``, OpenCV camera axes).
What it needs is ``map_from_session`` (``x_map = R x_session + t``); the camera of frame ``i``
is then at ``map_from_cam_i = map_from_session ∘ session_from_cam_i`` in the map. Frames that
each see one or two objects — too few alone — give the alignment together.

Hypotheses (:func:`align_session`):

* with ``session_up`` (the session frame's up, e.g. ``[0, 1, 0]`` for ARKit): the alignment
  keeps it, 4 degrees of freedom (a yaw about the map's up, and a translation). Two
  ellipse–ellipsoid pairs of distinct objects, from any frames (a generalized camera), give
  the yaw in closed form: each pair places its object in the session frame (P1E with that
  frame's gravity, ``session_up`` seen from its camera), and the two objects' offset there
  must turn onto their offset in the map (:func:`_two_pair_alignments`); P1E at that yaw then
  places each pair's camera. Sessions without two such pairs fall back to every pair over
  the yaw grid :data:`~service.pose.solvers.gravity.YAW_GRID`
  (:func:`~service.pose.solvers.gravity.gravity_one_ellipse`);
* without it, 6 degrees of freedom: each frame with two or more detections is posed on its
  own (P3P, P2E; no significance test) and lifted to the session: its best pose, and the
  distinct ones it cannot tell from it (:func:`~service.pose.estimate.pose_candidates`: two
  objects of one label swapped, the P3P ambiguities), for the other frames to choose among;
  and three pairs of distinct objects from any frames: each placed at the depth its
  ellipse's size gives, then aligned (:func:`_three_pair_alignments`), which is all there is
  where no frame poses alone (one detection each), and what finds a venue's alignment,
  where a frame of two detections cannot tell its objects from their many namesakes.

Every hypothesis is scored on every frame at once (a centre pre-score, then the exact
ellipse IoU of the best :data:`EXACT` per hypothesis batch, summed over frames), the best
whose every camera is plausible (:func:`_by_plausibility`) is refined jointly on all frames'
inliers (4 or 6 parameters, the level-set residuals of the
single-frame refinement on 16 boundary points per ellipse, evaluated by one compiled
kernel; a fit that falls short of the significance test is fitted again from what it
overlaps loosely, and while none passes, the next distinct hypotheses are, up to
``_Search.tries``: :func:`_tested`), and it is answered only when:

* its spread (the last camera's: ``position_std_m``, ``orientation_std_deg``) is within
  the caller's limits (:data:`MAX_POSITION_STD_M`, :data:`MAX_ORIENTATION_STD_DEG` by
  default), else ``insufficient_evidence``: an answer that cannot say where it is within
  an AR session's tolerance makes no claim;
* its evidence over all frames is more than chance (:func:`session_log10_nfa`: the
  single-frame a-contrario test of :mod:`service.pose.significance` over the detections of
  every frame, the tests counted over all frames' pairs and yaws), so that a session is no
  easier to fool than a frame;
* every frame's camera is plausible (in front of its inliers, outside every ellipsoid, above
  the map's floor, below its ceiling);
* no distinct alignment explains the detections nearly as well (``ambiguous``, with the
  single-frame ``ambiguity_ratio``; a rival refined onto the answer's neighbourhood that
  explains more detections and misfits less becomes the answer, :func:`_rival`);
* the same search with every label ignored finds no other assignment that fits clearly
  better (``labels_inconsistent``; without ``session_up`` only for answers of at most
  :data:`FREE_BLIND_INLIERS` inliers), and the frames flipped left-right do not fit clearly
  better either (``implausible_pose``: a mirrored session), both on the
  :data:`CHECK_FRAMES` frames of most detections;
* with ``session_up``, neither the answer refined in 6 degrees with a significant tilt, nor
  (where that refinement leaves doubt) a free 6-degree alignment that explains them better,
  turns the session's up away from the map's by more than the tolerance of the gravity
  prior (``prior_inconsistent``, :func:`_up_contradicted`);
* no frame that the alignment leaves without an inlier localizes on its own elsewhere
  than the alignment puts it (``prior_inconsistent``: the tracker's pose of that frame
  contradicts its image; :func:`_tracker_contradicted`).

The answer is refined once more with the tracker's drift (:func:`_drift_fit`,
:func:`_refine_with_drift`): every earlier frame's session pose gets a small correction
under an odometry random-walk prior, the last frame's staying the reference (with
``session_up`` its tilt is a parameter of the fit too, so that it does not bias the
alignment, and the answer's last camera takes the fitted tilt), so that the frames' drift
neither tilts the alignment's yaw nor hides from its spread; every frame is then re-matched
at its corrected camera. The rivals of the ambiguity test are fitted so too (rigid fits of
a drifted session are decimetres apart and misfit alike); the significance test and the
other checks compare rigid fits (the tracker's poses as given, recent frames weighing
more).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.ellipse import Ellipse
from service.geometry.rigid import (
    Rigid3,
    basis_with_last,
    rigid_from_points,
    rotation_angle_deg,
)
from service.geometry.types import BoolArray, FloatArray
from service.pose.estimate import (
    candidates_only,
    estimate_pose,
    mirrored_problem,
    pairs_in_reach,
    pose_candidates,
)
from service.pose.refine import (
    point_sigma,
    rotation_matrices,
    session_drift_fit,
    session_levenberg_marquardt,
    singular,
)
from service.pose.scoring import (
    FrameScorer,
    candidate_pairs,
    centre_prescore,
    session_exact,
    session_residuals,
)
from service.pose.significance import (
    chance_probabilities,
    implausible,
    log10_tail,
    log10_tests,
)
from service.pose.solvers.gravity import YAW_GRID, gravity_alignment, gravity_one_ellipse
from service.pose.solvers.p1e import p1e_arrays
from service.pose.types import (
    FailureReason,
    IntArray,
    LocationPrior,
    PoseOptions,
    PoseProblem,
)

#: Frames a session may hold (the contract's window).
MAX_FRAMES = 16
#: The default limits of the answer's spread (its last camera's 1-sigma position radius,
#: m, and rotation, deg): an answer less precise is refused (``insufficient_evidence``).
#: An AR session is aligned right within 5 cm and 2° (docs/conventions.md). A 1-sigma
#: radius of 5 cm let 2.2 % of 1000 venue walks with ``session_up`` (``make
#: bench-session``'s generator, seeds 0-9) be answered beyond 5 cm, for 91.5 % right; 4 cm
#: gives 90.0 % right and 1.1 % wrong (3.5 cm: 88.6 / 0.4 %); without ``session_up`` 81.8 /
#: 2.5 % at 5 cm, 80.2 / 1.7 % at 4 cm. The bundled maps' 1600 sessions (seeds 0-1, with
#: and without it) answer the same at both. The rotation's limit: at 1.5° the bundled maps
#: without ``session_up`` answer 89.1 % right and 1.8 % wrong, against 92.2 / 3.0 % at 2°.
MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG = 0.04, 2.0
#: Hypotheses scored exactly on every frame, after the centre pre-score.
EXACT = 48
#: Boundary points per ellipse in the joint refinement's residuals.
BOUNDARY_POINTS = 16
#: Frames weigh ``exp(-age / RECENCY)`` in the joint refinement (age 0: the last frame):
#: the tracker drifts, so the answer (the last frame's pose) leans on the recent frames.
RECENCY = 4.0
#: The tracker's drift per frame, 1 sigma per axis, of :func:`_refine_with_drift`'s
#: random-walk prior: a third of the contract's design point (drift up to 1 cm and 0.5° per
#: frame, docs/conventions.md "AR sessions"), the spread per axis of a step of uniform length
#: up to those in a random direction.
DRIFT_STEP_M, DRIFT_STEP_DEG = 0.01 / 3, 0.5 / 3
#: How far a frame posed alone may be from the answer's camera of that frame before its
#: tracker pose is contradicted (:func:`_tracker_contradicted`): a gross error of one frame
#: (10 cm, 5°, ``make bench-venue``'s) plus, per frame back from the last, the contract's
#: drift (1 cm and 0.5°: three times :data:`DRIFT_STEP_M`, :data:`DRIFT_STEP_DEG`).
TRACKER_SLACK_M, TRACKER_SLACK_DEG = 0.10, 5.0
#: Damped Gauss-Newton steps of :func:`_refine_with_drift` at most in each round, on that
#: round's Jacobian.
DRIFT_ITERATIONS = 4
#: ... and stops once a step lowers the cost by less than this share.
DRIFT_TOLERANCE = 1e-3
#: :func:`_refine_with_drift` solves this many times, each linearized where the previous
#: one ended and with the ellipses' spread there (the first: the rigid fit's, which the
#: frames' drift inflates, so that the ellipses would pull the corrections too weakly).
SIGMA_ROUNDS = 3
#: The label-blind check runs up to this many (detection, object) pairs over a session.
MAX_BLIND_PAIRS = 300
#: Without ``session_up`` the label-blind check runs only for answers of this many inliers
#: at most (over all frames; the 6-degree sample's 3, plus one), as a frame's does for its
#: answers of little redundancy (:mod:`service.pose.estimate`): it poses frames by P2E over
#: every pair of objects, 60 % of the time of 8-frame demo sessions in a profile. On 2400
#: generated sessions (``bench/session.py``'s, seeds 0-2, both maps, genuine and labels
#: swapped) it refused 3 when it always ran, all 3 answered right without it, and no wrong
#: answer.
FREE_BLIND_INLIERS = 4
#: Without ``session_up``, three pairs of distinct objects from any frames give an alignment
#: (:func:`_three_pair_alignments`) when the offsets their
#: sizes' depths place them at agree with the map's within this share of their depths (plus
#: :data:`OFFSET_SLACK_M`) ...
DEPTH_SLACK_SHARE = 0.3
#: ... and this many such triples at most are tried, those that agree best of this many
#: at most found (:data:`TRIPLE_CHUNK` couples of pairs at a time).
MAX_TRIPLES, MAX_ENUMERATED_TRIPLES, TRIPLE_CHUNK = 1000, 50_000, 1024
#: The two- and three-pair searches place this many pairs at most (:meth:`_Placed.limited`),
#: and the two-pair search keeps this many agreeing couples at most. Their matrices are
#: pairs × pairs, their hypotheses couples × yaws: a venue session of 16 frames and 155
#: detections without a location prior (~40 namesakes each) took 56 s with
#: ``session_up`` and 17 s without. Generated sessions place at most 218 pairs and keep at
#: most ~840 couples (venue walks with a 5 m prior, bundled maps): these leave them as
#: they were.
MAX_PLACED, MAX_COUPLES = 512, 2048
#: Two pairs whose objects' offsets, in the map and as their frames place them in the
#: session, differ by more than this (m, plus a share of the depths) vertically or in
#: horizontal length give no alignment.
OFFSET_SLACK_M, OFFSET_SLACK_SHARE = 0.05, 0.05


@dataclass(frozen=True)
class _Search:
    """How widely an alignment is searched for (:func:`_hypotheses`).

    Attributes:
        jitter: yaws (radians) tried about each two-pair alignment's own (with
            ``session_up``): its yaw rests on two single-pair depths, a few degrees off for
            small ellipses.
        lifted: without ``session_up``, at most this many frames are posed alone and
            lifted (those with the most detections, the latest first); None: every frame.
        poses: ... each giving this many of its poses at most
            (:func:`~service.pose.estimate.pose_candidates`): its refined best, and
            distinct ones it cannot tell from it, which the other frames may.
        triples: without ``session_up``, whether three pairs across frames give
            alignments too (:func:`_three_pair_alignments`) where frames posed alone do;
            they always do where none does.
        tries: at most this many of the best hypotheses are fitted and tested, distinct
            ones in turn, until one passes (:func:`_aligned`).
    """

    jitter: FloatArray
    lifted: int | None
    poses: int
    triples: bool = False
    tries: int = 1


#: The answer's own search. Without ``session_up`` it poses alone the 8 frames of most
#: detections at most (a generated session's 3-8 frames, all of them): a frame of 8-12
#: venue detections takes ~80 ms alone: a 16-frame window of them took 2.2 s, now 1.5 s.
#: It tries 4 hypotheses: on 200 venue walks without ``session_up`` (seeds 2-3) 138 right
#: with one, 145 with two, 149 with four, 151 with six, 5 wrong each (131 before fits
#: that fail the test grew, :func:`_tested`). Only sessions refused pay for the tries.
#: The checks' searches try one, as they were measured.
MAIN_SEARCH = _Search(np.radians([-3.0, 0.0, 3.0]), 8, 8, True, 4)
#: The checks' searches (labels ignored, mirrored, without ``session_up``): each looks for
#: a clearly better fit than the answer's, which the two-pair yaws alone find, and which a
#: frame posed alone gives. Two such frames: on 80 generated sessions with ``session_up``
#: turned 10°, 20° or 60°, the refusals were the same as with every frame posed; with one,
#: 3-7 more sessions a case were answered wrong.
CHECK_SEARCH = _Search(np.zeros(1), 2, 1)
#: The mirror check's search: :data:`CHECK_SEARCH`'s, and without ``session_up`` the main
#: search's three pairs across frames, which then pose alone only the frames whose every
#: couple of pairs P2E tries (:func:`_hypotheses`). A venue frame's two detections with
#: ~40 namesakes each give P2E ~1600 couples, of which the frame's 12 samples rarely hold
#: the mirror's fit: 8-frame venue walks without ``session_up`` took 41 ms instead of 62
#: (same run), with the same verdicts on 3800 sessions of the bundled maps and the venue
#: (seeds 0-1, every case) and 1200 venue walks, genuine and mirrored (seeds 2-4).
MIRROR_SEARCH = replace(CHECK_SEARCH, triples=True)
#: The mirror and label checks search the session's frames of most detections, this many at
#: most (:func:`_richest`): a mirrored or label-swapped session is so in every frame, and
#: the frames of most detections show it best. On 400 generated sessions with
#: ``session_up`` (seeds 0-4, both maps) and each hostile case, the verdicts were the same
#: as with every frame (seeds 5-9 too; without ``session_up``, one label-swapped session
#: of 400 more refused); 8-frame sessions took 30-34 ms instead of 40-42 with a training
#: beside, 25.9 instead of 36.3 on a quiet machine (docs/benchmarks.md, AR sessions).
CHECK_FRAMES = 4
#: The 16 boundary points of an ellipse carry about its 5 parameters' worth of independent
#: noise: the refinement's covariance (from its residuals, as if independent) is scaled by
#: this.
RESIDUAL_CORRELATION = BOUNDARY_POINTS / 5
#: The refinement's covariance is cluster-robust (per inlier ellipse) from this many ellipses
#: per parameter on (:func:`_covariance`). On 160 generated sessions with ``session_up`` (both
#: maps, 2 seeds) the last camera's error over ``position_std_m`` fell from a median 2.54 to
#: 1.82 (its rotation's over ``orientation_std_deg`` from 2.0 to 1.46) against the
#: residuals-times-16/5 estimate; from 2 ellipses per parameter on, 2.06 and 1.61.
CLUSTER_MIN = 1
#: A tilt of ``session_up`` beyond this squared Mahalanobis distance (two degrees of
#: freedom: p = 0.01) in the 6-degree refinement is significant. On 2400 generated sessions
#: (``bench/session.py``'s, seeds 0-5, both maps) with ``session_up`` turned 10°, 25 were
#: answered beyond 10 cm with p = 0.001 (13.8), 16 with this, 11 with p = 0.05 (6.0); of the
#: 2379 answered right with the true up, this refuses 3 more, p = 0.05 6. (With p = 0.001
#: and a spread 1.15 times narrower, before :func:`_point_sigma`, 12 of the first 1200.)
TILT_CHI2 = 9.21
#: The answer's fit tries the detections it leaves unmatched whose ellipse overlaps an
#: object's by this IoU (:func:`_grown`). On 200 venue walks with ``session_up`` (10 seeds)
#: right 176 -> 184, wrong 9 -> 6 (0.2: 179 / 10; 0.1: 182 / 7; 0.02 as 0.05); on the
#: 1600 sessions of the bundled maps with and without ``session_up``, the same verdicts.
GROW_IOU = 0.05
#: Alignments closer than this (the last camera's centre, m; its rotation, deg) are the same.
DISTINCT_M, DISTINCT_DEG = 0.05, 3.0
#: With ``session_up``, hypotheses closer than this to the refined answer, before their own
#: refinement, lie in its basin and are not tried as rivals: the two-pair search scatters its
#: own alignment by a few cm and degrees (the jitter, the depths of the pairs). On 80 genuine
#: sessions of the bundled maps, every one of the 197 rivals tried beyond 5 cm or 3 degrees
#: refined back onto the answer (within 5 cm and 3°), 194 of them from within 10 cm and 6°.
#: (Without ``session_up``, where frames posed alone give the hypotheses, a rival from within
#: 10 cm and 6° did find a second alignment: the plain :data:`DISTINCT_M` radius stays.)
NEIGHBOUR_M, NEIGHBOUR_DEG = 2 * DISTINCT_M, 2 * DISTINCT_DEG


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
        (:func:`~service.pose.estimate.pairs_in_reach`): what keeps a venue tractable.
        Each frame's problem keeps only the objects of its candidate pairs
        (:func:`~service.pose.estimate.candidates_only`): scoring projects those alone.
        """
        reach: list[LocationPrior | None] = [None] * len(frames)
        if location is not None:
            last = frames[-1].session_from_cam.t
            reach = [LocationPrior(location.position, location.radius_m + float(
                np.linalg.norm(f.session_from_cam.t - last))) for f in frames]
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
                                 for f, p in zip(kept, pairs, strict=True)], reach, objects)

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


def align_session(frames: list[SessionFrame], session_up: FloatArray | None = None,
                  options: PoseOptions | None = None, location: LocationPrior | None = None,
                  max_position_std_m: float = MAX_POSITION_STD_M,
                  max_orientation_std_deg: float = MAX_ORIENTATION_STD_DEG) -> SessionReport:
    """``map_from_session`` from every frame's ellipses (see the module); never raises.

    Args:
        frames: 1 to :data:`MAX_FRAMES` frames of one session, all of the same map.
        session_up: (3,) the session frame's up, any norm; None for 6 degrees of freedom.
        options: the pose options (thresholds, ambiguity, significance).
        location: where the last frame's camera is (map frame): only objects in reach are
            candidates, and an alignment that puts the camera outside is refused
            (``prior_inconsistent``).
        max_position_std_m: an answer whose ``position_std_m`` exceeds this (or has none)
            is refused (``insufficient_evidence``); infinite: no limit.
        max_orientation_std_deg: the same for ``orientation_std_deg``.
    """
    options = options or PoseOptions()
    options.validate()
    if not frames or len(frames) > MAX_FRAMES or not (
            max_position_std_m > 0 and max_orientation_std_deg > 0):
        return SessionReport.failure(FailureReason.INVALID_INPUT)
    up_s = None
    if session_up is not None:
        up_s = np.asarray(session_up, float).reshape(3)
        if not np.all(np.isfinite(up_s)) or np.linalg.norm(up_s) < 1e-9:
            return SessionReport.failure(FailureReason.INVALID_INPUT)
        up_s = up_s / np.linalg.norm(up_s)
    data = _Frames.of(frames, location)
    if sum(len(p) for p in data.pairs) == 0:
        return SessionReport.failure(FailureReason.NO_OBJECTS_DETECTED if not any(
            f.problem.num_detections for f in frames) else FailureReason.TOO_FEW_CORRESPONDENCES)
    report, rigid = _aligned(data, up_s, options)
    if report.success and not _precise(report, max_position_std_m, max_orientation_std_deg):
        return SessionReport.failure(FailureReason.INSUFFICIENT_EVIDENCE, report.num_hypotheses,
                                     report.log10_nfa)
    if report.success and location is not None and report.last_cam_from_map is not None and \
            np.linalg.norm(report.last_cam_from_map.inverse().t - location.position) > \
            location.radius_m:
        return SessionReport.failure(FailureReason.PRIOR_INCONSISTENT, report.num_hypotheses,
                                     report.log10_nfa)
    if report.success and options.verify and _tracker_contradicted(frames, data.reach, up_s,
                                                                   options, report):
        return SessionReport.failure(FailureReason.PRIOR_INCONSISTENT, report.num_hypotheses,
                                     report.log10_nfa)
    if report.success and options.verify:
        richest, on_them = _richest(frames, rigid)
        if _mirror_fits_better(richest, up_s, options, on_them, location):
            return SessionReport.failure(FailureReason.IMPLAUSIBLE_POSE,
                                         report.num_hypotheses, report.log10_nfa)
        if (up_s is not None or rigid.num_inliers <= FREE_BLIND_INLIERS) and \
                _labels_contradicted(richest, up_s, options, on_them, location):
            return SessionReport.failure(FailureReason.LABELS_INCONSISTENT,
                                         report.num_hypotheses, report.log10_nfa)
    if report.success and up_s is not None and options.verify and _up_contradicted(
            data, up_s, options, rigid, report.num_inliers):
        return SessionReport.failure(FailureReason.PRIOR_INCONSISTENT, report.num_hypotheses,
                                     report.log10_nfa)
    return report


def _precise(report: SessionReport, max_position_std_m: float,
             max_orientation_std_deg: float) -> bool:
    """Whether the answer's spread is within the limits.

    An unknown spread (a singular covariance) is not, unless both limits are infinite.
    """
    if math.isinf(max_position_std_m) and math.isinf(max_orientation_std_deg):
        return True
    pos, rot = report.position_std_m, report.orientation_std_deg
    return pos is not None and rot is not None and pos <= max_position_std_m and \
        rot <= max_orientation_std_deg


def _up_contradicted(data: _Frames, up_s: FloatArray, options: PoseOptions,
                     report: SessionReport, explained: int) -> bool:
    """Whether the evidence wants another up than ``session_up``, clearly.

    The answer is refined in 6 degrees of freedom on its inliers (which finds the tilt of a
    session of one object a frame, where no frame can be posed alone): it refutes the up
    when it turns it farther than the gravity prior's tolerance from the map's and the turn
    is significant, beyond :data:`TILT_CHI2` in its own covariance. Where that leaves doubt
    — a detection the answer does not explain, or a tilt beyond half the tolerance — the
    free search (frames posed alone, lifted: :data:`CHECK_SEARCH`) runs too, and refutes it
    when it scores ``labels_margin`` more (IoUs summed) and turns the session's up farther
    than the tolerance. (An answer that explains every detection and stays upright when
    freed leaves the free search only a second basin to find: on 960 generated sessions,
    3 seeds × both bundled maps × the up exact or turned 10°, 20° or 60°, the verdicts were
    those of running it always, and genuine sessions took 0.7 times as long.)
    """
    assert report.map_from_session is not None
    tolerance = max(5.0, 4.0 * options.gravity_sigma_deg)
    up_m = data.frames[0].problem.up / np.linalg.norm(data.frames[0].problem.up)
    R, t = report.map_from_session.R, report.map_from_session.t
    _, matches, _ = _exact(data, R[None], t[None], options.min_inlier_iou)
    fitted = _fit(data, R, t, [m[0] for m in matches], None, options)
    tilt_deg = math.inf
    if fitted is not None and fitted[4] is not None:
        R6, cov = fitted[0], fitted[4]
        horizontal = np.eye(3) - np.outer(up_m, up_m)
        turn = horizontal @ Rotation.from_matrix(R6 @ R.T).as_rotvec()  # the tilt, about a
        spread = horizontal @ cov[:3, :3] @ horizontal  # horizontal axis
        significance = float(turn @ np.linalg.pinv(spread, rcond=1e-9) @ turn)
        tilt_deg = math.degrees(float(np.linalg.norm(turn)))
        if tilt_deg > tolerance and significance > TILT_CHI2:
            return True
    unexplained = explained < sum(f.problem.num_detections for f in data.frames)
    if not unexplained and tilt_deg <= tolerance / 2:
        return False
    free = _align(data, None, replace(options, verify=False), CHECK_SEARCH)
    return bool(free.success and free.map_from_session is not None and
                free.mean_iou * free.num_inliers >
                report.mean_iou * report.num_inliers * (1 + options.labels_margin) and
                rotation_angle_deg(np.eye(3), _up_rotation(free.map_from_session.R @ up_s,
                                                           up_m)) > tolerance)


def _tracker_contradicted(frames: list[SessionFrame], reach: list[LocationPrior | None],
                          up_s: FloatArray | None, options: PoseOptions,
                          report: SessionReport) -> bool:
    """Whether a frame's own evidence places its camera where the tracker's pose does not.

    A frame whose detections the answer leaves all unmatched, but which localizes on its
    own (significantly, with the session's gravity when there is one, within its ``reach``
    of the location prior) farther from the answer's camera of that frame than
    :data:`TRACKER_SLACK_M` and :data:`TRACKER_SLACK_DEG` allow (plus the contract's drift
    per frame back from the last), has a tracker pose the image contradicts: the session's
    relative poses are not to be trusted. (A frame alone that agrees with the answer only
    lost its matches to the drift: on 200 venue walks with ``session_up``, two right
    answers were refused so.)
    """
    assert report.map_from_session is not None
    A = report.map_from_session
    last = len(frames) - 1
    for i, (f, m) in enumerate(zip(frames, report.matches, strict=True)):
        if f.problem.num_detections < 2 or (m >= 0).any():
            continue
        down = None if up_s is None else -(f.session_from_cam.R.T @ up_s)
        alone = estimate_pose(f.problem, options, gravity=down, location=reach[i])
        if not alone.success or alone.cam_from_world is None:
            continue
        aligned = A * f.session_from_cam  # the answer's map_from_cam of frame i
        found = alone.cam_from_world.inverse()
        back = last - i
        if np.linalg.norm(found.t - aligned.t) > TRACKER_SLACK_M + back * 3 * DRIFT_STEP_M \
                or rotation_angle_deg(found.R, aligned.R) > \
                TRACKER_SLACK_DEG + back * 3 * DRIFT_STEP_DEG:
            return True
    return False


def _richest(frames: list[SessionFrame], report: SessionReport
             ) -> tuple[list[SessionFrame], SessionReport]:
    """The :data:`CHECK_FRAMES` frames of most detections (the latest first), in order.

    Also ``report`` restricted to them (matches, IoUs, inliers and their mean IoU; its
    alignment and significance unchanged): what the mirror and label checks compare with.
    """
    if len(frames) <= CHECK_FRAMES:
        return frames, report
    order = sorted(range(len(frames)), key=lambda i: (-frames[i].problem.num_detections, -i))
    keep = sorted(order[:CHECK_FRAMES])
    matches = [report.matches[i] for i in keep]
    ious = [report.ious[i] for i in keep]
    inliers = _inliers(matches)
    total = float(sum(v[m >= 0].sum() for v, m in zip(ious, matches, strict=True)))
    return [frames[i] for i in keep], replace(report, matches=matches, ious=ious,
                                              num_inliers=inliers,
                                              mean_iou=total / max(inliers, 1))


def _labels_contradicted(frames: list[SessionFrame], up_s: FloatArray | None,
                         options: PoseOptions, report: SessionReport,
                         location: LocationPrior | None) -> bool:
    """Whether the detections fit other objects clearly better than their labels allow.

    As for one frame (``estimate._labels_contradicted``): the same alignment with every
    label ignored (any detection may be any object; at most :data:`MAX_BLIND_PAIRS` pairs
    over the session); another assignment scoring ``labels_margin`` more refutes the labels.
    """
    if sum(f.problem.num_detections for f in frames) * len(frames[0].problem.ellipsoids) \
            > MAX_BLIND_PAIRS:
        return False
    blind = [SessionFrame(replace(f.problem,
                                  detection_labels=np.zeros_like(f.problem.detection_labels),
                                  object_labels=np.zeros_like(f.problem.object_labels)),
                          f.session_from_cam) for f in frames]
    other = _align(_Frames.of(blind, location), up_s, replace(options, verify=False,
                                                    max_log10_nfa=math.inf), CHECK_SEARCH)
    if not other.success:
        return False
    same = all(np.array_equal(a[a >= 0], b[a >= 0])
               for a, b in zip(report.matches, other.matches, strict=True))
    return not same and other.num_inliers * other.mean_iou > \
        report.num_inliers * report.mean_iou * (1 + options.labels_margin)


def _mirror_fits_better(frames: list[SessionFrame], up_s: FloatArray | None,
                        options: PoseOptions, report: SessionReport,
                        location: LocationPrior | None) -> bool:
    """Whether every frame flipped left-right aligns clearly better: a mirrored session.

    As for one frame (:func:`~service.pose.estimate.mirrored_problem`): a flipped
    alignment scoring ``labels_margin`` more and less likely by chance refuses the answer.
    """
    flipped = _Frames.of([SessionFrame(mirrored_problem(f.problem), f.session_from_cam)
                          for f in frames], location)

    def fits_better(other: SessionReport) -> bool:
        return other.success and other.num_inliers * other.mean_iou > \
            report.num_inliers * report.mean_iou * (1 + options.labels_margin)

    # First without the significance test (the same alignment, its NFA not computed): the
    # test only matters for a flipped alignment that fits better, which genuine sessions
    # rarely have.
    quick = replace(options, verify=False, max_log10_nfa=math.inf)
    if not fits_better(_align(flipped, up_s, quick, MIRROR_SEARCH)):
        return False
    other = _align(flipped, up_s, replace(options, verify=False), MIRROR_SEARCH)
    return fits_better(other) and other.log10_nfa < report.log10_nfa


def _up_rotation(a: FloatArray, b: FloatArray) -> FloatArray:
    """A rotation (3, 3) taking the unit vector ``a`` to ``b`` (the shortest one)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.asarray(Rotation.from_rotvec(np.pi * basis_with_last(a)[0]).as_matrix())
    return np.asarray(Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix())


def _hypotheses(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
                search: _Search = MAIN_SEARCH) -> tuple[FloatArray, FloatArray, float]:
    """Alignments (H, 3, 3), (H, 3) and the number of tests they stand for (log10).

    With ``session_up``: the two-pair alignments (:func:`_two_pair_alignments`, each at
    the yaws ``search.jitter`` about its own), or where no two pairs of distinct objects
    give one, every pair over the yaw grid. Without: frames of two or more detections
    (``search.lifted`` of them at most) posed alone, ``search.poses`` of each frame's poses
    lifted to the session; and three pairs of any frames (:func:`_three_pair_alignments`)
    with ``search.triples`` or where no frame gives a pose. With ``search.triples``, a frame
    of two detections (P2E's) is posed only when its search tries every couple of their
    candidates (:func:`_couples`, at most ``max_p2e_samples``): in a venue, ~40 namesakes
    each give ~1600 couples, of which the frame's 12 tries rarely hold the right one (on
    300 venue walks, 198 right with them, 201 without, in half the time).
    """
    Rs: list[FloatArray] = []
    ts: list[FloatArray] = []
    if up_s is not None:
        R2, t2 = _two_pair_alignments(data, up_s, search.jitter)
        if len(R2):
            Rs, ts = [R2], [t2]
        else:
            for f, pairs in zip(data.frames, data.pairs, strict=True):
                if not len(pairs):
                    continue
                p = f.problem
                ell = p.ellipsoids[pairs[:, 1]]
                down_cam = -(f.session_from_cam.R.T @ up_s)
                R_cw, t_cw = gravity_one_ellipse(ell.center, ell.R, ell.axes,
                                                 p.pair_params(pairs).reshape(-1, 5), p.K,
                                                 down_cam, p.up)
                _lift(Rs, ts, R_cw, t_cw, f.session_from_cam)
        # Counted as the yaw grid's tests, which bound the two-pair ones (pairs² ≤ pairs ×
        # yaws for the few dozen pairs of a session).
        tests = log10_tests(sum(len(p) for p in data.pairs), 1) + math.log10(len(YAW_GRID))
    else:
        free = replace(options, verify=False, max_log10_nfa=math.inf)
        posed = [i for i, f in enumerate(data.frames) if f.problem.num_detections > 2 or (
            f.problem.num_detections == 2 and (
                not search.triples or _couples(data.pairs[i]) <= options.max_p2e_samples))]
        posed.sort(key=lambda i: (-data.frames[i].problem.num_detections, -i))
        for i in sorted(posed[:search.lifted]):
            f, reach = data.frames[i], data.reach[i]
            R_cw, t_cw = pose_candidates(f.problem, free, reach, search.poses)
            if len(R_cw):
                _lift(Rs, ts, R_cw, t_cw, f.session_from_cam)
        if search.triples or not Rs:
            R3, t3 = _three_pair_alignments(data)
            if len(R3):
                Rs, ts = [*Rs, R3], [*ts, t3]
        tests = log10_tests(sum(len(p) for p in data.pairs), 3)
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), 0.0
    return np.concatenate(Rs), np.concatenate(ts), tests


def _couples(pairs: IntArray) -> int:
    """Couples of candidate pairs (P, 2) of two distinct detections and distinct objects."""
    n = 0
    for d in np.unique(pairs[:, 0]):
        mine, others = pairs[pairs[:, 0] == d], pairs[pairs[:, 0] > d]
        n += int(np.sum(mine[:, 1][:, None] != others[:, 1][None, :]))
    return n


@dataclass(frozen=True)
class _Placed:
    """Every usable pair of a session's frames, its object's centre placed in the session.

    Each field is (Q,) or (Q, 3): the frame, the row into that frame's pairs, the
    detection, the map object, its centre in the map, its centre in the session frame as
    the pair places it, and its depth in the camera (m).
    """

    frame: IntArray
    row: IntArray
    detection: IntArray
    obj: IntArray
    centre_map: FloatArray
    centre_session: FloatArray
    depth: FloatArray

    @classmethod
    def of(cls, parts: list[tuple[np.ndarray, ...]]) -> _Placed:
        """The frames' parts, each a tuple of the seven fields for that frame, joined."""
        if not parts:
            no = np.zeros(0, np.int64)
            return cls(no, no, no, no, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        fr, r, d, o, cm, cs, z = (np.concatenate(c) for c in zip(*parts, strict=True))
        return cls(fr.astype(np.int64), r.astype(np.int64), d.astype(np.int64),
                   o.astype(np.int64), cm, cs, z)

    def limited(self, most: int) -> _Placed:
        """At most ``most`` of the pairs: those of the detections with fewest candidates.

        A detection whose label has few objects in reach tells more; the order is stable
        (frames, then rows), so that the same session keeps the same pairs.
        """
        if len(self.frame) <= most:
            return self
        key = self.frame * (int(self.detection.max()) + 1) + self.detection
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        keep = np.sort(np.argsort(counts[inverse], kind="stable")[:most])
        return _Placed(self.frame[keep], self.row[keep], self.detection[keep],
                       self.obj[keep], self.centre_map[keep], self.centre_session[keep],
                       self.depth[keep])

    def distinct(self) -> BoolArray:
        """(Q, Q) whether two pairs are of distinct objects and distinct detections."""
        same_detection = (self.frame[:, None] == self.frame[None, :]) & \
            (self.detection[:, None] == self.detection[None, :])
        return np.asarray((self.obj[:, None] != self.obj[None, :]) & ~same_detection)


def _session_centres(data: _Frames, up_s: FloatArray) -> _Placed:
    """Every pair's object centre in the session frame (:class:`_Placed`).

    Per pair: P1E at one yaw (the frame's gravity from ``up_s``) puts the ellipsoid's centre
    in the camera frame; a yaw about the map's up turns the camera about the vertical, so
    the centre's place in the camera frame, and in the session frame, hardly depends on it
    (only through the ellipsoid's outline, which the yaw turns).
    """
    parts: list[tuple[np.ndarray, ...]] = []
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        if not len(pairs):
            continue
        p, S = f.problem, f.session_from_cam
        ell = p.ellipsoids[pairs[:, 1]]
        A, U = gravity_alignment(-(S.R.T @ up_s), p.up)
        R_cw = A @ U  # the yaw 0 of R_cw(ψ) = A Rz(ψ) U
        E, ok = p1e_arrays(R_cw.T, ell.center, ell.R, ell.axes,
                           p.pair_params(pairs).reshape(-1, 5), p.K)
        in_cam = (ell.center - E) @ R_cw.T  # (N, 3) the centres in the camera frame
        keep = np.flatnonzero(ok & (in_cam[:, 2] > 0))
        parts.append((np.full(len(keep), i), keep, pairs[keep, 0],
                      data.objects[i][pairs[keep, 1]], ell.center[keep],
                      in_cam[keep] @ S.R.T + S.t, np.linalg.norm(in_cam[keep], axis=1)))
    return _Placed.of(parts)


def _sized_centres(data: _Frames) -> _Placed:
    """Every pair's object centre in the session frame at the distance its size gives.

    Without an orientation: on the ray through the pair's ellipse centre, at the distance
    ``f r / (sqrt(a b) cos^1.5 θ)`` (``r`` the ellipsoid's geometric-mean semi-axis, ``a, b``
    the ellipse's, ``θ`` the ray's angle off the optical axis). A sphere of angular radius
    ``α`` there images as an ellipse of semi-axes ``f α / cos θ`` across the ray and
    ``f α / cos² θ`` along it: without the ``cos^1.5 θ`` the objects off the image centre
    were placed 10-35 % too near (venue walks; the triples of their true pairs failed
    :data:`DEPTH_SLACK_SHARE`).
    """
    parts: list[tuple[np.ndarray, ...]] = []
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        if not len(pairs):
            continue
        p, S, scorer = f.problem, f.session_from_cam, data.scorers[i]
        params = scorer.det_params
        ray = scorer.pair_rays / np.linalg.norm(scorer.pair_rays, axis=1, keepdims=True)
        focal = math.sqrt(float(p.K[0, 0] * p.K[1, 1]))
        depth = focal * np.cbrt(np.prod(p.ellipsoids.axes[pairs[:, 1]], axis=1)) / \
            (np.sqrt(params[:, 2] * params[:, 3]) * ray[:, 2] ** 1.5)  # ray[:, 2]: cos θ
        parts.append((np.full(len(pairs), i), np.arange(len(pairs)), pairs[:, 0],
                      data.objects[i][pairs[:, 1]], p.ellipsoids.center[pairs[:, 1]],
                      S.t + (depth[:, None] * ray) @ S.R.T, depth))
    return _Placed.of(parts)


def _two_pair_alignments(data: _Frames, up_s: FloatArray, jitter: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
    """4-DoF alignments (H, 3, 3), (H, 3) from two pairs of distinct objects, any frames.

    Two ellipse–ellipsoid pairs, seen from two cameras whose relative pose the tracker
    gives (a generalized camera), fix the yaw in closed form: their objects' offset in the
    session frame (:func:`_session_centres`), turned so that ``up_s`` is the map's up, must
    turn about the map's up onto their offset in the map. Two pairs whose offsets disagree
    in height or horizontal length by more than :data:`OFFSET_SLACK_M` plus
    :data:`OFFSET_SLACK_SHARE` of their depths give none. Each of the two pairs then gives
    one alignment per yaw of ``jitter`` (radians) about the found one: P1E at that
    orientation places its frame's camera.
    """
    q = _session_centres(data, up_s).limited(MAX_PLACED)
    up_m = data.frames[0].problem.up / np.linalg.norm(data.frames[0].problem.up)
    turn = _up_rotation(up_s, up_m)  # the session's axes turned so that its up is the map's
    c_m, c_s = q.centre_map, q.centre_session @ turn.T  # (Q, 3) each, up along up_m
    z_m, z_s = c_m @ up_m, c_s @ up_m
    depth = q.depth
    # Heights first, as (Q, Q) scalars: most pairs of a venue's objects fail there.
    rise = z_m - z_s
    height_ok = np.abs(rise[:, None] - rise[None, :]) <= \
        OFFSET_SLACK_M + OFFSET_SLACK_SHARE * (depth[:, None] + depth[None, :])
    a, b = np.nonzero(height_ok & q.distinct())
    h_m = (c_m[a] - c_m[b]) - (z_m[a] - z_m[b])[:, None] * up_m  # horizontal offsets
    h_s = (c_s[a] - c_s[b]) - (z_s[a] - z_s[b])[:, None] * up_m
    n_m, n_s = np.linalg.norm(h_m, axis=1), np.linalg.norm(h_s, axis=1)
    slack = OFFSET_SLACK_M + OFFSET_SLACK_SHARE * (depth[a] + depth[b])
    share = np.abs(n_m - n_s) / slack
    ok = np.flatnonzero((share <= 1) & (n_m > 1e-3) & (n_s > 1e-3))
    if len(ok) > MAX_COUPLES:  # those whose horizontal offsets agree best
        ok = np.sort(ok[np.argsort(share[ok], kind="stable")[:MAX_COUPLES]])
    a, h_m, h_s = a[ok], h_m[ok], h_s[ok]
    yaw = np.arctan2(np.cross(h_s, h_m) @ up_m, np.sum(h_s * h_m, axis=1))
    yaw = (yaw[:, None] + jitter).ravel()
    a = np.repeat(a, len(jitter))
    R_ms = np.asarray(Rotation.from_rotvec(yaw[:, None] * up_m).as_matrix()).reshape(-1, 3, 3) \
        @ turn
    Rs, ts = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
    for i in np.unique(q.frame[a]):
        mine = np.flatnonzero(q.frame[a] == i)
        f = data.frames[i]
        S, pairs = f.session_from_cam, data.pairs[i][q.row[a[mine]]]
        ell = f.problem.ellipsoids[pairs[:, 1]]
        E, good = p1e_arrays(R_ms[mine] @ S.R, ell.center, ell.R, ell.axes,
                             f.problem.pair_params(pairs).reshape(-1, 5), f.problem.K)
        Rs.append(R_ms[mine][good])
        ts.append(E[good] - R_ms[mine][good] @ S.t)
    return np.concatenate(Rs), np.concatenate(ts)


def _three_pair_alignments(data: _Frames) -> tuple[FloatArray, FloatArray]:
    """6-DoF alignments (H, 3, 3), (H, 3) from three pairs of distinct objects, any frames.

    For sessions without ``session_up`` (where no frame poses alone, one detection each,
    the only hypotheses): each pair places its object in the session frame at the depth its
    size gives
    (:func:`_sized_centres`). Three pairs of distinct objects and detections whose placed
    offsets agree in length with their map offsets, within :data:`DEPTH_SLACK_SHARE` of
    their mean depth plus :data:`OFFSET_SLACK_M`, give an alignment
    (:func:`rigid_from_points`, the :data:`MAX_TRIPLES` that agree best:
    :func:`_agreeing_triples`). At that orientation each ellipsoid is seen along its ray:
    its outline's radius there (``sqrt(area / π)`` of its orthographic projection,
    ``(Σ (r_j r_k v_i)²)^¼`` for the ray ``v`` in its axes) replaces the geometric-mean
    semi-axis in its distance, and the objects so re-placed are aligned again. (P1E's
    exact placement at that orientation answered 399 of 500 venue walks right and 14 wrong,
    this 397 and 15, and it took 6 of the search's 14 ms.)
    """
    q = _sized_centres(data).limited(MAX_PLACED)
    c_m, c_s = q.centre_map, q.centre_session
    tri = _agreeing_triples(q)
    if not len(tri):  # (T, 3) rows into the placed pairs
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    R = rigid_from_points(c_s[tri], c_m[tri])[0]
    origin = data.session_arrays[1][q.frame]  # (Q, 3) each pair's camera centre
    ray = (c_s - origin) / q.depth[:, None]  # (Q, 3) unit rays, session frame
    ells = [data.frames[i].problem.ellipsoids[data.pairs[i][q.row[q.frame == i], 1]]
            for i in np.unique(q.frame)]  # in q's order: q is sorted by frame
    axes = np.concatenate([e.axes for e in ells])  # (Q, 3)
    turn = np.concatenate([e.R for e in ells])  # (Q, 3, 3)
    seen = np.einsum("tkji,tkj->tki", turn[tri],
                     np.einsum("tij,tkj->tki", R, ray[tri]))  # rays in the ellipsoids' axes
    a = axes[tri]  # (T, 3, 3)
    outline = np.sqrt(np.sqrt((a[..., 1] * a[..., 2] * seen[..., 0]) ** 2 +
                              (a[..., 0] * a[..., 2] * seen[..., 1]) ** 2 +
                              (a[..., 0] * a[..., 1] * seen[..., 2]) ** 2))
    distance = q.depth[tri] * outline / np.cbrt(np.prod(a, axis=-1))
    return rigid_from_points(origin[tri] + distance[..., None] * ray[tri], c_m[tri])


def _agreeing_triples(q: _Placed) -> IntArray:
    """(T, 3) rows into ``q``: triples of pairs whose offsets agree (the best, when many).

    Each of a triple's three offsets agrees in length, in the session and in the map, within
    :data:`DEPTH_SLACK_SHARE` of its pairs' mean depth plus :data:`OFFSET_SLACK_M`; its
    share of that slack, squared and summed over the three, ranks it, and the
    :data:`MAX_TRIPLES` lowest are kept (of :data:`MAX_ENUMERATED_TRIPLES` enumerated at
    most, :data:`TRIPLE_CHUNK` couples at a time). The enumeration runs in the pairs' order
    (frames first): stopped at its first :data:`MAX_TRIPLES`, it held no true triple in 15
    of the 86 venue walks that have more (seeds 2-3, up to 23,000), and ranked, every one
    of them held some. On 500 venue walks without ``session_up`` (seeds 0-4) 411 were
    answered right, against 397 with the first 2000 in the pairs' order.
    """
    c_m, c_s = q.centre_map, q.centre_session
    gap_m = np.linalg.norm(c_m[:, None] - c_m[None], axis=2)
    gap_s = np.linalg.norm(c_s[:, None] - c_s[None], axis=2)
    slack = OFFSET_SLACK_M + DEPTH_SLACK_SHARE * (q.depth[:, None] + q.depth[None]) / 2
    share = (gap_m - gap_s) ** 2 / slack ** 2
    ok = (share <= 1) & q.distinct() & (gap_m > 1e-3)  # symmetric
    a, b = np.nonzero(np.triu(ok, 1))  # agreeing couples, then each's agreeing thirds c > b
    parts, count = [np.zeros((0, 3), np.int64)], 0
    for start in range(0, len(a), TRIPLE_CHUNK):
        ab = slice(start, start + TRIPLE_CHUNK)
        row, c = np.nonzero(ok[a[ab]] & ok[b[ab]] & (np.arange(len(ok)) > b[ab, None]))
        parts.append(np.stack([a[ab][row], b[ab][row], c], 1))
        count += len(c)
        if count >= MAX_ENUMERATED_TRIPLES:
            break
    tri = np.concatenate(parts)[:MAX_ENUMERATED_TRIPLES]
    if len(tri) <= MAX_TRIPLES:
        return tri
    score = share[tri[:, 0], tri[:, 1]] + share[tri[:, 0], tri[:, 2]] + \
        share[tri[:, 1], tri[:, 2]]
    return tri[np.argsort(score, kind="stable")[:MAX_TRIPLES]]


def _lift(Rs: list[FloatArray], ts: list[FloatArray], R_cw: FloatArray, t_cw: FloatArray,
          S: Rigid3) -> None:
    """Append ``map_from_session = inverse(cam_from_map) ∘ inverse(session_from_cam)``."""
    R_wc = np.swapaxes(R_cw, -1, -2)
    c = -np.einsum("hij,hj->hi", R_wc, t_cw)  # camera centres in the map
    R = R_wc @ S.R.T
    Rs.append(R)
    ts.append(c - np.einsum("hij,j->hi", R, S.t))


def _prescore(data: _Frames, R: FloatArray, t: FloatArray) -> FloatArray:
    """(H,): detections whose centre lies within half its minor axis of a candidate's."""
    total = np.zeros(len(R))
    R, t = np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(t, dtype=float)
    for f, pairs in zip(data.frames, data.pairs, strict=True):
        if not len(pairs):
            continue
        S = f.session_from_cam
        objects, column = np.unique(pairs[:, 1], return_inverse=True)
        total += centre_prescore(R, t, np.ascontiguousarray(S.R, dtype=float),
                                 np.ascontiguousarray(S.t, dtype=float), f.problem.K,
                                 np.ascontiguousarray(f.problem.ellipsoids.center[objects]),
                                 column.astype(np.int64), np.ascontiguousarray(pairs[:, 0]),
                                 np.ascontiguousarray(f.problem.pair_params(pairs)
                                                      .reshape(-1, 5)),
                                 f.problem.num_detections)
    return total


def _exact(data: _Frames, R: FloatArray, t: FloatArray, threshold: float
           ) -> tuple[FloatArray, list[IntArray], list[FloatArray]]:
    """Summed exact scores (H,) and per frame the matches and IoUs (H, D_i).

    Every frame in one compiled call (:func:`~service.pose.scoring.session_exact`).
    """
    st = data.stacked
    S_R, S_t, K = data.session_arrays
    total, matches, ious = session_exact(
        np.ascontiguousarray(R, dtype=float).reshape(-1, 3, 3),
        np.ascontiguousarray(t, dtype=float).reshape(-1, 3), S_R, S_t, K, st.det_base,
        st.obj_base, st.pair_base, st.pairs, st.pair_params, st.pair_box, st.centers,
        st.duals, st.frames, float(threshold))
    cuts = list(zip(st.det_base[:-1], st.det_base[1:], strict=True))
    return total, [matches[:, a:b] for a, b in cuts], [ious[:, a:b] for a, b in cuts]


def _params_to_alignment(x: FloatArray, R0: FloatArray, t0: FloatArray,
                         axis: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """Alignments (P, 3, 3), (P, 3) from parameters (P, n), applied to (R0, t0).

    The parameters are a yaw about ``axis`` (n = 4) or a rotation vector (n = 6), then a
    shift (m).
    """
    x = np.atleast_2d(x)
    if axis is not None:
        return _rotations(x[:, :1] * axis) @ R0, t0 + x[:, 1:4]
    return _rotations(x[:, :3]) @ R0, t0 + x[:, 3:6]


#: Forward-difference step of the joint refinement's Jacobian (rad, m).
JACOBIAN_STEP = 1e-6


@dataclass(frozen=True)
class _Rows:
    """The inlier ellipses of a refinement, as the compiled residual kernel takes them.

    Row ``k`` is one inlier of frame ``frame[k]``: its matched ellipsoid (``centers`` (n, 3),
    ``duals`` (n, 4, 4), ``frames`` (n, 3, 3)) and the detection's boundary points
    (``points`` (n, T, 2)); ``S_R``/``S_t`` (F, 3, 3)/(F, 3) are the frames'
    ``session_from_cam`` and ``K`` (F, 3, 3) their intrinsics.
    """

    frame: IntArray
    centers: FloatArray
    duals: FloatArray
    frames: FloatArray
    points: FloatArray
    S_R: FloatArray
    S_t: FloatArray
    K: FloatArray

    @classmethod
    def of(cls, data: _Frames, matches: list[IntArray]) -> _Rows | None:
        """The rows of every frame's inliers (``matches`` >= 0); None when there are none."""
        st = data.stacked
        m = np.concatenate(matches)
        inl = np.flatnonzero(m >= 0)
        if not len(inl):
            return None
        frame, obj = st.det_frame[inl], m[inl]
        rows = st.pair_of[st.lookup_base[frame] + st.det_index[inl] * st.num_objects(frame) +
                          obj]
        if (rows < 0).any():
            raise ValueError("matches: a pair that is not a candidate")
        at = st.obj_base[frame] + obj
        return cls(frame, st.centers[at], st.duals[at], st.frames[at], st.points[rows],
                   *data.session_arrays)

    def residuals(self, R: FloatArray, t: FloatArray, weight: FloatArray,
                  S_R: FloatArray | None = None, S_t: FloatArray | None = None) -> FloatArray:
        """Residuals (H, n·T) under alignments (H, 3, 3), (H, 3) (:func:`session_residuals`).

        ``S_R``/``S_t``: the frames' session poses, when not the given ones.
        """
        return np.asarray(session_residuals(
            np.ascontiguousarray(R), np.ascontiguousarray(t), self.frame,
            self.S_R if S_R is None else S_R, self.S_t if S_t is None else S_t, self.K,
            self.centers, self.duals, self.frames, self.points, weight))


def _refine(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
            axis: FloatArray | None) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Joint refinement on the inliers of every frame; also the parameters' covariance.

    Levenberg–Marquardt on the residuals of :func:`~service.pose.scoring.session_residuals`,
    the whole loop compiled (:func:`~service.pose.refine.session_levenberg_marquardt`;
    :data:`LM_ITERATIONS`, :data:`LM_FTOL`, :data:`LM_XTOL`, :data:`JACOBIAN_STEP`), each
    iteration's forward differences in one residual call.
    """
    rows = _Rows.of(data, matches)
    if rows is None:
        return R0, t0, None
    weight = np.sqrt(np.exp(-(len(data.frames) - 1 - rows.frame) / RECENCY))
    n = 4 if axis is not None else 6
    x, r, jac = session_levenberg_marquardt(
        n, np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(t0, dtype=float),
        np.zeros(3) if axis is None else np.ascontiguousarray(axis, dtype=float), rows.frame,
        rows.S_R, rows.S_t, rows.K, rows.centers, rows.duals, rows.frames, rows.points,
        weight, LM_ITERATIONS, LM_FTOL, LM_XTOL, JACOBIAN_STEP)
    R, t = (v[0] for v in _params_to_alignment(x, R0, t0, axis))
    return R, t, _covariance(jac, r, len(rows.frame))


#: The joint refinement stops after this many Levenberg-Marquardt iterations, or once a step
#: lowers the cost by less than :data:`LM_FTOL` (relative) or moves no parameter by more
#: than :data:`LM_XTOL` (rad, m).
LM_ITERATIONS, LM_FTOL, LM_XTOL = 100, 1e-8, 1e-8


@dataclass(frozen=True, eq=False)
class _Drift:
    """An alignment refined with the tracker's drift (:func:`_refine_with_drift`).

    Attributes:
        R: (3, 3) and ``t`` (3,): the alignment.
        cov: (n, n) its parameters' covariance (:func:`_params_to_alignment`); None when
            singular.
        corrections: (F, 6) every frame's (:meth:`_Frames.drifted`).
        turn_var: the variance of the last frame's fitted tilt (rad², summed over its axes;
            0 without ``session_up``, where the last frame is the reference).
    """

    R: FloatArray
    t: FloatArray
    cov: FloatArray | None
    corrections: FloatArray
    turn_var: float = 0.0


def _refine_with_drift(data: _Frames, R0: FloatArray, t0: FloatArray,
                       matches: list[IntArray], axis: FloatArray | None) -> _Drift:
    """The alignment refined with the tracker's drift, its covariance, the corrections.

    Each earlier frame's session pose is corrected too, under a random-walk prior. The last
    frame's session pose is the reference (its camera is the answer's): frame ``i`` < F-1
    gets a rotation ``ρ_i`` (about the session's axes, about its camera's centre) and a
    shift ``c_i`` (m) of its ``session_from_cam``, and with ``session_up`` the last frame a
    tilt (:func:`_drift_parameters`, which also states the prior). The corrections returned
    are every frame's ``(ρ_i, c_i)`` (:meth:`_Frames.drifted` applies them); the last
    frame's is its tilt alone (zero without ``session_up``), which the answer's last camera
    takes.
    Each step between consecutive frames costs as an odometry error of
    :data:`DRIFT_STEP_DEG` / :data:`DRIFT_STEP_M` per axis, against the ellipses' residuals
    at the spread of the rigid fit's (correlated in blocks, :data:`RESIDUAL_CORRELATION`),
    then :data:`SIGMA_ROUNDS` - 1 times at the spread of the fit with drift (the rigid fit's
    is inflated by the drift, which would weigh the ellipses too little). Without drift the
    frames disagree by up to the drift of the window, which tilts a rigid alignment's yaw by
    degrees where the objects lie in few directions.

    The rounds, steps and linearizations are one compiled call
    (:func:`~service.pose.refine.session_drift_fit`). The Jacobian by forward differences,
    at the start of each round (where the last one ended): a correction changes only its
    frame's residuals, so one residual call perturbs the same component of every frame's
    correction at once (6 calls for all of them, the last frame's included). (Linearized
    once, at the rigid optimum, the fit stopped short of the optimum: on a venue walk,
    started there it answered 5.7 cm off, started at the truth 1.2 cm, with the same
    matches; relinearized, both 1.8 cm.) The covariance: the inverse of JᵀJ, prior rows
    included, times the residuals' variance, the alignment's block (a Gaussian
    posterior's), at the last round's linearization.
    """
    rows = _Rows.of(data, matches)
    F = len(data.frames)
    if rows is None or F < 2:
        return _Drift(*_refine(data, R0, t0, matches, axis), np.zeros((F, 6)))
    na = 4 if axis is not None else 6
    basis, unit_prior = _drift_parameters(rows.S_t, None if axis is None else R0.T @ axis)
    x, JtJ, sigma = session_drift_fit(
        na, np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(t0, dtype=float),
        np.zeros(3) if axis is None else np.ascontiguousarray(axis, dtype=float), rows.frame,
        rows.S_R, rows.S_t, rows.K, rows.centers, rows.duals, rows.frames, rows.points,
        basis, unit_prior, SIGMA_ROUNDS, DRIFT_ITERATIONS, DRIFT_TOLERANCE, JACOBIAN_STEP,
        RESIDUAL_CORRELATION, SINGULAR_CONDITION)
    R, t = (v[0] for v in _params_to_alignment(x[:na], R0, t0, axis))
    corrections = (basis @ x[na:]).reshape(F, 6)
    if _singular(JtJ):
        return _Drift(R, t, None, corrections)
    cov = np.linalg.inv(JtJ) * sigma**2
    last = basis[6 * (F - 1):6 * (F - 1) + 3]  # (3, nc): the last frame's turn
    return _Drift(R, t, np.asarray(cov[:na, :na]), corrections,
                  float(np.trace(last @ cov[na:, na:] @ last.T)))


def _point_sigma(cost: float, m: int, used: float) -> float:
    """The boundary points' residual spread (px) behind a fit's covariance.

    ``cost`` is the sum of m squared point residuals, spread over the independent components
    that ``used`` parameters leave, :data:`RESIDUAL_CORRELATION` points each
    (:func:`~service.pose.refine.point_sigma`).
    """
    return float(point_sigma(float(cost), int(m), float(used), RESIDUAL_CORRELATION))


#: The random walk's step per axis (rad, m) of :func:`_drift_parameters`.
_DRIFT_STEPS = np.r_[[math.radians(DRIFT_STEP_DEG)] * 3, [DRIFT_STEP_M] * 3]


def _drift_parameters(centres: FloatArray, up_s: FloatArray | None
                      ) -> tuple[FloatArray, FloatArray]:
    """The drift corrections' free parameters and their random-walk prior, per unit spread.

    Frame ``i``'s correction ``(ρ_i, c_i)`` (6,: a rotation about the session's axes, rad,
    then a shift, m) is ``basis @ p`` (``basis`` (6F, n)). Every earlier frame's six
    components are free; the last frame's yaw and shift are the alignment's own (its
    session pose is the reference), and so is its tilt without ``session_up``. With
    ``session_up`` (the session's up, (3,)) the last frame's tilt, about the session's two
    horizontal axes, is free too: the alignment keeps the session's up, which the tracker's
    drift tilts each camera away from.

    The prior's rows (per unit of the ellipses' spread), ``(k, n)``: each step between
    consecutive frames, ``(x_i - x_{i+1}) / step`` for :data:`DRIFT_STEP_DEG` and
    :data:`DRIFT_STEP_M`, and with ``session_up`` the first frame's tilt over one step (the
    session frame's up is the tracker's gravity, which the walk starts from).
    """
    F = len(centres)
    steps = _DRIFT_STEPS
    basis = np.eye(6 * F, 6 * (F - 1))
    rows = np.zeros((6 * (F - 1), 6 * F))  # frame-major: x_i - x_{i+1}, component-wise
    k = np.arange(6 * (F - 1))
    rows[k, k], rows[k, k + 6] = 1.0, -1.0
    # odometry: a turn of frame i+1 moves frame i by ρ × (p_i - p_{i+1})
    d = centres[:-1] - centres[1:]  # (F-1, 3)
    skews = np.zeros((F - 1, 3, 3))
    skews[:, 0, 1], skews[:, 0, 2], skews[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    skews[:, 1, 0], skews[:, 2, 0], skews[:, 2, 1] = d[:, 2], -d[:, 1], d[:, 0]
    i = np.arange(F - 1)[:, None, None]
    rows[6 * i + 3 + np.arange(3)[:, None], 6 * (i + 1) + np.arange(3)] = skews
    rows = rows / np.tile(steps, F - 1)[:, None]
    if up_s is not None:
        tilt = basis_with_last(up_s)[:2].T  # (3, 2): the session's horizontal axes
        last = np.zeros((6 * F, 2))
        last[6 * (F - 1):6 * (F - 1) + 3] = tilt
        basis = np.hstack([basis, last])
        first = np.zeros((2, 6 * F))
        first[:, :3] = tilt.T / steps[0]
        rows = np.vstack([rows, first])
    return basis, rows @ basis


def _rotations(v: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (Rodrigues' formula, compiled)."""
    return np.asarray(rotation_matrices(np.ascontiguousarray(v, dtype=float)))


#: A normal matrix whose condition number reaches this is singular: it has parameters that
#: the evidence does not fix.
SINGULAR_CONDITION = 1e12


def _singular(JtJ: FloatArray) -> bool:
    """Whether a normal matrix (n, n) has parameters the evidence does not fix.

    Its condition number reaches :data:`SINGULAR_CONDITION`
    (:func:`~service.pose.refine.singular`).
    """
    return bool(singular(np.ascontiguousarray(JtJ, dtype=float), SINGULAR_CONDITION))


def _covariance(jac: FloatArray, r: FloatArray, ellipses: int) -> FloatArray | None:
    """(n, n) covariance of the refined parameters from the Jacobian (m, n) and residuals (m,).

    The residuals come in blocks of :data:`BOUNDARY_POINTS` per inlier ellipse, correlated
    within a block (one ellipse's error moves all its points). With at least
    :data:`CLUSTER_MIN` × n ellipses: the cluster-robust (sandwich) estimate over those
    blocks, ``B (Σ_k J_kᵀ r_k r_kᵀ J_k) B`` with ``B = (JᵀJ)⁻¹`` and the small-sample factor
    ``G/(G-1) · (m-1)/(m-n)``; with fewer (the estimate then lacks ranks): the residuals'
    spread over the ellipses' independent components (:func:`_point_sigma`). None when
    singular. (The tracker's drift is in neither: the answer's spread is
    :func:`_refine_with_drift`'s.)
    """
    m, n = jac.shape
    if m <= n:
        return None
    JtJ = jac.T @ jac
    if _singular(JtJ):
        return None
    bread = np.linalg.inv(JtJ)
    if ellipses < CLUSTER_MIN * n:
        return np.asarray(bread * _point_sigma(float(r @ r), m, n) ** 2)
    blocks = (jac * r[:, None]).reshape(ellipses, BOUNDARY_POINTS, n).sum(axis=1)  # (G, n)
    factor = ellipses / (ellipses - 1) * (m - 1) / (m - n)
    return np.asarray(bread @ (blocks.T @ blocks) @ bread * factor)


def session_log10_nfa(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray],
                      ious: list[FloatArray], sample_size: int, tests: float) -> float:
    """log10 NFA of an alignment: the single-frame test over every frame's detections."""
    inl = np.concatenate([m >= 0 for m in matches])
    k = int(inl.sum())
    u = float(np.concatenate(ious)[inl].min()) if k else 1.0
    p_all, q_all = [], []
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        D = f.problem.num_detections
        if not len(pairs):
            p_all.append(np.zeros(D))
            q_all.append(np.zeros(D))
            continue
        R_cm, t_cm = data.cameras(R[None], t[None], i)
        projected = data.scorers[i].project(R_cm, t_cm)[0]
        size = f.problem.image_size or (2 * f.problem.K[0, 2], 2 * f.problem.K[1, 2])
        p, q = chance_probabilities(pairs, projected, D, size, u, scale_fitted=True)
        p_all.append(p)
        q_all.append(q)
    p, q = np.concatenate(p_all), np.concatenate(q_all)
    s = min(sample_size, k)
    order = np.argsort(-np.where(inl, q, -1.0))[:s]
    sample = np.zeros(len(q), bool)
    sample[order] = True
    log_sample = float(np.sum(np.log10(np.maximum(q[sample], 1e-300))))
    return tests + log_sample + log10_tail(p[~sample], k - s)


def _plausible(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray]) -> bool:
    """Every frame's camera is plausible for its inliers (:func:`implausible`)."""
    for i, f in enumerate(data.frames):
        R_cm, t_cm = data.cameras(R[None], t[None], i)
        objects = np.unique(matches[i][matches[i] >= 0])
        p = f.problem
        if implausible(R_cm[0], t_cm[0], p.ellipsoids.center, data.scorers[i].frames,
                       objects, p.up, p.floor, p.ceiling) is not None:
            return False
    return True


def _align(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
           search: _Search = MAIN_SEARCH) -> SessionReport:
    """The checks' searches: :func:`_aligned` with a rigid fit, its answer."""
    return _aligned(data, up_s, options, search, drift=False)[0]


def _aligned(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
             search: _Search = MAIN_SEARCH, drift: bool = True
             ) -> tuple[SessionReport, SessionReport]:
    """The answer, and the same answer with the rigid fit's evidence.

    Hypotheses (``search``: :func:`_hypotheses`), scoring, then the best plausible ones
    refined and tested in turn (:func:`_tested`), skipping those within
    :data:`DISTINCT_M` and :data:`DISTINCT_DEG` of where an earlier one started or
    landed, until one passes or ``search.tries`` have failed (then the first one's
    failure is the answer's). The tests count every hypothesis the search could try
    (:func:`session_log10_nfa`'s ``tests``), so trying several does not make a session
    easier to fool.
    ``drift``: the answer, once significant and plausible, refined again with the
    tracker's drift (:func:`_drift_fit`), and its rivals too (:func:`_rival`); its matches,
    IoUs and inliers are then that fit's. A distinct rival that explains more than it
    (:func:`_explains_more`) is tested in turn and, if it passes and has no rival of its
    own, is the answer; else the session is ambiguous (:func:`_answered`, which also tests
    again an answer whose drift fit left its rigid fit's basin). (The first hypothesis to
    pass is the most plausible, not always the best fit: on 500 venue walks, seeds 0-4,
    415 -> 418 right without ``session_up`` and 455 -> 460 with it, no more wrong; no
    hostile session of seeds 0-1 answered.) The second report keeps the rigid fit's (the
    tracker's poses as given), which the checks compare with their own rigid fits; both
    have the rigid fit's significance.
    """
    failed = _align_failure
    R, t, tests = _hypotheses(data, up_s, options, search)
    if not len(R):
        return failed(FailureReason.NO_CONSISTENT_POSE)
    H = len(R)
    top = np.argsort(-_prescore(data, R, t), kind="stable")[:EXACT]
    score, matches, _ = _exact(data, R[top], t[top], options.min_inlier_iou)
    axis = data.frames[0].problem.up if up_s is not None else None
    sample = 1 if up_s is not None else 3
    outcomes: list[_Tested] = []
    for h in _by_plausibility(data, R[top], t[top], score, matches):
        if any(_near(data, R[top][h], t[top][h], o.start, DISTINCT_M, DISTINCT_DEG) or
               (o.fit is not None and _near(data, R[top][h], t[top][h], o.fit[:2],
                                            DISTINCT_M, DISTINCT_DEG)) for o in outcomes):
            continue  # where a fit already started or landed
        outcomes.append(_tested(data, R[top][h], t[top][h], [m[h] for m in matches], axis,
                                options, sample, tests))
        if outcomes[-1].failure is None or len(outcomes) >= search.tries:
            break
    out = outcomes[-1]
    if out.failure is not None or out.fit is None:
        return failed(outcomes[0].failure or FailureReason.NO_CONSISTENT_POSE, H,
                      outcomes[0].log10_nfa)
    answered = _answered(data, R[top], t[top], score, matches, out, axis, options, sample,
                         tests, drift)
    if answered is None:
        return failed(FailureReason.AMBIGUOUS, H, out.log10_nfa)
    out, settled = answered
    assert out.fit is not None
    m1, i1 = out.fit[2:4]
    k, nfa = out.inliers, out.log10_nfa
    fit, answer, ma, ia = settled.fit, settled.frames, settled.matches, settled.ious
    pos_std, rot_std = _spread(answer, fit, axis)
    R_cm, t_cm = (v[0] for v in answer.cameras(fit.R[None], fit.t[None],
                                               len(data.frames) - 1))
    report = SessionReport(True, Rigid3.trusted(fit.R, fit.t), None,
                           "session_up" if up_s is not None else "frame_lifted",
                           data.in_map(ma), ia, *_evidence(ma, ia), nfa, H,
                           Rigid3.trusted(R_cm, t_cm), pos_std, rot_std)
    return report, replace(report, matches=data.in_map(m1), ious=i1,
                           num_inliers=k, mean_iou=_evidence(m1, i1)[1])


def _answered(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
              matches: list[IntArray], out: _Tested, axis: FloatArray | None,
              options: PoseOptions, sample: int, tests: float, drift: bool
              ) -> tuple[_Tested, _Settled] | None:
    """The passing hypothesis ``out`` settled (:func:`_settled`), or what replaces it.

    ``R, t, score, matches``: the scored hypotheses and their matches. A distinct rival
    that explains more than the answer (:attr:`_Settled.stronger`) is tested in turn and is
    the answer if it passes; else the session is ambiguous (None). An answer whose drift
    fit left its rigid fit's basin (beyond :data:`DISTINCT_M`, :data:`DISTINCT_DEG`) is
    tested again from where it landed, and that is the answer if it passes and has no
    rival: its significance and its spread are then those of its own matches (a venue
    walk's rigid fit 41 cm off on 3 inliers drift-fitted to 1 cm on 6 with a spread of
    8.8 cm, and 1.7 cm so tested again; on the five seeds of venue walks 418 -> 420
    right and 15 -> 13 wrong without ``session_up``, 460 -> 462 and 8 -> 8 with it).
    """
    def settle(R0: FloatArray, t0: FloatArray, m0: list[IntArray]
               ) -> tuple[_Tested, _Settled | None] | None:
        """Tested from that start and, if it passes, settled; None: it fails the test."""
        again = _tested(data, R0, t0, m0, axis, options, sample, tests)
        if again.failure is not None or again.fit is None:
            return None
        return again, _settled(data, R, t, score, again, axis, options, drift)

    settled = _settled(data, R, t, score, out, axis, options, drift)
    if settled is not None and settled.stronger is not None:
        h = settled.stronger
        swapped = settle(R[h], t[h], [m[h] for m in matches])
        if swapped is not None:
            out, settled = swapped
    if settled is None or settled.stronger is not None:
        return None
    assert out.fit is not None
    if drift and not _near(data, settled.fit.R, settled.fit.t, out.fit[:2], DISTINCT_M,
                           DISTINCT_DEG):
        moved = settle(settled.fit.R, settled.fit.t, settled.matches)
        if moved is not None and moved[1] is not None and moved[1].stronger is None:
            return moved[0], moved[1]
    return out, settled


@dataclass(frozen=True, eq=False)
class _Settled:
    """A tested hypothesis's answer (:func:`_settled`).

    Attributes:
        fit: its fit (with the tracker's drift, where asked).
        frames: the frames that fit holds (drift-corrected).
        matches, ious: per frame, its matches and IoUs.
        stronger: a distinct hypothesis (a row of the scored ones) whose fit explains
            more than this one (:func:`_explains_more`); None if none.
    """

    fit: _Drift
    frames: _Frames
    matches: list[IntArray]
    ious: list[FloatArray]
    stronger: int | None = None


def _settled(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray, out: _Tested,
             axis: FloatArray | None, options: PoseOptions, drift: bool) -> _Settled | None:
    """A passing hypothesis's answer: refined with the drift, then checked for rivals.

    ``R, t, score``: the scored hypotheses (H, 3, 3), (H, 3), (H,). None: ambiguous (a
    distinct rival misfits about as little, :func:`_rival`).
    """
    assert out.fit is not None
    R1, t1, m1, i1, cov = out.fit
    fit, answer, ma, ia = _Drift(R1, t1, cov, np.zeros((len(data.frames), 6))), data, m1, i1
    if drift:
        fit, answer, ma, ia = _drift_fit(data, R1, t1, m1, axis, options)
    if not options.verify:
        return _Settled(fit, answer, ma, ia)
    rigid = (R1, t1)
    rivals = _rival(data, R, t, score, [(fit.R, fit.t), rigid], ma, ia, axis, options, drift)
    if rivals.better is not None:  # the same alignment, explaining more: the answer
        fit, answer, ma, ia = rivals.better
        rivals = _rival(data, R, t, score, [(fit.R, fit.t), rigid], ma, ia, axis, options,
                        drift)
    if rivals.stronger is not None:
        return _Settled(fit, answer, ma, ia, rivals.stronger)
    return None if rivals.ambiguous else _Settled(fit, answer, ma, ia)


def _by_plausibility(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
                     matches: list[IntArray]) -> Iterator[int]:
    """The hypotheses whose cameras are plausible (:func:`_plausible`) by score, then the rest.

    ``R`` (H, 3, 3), ``t`` (H, 3), ``score`` (H,), ``matches`` per frame (H, D_i). A frame's
    poses that it cannot tell apart (the lifted ones) include poses behind or inside its
    objects, which can score more than the right one on the other frames' few ellipses.
    Lazily: each is tested for plausibility only when the caller asks past the one before.
    """
    implausible = []
    for h in np.argsort(-score, kind="stable"):
        if _plausible(data, R[h], t[h], [m[h] for m in matches]):
            yield int(h)
        else:
            implausible.append(int(h))
    yield from implausible


def _near(data: _Frames, R: FloatArray, t: FloatArray, other: tuple[FloatArray, FloatArray],
          metres: float, degrees: float) -> bool:
    """Whether two alignments put the last camera within ``metres`` and ``degrees``."""
    last = data.frames[-1].session_from_cam
    R2, t2 = other
    return bool(np.linalg.norm(R @ last.t + t - (R2 @ last.t + t2)) < metres and
                rotation_angle_deg(R, R2) < degrees)


_Fitted = tuple[FloatArray, FloatArray, list[IntArray], list[FloatArray], FloatArray | None]


@dataclass(frozen=True)
class _Tested:
    """A hypothesis fitted and tested (:func:`_tested`).

    Attributes:
        start: the hypothesis (R (3, 3), t (3,)).
        fit: :func:`_fit`'s (R, t, matches, IoUs, covariance); None: no inliers.
        inliers: the fit's inliers over all frames.
        log10_nfa: its significance (NaN when untested).
        failure: why it is refused; None: it passed.
    """

    start: tuple[FloatArray, FloatArray]
    fit: _Fitted | None
    inliers: int
    log10_nfa: float
    failure: FailureReason | None


def _tested(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
            axis: FloatArray | None, options: PoseOptions, sample: int, tests: float
            ) -> _Tested:
    """A hypothesis refined (:func:`_fit`) and tested: enough inliers, significant, plausible.

    A fit that keeps too few inliers for the test (``sample`` + 1) is fitted again from
    every detection the hypothesis overlaps by :data:`GROW_IOU`; one that still keeps too
    few, or that fails the test, from every detection the fit overlaps so; either is kept
    when it has more inliers. A hypothesis of three pairs at their sizes' depths can be a
    decimetre off, its small ellipses short of ``min_inlier_iou`` until refined (on 300
    venue walks without ``session_up``, 198 -> 205 right, no more wrong), and a fit on the
    few it matched leaves the frames far from them unmatched; a fit of the three a
    hypothesis matched can be centimetres from the truth where the hypothesis was 13 cm
    off (growing it too: 411 -> 415 right of 500 walks, 15 -> 15 wrong). Untested (an
    infinite ``max_log10_nfa``, the checks' quick searches): NaN.
    """
    testing = math.isfinite(options.max_log10_nfa)

    def significance(f: _Fitted) -> tuple[int, float]:
        k = _inliers(f[2])
        if not testing:
            return k, math.nan
        return k, session_log10_nfa(data, f[0], f[1], f[2], f[3], sample, tests) \
            if k > sample else math.inf

    fitted = _fit(data, R0, t0, matches, axis, options)
    if fitted is None:
        return _Tested((R0, t0), None, 0, math.nan, FailureReason.NO_CONSISTENT_POSE)
    k, nfa = significance(fitted)

    def grown(R: FloatArray, t: FloatArray) -> None:
        """Fitted again from every detection ``(R, t)`` overlaps loosely, if that has more."""
        nonlocal fitted, k, nfa
        _, loose, _ = _exact(data, R[None], t[None], GROW_IOU)
        again = _fit(data, R, t, [m[0] for m in loose], axis, options)
        if again is not None and _inliers(again[2]) > k:
            fitted, (k, nfa) = again, significance(again)

    if k <= sample:  # from what the hypothesis overlaps, then (below) what its fit does
        grown(R0, t0)
    if k <= sample or nfa > options.max_log10_nfa:
        grown(*fitted[:2])
    failure = None
    if k <= sample:
        failure, nfa = FailureReason.INSUFFICIENT_EVIDENCE, math.nan
    elif nfa > options.max_log10_nfa:
        failure = FailureReason.INSUFFICIENT_EVIDENCE
    elif not _plausible(data, fitted[0], fitted[1], fitted[2]):
        failure = FailureReason.IMPLAUSIBLE_POSE
    return _Tested((R0, t0), fitted, k, nfa, failure)


def _align_failure(reason: FailureReason, tried: int = 0, log10_nfa: float = math.nan
                   ) -> tuple[SessionReport, SessionReport]:
    """A failure of :func:`_aligned`, twice."""
    report = SessionReport.failure(reason, tried, log10_nfa)
    return report, report


def _evidence(matches: list[IntArray], ious: list[FloatArray]) -> tuple[int, float]:
    """Inliers over all frames, and their mean IoU."""
    inlier_ious = np.concatenate([v[m >= 0] for v, m in zip(ious, matches, strict=True)])
    return len(inlier_ious), float(inlier_ious.mean()) if len(inlier_ious) else 0.0


def _inliers(matches: list[IntArray]) -> int:
    """Detections matched over all frames."""
    return sum(int((m >= 0).sum()) for m in matches)


def _fit(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
         axis: FloatArray | None, options: PoseOptions
         ) -> tuple[FloatArray, FloatArray, list[IntArray], list[FloatArray],
                    FloatArray | None] | None:
    """Refine, re-match, and refine again when the inliers changed; None: no inliers."""
    if not any((m >= 0).any() for m in matches):
        return None
    R, t, cov = R0, t0, None
    for _ in range(2):
        R, t, cov = _refine(data, R, t, matches, axis)
        _, again, ious = _exact(data, R[None], t[None], options.min_inlier_iou)
        new = [m[0] for m in again]
        same = all(np.array_equal(a, b) for a, b in zip(new, matches, strict=True))
        matches = new
        if same:
            break
    if not any((m >= 0).any() for m in matches):
        return None
    return R, t, matches, [v[0] for v in ious], cov


def _drift_fit(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray],
               axis: FloatArray | None, options: PoseOptions
               ) -> tuple[_Drift, _Frames, list[IntArray], list[FloatArray]]:
    """A rigid fit (:func:`_fit`) refined with the tracker's drift, and re-matched.

    Each frame is re-matched at its corrected camera (:func:`_refine_with_drift`,
    :meth:`_Frames.drifted`): a rigid alignment can leave the inliers of the frames far
    from the recent ones unmatched, by up to the drift of the window. When the inliers
    change, the rigid fit and the drift's again, once; then the detections it leaves out
    are tried (:func:`_grown`). Returns the fit, the corrected frames, and the matches and
    IoUs there.
    """
    for round_ in range(2):
        fit = _refine_with_drift(data, R, t, matches, axis)
        drifted = data.drifted(fit.corrections)
        _, again, ious = _exact(drifted, fit.R[None], fit.t[None], options.min_inlier_iou)
        new = [m[0] for m in again]
        if round_ or all(np.array_equal(a, b) for a, b in zip(new, matches, strict=True)) \
                or not any((m >= 0).any() for m in new):
            break
        matches = new
        R, t, _ = _refine(data, fit.R, fit.t, matches, axis)
    ious = [v[0] for v in ious]
    if any((m < 0).any() for m in new):
        grown = _grown(data, fit, drifted, new, ious, axis, options)
        if grown is not None:
            return grown
    return fit, drifted, new, ious


def _grown(data: _Frames, fit: _Drift, drifted: _Frames, matches: list[IntArray],
           ious: list[FloatArray], axis: FloatArray | None, options: PoseOptions
           ) -> tuple[_Drift, _Frames, list[IntArray], list[FloatArray]] | None:
    """The fit again with the detections it leaves unmatched but overlaps, if it is better.

    A detection of no inlier whose ellipse overlaps an object's by :data:`GROW_IOU` at the
    fit's (corrected) camera joins the inliers; the rigid and drift fits run again on them,
    and the result is kept when, re-matched at ``min_inlier_iou``, it has more inliers and
    misfits less (:func:`_misfit`). The ellipses of distant objects constrain their depth
    weakly: a fit on some frames can explain them well a decimetre off, leaving out the
    frames that would have placed it. None: not better.
    """
    _, loose, _ = _exact(drifted, fit.R[None], fit.t[None], GROW_IOU)
    start = [np.where(m >= 0, m, g[0]) for m, g in zip(matches, loose, strict=True)]
    if _inliers(start) == _inliers(matches):
        return None
    R, t, _ = _refine(data, fit.R, fit.t, start, axis)
    other = _refine_with_drift(data, R, t, start, axis)
    frames = data.drifted(other.corrections)
    _, again, scores = _exact(frames, other.R[None], other.t[None], options.min_inlier_iou)
    new, new_ious = [m[0] for m in again], [v[0] for v in scores]
    if _explains_more(new, new_ious, matches, ious):
        return other, frames, new, new_ious
    return None


def _explains_more(matches: list[IntArray], ious: list[FloatArray], other: list[IntArray],
                   other_ious: list[FloatArray]) -> bool:
    """Whether a fit has more inliers than another and misfits less (:func:`_misfit`)."""
    return _inliers(matches) > _inliers(other) and \
        _misfit(ious, other_ious) < _misfit(other_ious, ious)


def _misfit(ious: list[FloatArray], other: list[FloatArray]) -> float:
    """``Σ (1 - IoU)`` over the detections either alignment explains."""
    total = 0.0
    for a, b in zip(ious, other, strict=True):
        either = (a > 0) | (b > 0)
        total += float(np.sum(1 - a[either]))
    return total


@dataclass(frozen=True, eq=False)
class _Rivals:
    """What :func:`_rival` found.

    Attributes:
        ambiguous: a distinct alignment misfits about as little as the winner.
        better: a rival fitted with the drift onto the winner's neighbourhood that explains
            more than the winner (:func:`_explains_more`), as :func:`_drift_fit` returns it;
            None if none.
        stronger: the hypothesis (a row of ``R``, ``t``) of a rival fitted with the drift
            elsewhere that explains more than the winner (then ``ambiguous``); None if none.
    """

    ambiguous: bool
    better: tuple[_Drift, _Frames, list[IntArray], list[FloatArray]] | None = None
    stronger: int | None = None


def _rival(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
           winner: list[tuple[FloatArray, FloatArray]], m1: list[IntArray],
           i1: list[FloatArray], axis: FloatArray | None, options: PoseOptions,
           drift: bool = False) -> _Rivals:
    """Whether a distinct alignment, refined, misfits about as little as the winner.

    ``winner``: the answer's alignment (R (3, 3), t (3,)), then its other fits (the rigid
    one, before the drift): hypotheses near any of them are the winner's basin, not
    rivals, and so is a rival whose rigid fit lands on one.

    ``drift``: the winner's fit (``m1``, ``i1``) is :func:`_drift_fit`'s, and so is each
    rival's: rigid fits of a session whose tracker drifted leave a few detections of the
    early frames to whichever alignment leans toward them, and two such alignments a
    decimetre apart then misfit alike. A rival whose rigid fit lands on the winner is not
    fitted with the drift (on 300 sessions without up, all 588 such rivals' drift fits
    landed there too). A rival whose drift fit lands within :data:`DISTINCT_M` and
    :data:`DISTINCT_DEG` of the answer is the same alignment; when it explains more, it is
    returned as ``better`` (a venue walk's winner left a detection of its oldest frame
    unmatched 6.5 cm off; a rival 4 cm from it matched all five).
    """
    def near(R2: FloatArray, t2: FloatArray, metres: float, degrees: float,
             of: list[tuple[FloatArray, FloatArray]]) -> bool:
        """Whether the alignment's last camera is within the radii of one of ``of``."""
        return any(_near(data, R2, t2, w, metres, degrees) for w in of)

    near_m, near_deg = (NEIGHBOUR_M, NEIGHBOUR_DEG) if axis is not None else (DISTINCT_M,
                                                                              DISTINCT_DEG)
    better = None
    tried = 0
    for h in np.argsort(-score):
        if score[h] <= 0 or tried >= 3:
            break
        if near(R[h], t[h], near_m, near_deg, winner):
            continue
        tried += 1
        _, matches, _ = _exact(data, R[h][None], t[h][None], options.min_inlier_iou)
        fitted = _fit(data, R[h], t[h], [m[0] for m in matches], axis, options)
        if fitted is None:
            continue
        R2, t2, m2, i2, _ = fitted
        if near(R2, t2, DISTINCT_M, DISTINCT_DEG, winner):
            continue  # the winner's basin (its drift fit would land there too)
        if drift:
            drifted = _drift_fit(data, R2, t2, m2, axis, options)
            fit, _, m2, i2 = drifted
            if near(fit.R, fit.t, DISTINCT_M, DISTINCT_DEG, winner[:1]):
                if better is None and _explains_more(m2, i2, m1, i1):
                    better = drifted
                continue
            if _explains_more(m2, i2, m1, i1):
                return _Rivals(True, better, int(h))
        n = sum(int(((a > 0) | (b > 0)).sum()) for a, b in zip(i1, i2, strict=True))
        if _misfit(i2, i1) <= options.ambiguity_ratio * _misfit(i1, i2) + 0.01 * n:
            return _Rivals(True, better)
    return _Rivals(False, better)


def _spread(data: _Frames, fit: _Drift, axis: FloatArray | None
            ) -> tuple[float | None, float | None]:
    """1-sigma radius of the last camera's centre (m) and of its rotation (deg).

    The rotation's: the alignment's, and with ``session_up`` the last frame's fitted tilt
    (about horizontal axes, the alignment's yaw about the vertical: the variances add).
    """
    R, t, cov = fit.R, fit.t, fit.cov
    if cov is None:
        return None, None
    last = data.frames[-1].session_from_cam
    n = cov.shape[0]
    eps = 1e-6
    Rj, tj = _params_to_alignment(eps * np.eye(n), R, t, axis)
    J = ((Rj @ last.t + tj) - (R @ last.t + t)).T / eps  # (3, n)
    pos = float(np.sqrt(max(np.trace(J @ cov @ J.T), 0.0)))
    rot_block = cov[:1, :1] if axis is not None else cov[:3, :3]
    rot = float(np.degrees(np.sqrt(max(np.trace(rot_block) + fit.turn_var, 0.0))))
    return pos, rot

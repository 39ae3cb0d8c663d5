"""Pose estimation for one frame: solver choice, robust search, refinement, report.

What the frame offers decides the solver (the paper, §3, and the authors' later code):

* an orientation prior and >= 1 candidate pair: P1E, one pair per hypothesis;
* no prior, >= 3 detections with candidates: P3P on ellipse centres, three pairs per
  hypothesis; P2E is tried as well when P3P finds nothing consistent;
* no prior and 2 detections: P2E (zero-roll, scene ``up``);
* gravity known (and no orientation prior): the two-point gravity solver with >= 2
  detections, whatever the camera roll, and the one-object yaw scan when it finds nothing
  or only one detection has candidates (:mod:`service.pose.solvers.gravity`).

Association is by label: a detection may match every ellipsoid of its label, so objects that
share a label only add candidate pairs. Hypotheses are scored by ellipse IoU with a one-to-one
assignment (:mod:`service.pose.scoring`), the best is refined on its inliers
(:mod:`service.pose.refine`) and kept if it scores at least as well. The pose is answered only
if its inliers are more than chance would give (an a-contrario test) and it is plausible
(:mod:`service.pose.significance`). Every answer carries its first-order covariance
(:func:`service.pose.refine.pose_covariance`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.jit import kernel
from service.geometry.rigid import (
    Quaternion,
    Rigid3,
    depths_on_rays,
    rigid_from_points,
    rotation_angle_deg,
)
from service.geometry.types import BoolArray, FloatArray
from service.pose.consistency import compatible_pairs, depth_bounds, guided_samples
from service.pose.ransac import RansacOptions, ransac
from service.pose.refine import (
    Priors,
    point_sigma,
    pose_covariance,
    refine_pose,
    rotation_matrices,
    session_drift_fit,
    session_levenberg_marquardt,
    singular,
)
from service.pose.scoring import (
    FrameScorer,
    Scores,
    candidate_pairs,
    centre_prescore,
    session_exact,
)
from service.pose.significance import implausible, log10_nfa, shape_table
from service.pose.solvers.gravity import YAW_GRID, gravity_one_ellipse, gravity_two_point
from service.pose.solvers.p1e import p1e_arrays
from service.pose.solvers.p2e import p2e
from service.pose.solvers.p3p import p3p_solutions
from service.pose.types import (
    FailureReason,
    IntArray,
    LocationPrior,
    PoseOptions,
    PoseProblem,
    PoseReport,
    Solver,
)

#: Pairs per minimal sample, which is also the fewest inliers a pose must explain.
MIN_INLIERS = {Solver.P1E: 1, Solver.P2E: 2, Solver.P3P: 3, Solver.GRAVITY: 2,
               Solver.GRAVITY_1E: 1}
#: Poses each minimal sample tries beyond the solver's own roots (the yaw scan's grid); the
#: significance test counts them as tests.
SEARCHED = {Solver.GRAVITY_1E: len(YAW_GRID)}
#: Hypotheses kept per batch (and overall) as rivals of the winner (:func:`_rival`).
POOL = 16
#: The label-blind search (:func:`_labels_contradicted`) runs up to this many pairs.
MAX_BLIND_PAIRS = 300


@dataclass(frozen=True)
class Hypotheses:
    """A batch of H poses ``cam_from_world = (R, t)`` with the solver that made each.

    ``scores`` is filled in once the batch has been scored (kept for the winner so that it
    need not be scored again).
    """

    R: FloatArray
    t: FloatArray
    solver: Solver
    scores: Scores | None = None

    def __len__(self) -> int:
        return len(self.R)


class _PairEstimator:
    """Adapts a minimal solver to :class:`service.pose.ransac.Estimator` (data = pairs)."""

    def __init__(self, problem: PoseProblem, scorer: FrameScorer, options: PoseOptions,
                 solver: Solver, prior_R_wc: FloatArray | None,
                 down_cam: FloatArray | None = None,
                 location: LocationPrior | None = None) -> None:
        self.problem, self.scorer, self.options = problem, scorer, options
        self.pairs = scorer.pairs
        self.solver, self.prior_R_wc, self.down_cam = solver, prior_R_wc, down_cam
        self.location = location
        self._last: tuple[Hypotheses, Scores] | None = None
        self.guided = self._guided()
        #: The best-scored hypotheses seen, (score, R, t): the rivals of the winner.
        self.pool: list[tuple[float, FloatArray, FloatArray]] = []

    def _guided(self) -> IntArray | None:
        """Ranked compatible samples when there are too many samples to try them all.

        (:mod:`service.pose.consistency`; None: RANSAC draws them as usual.)
        """
        s = self.sample_size
        if (not self.options.guided or s < 2
                or math.comb(len(self.pairs), s) <= self.options.max_exhaustive):
            return None
        ok = compatible_pairs(self.problem, self.pairs, self.scorer.pair_rays)
        return guided_samples(ok, s, self.options.seed)

    @property
    def num_data(self) -> int:
        return len(self.pairs)

    @property
    def sample_size(self) -> int:
        return MIN_INLIERS[self.solver]

    def valid_samples(self, samples: IntArray) -> np.ndarray:
        """Samples whose pairs use distinct detections and distinct ellipsoids."""
        return _distinct_pairs(self.pairs, np.ascontiguousarray(samples, dtype=np.int64))

    def generate(self, samples: IntArray) -> Hypotheses:
        models = self._solve(samples)
        if self.location is None or len(models) == 0:
            return models
        inside = _inside(self.location, models.R, models.t)  # the others are not scored
        return Hypotheses(models.R[inside], models.t[inside], models.solver)

    def _solve(self, samples: IntArray) -> Hypotheses:
        if self.solver is Solver.P3P:
            return self._p3p(samples)
        if self.solver is Solver.GRAVITY:
            return self._gravity(samples)
        chosen = self.pairs[samples]
        if self.solver is Solver.P1E:
            return self._p1e(chosen[:, 0])
        if self.solver is Solver.GRAVITY_1E:
            return self._gravity_1e(chosen[:, 0])
        return self._p2e(chosen)

    def _p1e(self, pairs: IntArray) -> Hypotheses:
        assert self.prior_R_wc is not None
        ell, m = self.problem.ellipsoids, pairs[:, 1]
        rows = self.scorer.pair_row[pairs[:, 0], m]
        centers, ok = p1e_arrays(self.prior_R_wc, ell.center[m], ell.R[m], ell.axes[m],
                                 self.scorer.det_params[rows], self.scorer.K)
        R = np.broadcast_to(self.prior_R_wc.T, (int(ok.sum()), 3, 3)).copy()
        t = -np.einsum("hij,hj->hi", R, centers[ok])
        return Hypotheses(R, t, Solver.P1E)

    def _gravity(self, samples: IntArray) -> Hypotheses:
        """The two-point gravity solver on the ellipse centres of each sample's two pairs."""
        assert self.down_cam is not None
        scorer = self.scorer
        R, t, ok = gravity_two_point(scorer.pair_rays[samples],
                                     scorer.centers[self.pairs[samples, 1]], self.down_cam,
                                     self.problem.up)
        return Hypotheses(np.ascontiguousarray(R[ok]), np.ascontiguousarray(t[ok]),
                          Solver.GRAVITY)

    def _gravity_1e(self, pairs: IntArray) -> Hypotheses:
        """The yaw scan (P1E at every yaw of the grid) on each single pair."""
        assert self.down_cam is not None
        ell, m = self.problem.ellipsoids, pairs[:, 1]
        rows = self.scorer.pair_row[pairs[:, 0], m]
        R, t = gravity_one_ellipse(ell.center[m], ell.R[m], ell.axes[m],
                                   self.scorer.det_params[rows], self.scorer.K, self.down_cam,
                                   self.problem.up)
        return Hypotheses(R, t, Solver.GRAVITY_1E)

    def _p3p(self, samples: IntArray) -> Hypotheses:
        """P3P on the ellipse centres of each sample's three pairs (rays precomputed)."""
        scorer = self.scorer
        R, t = p3p_solutions(scorer.pair_rays[samples], scorer.centers[self.pairs[samples, 1]])
        return Hypotheses(R, t, Solver.P3P)

    def _p2e(self, couples: IntArray) -> Hypotheses:
        prob = self.problem
        Rs, ts = [], []
        for couple in couples:
            R_wc, centers = p2e(prob.ellipsoids[couple[:, 1]], prob.pair_ellipse(couple),
                                prob.K, prob.up)
            Rs.append(np.swapaxes(R_wc, -1, -2))
            ts.append(-np.einsum("hij,hj->hi", np.swapaxes(R_wc, -1, -2), centers))
        return Hypotheses(np.concatenate(Rs), np.concatenate(ts), Solver.P2E)

    def score(self, models: Hypotheses) -> tuple[np.ndarray, np.ndarray]:
        if len(models) == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        scores = self.scorer.score(models.R, models.t, self.options.min_inlier_iou,
                                   self.options.rescore_top_k)
        # A pose that does not even explain the pairs it was solved from is not consistent.
        scores.score[scores.num_inliers < self.sample_size] = -np.inf
        self._last = (models, scores)
        self._remember(models, scores.score)
        return scores.score, scores.num_inliers

    def _remember(self, models: Hypotheses, score: FloatArray) -> None:
        """Keep the batch's best :data:`POOL` hypotheses among the best seen."""
        k = min(len(score), POOL)
        for i in np.argpartition(-score, k - 1)[:k]:
            if np.isfinite(score[i]):
                self.pool.append((float(score[i]), models.R[i].copy(), models.t[i].copy()))
        if len(self.pool) > 4 * POOL:
            self.pool = sorted(self.pool, key=lambda e: -e[0])[:POOL]

    def select(self, models: Hypotheses, index: int) -> Hypotheses:
        picked = slice(index, index + 1)
        scores = None
        if self._last is not None and self._last[0] is models:
            scores = self._last[1].take(picked)
        return Hypotheses(models.R[picked], models.t[picked], models.solver, scores)


@kernel
def _distinct_pairs(pairs: IntArray, samples: IntArray) -> BoolArray:
    """Mask (B,) of the samples (B, s) of pairs (P, 2) with no detection or ellipsoid twice."""
    ok = np.ones(samples.shape[0], np.bool_)
    for b in range(samples.shape[0]):
        for i in range(samples.shape[1]):
            for j in range(i + 1, samples.shape[1]):
                p, q = samples[b, i], samples[b, j]
                if pairs[p, 0] == pairs[q, 0] or pairs[p, 1] == pairs[q, 1]:
                    ok[b] = False
    return ok


def _prior_matrix(orientation_prior: Any) -> FloatArray | None:
    """``R_world_from_cam`` (3, 3) from a rotation matrix or an ``{x, y, z, w}`` mapping.

    Raises ``ValueError`` for anything that is not a rotation (zero-norm quaternion, ...).
    """
    if orientation_prior is None:
        return None
    if isinstance(orientation_prior, dict):
        q = np.array([orientation_prior.get(k, np.nan) for k in "xyzw"], dtype=float)
        norm = np.linalg.norm(q)
        if not np.isfinite(norm) or norm < 1e-6:
            raise ValueError("orientation prior: quaternion must be finite with non-zero norm")
        return Quaternion(*(float(v) for v in q / norm)).as_matrix()
    return Rigid3(np.asarray(orientation_prior, dtype=float), np.zeros(3)).R


def _inside(location: LocationPrior, R: FloatArray, t: FloatArray) -> BoolArray:
    """Whether the camera centres ``-Rᵀ t`` of H poses (R (H, 3, 3), t (H, 3)) are in reach."""
    centres = -np.einsum("hji,hj->hi", R, t)
    return np.asarray(np.linalg.norm(centres - location.position, axis=1) <= location.radius_m)


def pairs_in_reach(problem: PoseProblem, pairs: IntArray, location: LocationPrior) -> IntArray:
    """The candidate pairs whose object a camera within the prior could see as that detection.

    Each pair's object lies at a depth between the bounds its ellipse's size allows
    (:func:`service.pose.consistency.depth_bounds`): its centre must lie in that annulus
    around the prior's ball. This is what keeps a venue with dozens of objects of each label
    tractable: only the instances in reach stay candidates.
    """
    if len(pairs) == 0:
        return pairs
    near, far = depth_bounds(problem, pairs)
    distance = np.linalg.norm(problem.ellipsoids.center[pairs[:, 1]] - location.position,
                              axis=1)
    keep = (distance <= location.radius_m + far) & (distance >= near - location.radius_m)
    return np.ascontiguousarray(pairs[keep])


def candidates_only(problem: PoseProblem, pairs: IntArray
                     ) -> tuple[PoseProblem, IntArray, IntArray]:
    """The problem with only the objects of some candidate pair, its pairs, their indices.

    Every hypothesis is scored against the objects of the problem: in a venue of a thousand,
    most can match no detection (another label, out of the prior's reach), and scoring them
    is most of the time. The report's matches are mapped back with the indices.
    """
    objects = np.unique(pairs[:, 1])
    if len(objects) == len(problem.ellipsoids):
        return problem, pairs, objects
    remapped = pairs.copy()
    remapped[:, 1] = np.searchsorted(objects, pairs[:, 1])
    pair_ellipses = (None if problem.pair_ellipses is None
                     else problem.pair_ellipses[:, objects])
    sub = PoseProblem(problem.ellipses, problem.detection_labels, problem.ellipsoids[objects],
                      problem.object_labels[objects], problem.K, problem.up, pair_ellipses,
                      problem.image_size, problem.floor, problem.ceiling)
    return sub, np.ascontiguousarray(remapped), objects


def _gravity_vector(gravity: Any) -> FloatArray | None:
    """Gravity (3,) in the camera frame, or None; ``ValueError`` unless finite and non-zero."""
    if gravity is None:
        return None
    g = np.asarray(gravity, dtype=float).reshape(-1)
    if g.shape != (3,) or not np.isfinite(g).all() or not np.any(g):
        raise ValueError("gravity: must be three finite numbers, not all zero")
    g = g / np.abs(g).max()  # any norm: scaled first so that tiny ones do not underflow
    return np.asarray(g / np.linalg.norm(g))


def _search(problem: PoseProblem, scorer: FrameScorer, options: PoseOptions, solver: Solver,
            prior_R_wc: FloatArray | None, down_cam: FloatArray | None,
            location: LocationPrior | None
            ) -> tuple[Hypotheses | None, int, list[tuple[float, FloatArray, FloatArray]]]:
    estimator = _PairEstimator(problem, scorer, options, solver, prior_R_wc, down_cam,
                               location)
    if solver is Solver.P2E:  # expensive per sample: bounded
        limits = RansacOptions(max_exhaustive=options.max_p2e_samples,
                               max_iterations=options.max_p2e_samples,
                               confidence=options.confidence, seed=options.seed, batch_size=4)
    elif solver is Solver.GRAVITY_1E:  # a yaw grid of poses per sample
        limits = RansacOptions(max_exhaustive=options.max_exhaustive,
                               max_iterations=options.max_exhaustive,
                               confidence=options.confidence, seed=options.seed, batch_size=8)
    else:
        limits = RansacOptions(max_exhaustive=options.max_exhaustive,
                               max_enumerated=options.max_enumerated,
                               max_iterations=options.max_iterations,
                               confidence=options.confidence, seed=options.seed, batch_size=256)
    report = ransac(estimator, limits)
    return (report.model if report.success else None), report.num_models, estimator.pool


def _plan(n_dets: int, prior: bool, gravity: bool,
          solvers: tuple[Solver, ...] | None = None) -> list[Solver]:
    """The solvers to try, in order, for a frame with n_dets detections that have candidates.

    ``solvers`` (:attr:`PoseOptions.solvers`) replaces the free-pose choice.
    """
    if prior:
        return [Solver.P1E] if n_dets >= 1 else []
    if gravity:
        return ([Solver.GRAVITY, Solver.GRAVITY_1E] if n_dets >= 2
                else [Solver.GRAVITY_1E] if n_dets == 1 else [])
    if solvers is not None:
        return [s for s in solvers if n_dets >= MIN_INLIERS[s]]
    return [Solver.P3P, Solver.P2E] if n_dets >= 3 else [Solver.P2E] if n_dets == 2 else []


def estimate_pose(problem: PoseProblem, options: PoseOptions | None = None,
                  orientation_prior: Any = None, gravity: Any = None,
                  location: LocationPrior | None = None) -> PoseReport:
    """Estimate ``cam_from_world`` for one frame; never raises for bad data.

    A pose is a claim, so it is answered only when the evidence supports it over the
    alternatives: more than chance would give (the significance test), plausible (in front
    of the camera, on the map's side of its support), clearly ahead of any distinct pose
    (else ``ambiguous``), not beaten by another assignment of the detections to objects when
    the pose has little redundancy (else ``labels_inconsistent``), and, with a prior, not
    beaten by a free pose that the prior contradicts (else ``prior_inconsistent``).

    Args:
        problem: detections (undistorted ellipses and labels) and the scene's ellipsoids.
        options: see :class:`PoseOptions` (validated here; invalid options do raise).
        orientation_prior: optional ``world_from_cam`` rotation, as a (3, 3) matrix or an
            ``{x, y, z, w}`` quaternion mapping.
        gravity: optional (3,) direction of gravity (down) in the camera frame (OpenCV axes),
            any norm; used when there is no orientation prior (which has it already).
        location: optional prior on the camera centre: only the objects a camera there
            could see stay candidates (:func:`pairs_in_reach`) and poses outside it are
            rejected.
    """
    options = options or PoseOptions()
    options.validate()
    D = problem.num_detections
    try:
        prior = _prior_matrix(orientation_prior)
        down_cam = _gravity_vector(gravity)
    except ValueError:
        return PoseReport.failure(FailureReason.INVALID_INPUT, D)
    if prior is not None:
        down_cam = None
    report, seen = _estimate(problem, options, prior, down_cam, location)
    if not options.verify:
        return report
    if (report.success and report.solver is not None
            and report.num_inliers <= MIN_INLIERS[report.solver] + 1):
        if _labels_contradicted(problem, options, prior, down_cam, location, report):
            return PoseReport.failure(FailureReason.LABELS_INCONSISTENT, D,
                                      report.num_hypotheses, report.log10_nfa)
    if prior is None and down_cam is None and report.success and _mirror_fits_better(
            problem, options, location, report):
        return PoseReport.failure(FailureReason.IMPLAUSIBLE_POSE, D, report.num_hypotheses,
                                  report.log10_nfa)
    if (prior is not None or down_cam is not None) and seen >= 3:
        if _prior_contradicted(problem, options, prior, down_cam, location, report):
            return PoseReport.failure(FailureReason.PRIOR_INCONSISTENT, D,
                                      report.num_hypotheses, report.log10_nfa)
    return report


@dataclass(frozen=True, eq=False)
class _Searched:
    """A frame's robust search (:func:`_searched`).

    Attributes:
        problem: the frame kept to its candidate objects (:func:`candidates_only`), and
            ``objects`` (M,) the original index of each.
        scorer: its scorer.
        best: the winning hypothesis (unrefined), None when no solver found one.
        tried: hypotheses scored.
        pool: the best-scored hypotheses met, ``(score, R, t)``: the winner's rivals.
    """

    problem: PoseProblem
    objects: IntArray
    scorer: FrameScorer
    best: Hypotheses | None
    tried: int
    pool: list[tuple[float, FloatArray, FloatArray]]


def _searched(problem: PoseProblem, options: PoseOptions, prior: FloatArray | None,
              down_cam: FloatArray | None, location: LocationPrior | None
              ) -> tuple[_Searched | None, int]:
    """The frame's candidate pairs and the search of its plan's solvers, in order.

    Also how many detections have candidates; None (no search) when no solver has enough.
    """
    pairs = candidate_pairs(problem)
    if location is not None:
        pairs = pairs_in_reach(problem, pairs, location)
    seen = len(set(pairs[:, 0].tolist()))
    plan = _plan(seen, prior is not None, down_cam is not None, options.solvers)
    if not plan:
        return None, seen
    problem, pairs, objects = candidates_only(problem, pairs)
    scorer = FrameScorer.for_problem(problem, pairs)
    best, tried = None, 0
    pool: list[tuple[float, FloatArray, FloatArray]] = []
    for solver in plan:
        best, count, pool = _search(problem, scorer, options, solver, prior, down_cam,
                                    location)
        tried += count
        if best is not None:
            break
    return _Searched(problem, objects, scorer, best, tried, pool), seen


def _estimate(problem: PoseProblem, options: PoseOptions, prior: FloatArray | None,
              down_cam: FloatArray | None, location: LocationPrior | None
              ) -> tuple[PoseReport, int]:
    """The search, refinement and tests; also how many detections have candidates."""
    D = problem.num_detections
    if D == 0:
        return PoseReport.failure(FailureReason.NO_OBJECTS_DETECTED, D), 0
    found, seen = _searched(problem, options, prior, down_cam, location)
    if found is None:
        return PoseReport.failure(FailureReason.TOO_FEW_CORRESPONDENCES, D), seen
    if found.best is None:
        return PoseReport.failure(FailureReason.NO_CONSISTENT_POSE, D, found.tried), seen
    report = _finish(found.problem, found.scorer, options, found.best, prior, down_cam,
                     location, found.tried, found.pool)
    matches = np.where(report.matches >= 0, found.objects[np.maximum(report.matches, 0)], -1)
    return replace(report, matches=matches), seen


def pose_candidates(problem: PoseProblem, options: PoseOptions,
                    location: LocationPrior | None = None, keep: int = POOL
                    ) -> tuple[FloatArray, FloatArray]:
    """A frame's free poses (H, 3, 3), (H, 3) ``cam_from_world``, without any test.

    The search of :func:`estimate_pose` without priors (P3P, P2E): its winner refined on
    its inliers first, then up to ``keep - 1`` of the best-scored hypotheses it met (as
    solved, each another answer than those before it, :func:`_distinct`):
    the poses a frame cannot tell apart (a swap of two objects of one label, the P3P
    ambiguities), for evidence beyond the frame to choose among (AR sessions lift them).
    None when the frame gives no pose: (0, 3, 3), (0, 3).
    """
    found, _ = _searched(problem, options, None, None, location)
    if found is None or found.best is None:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    best, scorer = found.best, found.scorer
    scores = best.scores or scorer.score(best.R, best.t, options.min_inlier_iou, 1)
    R, t, *_ = _refined(scorer, options, best.R[0], best.t[0], scores.take(slice(0, 1)),
                        _priors(options, None, None, problem.up), False, False)
    depth = _median_depth(scorer, R, t)
    Rs, ts = [R], [t]
    for _, R_h, t_h in sorted(found.pool, key=lambda e: -e[0]):
        if len(Rs) >= keep:
            break
        if all(_distinct(R_k, t_k, R_h, t_h, depth) for R_k, t_k in zip(Rs, ts, strict=True)):
            Rs.append(R_h)
            ts.append(t_h)
    return np.stack(Rs), np.stack(ts)


def _labels_contradicted(problem: PoseProblem, options: PoseOptions, prior: FloatArray | None,
                         down_cam: FloatArray | None, location: LocationPrior | None,
                         report: PoseReport) -> bool:
    """Whether the detections fit other objects clearly better than their labels allow.

    A pose with no redundancy (its inliers hardly more than its minimal sample) rests on
    the labels: two detections with their labels swapped give an exact two-point pose.
    The same search with every label ignored (any detection may be any object; at most
    :data:`MAX_BLIND_PAIRS` pairs) finds the assignment the geometry prefers; if that is
    another one and scores more than ``labels_margin`` higher, the labels are wrong.
    """
    known = problem.detection_labels >= 0
    if np.count_nonzero(known) * len(problem.ellipsoids) > MAX_BLIND_PAIRS:
        return False
    blind = replace(problem, detection_labels=np.where(known, 0, -1),
                    object_labels=np.zeros(len(problem.ellipsoids), np.int64))
    # Every detection now pairs with every object: many more hypotheses explain two or three
    # of them by their boxes, so more of each batch is scored exactly.
    other, _ = _estimate(blind, replace(options, max_log10_nfa=math.inf, verify=False,
                                        rescore_top_k=max(options.rescore_top_k, 32)),
                         prior, down_cam, location)
    if not other.success:
        return False
    same = np.array_equal(other.matches[report.inlier_mask], report.matches[report.inlier_mask])
    return not same and other.score > report.score * (1 + options.labels_margin)


def mirrored_problem(problem: PoseProblem) -> PoseProblem:
    """The problem with its detections flipped left-right about the principal point."""
    cx = float(problem.K[0, 2])
    pair = None if problem.pair_ellipses is None else problem.pair_ellipses.mirrored_x(cx)
    return replace(problem, ellipses=problem.ellipses.mirrored_x(cx), pair_ellipses=pair)


def _mirror_fits_better(problem: PoseProblem, options: PoseOptions,
                        location: LocationPrior | None, report: PoseReport) -> bool:
    """Whether the detections, flipped left-right, are explained clearly better.

    A mirrored frame (a selfie camera, a flipped upload) is the view of the mirrored scene;
    a layout that is not planar has no true pose that explains it, but a compromise pose
    may still be significant. Flipped back (about the principal point's column, which also
    undoes a top-bottom flip up to a roll of 180°), such detections fit the map far better:
    when the flipped frame's pose scores more than ``labels_margin`` higher and is also the
    less likely by chance (a lower ``log10_nfa``: a genuine frame with spurious detections
    can flip into a slightly higher score from more, worse-fitting inliers), the image is
    mirrored and the answer is refused (``implausible_pose``). Only without an orientation
    or gravity prior, which the prior checks cover.
    """
    flipped = mirrored_problem(problem)
    other, _ = _estimate(flipped, replace(options, verify=False), None, None, location)
    return (other.success and other.score > report.score * (1 + options.labels_margin)
            and other.log10_nfa < report.log10_nfa)


def _prior_contradicted(problem: PoseProblem, options: PoseOptions, prior: FloatArray | None,
                        down_cam: FloatArray | None, location: LocationPrior | None,
                        report: PoseReport) -> bool:
    """Whether a free pose explains the detections better and lies outside the prior.

    The frame is posed again without the orientation or gravity (P3P needs three
    detections); when that pose is significant, scores higher than the prior's answer (or
    the prior found none) and its rotation (or its gravity) is farther from the prior than
    :func:`_prior_tolerance_deg`, the prior is what made the answer, and it is wrong.
    """
    free, _ = _estimate(problem, replace(options, verify=False), None, None, location)
    if not free.success or free.score <= report.score:
        return False
    R_wc = free.cam_from_world.R.T
    spread = 0.0 if free.covariance is None else free.covariance.orientation_std_deg
    if prior is not None:
        off = rotation_angle_deg(R_wc, prior)
        own = options.orientation_prior_sigma_deg
    else:
        assert down_cam is not None
        down = free.cam_from_world.R @ (-problem.up)
        off = float(np.degrees(np.arccos(np.clip(down @ down_cam, -1.0, 1.0))))
        own = options.gravity_sigma_deg
    return off > _prior_tolerance_deg(own, spread)


def _prior_tolerance_deg(prior_sigma_deg: float, free_std_deg: float) -> float:
    """How far (deg) a free pose may lie from a prior and still agree with it.

    The prior's spread is per axis; the free pose's ``orientation_std_deg`` is a radius
    (``sqrt(trace)``), a third of which falls on each axis. With ``σ`` their combined
    per-axis spread, the angle between two rotations that agree exceeds ``4 σ`` with
    probability under 0.1 % (a Maxwell tail); never under 5° (a phone's compass is good to a
    few degrees, and an exact prior is a claim, not a guarantee).
    """
    return max(5.0, 4.0 * math.sqrt(prior_sigma_deg**2 + free_std_deg**2 / 3))


def _priors(options: PoseOptions, prior: FloatArray | None, down_cam: FloatArray | None,
            up: FloatArray) -> Priors:
    """The refinement's priors: the orientation prior's ``R_cw`` and the gravity, if any."""
    return Priors(None if prior is None else prior.T,
                  float(np.radians(options.orientation_prior_sigma_deg)),
                  None if down_cam is None else -up, down_cam,
                  float(np.radians(options.gravity_sigma_deg)), options.levelset_sigma)


def _finish(problem: PoseProblem, scorer: FrameScorer, options: PoseOptions, best: Hypotheses,
            prior: FloatArray | None, down_cam: FloatArray | None,
            location: LocationPrior | None, tried: int,
            pool: list[tuple[float, FloatArray, FloatArray]]) -> PoseReport:
    """Refine the winner on its inliers, test it against chance and its rivals, report."""
    scores = best.scores or scorer.score(best.R, best.t, options.min_inlier_iou, 1)
    priors = _priors(options, prior, down_cam, problem.up)
    refined = _refined(scorer, options, best.R[0], best.t[0], scores.take(slice(0, 1)), priors,
                       prior is not None, down_cam is not None)
    R, t, matches, ious, was_refined = refined
    inlier = matches >= 0
    D = problem.num_detections
    if np.count_nonzero(inlier) < MIN_INLIERS[best.solver]:
        return PoseReport.failure(FailureReason.NO_CONSISTENT_POSE, D, tried)
    nfa = _log10_nfa(problem, scorer, R, t, inlier, ious, best.solver)
    if nfa > options.max_log10_nfa:
        return PoseReport.failure(FailureReason.INSUFFICIENT_EVIDENCE, D, tried, nfa)
    if not _plausible(problem, scorer, location, R, t, matches):
        return PoseReport.failure(FailureReason.IMPLAUSIBLE_POSE, D, tried, nfa)
    ious = np.where(inlier, ious, 0.0)
    score = float(ious.sum())
    if options.verify and _rival(problem, scorer, options, pool, R, t, ious, priors,
                                 prior is not None, down_cam is not None, location):
        return PoseReport.failure(FailureReason.AMBIGUOUS, D, tried, nfa)
    inliers = np.flatnonzero(inlier)
    rows = scorer.pair_row[inliers, matches[inliers]]
    held = _held(options, prior is not None, down_cam is not None, len(inliers))
    covariance = pose_covariance(scorer.K, scorer.duals[matches[inliers]],
                                 scorer.det_params[rows], R, t, fix_rotation=held,
                                 priors=priors,
                                 held_rotation_sigma=(priors.rotation_sigma if prior is not None
                                                      else 0.0))
    return PoseReport(True, Rigid3.trusted(R, t), best.solver, inlier, matches, ious, score,
                      tried, was_refined, None, nfa, covariance)


def _held(options: PoseOptions, has_prior: bool, has_gravity: bool, inliers: int) -> bool:
    """Whether the rotation stays as it is: an exact prior, or too little to refine it."""
    exact_prior = has_prior and options.orientation_prior_sigma_deg == 0
    return exact_prior or (inliers < 2 and not has_gravity)


def _refined(scorer: FrameScorer, options: PoseOptions, R: FloatArray, t: FloatArray,
             scores: Scores, priors: Priors, has_prior: bool, has_gravity: bool
             ) -> tuple[FloatArray, FloatArray, IntArray, FloatArray, bool]:
    """A hypothesis refined on its inliers when that scores at least as well.

    Returns (R, t, matches (D,), ious (D,), whether the refinement was kept).
    """
    matches, ious = scores.matches[0], scores.ious[0]
    if not options.refine or not np.any(matches >= 0):
        return R, t, matches, ious, False
    inliers = np.flatnonzero(matches >= 0)
    rows = scorer.pair_row[inliers, matches[inliers]]
    result = refine_pose(scorer.K, scorer.duals[matches[inliers]], scorer.det_params[rows],
                         R, t, fix_rotation=_held(options, has_prior, has_gravity,
                                                  len(inliers)), priors=priors)
    again = scorer.score(result.R[None], result.t[None], options.min_inlier_iou, 1)
    if again.score[0] >= scores.score[0] - 1e-9:
        return result.R, result.t, again.matches[0], again.ious[0], True
    return R, t, matches, ious, False


def _plausible(problem: PoseProblem, scorer: FrameScorer, location: LocationPrior | None,
               R: FloatArray, t: FloatArray, matches: IntArray) -> bool:
    """In the location prior, inliers in front, outside every object, on the support's side."""
    if location is not None and not _inside(location, R[None], t[None])[0]:
        return False
    return implausible(R, t, scorer.centers, scorer.frames, matches[matches >= 0], problem.up,
                       problem.floor, problem.ceiling) is None


def _median_depth(scorer: FrameScorer, R: FloatArray, t: FloatArray) -> float:
    """The median depth (m) of the frame's candidate objects under ``cam_from_world``."""
    return float(np.median((scorer.centers @ R.T + t)[:, 2]))


def _distinct(R_a: FloatArray, t_a: FloatArray, R_b: FloatArray, t_b: FloatArray,
              depth: float) -> bool:
    """Whether two poses are different answers.

    Their centres are more than max(5 cm, 10 % of the depth) apart, or their rotations more
    than 10°.
    """
    gap = float(np.linalg.norm(R_a.T @ t_a - R_b.T @ t_b))
    return gap > max(0.05, 0.1 * depth) or rotation_angle_deg(R_a, R_b) > 10.0


def _rival(problem: PoseProblem, scorer: FrameScorer, options: PoseOptions,
           pool: list[tuple[float, FloatArray, FloatArray]], R: FloatArray, t: FloatArray,
           ious: FloatArray, priors: Priors, has_prior: bool, has_gravity: bool,
           location: LocationPrior | None) -> bool:
    """Whether a distinct plausible pose explains the detections about as well.

    The search's best few hypotheses (:data:`POOL`) that are another answer
    (:func:`_distinct`) are refined as the winner was. Each pose's misfit is ``Σ (1 - IoU)``
    over the detections either pose explains (0 IoU where a pose explains none); if a rival's
    misfit is within ``ambiguity_ratio`` times the winner's (plus 0.01 a detection, the
    noise floor of exact ellipses), the evidence cannot tell them apart: three centres always
    fit up to four P3P poses, two with gravity two, and objects of nearly symmetric shapes
    (cans, bottles, mugs) then look alike from both.
    """
    depth = _median_depth(scorer, R, t)
    score = float(ious.sum())
    checked = 0
    for value, R_h, t_h in sorted(pool, key=lambda e: -e[0]):
        if checked >= 3 or value < score - 1.0:  # a whole detection's IoU behind
            break
        if not _distinct(R, t, R_h, t_h, depth):
            continue
        checked += 1
        scores = scorer.score(R_h[None], t_h[None], options.min_inlier_iou, 1)
        R_r, t_r, matches, rival, _ = _refined(scorer, options, R_h, t_h, scores, priors,
                                               has_prior, has_gravity)
        either = (ious > 0) | (rival > 0)
        misfit, rival_misfit = (float(np.sum(1 - v[either])) for v in (ious, rival))
        tied = rival_misfit <= options.ambiguity_ratio * misfit + 0.01 * either.sum()
        if (tied and _distinct(R, t, R_r, t_r, depth)
                and _plausible(problem, scorer, location, R_r, t_r, matches)):
            return True
    return False


def _log10_nfa(problem: PoseProblem, scorer: FrameScorer, R: FloatArray, t: FloatArray,
               inlier: BoolArray, ious: FloatArray, solver: Solver) -> float:
    """The pose's a-contrario score (:func:`service.pose.significance.log10_nfa`)."""
    K = scorer.K
    size = problem.image_size or (2 * K[0, 2] + 1, 2 * K[1, 2] + 1)
    projected = scorer.project(R[None], t[None])[0]
    searched = float(np.log10(SEARCHED.get(solver, 1)))
    return searched + log10_nfa(scorer.pairs, projected, inlier, ious, size,
                                MIN_INLIERS[solver],
                                scale_fitted=solver in (Solver.P1E, Solver.P2E,
                                                        Solver.GRAVITY_1E))



def warm_up() -> float:
    """Compile (or load from numba's cache) every pose kernel; returns the seconds it took.

    Runs P1E, P3P and P2E with refinement on a small generated frame (four ellipsoids seen
    from 2 m), with the argument types the service uses, and the sessions' centre pre-score,
    exact scores, rigid fit, fit with drift and three-point alignments and depths, and builds the
    significance test's shape tables (~1 s).
    Without numba's cache this takes tens of seconds.
    """
    from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids

    start = time.perf_counter()
    shape_table(False), shape_table(True)
    centers = np.array([[0.3, 0.0, 0.0], [-0.3, 0.1, 0.0], [0.0, 0.35, 0.1], [0.1, -0.3, -0.1]])
    ellipsoids = Ellipsoid(centers, np.array([0.12, 0.08, 0.05]), np.eye(3))
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    R_cw = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # looking down -z
    cam_from_world = Rigid3(R_cw, -R_cw @ np.array([0.05, 0.02, 2.0]))
    ellipses: Ellipse = project_ellipsoids(ellipsoids, K, cam_from_world).ellipses
    labels = np.arange(4)
    problem = PoseProblem(ellipses, labels, ellipsoids, labels, K)
    estimate_pose(problem, orientation_prior=R_cw.T)
    estimate_pose(problem, PoseOptions(orientation_prior_sigma_deg=2.0), R_cw.T)
    estimate_pose(problem)
    estimate_pose(PoseProblem(ellipses[:2], labels[:2], ellipsoids, labels, K))
    down = R_cw @ np.array([0.0, 0.0, -1.0])
    estimate_pose(PoseProblem(ellipses[:2], labels[:2], ellipsoids, labels, K), gravity=down)
    estimate_pose(PoseProblem(ellipses[:1], labels[:1], ellipsoids, labels, K), gravity=down)
    centre_prescore(R_cw.T[None].copy(), np.zeros((1, 3)), R_cw.T.copy(),  # sessions
                    cam_from_world.inverse().t.copy(), K, centers, np.arange(4), np.arange(4),
                    ellipses.as_params(), 4)
    rotation_matrices(np.zeros((1, 3)))
    scorer = FrameScorer.for_problem(problem, candidate_pairs(problem))
    for axis in (np.zeros(3), np.array([0.0, 0.0, 1.0])):  # the session's rigid fit
        session_levenberg_marquardt(
            6 if not axis.any() else 4, R_cw.T.copy(), np.zeros(3), axis,
            np.zeros(4, np.int64), R_cw.T[None].copy(), cam_from_world.inverse().t[None].copy(),
            K[None].copy(), scorer.centers, scorer.duals, scorer.frames,
            np.ascontiguousarray(ellipses.sample(16)), np.ones(4), 5, 1e-8, 1e-8, 1e-6)
        session_drift_fit(  # ... and the fit with the tracker's drift (two frames)
            6 if not axis.any() else 4, R_cw.T.copy(), np.zeros(3), axis,
            np.array([0, 0, 1, 1], np.int64), np.ascontiguousarray([R_cw.T, R_cw.T]),
            np.stack([cam_from_world.inverse().t] * 2), np.stack([K, K]), scorer.centers,
            scorer.duals, scorer.frames, np.ascontiguousarray(ellipses.sample(16)),
            np.eye(12, 6), np.eye(6), 1, 1, 1e-3, 1e-6, 16 / 5, 1e12, 0.01)
    singular(np.eye(6), 1e12)
    point_sigma(1.0, 16, 6.0, 16 / 5)
    rigid_from_points(centers[None, :3], centers[None, 1:])  # the three-pair alignments
    depths_on_rays(np.zeros((1, 3, 3)), np.eye(3)[None], centers[None, :3], np.ones((1, 3)))
    bases = np.array([0, 4], np.int64)
    session_exact(R_cw.T[None].copy(), np.zeros((1, 3)), R_cw.T[None].copy(),
                  cam_from_world.inverse().t[None].copy(), K[None].copy(), bases, bases, bases,
                  scorer.pairs, scorer.det_params, scorer.det_box, scorer.centers, scorer.duals,
                  scorer.frames, 0.1)
    return time.perf_counter() - start

"""Inputs, options and reports of the pose layer (plain data, no behaviour beyond checks)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.rigid import Rigid3
from service.geometry.types import BoolArray, FloatArray, as_float_array

IntArray = npt.NDArray[np.int64]


class FailureReason(StrEnum):
    """Stable reason codes of a pose report that did not localize."""

    NO_OBJECTS_DETECTED = "no_objects_detected"
    TOO_FEW_CORRESPONDENCES = "too_few_correspondences"
    NO_CONSISTENT_POSE = "no_consistent_pose"
    INSUFFICIENT_EVIDENCE = "insufficient_evidence"  # the inliers could be chance
    IMPLAUSIBLE_POSE = "implausible_pose"  # inliers behind the camera, camera in an object,
    # under the map's floor (on the far side of the objects' support), or outside its
    # location prior
    AMBIGUOUS = "ambiguous"  # a distinct pose explains the detections nearly as well
    LABELS_INCONSISTENT = "labels_inconsistent"  # other objects than the labels name fit
    # the detections clearly better
    PRIOR_INCONSISTENT = "prior_inconsistent"  # a free pose explains the detections better
    # and lies outside the orientation or gravity prior
    INVALID_INPUT = "invalid_input"


class Solver(StrEnum):
    """The minimal solver that produced the winning hypothesis."""

    P1E = "p1e"
    P2E = "p2e"
    P3P = "p3p"
    GRAVITY = "gravity"  # two objects, roll and pitch from gravity
    GRAVITY_1E = "gravity_1e"  # one object, roll and pitch from gravity, yaw scanned


@dataclass(frozen=True, eq=False)
class PoseProblem:
    """One frame's correspondence problem.

    Attributes:
        ellipses: (D,) detected ellipses, undistorted px.
        detection_labels: (D,) integer labels of the detections.
        ellipsoids: (M,) the scene's ellipsoids (world frame).
        object_labels: (M,) their labels (same label space as the detections).
        K: (3, 3) intrinsics of the undistorted pixels.
        up: (3,) the scene's vertical (P2E's zero-roll assumption uses it).
        pair_ellipses: optional (D, M): the ellipse of detection d *as object m* — what a
            predictor with one head per object gives (the paper's one network per object),
            so that two objects of one label each get their own 3D-aware ellipse. Without
            it every pair of a detection uses ``ellipses[d]``.
        image_size: (width, height) px of the frame, for the significance test's null
            model; None: twice the principal point.
        ceiling: height along ``up`` that cameras stay below (m), if the map has one.
        floor: height along ``up`` of the scene's floor (m), if it has one: a pose with the
            camera below it is implausible.
    """

    ellipses: Ellipse
    detection_labels: IntArray
    ellipsoids: Ellipsoid
    object_labels: IntArray
    K: FloatArray
    up: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    pair_ellipses: Ellipse | None = None
    image_size: tuple[float, float] | None = None
    floor: float | None = None
    ceiling: float | None = None

    def __post_init__(self) -> None:
        labels = np.asarray(self.detection_labels, dtype=np.int64).reshape(-1)
        objects = np.asarray(self.object_labels, dtype=np.int64).reshape(-1)
        if self.ellipses.shape != labels.shape:
            raise ValueError("detection_labels: one label per ellipse")
        if self.ellipsoids.shape != objects.shape:
            raise ValueError("object_labels: one label per ellipsoid")
        if (self.pair_ellipses is not None
                and self.pair_ellipses.shape != (*labels.shape, *objects.shape)):
            raise ValueError("pair_ellipses: need one ellipse per (detection, ellipsoid)")
        up = as_float_array(self.up, (3,), "up")
        if np.linalg.norm(up) < 1e-9:
            raise ValueError("up: must be a non-zero vector")
        object.__setattr__(self, "detection_labels", labels)
        object.__setattr__(self, "object_labels", objects)
        object.__setattr__(self, "K", as_float_array(self.K, (3, 3), "K"))
        object.__setattr__(self, "up", up / np.linalg.norm(up))

    @property
    def num_detections(self) -> int:
        """D."""
        return int(self.detection_labels.shape[0])

    def pair_ellipse(self, pairs: IntArray) -> Ellipse:
        """The observed ellipse (...,) of each pair (..., 2) ``[detection, ellipsoid]``."""
        if self.pair_ellipses is None:
            return self.ellipses[pairs[..., 0]]
        return self.pair_ellipses[pairs[..., 0], pairs[..., 1]]

    def pair_params(self, pairs: IntArray) -> FloatArray:
        """:meth:`pair_ellipse` as params rows (..., 5) ``[cx, cy, a, b, angle]`` (cheaper)."""
        if self.pair_ellipses is None:
            return self.ellipses.as_params()[pairs[..., 0]]
        return self.pair_ellipses.as_params()[pairs[..., 0], pairs[..., 1]]

    def pair_valid(self) -> BoolArray:
        """(D, M) whether the ellipse of each (detection, ellipsoid) pair is usable."""
        if self.pair_ellipses is None:
            return np.broadcast_to(self.ellipses.valid[:, None],
                                   (self.num_detections, len(self.ellipsoids)))
        return np.asarray(self.pair_ellipses.valid)


@dataclass(frozen=True)
class LocationPrior:
    """Where the camera is known to be: within ``radius_m`` of ``position`` (world, m)."""

    position: FloatArray
    radius_m: float

    def __post_init__(self) -> None:
        position = as_float_array(self.position, (3,), "location_prior.position")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError("location_prior.radius_m: must be finite and > 0")
        object.__setattr__(self, "position", position)


@dataclass(frozen=True)
class PoseOptions:
    """Options of :func:`service.pose.estimate.estimate_pose`.

    Attributes:
        min_inlier_iou: a detection is an inlier when the IoU of its ellipse with the
            projection of its matched ellipsoid reaches this.
        refine: refine the best hypothesis on all its inliers.
        orientation_prior_sigma_deg: spread of the orientation prior; 0 means exact (P1E
            refines the position only), > 0 lets the refinement correct the orientation
            within about that spread.
        levelset_sigma: expected noise of one level-set residual; weighs the orientation
            prior against the image evidence.
        max_exhaustive: visit every minimal sample when there are at most this many.
        max_enumerated: above ``max_exhaustive`` and up to this many, visit them in a
            seeded random order until the adaptive stopping rule is met (sampling without
            replacement); above, sample at random with replacement.
        max_iterations: cap on random samples.
        confidence: RANSAC stopping confidence.
        rescore_top_k: hypotheses re-scored with the exact ellipse IoU after the box-IoU
            pre-score.
        max_p2e_samples: P2E costs milliseconds a sample (a 1-D search with re-scans; see
            ``make bench-pose``), so at most this many pairs of pairs are tried (all of them
            when there are fewer).
        seed: random seed of the sampler.
        max_log10_nfa: a pose is kept only when the expected number of poses at least as
            well supported by chance (:mod:`service.pose.significance`) is at most
            ``10 ** max_log10_nfa``; ``inf`` keeps every consistent pose. -2 was calibrated
            in ``make bench-pose``: no random-detection frame (20-256 of them) passes it,
            while frames with 3-5 true detections among as many spurious ones keep
            their localization rate (see ``bench/results/pose.md``).
        gravity_sigma_deg: spread of a gravity measurement (a phone's accelerometer at rest
            is good to a few tenths of a degree); the refinement keeps the pose's gravity
            within about that of the measured one.
        guided: when there are more minimal samples than ``max_exhaustive``, visit only
            those whose pairs can be true together (depth from size,
            :mod:`service.pose.consistency`) instead of drawing among all.
        verify: check the answer against its alternatives (a distinct pose nearly as good,
            another assignment of the labels, a free pose the prior contradicts) and refuse
            it when one wins or ties (:func:`service.pose.estimate.estimate_pose`).
        ambiguity_ratio: a distinct plausible pose whose misfit (``Σ 1 - IoU``) is within
            this many times the winner's makes the answer ``ambiguous``.
        labels_margin: a label-blind assignment must score this much more (relative) than
            the labelled answer to refute its labels.
        solvers: without a prior or gravity, the solvers to try in order (each needs its
            minimal sample: P3P three detections, P2E two); None: P3P then P2E from three
            detections, P2E from two. ``(Solver.P2E,)`` is the paper's full-pose solver.
    """

    min_inlier_iou: float = 0.5
    refine: bool = True
    orientation_prior_sigma_deg: float = 0.0
    levelset_sigma: float = 0.05
    max_exhaustive: int = 100
    max_enumerated: int = 20000
    max_iterations: int = 5000
    confidence: float = 0.999
    rescore_top_k: int = 4
    max_p2e_samples: int = 12
    seed: int = 0
    max_log10_nfa: float = -2.0
    gravity_sigma_deg: float = 0.5
    guided: bool = True
    verify: bool = True
    ambiguity_ratio: float = 1.5
    labels_margin: float = 0.05
    solvers: tuple[Solver, ...] | None = None

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first option out of range."""
        checks = [
            (0.0 < self.min_inlier_iou <= 1.0, "min_inlier_iou must be in (0, 1]"),
            (self.orientation_prior_sigma_deg >= 0, "orientation_prior_sigma_deg must be >= 0"),
            (self.levelset_sigma > 0, "levelset_sigma must be > 0"),
            (self.max_exhaustive >= 0, "max_exhaustive must be >= 0"),
            (self.max_enumerated >= 0, "max_enumerated must be >= 0"),
            (self.max_iterations >= 1, "max_iterations must be >= 1"),
            (0.0 < self.confidence < 1.0, "confidence must be in (0, 1)"),
            (self.rescore_top_k >= 1, "rescore_top_k must be >= 1"),
            (self.max_p2e_samples >= 1, "max_p2e_samples must be >= 1"),
            (not math.isnan(self.max_log10_nfa), "max_log10_nfa must not be NaN"),
            (self.gravity_sigma_deg > 0, "gravity_sigma_deg must be > 0"),
            (self.ambiguity_ratio >= 0, "ambiguity_ratio must be >= 0"),
            (self.labels_margin >= 0, "labels_margin must be >= 0"),
            (self.solvers is None or (len(self.solvers) > 0 and set(self.solvers) <= {
                Solver.P3P, Solver.P2E}), "solvers must be None or a non-empty tuple of "
             "Solver.P3P and Solver.P2E"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"PoseOptions: {message}")


@dataclass(frozen=True)
class PoseCovariance:
    """Spread of a pose: covariances of the camera centre (m², world) and rotation (rad²).

    ``rotation`` is the covariance of the rotation vector ω (``R_cw = exp([ω]×) R̂_cw``, the
    camera frame); ``noise_px`` is the ellipse noise the fit's residuals imply.
    """

    position: FloatArray
    rotation: FloatArray
    noise_px: float

    @property
    def position_std_m(self) -> float:
        """1-sigma radius of the position: ``sqrt(trace)``."""
        return float(np.sqrt(max(np.trace(self.position), 0.0)))

    @property
    def orientation_std_deg(self) -> float:
        """1-sigma radius of the rotation vector, degrees."""
        return float(np.degrees(np.sqrt(max(np.trace(self.rotation), 0.0))))


@dataclass(frozen=True, eq=False)
class PoseReport:
    """The outcome of one pose estimation; never ``None`` fields on success.

    Attributes:
        success: whether a consistent pose was found.
        cam_from_world: the pose (identity when not successful).
        solver: the minimal solver of the winning hypothesis, if any.
        inlier_mask: (D,) detections explained by the pose.
        matches: (D,) index of the ellipsoid matched to each detection, -1 for none.
        ious: (D,) IoU of each detection with its matched ellipsoid's projection (0 if none).
        score: sum of the inliers' IoUs.
        num_hypotheses: how many poses were scored.
        refined: whether the refinement ran and was kept.
        failure_reason: why not, when not successful.
        log10_nfa: log10 of the number of false alarms of the pose (how many poses this
            well supported chance would give); NaN when no pose was tested.
        covariance: the pose's first-order spread (successful reports only).
    """

    success: bool
    cam_from_world: Rigid3
    solver: Solver | None
    inlier_mask: BoolArray
    matches: IntArray
    ious: FloatArray
    score: float
    num_hypotheses: int
    refined: bool
    failure_reason: FailureReason | None
    log10_nfa: float = float("nan")
    covariance: PoseCovariance | None = None

    @property
    def num_inliers(self) -> int:
        """How many detections the pose explains."""
        return int(np.count_nonzero(self.inlier_mask))

    @property
    def mean_iou(self) -> float:
        """Mean IoU over the inliers (0 without inliers)."""
        return float(self.ious[self.inlier_mask].mean()) if self.num_inliers else 0.0

    @classmethod
    def failure(cls, reason: FailureReason, num_detections: int,
                num_hypotheses: int = 0, log10_nfa: float = float("nan")) -> PoseReport:
        """A report that did not localize."""
        return cls(False, Rigid3.identity(), None, np.zeros(num_detections, bool),
                   -np.ones(num_detections, np.int64), np.zeros(num_detections), 0.0,
                   num_hypotheses, False, reason, log10_nfa)

"""The use case: one alignment of a session's frames, checked, within the caller's limits."""

from __future__ import annotations

import math

import numpy as np

from service.geometry.types import FloatArray
from service.pose.session.checks import (
    FREE_BLIND_INLIERS,
    _labels_contradicted,
    _mirror_fits_better,
    _richest,
    _tracker_contradicted,
    _up_contradicted,
)
from service.pose.session.frames import MAX_FRAMES, SessionFrame, SessionReport, _Frames
from service.pose.session.hypotheses import PLACED_SEARCH
from service.pose.session.search import _aligned
from service.pose.types import (
    FailureReason,
    LocationPrior,
    PoseOptions,
)

#: The default limits of the answer's spread (its last camera's 1-sigma position radius,
#: m, and rotation, deg): an answer less precise is refused (``insufficient_evidence``).
#: An AR session is aligned right within 5 cm and 2° (docs/conventions.md); the limits are
#: 0.8 of those, for a spread that describes the errors (its covariance's Mahalanobis
#: distances as χ²₃'s, :data:`~service.pose.session.fit.RESIDUAL_CORRELATION`). A refusal
#: costs a session little (its next frame brings more evidence), an answer beyond them
#: places the app's content wrong. On the answers of ``make bench-session-limits`` (1000
#: venue walks, seeds 0-9; 800 sessions of the bundled maps, seeds 0-1; with
#: ``session_up`` / without; 12-25 03:58), right / wrong in %:
#:
#: ==============================  ===========  ===========  ===========  =============
#: limits                          venue, up    venue, none  bundled, up  bundled, none
#: ==============================  ===========  ===========  ===========  =============
#: 5 cm, 2°                        92.5 / 1.7   85.5 / 1.7   99.4 / 0.2   92.6 / 2.1
#: 4 cm, 1.6°                      90.9 / 0.8   84.0 / 1.2   99.4 / 0.1   90.2 / 1.2
#: 3.5 cm, 1.4°                    89.8 / 0.6   82.8 / 0.9   99.4 / 0.1   88.0 / 0.6
#: 3.5 cm, 1.4°, narrower spread   89.5 / 0.9   80.7 / 1.5   99.2 / 0.1   90.1 / 1.5
#: ==============================  ===========  ===========  ===========  =============
#:
#: (The last row: the default until 12-25, with the spread of 5 components an ellipse,
#: 1.2-1.3 times too narrow in variance, and before the search's changes of that day.)
MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG = 0.04, 1.6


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
    report, rigid = _searched(data, up_s, options)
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
        richest, reach, on_them = _richest(frames, rigid, data.reach)
        if _mirror_fits_better(richest, up_s, options, on_them, reach):
            return SessionReport.failure(FailureReason.IMPLAUSIBLE_POSE,
                                         report.num_hypotheses, report.log10_nfa)
        if (up_s is not None or rigid.num_inliers <= FREE_BLIND_INLIERS) and \
                _labels_contradicted(richest, up_s, options, on_them, reach):
            return SessionReport.failure(FailureReason.LABELS_INCONSISTENT,
                                         report.num_hypotheses, report.log10_nfa)
    if report.success and up_s is not None and options.verify and _up_contradicted(
            data, up_s, options, rigid, report.num_inliers):
        return SessionReport.failure(FailureReason.PRIOR_INCONSISTENT, report.num_hypotheses,
                                     report.log10_nfa)
    return report


def _searched(data: _Frames, up_s: FloatArray | None, options: PoseOptions
              ) -> tuple[SessionReport, SessionReport]:
    """The search's answer and its rigid fit (:func:`~.search._aligned`).

    With ``session_up``, where no hypothesis of the main search passes the test, the pairs
    placed at the session's yaws (:data:`~.hypotheses.PLACED_SEARCH`) are searched too:
    only sessions refused pay for it.
    """
    report, rigid = _aligned(data, up_s, options)
    if up_s is not None and report.failure_reason in (FailureReason.INSUFFICIENT_EVIDENCE,
                                                       FailureReason.NO_CONSISTENT_POSE):
        return _aligned(data, up_s, options, PLACED_SEARCH)
    return report, rigid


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

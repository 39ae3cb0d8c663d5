"""The checks an answered session passes: its up, its tracker, its labels, its mirror.

Each runs the search again on a variant of the session (:data:`CHECK_SEARCH`,
:data:`MIRROR_SEARCH`) or poses frames alone, and refuses the answer it contradicts.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.rigid import (
    rotation_angle_deg,
)
from service.geometry.types import FloatArray
from service.pose.estimate import (
    estimate_pose,
    mirrored_problem,
)
from service.pose.session.fit import DRIFT_STEP_DEG, DRIFT_STEP_M
from service.pose.session.frames import SessionFrame, SessionReport, _Frames
from service.pose.session.hypotheses import _exact, _Search, _up_rotation
from service.pose.session.search import _align, _fit, _inliers
from service.pose.types import (
    LocationPrior,
    PoseOptions,
)

#: How far a frame posed alone may be from the answer's camera of that frame before its
#: tracker pose is contradicted (:func:`_tracker_contradicted`): a gross error of one frame
#: (10 cm, 5°, ``make bench-venue``'s) plus, per frame back from the last, the contract's
#: drift (1 cm and 0.5°: three times :data:`DRIFT_STEP_M`, :data:`DRIFT_STEP_DEG`).
TRACKER_SLACK_M, TRACKER_SLACK_DEG = 0.10, 5.0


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


#: A tilt of ``session_up`` beyond this squared Mahalanobis distance (two degrees of
#: freedom: p = 0.01) in the 6-degree refinement is significant. On 2400 generated sessions
#: (``bench/session.py``'s, seeds 0-5, both maps) with ``session_up`` turned 10°, 25 were
#: answered beyond 10 cm with p = 0.001 (13.8), 16 with this, 11 with p = 0.05 (6.0); of the
#: 2379 answered right with the true up, this refuses 3 more, p = 0.05 6. (With p = 0.001
#: and a spread 1.15 times narrower, before :func:`_point_sigma`, 12 of the first 1200.)
TILT_CHI2 = 9.21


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


def _richest(frames: list[SessionFrame], report: SessionReport,
             reach: list[LocationPrior | None]
             ) -> tuple[list[SessionFrame], list[LocationPrior | None], SessionReport]:
    """The :data:`CHECK_FRAMES` frames of most detections (the latest first), in order.

    Also their ``reach`` (the session's, per frame: the location prior holds the session's
    last camera, which the kept frames may not include), and ``report`` restricted to them
    (matches, IoUs, inliers and their mean IoU; its alignment and significance unchanged):
    what the mirror and label checks compare with.
    """
    if len(frames) <= CHECK_FRAMES:
        return frames, reach, report
    order = sorted(range(len(frames)), key=lambda i: (-frames[i].problem.num_detections, -i))
    keep = sorted(order[:CHECK_FRAMES])
    matches = [report.matches[i] for i in keep]
    ious = [report.ious[i] for i in keep]
    inliers = _inliers(matches)
    total = float(sum(v[m >= 0].sum() for v, m in zip(ious, matches, strict=True)))
    return [frames[i] for i in keep], [reach[i] for i in keep], replace(
        report, matches=matches, ious=ious, num_inliers=inliers,
        mean_iou=total / max(inliers, 1))


def _labels_contradicted(frames: list[SessionFrame], up_s: FloatArray | None,
                         options: PoseOptions, report: SessionReport,
                         reach: list[LocationPrior | None]) -> bool:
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
    other = _align(_Frames.within(blind, reach), up_s, replace(options, verify=False,
                                                    max_log10_nfa=math.inf), CHECK_SEARCH)
    if not other.success:
        return False
    same = all(np.array_equal(a[a >= 0], b[a >= 0])
               for a, b in zip(report.matches, other.matches, strict=True))
    return not same and other.num_inliers * other.mean_iou > \
        report.num_inliers * report.mean_iou * (1 + options.labels_margin)


def _mirror_fits_better(frames: list[SessionFrame], up_s: FloatArray | None,
                        options: PoseOptions, report: SessionReport,
                        reach: list[LocationPrior | None]) -> bool:
    """Whether every frame flipped left-right aligns clearly better: a mirrored session.

    As for one frame (:func:`~service.pose.estimate.mirrored_problem`): a flipped
    alignment scoring ``labels_margin`` more and less likely by chance refuses the answer.
    """
    flipped = _Frames.within([SessionFrame(mirrored_problem(f.problem), f.session_from_cam)
                              for f in frames], reach)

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

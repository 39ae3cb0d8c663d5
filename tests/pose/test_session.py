"""AR sessions: one alignment from several frames of one or two objects each.

Frames of the bundled demo map (exact ellipses with 1 px of noise, ``tooling.views``),
a random session frame and the tracker's exact poses; the alignment must be right with
and without ``session_up`` where the frames alone are too few, and hostile sessions
(mirrored, random ellipses) must not align.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.pose.estimate import estimate_pose, pose_candidates
from service.pose.refine import _drift_linearized, _drift_residuals
from service.pose.session import (
    MAX_FRAMES,
    MAX_ORIENTATION_STD_DEG,
    MAX_POSITION_STD_M,
    SessionFrame,
    SessionReport,
    align_session,
)
from service.pose.session import checks as checks_module
from service.pose.session import hypotheses as hypotheses_module
from service.pose.session import search as search_module
from service.pose.session.checks import CHECK_FRAMES, _richest
from service.pose.session.fit import (
    _Drift,
    _drift_parameters,
    _params_to_alignment,
    _refine,
    _refine_with_drift,
    _Rows,
)
from service.pose.session.frames import _Frames
from service.pose.session.hypotheses import (
    MAX_COUPLES,
    MAX_PLACED,
    MAX_TRIPLES,
    _agreeing_triples,
    _exact,
    _session_centres,
    _sized_centres,
    _three_pair_alignments,
    _two_pair_alignments,
)
from service.pose.session.search import _by_plausibility, _grown
from service.pose.types import FailureReason, LocationPrior, PoseOptions, PoseProblem
from service.scene.scene_map import load_scene_map
from tooling.cameras import VGA
from tooling.odometry import Odometry, drift_step
from tooling.venue import Venue, VenueWalk, crowded_session, make_venue
from tooling.views import Frame, frames_of, mirrored

ROOT = Path(__file__).resolve().parents[2]
SCENE = load_scene_map(ROOT / "scene_maps" / "demo.json")


def session(seed: int, n: int = 6, per_frame: int = 1
            ) -> tuple[list[Frame], list[SessionFrame], Rigid3, np.ndarray]:
    """``n`` views keeping ``per_frame`` objects each, tracked in a random session frame."""
    rng = np.random.default_rng(seed)
    views = frames_of(SCENE, n, rng)
    session_from_map = Rigid3(Rotation.random(random_state=seed).as_matrix(),
                              rng.normal(size=3))
    frames = []
    for v in views:
        keep = np.arange(per_frame)
        frames.append(SessionFrame(v.problem(v.ellipses[keep], v.labels[keep]),
                                   session_from_map * v.cam_from_world.inverse()))
    return views, frames, session_from_map, session_from_map.R @ SCENE.up


def last_error(report: SessionReport, views: list[Frame]) -> tuple[float, float]:
    assert report.success and report.last_cam_from_map is not None
    est, truth = report.last_cam_from_map, views[-1].cam_from_world
    return (float(np.linalg.norm(est.inverse().t - truth.inverse().t)),
            rotation_angle_deg(est.R, truth.R))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_object_a_frame_aligns_with_session_up(seed: int) -> None:
    views, frames, session_from_map, up = session(seed)
    assert not any(estimate_pose(f.problem).success for f in frames)  # too few alone
    report = align_session(frames, up)
    assert report.solver == "session_up" and report.log10_nfa <= -2
    position, angle = last_error(report, views)
    assert position < 0.02 and angle < 1.0
    assert report.map_from_session is not None
    found = report.map_from_session * session_from_map
    assert rotation_angle_deg(found.R, np.eye(3)) < 1.0 and np.linalg.norm(found.t) < 0.05


def test_two_objects_a_frame_align_in_six_degrees_without_up() -> None:
    views, frames, _, _ = session(3, n=5, per_frame=2)
    report = align_session(frames)
    assert report.solver == "frame_lifted"
    position, angle = last_error(report, views)
    assert position < 0.02 and angle < 1.0


@pytest.mark.parametrize("view", [2, 4])
def test_a_frame_that_cannot_tell_two_poses_apart_gives_both(view: int) -> None:
    """Without ``session_up``: one frame sees the tabletop's two objects of one label, the
    others one other object each. Alone, that frame's best pose swaps the two (its only
    other evidence is their shapes); the session lifts its poses that it cannot tell apart
    too, and the other frames choose."""
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    assert scene.category_ids[0] == scene.category_ids[1]
    rng = np.random.default_rng(38)
    views = frames_of(scene, 8, rng)
    session_from_map = Rigid3(Rotation.random(random_state=38).as_matrix(), rng.normal(size=3))
    frames = []
    for i in [*(i for i in range(8) if i != view), view]:
        v, seen = views[i], list(views[i].objects)
        others = [k for k, o in enumerate(seen) if o not in (0, 1)]
        keep = np.array([seen.index(0), seen.index(1)] if i == view else [others[i % len(others)]])
        frames.append(SessionFrame(v.problem(v.ellipses[keep], v.labels[keep]),
                                   session_from_map * v.cam_from_world.inverse()))
    truth = views[view].cam_from_world
    alone = estimate_pose(frames[-1].problem, PoseOptions(verify=False, max_log10_nfa=np.inf))
    assert alone.success and np.linalg.norm(alone.cam_from_world.inverse().t -
                                            truth.inverse().t) > 0.05
    candidates = pose_candidates(frames[-1].problem, PoseOptions())
    assert len(candidates[0]) >= 2
    report = align_session(frames)
    assert report.success and report.solver == "frame_lifted"
    position, angle = last_error(report, [views[view]])
    assert position < 0.02 and angle < 1.0


def test_the_label_blind_check_runs_without_up_only_for_few_inliers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without ``session_up`` the label-blind search (P2E over every pair of objects) runs
    only for answers of at most FREE_BLIND_INLIERS inliers; with it, always."""
    calls: list[bool] = []
    original = checks_module._labels_contradicted

    def spy(frames, up_s, *rest):  # type: ignore[no-untyped-def]
        calls.append(up_s is not None)
        return original(frames, up_s, *rest)

    monkeypatch.setattr("service.pose.session.align._labels_contradicted", spy)
    _, frames, _, up = session(3, n=5, per_frame=2)
    free = align_session(frames)
    assert free.success and free.num_inliers > checks_module.FREE_BLIND_INLIERS and calls == []
    assert align_session(frames, up).success and calls == [True]
    _, few, _, _ = session(3, n=2, per_frame=2)
    report = align_session(few)
    assert report.success and report.num_inliers <= checks_module.FREE_BLIND_INLIERS
    assert calls == [True, False]


def test_the_hypotheses_are_refined_plausible_ones_first() -> None:
    """A higher-scoring alignment that puts the cameras under the map's floor comes after
    the plausible one; an implausible one alone still comes (refused later)."""
    _, frames, session_from_map, _ = session(0)
    data = _Frames.of(frames)
    truth = session_from_map.inverse()  # map_from_session
    assert SCENE.floor is not None
    under = np.max([(f.session_from_cam.t @ truth.R.T + truth.t) @ SCENE.up for f in frames])
    sunk = truth.t - (under - SCENE.floor + 1.0) * SCENE.up  # every camera 1 m under the floor
    R = np.stack([truth.R, truth.R])
    t = np.stack([sunk, truth.t])
    _, matches, _ = _exact(data, R, t, PoseOptions().min_inlier_iou)
    assert list(_by_plausibility(data, R, t, np.array([2.0, 1.0]), matches)) == [1, 0]
    assert list(_by_plausibility(data, R[:1], t[:1], np.array([2.0]),
                                 [m[:1] for m in matches])) == [0]


@functools.cache
def _venue(seed: int) -> Venue:
    """The thousand-object venue of a seed (its arrays are only read)."""
    return make_venue(np.random.default_rng(seed))


def _venue_walk(seed: int, k: int) -> VenueWalk:
    """Walk ``k`` of a venue seed's walks, as ``make bench-session`` draws them (drifting
    1 cm and 0.5° a frame)."""
    rng = np.random.default_rng(seed + 1)
    return [VenueWalk(_venue(seed), rng, 0.01, 0.5) for _ in range(k + 1)][k]


def test_pairs_placed_at_the_sessions_yaw_sit_where_their_objects_are() -> None:
    """A venue walk with ``session_up`` (seed 0, walk 11; detections 1, 1, 2): P1E at each
    frame's own yaw 0 places its true pairs' objects 0.2-1.2 m off (an elongated object's
    outline, and so its depth, depends on the yaw it is seen at), too far for the
    offsets' test; at the session's true yaw, three of the four within 0.2 m (the fourth,
    small at 6.5 m, 1.3 m off either way)."""
    walk = _venue_walk(0, 11)
    data = _Frames.of(walk.frames, walk.location)
    up = walk.session_up / np.linalg.norm(walk.session_up)
    up_m = data.frames[0].problem.up
    turn = hypotheses_module._up_rotation(up, up_m)
    true_yaw = float(Rotation.from_matrix(walk.map_from_session.R @ turn.T).as_rotvec() @ up_m)
    session_from_map = walk.map_from_session.inverse()

    def errors(yaw: float | None) -> list[float]:
        q = _session_centres(data, up, yaw)
        out = []
        for i, objects in enumerate(walk.objects):
            for d, o in enumerate(objects):
                j = np.flatnonzero((q.frame == i) & (q.detection == d) & (q.obj == o))
                assert len(j) == 1
                truth = session_from_map.R @ q.centre_map[j[0]] + session_from_map.t
                out.append(float(np.linalg.norm(q.centre_session[j[0]] - truth)))
        return out

    at_zero, at_truth = errors(None), errors(true_yaw)
    assert sum(e < 0.2 for e in at_zero) == 0
    assert sum(e < 0.25 for e in at_truth) == 3


def test_a_session_refused_at_its_frames_yaw_0_is_searched_at_the_sessions_yaws() -> None:
    """The same walk: no hypothesis of the main search passes the test; the pairs placed
    at 8 yaws of the session (``PLACED_SEARCH``) align it right."""
    walk = _venue_walk(0, 11)
    data = _Frames.of(walk.frames, walk.location)
    first = search_module._aligned(data, walk.session_up / np.linalg.norm(walk.session_up),
                                   PoseOptions())[0]
    assert first.failure_reason is FailureReason.INSUFFICIENT_EVIDENCE
    assert hypotheses_module.PLACED_SEARCH.yaws == 8
    _assert_right(align_session(walk.frames, walk.session_up, location=walk.location), walk)


def test_the_next_hypothesis_is_tried_when_the_best_fails_the_test() -> None:
    """A venue walk without ``session_up`` (seed 0, walk 7; detections 1, 2, 1, 1): its
    best-scoring hypothesis fails the test; a later one fits all five detections, 4.7 cm
    off, with a spread (7.9 cm) the default limits refuse. (Walk 50 was the example until
    the three-pair hypotheses' depths were made exact: its best now passes.)"""
    walk = _venue_walk(0, 7)
    data = _Frames.of(walk.frames, walk.location)
    once = replace(hypotheses_module.MAIN_SEARCH, tries=1)
    first = search_module._aligned(data, None, PoseOptions(), once)[0]
    assert first.failure_reason is FailureReason.INSUFFICIENT_EVIDENCE
    assert hypotheses_module.MAIN_SEARCH.tries > 1
    report = align_session(walk.frames, None, None, walk.location, math.inf, math.inf)
    _assert_right(report, walk)
    assert report.num_inliers == 5
    refused = align_session(walk.frames, None, location=walk.location)
    assert refused.failure_reason is FailureReason.INSUFFICIENT_EVIDENCE


def test_a_fit_that_fails_the_test_is_fitted_again_from_what_it_overlaps() -> None:
    """A venue walk without ``session_up`` (seed 1, walk 19; detections 2, 1, 1, 1, 1, 2):
    its best hypothesis matches four detections and so does its fit, short of the test;
    fitted again from the seven that fit overlaps by ``GROW_IOU``, it passes and answers
    right. (Refitting from the hypothesis's loose matches instead is tried only for fits
    of the sample alone.)"""
    walk = _venue_walk(1, 19)
    data = _Frames.of(walk.frames, walk.location)
    once = replace(hypotheses_module.MAIN_SEARCH, tries=1)
    report = search_module._aligned(data, None, PoseOptions(), once)[0]
    assert report.success and report.num_inliers >= 7
    _assert_right(align_session(walk.frames, None, location=walk.location), walk)


def test_a_fit_of_the_sample_alone_is_grown_from_what_it_overlaps() -> None:
    """A venue walk without ``session_up`` (seed 2, walk 68; detections 1, 2, 1): its best
    hypothesis, 13 cm off, matches three detections, and so does what it overlaps loosely;
    their fit is 2.5 cm off, and grown from what *it* overlaps it matches all four and
    passes the test. (Grown only from the hypothesis, the walk was refused.)"""
    walk = _venue_walk(2, 68)
    report = align_session(walk.frames, None, location=walk.location)
    _assert_right(report, walk)
    assert report.num_inliers == 4


def test_a_distinct_rival_that_explains_more_is_the_answer() -> None:
    """A venue walk without ``session_up`` (seed 2, walk 21; detections 2, 1, 1, 1, 2, 2):
    the first hypothesis to pass the test fits seven detections 6 cm off, leaving a frame's
    two unmatched; a rival farther than ``DISTINCT_M`` from it, fitted with the drift,
    matches all nine and misfits less. The walk was refused as ambiguous; the rival, tested
    in turn, is the answer."""
    walk = _venue_walk(2, 21)
    report = align_session(walk.frames, None, location=walk.location)
    _assert_right(report, walk)
    assert report.num_inliers == 9


def test_an_answer_that_left_its_rigid_fits_basin_is_tested_again() -> None:
    """A venue walk with ``session_up`` (seed 0, walk 78; detections 2, 2, 2): the first
    hypothesis to pass fits three detections 41 cm off; fitted with the drift it lands 1 cm
    from the truth on all six, but its spread came out at 8.8 cm and it was refused.
    Tested again from where it landed, its own rigid and drift fits give the significance
    and a spread of 1.7 cm."""
    walk = _venue_walk(0, 78)
    report = align_session(walk.frames, walk.session_up, location=walk.location)
    _assert_right(report, walk)
    assert report.num_inliers == 6
    assert report.position_std_m is not None and report.position_std_m < 0.03


def test_the_triples_that_agree_best_are_tried_first() -> None:
    """A venue walk without ``session_up`` (seed 2, walk 24; detections 2, 1, 2, 1, 2, 1,
    1) has 10,583 triples of pairs whose offsets agree, 99 of them true: the first
    :data:`MAX_TRIPLES` of them in the pairs' order hold none, and the walk was refused.
    Ranked by how well their offsets agree, the kept ones hold 35, and the walk is answered
    right."""
    walk = _venue_walk(2, 24)
    data = _Frames.of(walk.frames, walk.location)
    q = _sized_centres(data).limited(MAX_PLACED)
    true = np.array([walk.objects[f][d] == o
                     for f, d, o in zip(q.frame, q.detection, q.obj, strict=True)])
    kept = _agreeing_triples(q)
    assert len(kept) == MAX_TRIPLES
    assert true[kept].all(axis=1).sum() >= 20
    _assert_right(align_session(walk.frames, None, location=walk.location), walk)


@pytest.mark.parametrize("off_axis_deg", [0.0, 15.0, 26.0])
def test_a_size_places_an_object_off_the_image_centre_at_its_distance(
        off_axis_deg: float) -> None:
    """A ball 10 cm across, 4 m away, imaged exactly: placed by its ellipse's size alone
    (``_sized_centres``) within 1 % of its distance, on the image's axis and off it, out
    to near the image's edge at 26° (where ``f r / sqrt(a b)`` alone placed it 15 % too
    near: the ellipse of a ball off the axis is larger, ``1 / cos^1.5`` of the angle)."""
    angle = np.radians(off_axis_deg)
    centre = 4.0 * np.array([np.sin(angle), 0.0, np.cos(angle)])  # camera = session frame
    ball = Ellipsoid(centre[None], np.full((1, 3), 0.05), np.eye(3)[None])
    ellipses = project_ellipsoids(ball, VGA.K, Rigid3(np.eye(3), np.zeros(3))).ellipses
    problem = PoseProblem(ellipses, np.zeros(1, np.int64), ball, np.zeros(1, np.int64),
                          VGA.K, image_size=(VGA.width, VGA.height))
    placed = _sized_centres(_Frames.of([SessionFrame(problem, Rigid3(np.eye(3),
                                                                     np.zeros(3)))]))
    assert len(placed.frame) == 1
    assert np.linalg.norm(placed.centre_session[0] - centre) < 0.01 * 4.0


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_one_object_a_frame_aligns_without_up_from_three_pairs(seed: int) -> None:
    """No frame sees two objects, so none poses alone; three single-object frames of
    distinct objects, each placed at the depth its size gives, align in 6 degrees (right:
    within 5 cm and 2°; one ellipse a frame of 1 px noise leaves about a degree)."""
    rng = np.random.default_rng(seed)
    views = frames_of(SCENE, 8, rng)
    session_from_map = Rigid3(Rotation.random(random_state=seed).as_matrix(),
                              rng.normal(size=3))
    frames = [SessionFrame(v.problem(v.ellipses[[i % len(v.objects)]],
                                     v.labels[[i % len(v.objects)]]),
                           session_from_map * v.cam_from_world.inverse())
              for i, v in enumerate(views)]
    assert all(f.problem.num_detections == 1 for f in frames)
    report = align_session(frames)
    assert report.success and report.solver == "frame_lifted", report.failure_reason
    position, angle = last_error(report, views)
    assert position < 0.05 and angle < 2.0


def test_mirrored_or_random_sessions_do_not_align() -> None:
    rng = np.random.default_rng(0)
    for seed in range(3):
        views, frames, _, up = session(seed, per_frame=2)
        flipped = [SessionFrame(v.problem(mirrored(f.problem.ellipses, True),
                                          f.problem.detection_labels), f.session_from_cam)
                   for v, f in zip(views, frames, strict=True)]
        report = align_session(flipped, up)
        if report.success:  # only if right: a mirror image of a near-planar layout
            assert last_error(report, views)[0] < 0.05
        fake = [SessionFrame(v.problem(Ellipse(rng.uniform([40, 40], [600, 440], (2, 2)),
                                               rng.uniform(8, 80, (2, 2)),
                                               rng.uniform(-1.5, 1.5, 2)),
                                       rng.choice(SCENE.category_ids, 2)),
                             f.session_from_cam) for v, f in zip(views, frames, strict=True)]
        assert not align_session(fake, up).success


def test_labels_swapped_in_every_frame_give_no_confident_wrong_alignment() -> None:
    # Each two-object frame with its labels exchanged: an alignment that explains the
    # swapped labels exists only with few inliers; the label-blind check refutes it.
    # Eight frames: the checks search the CHECK_FRAMES frames of most detections.
    for seed, n in [*((seed, 4) for seed in range(6)), (6, 8), (7, 8)]:
        views, frames, _, up = session(seed, n=n, per_frame=2)
        swapped = [SessionFrame(replace(f.problem,
                                        detection_labels=f.problem.detection_labels[::-1].copy()),
                                f.session_from_cam) for f in frames]
        report = align_session(swapped, up)
        if report.success:
            assert last_error(report, views)[0] < 0.1, seed


def test_the_checks_frames_are_the_richest_and_the_report_restricted_to_them() -> None:
    """The checks' frames, with their reach of the session's location prior (which holds
    the session's last camera, not the kept frames' last) and the report on them."""
    views, frames, _, up = session(3, n=7)
    two = [SessionFrame(v.problem(v.ellipses[:2], v.labels[:2]), f.session_from_cam)
           for v, f in zip(views[4:6], frames[4:6], strict=True)]
    frames[4:6] = two  # frames 4 and 5 see two objects, the others one
    report = align_session(frames, up)
    assert report.success
    reach: list[LocationPrior | None] = [LocationPrior(np.zeros(3), 1.0 + i)
                                         for i in range(len(frames))]
    kept, kept_reach, on_them = _richest(frames, report, reach)
    assert len(kept) == CHECK_FRAMES
    assert kept == [frames[i] for i in (3, 4, 5, 6)]  # the two-object ones, then the latest
    assert kept_reach == [reach[i] for i in (3, 4, 5, 6)]  # the session's, not recomputed
    assert [m.tolist() for m in on_them.matches] == [report.matches[i].tolist()
                                                      for i in (3, 4, 5, 6)]
    inliers = sum(int((m >= 0).sum()) for m in on_them.matches)
    assert on_them.num_inliers == inliers < report.num_inliers
    assert on_them.mean_iou == pytest.approx(sum(
        float(v[m >= 0].sum()) for v, m in zip(on_them.ious, on_them.matches, strict=True))
        / inliers)
    assert on_them.map_from_session is report.map_from_session


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_session_up_turned_10_degrees_is_refused(seed: int) -> None:
    # One object a frame: no frame can be posed alone, so only the answer refined in six
    # degrees of freedom can show that the evidence wants another up.
    _, frames, _, up = session(seed)
    axis = np.cross(up, [1.0, 0.0, 0.0])
    turned = Rotation.from_rotvec(np.radians(10.0) * axis / np.linalg.norm(axis)).apply(up)
    assert align_session(frames, up).success
    report = align_session(frames, turned)
    assert not report.success
    assert report.failure_reason in {FailureReason.PRIOR_INCONSISTENT, FailureReason.AMBIGUOUS}


def test_an_answer_less_precise_than_asked_is_refused() -> None:
    """The spread limits: the default answers a genuine session, a limit below its spread
    refuses it (``insufficient_evidence``), and infinite limits answer it as the default."""
    views, frames, _, up = session(0)
    answer = align_session(frames, up)
    assert answer.success and answer.position_std_m is not None
    assert answer.last_cam_from_map is not None
    assert answer.orientation_std_deg is not None
    assert answer.position_std_m <= MAX_POSITION_STD_M
    assert answer.orientation_std_deg <= MAX_ORIENTATION_STD_DEG
    for limits in ((0.5 * answer.position_std_m, 180.0),
                   (1.0, 0.5 * answer.orientation_std_deg)):
        refused = align_session(frames, up, None, None, *limits)
        assert refused.failure_reason is FailureReason.INSUFFICIENT_EVIDENCE
        assert refused.map_from_session is None
    free = align_session(frames, up, None, None, np.inf, np.inf)
    assert free.success and free.last_cam_from_map is not None
    assert np.allclose(free.last_cam_from_map.t, answer.last_cam_from_map.t)
    assert last_error(free, views)[0] < 0.03


def test_a_limit_only_refuses_the_answer_it_would_give_without() -> None:
    """``make bench-session-limits`` refuses the unlimited answers by each pair of limits
    (:func:`bench.session.limited_shares`) instead of aligning again: a limit must change
    nothing but that. On generated sessions with and without ``session_up``, the answer
    under limits is the unlimited one where its spread is within them, else refused."""
    from bench.session import Session, limited_shares
    from service.pose.session.align import _precise

    rng = np.random.default_rng(7)
    sessions = [Session(SCENE, rng) for _ in range(6)]
    limits = [(0.035, 1.4), (0.012, 0.6), (0.006, 0.4)]
    seen = set()
    for s in sessions:
        for up in (s.session_up, None):
            free = align_session(s.frames, up, None, None, np.inf, np.inf)
            for lim in limits:
                limited = align_session(s.frames, up, None, None, *lim)
                kept = free.success and _precise(free, *lim)
                seen.add(kept)
                assert limited.success is kept
                if kept:
                    assert limited.last_cam_from_map is not None
                    assert free.last_cam_from_map is not None
                    assert np.allclose(limited.last_cam_from_map.t, free.last_cam_from_map.t)
                else:
                    assert limited.map_from_session is None
    assert seen == {True, False}  # some answers kept, some refused
    right, wrong = limited_shares([(align_session(s.frames, None, None, None, np.inf, np.inf), s)
                           for s in sessions], (np.inf, np.inf))
    assert 0.5 <= right <= 1 and right + wrong <= 1


def test_the_position_covariance_is_the_spread_it_reports() -> None:
    """An answer's ``position_covariance`` (3, 3) is symmetric, positive definite, and its
    trace is ``position_std_m`` squared, with ``session_up`` and without."""
    from bench.session import Session

    rng = np.random.default_rng(11)
    answered = 0
    for s in [Session(SCENE, rng) for _ in range(4)]:
        for up in (s.session_up, None):
            r = align_session(s.frames, up, None, None, np.inf, np.inf)
            if not r.success or r.position_std_m is None:
                continue
            answered += 1
            cov = r.position_covariance
            assert cov is not None and cov.shape == (3, 3)
            assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov)[0] > 0
            assert np.isclose(np.sqrt(np.trace(cov)), r.position_std_m, rtol=1e-9)
    assert answered >= 4


def test_the_perfect_search_is_the_ceiling_of_the_real_one() -> None:
    """``make bench-session-limits``' perfect search (the answer's fit and test started at
    the truth on the true matches) is right at least as often as the search, with and
    without ``session_up``, and its answers carry their spread."""
    from bench.session import Session, _verdict
    from bench.session_limits import perfect_answer

    rng = np.random.default_rng(5)
    sessions = [Session(SCENE, rng) for _ in range(8)]
    for up in (True, False):
        real = [_verdict(align_session(s.frames, s.session_up if up else None, None, None,
                                       np.inf, np.inf), s)[0] for s in sessions]
        perfect = [perfect_answer(s, up) for s in sessions]
        best = [_verdict(r, s)[0] for r, s in zip(perfect, sessions, strict=True)]
        assert best.count("right") >= max(real.count("right"), 5)
        assert all(r.position_std_m is not None and r.position_covariance is not None
                   for r in perfect if r.success)


def test_the_calibration_statistic_tells_a_narrow_spread() -> None:
    """``make bench-session-limits``' calibration: errors drawn from the answers' own
    covariances give a median d² ratio near 1 and about 1 % beyond χ²₃'s 99 % quantile;
    covariances half as wide in variance give about 2 and far more beyond; answers beyond
    its radius (another basin) are left out."""
    from types import SimpleNamespace
    from typing import Any

    from bench.session_limits import CALIBRATION_RADIUS_M, calibration

    rng = np.random.default_rng(0)

    def runs(scale: float, gross: int = 0) -> list[tuple[SessionReport, Any]]:
        out: list[tuple[SessionReport, Any]] = []
        for i in range(2000 + gross):
            A = rng.normal(size=(3, 3)) * 0.01
            cov = A @ A.T + 1e-6 * np.eye(3)
            e = rng.multivariate_normal(np.zeros(3), cov)
            if i >= 2000:
                e = np.array([2 * CALIBRATION_RADIUS_M, 0.0, 0.0])
            truth = Rigid3(np.eye(3), rng.normal(size=3))
            report = SessionReport(True, Rigid3(np.eye(3), np.zeros(3)), None,
                                   last_cam_from_map=Rigid3(np.eye(3), truth.t + e).inverse(),
                                   position_std_m=float(np.sqrt(np.trace(cov * scale))),
                                   position_covariance=cov * scale)
            out.append((report, SimpleNamespace(last_truth=truth)))
        return out

    right = calibration(runs(1.0, gross=50))
    assert right["answers"] == 2000
    assert 0.9 < right["median_ratio"] < 1.1 and right["beyond_99"] < 0.02
    narrow = calibration(runs(0.5))
    assert 1.8 < narrow["median_ratio"] < 2.2 and narrow["beyond_99"] > 0.04


def test_a_fit_takes_back_the_detections_it_overlaps() -> None:
    """``_grown``: a detection the fit left out, overlapping its object, joins the inliers
    when the fit with it explains more; one that overlaps nothing changes nothing."""
    _, frames, session_from_map, _ = session(0, n=4)
    data = _Frames.of(frames)
    truth = session_from_map.inverse()
    options = PoseOptions()
    _, matches, ious = _exact(data, truth.R[None], truth.t[None], options.min_inlier_iou)
    full = [m[0] for m in matches]
    assert all((m >= 0).all() for m in full)
    left_out = [m.copy() for m in full]
    left_out[0][0] = -1
    partial = [v[0].copy() for v in ious]
    partial[0][0] = 0.0
    fit = _Drift(truth.R, truth.t, None, np.zeros((len(frames), 6)))
    axis = data.frames[0].problem.up
    grown = _grown(data, fit, data, left_out, partial, axis, options)
    assert grown is not None
    assert all(np.array_equal(a, b) for a, b in zip(grown[2], full, strict=True))
    far = replace(frames[0].problem, ellipses=Ellipse(
        frames[0].problem.ellipses.center + 400.0, frames[0].problem.ellipses.axes,
        frames[0].problem.ellipses.angle))
    moved = _Frames.of([SessionFrame(far, frames[0].session_from_cam), *frames[1:]])
    assert _grown(moved, fit, moved, left_out, partial, axis, options) is None


def test_bad_sessions_are_invalid_input() -> None:
    _, frames, _, _ = session(0)
    assert align_session([]).failure_reason is FailureReason.INVALID_INPUT
    assert align_session(frames * 3).failure_reason is FailureReason.INVALID_INPUT  # > 16
    assert len(frames * 3) > MAX_FRAMES
    assert align_session(frames, np.zeros(3)).failure_reason is FailureReason.INVALID_INPUT
    nan_up = np.array([np.nan, 1.0, 0.0])
    assert align_session(frames, nan_up).failure_reason is FailureReason.INVALID_INPUT
    for limits in ((0.0, 2.0), (0.05, -1.0), (np.nan, 2.0)):
        assert align_session(frames, None, None, None, *limits).failure_reason is \
            FailureReason.INVALID_INPUT


def _assert_right(report: SessionReport, walk: VenueWalk) -> None:
    """The walk aligned right: its last camera within 5 cm and 2°."""
    assert report.success, report.failure_reason
    assert report.last_cam_from_map is not None
    camera = report.last_cam_from_map.inverse()
    assert np.linalg.norm(camera.t - walk.last_truth.t) < 0.05
    assert rotation_angle_deg(camera.R, walk.last_truth.R) < 2.0


@pytest.fixture(scope="module")
def venue_walks() -> list[VenueWalk]:
    venue = _venue(0)
    rng = np.random.default_rng(1)
    return [VenueWalk(venue, rng) for _ in range(4)]


def test_a_rival_whose_fit_is_singular_leaves_no_spread_and_raises_nothing() -> None:
    """A venue walk without ``session_up`` (seed 0, walk 60) has a rival alignment whose
    parameters its ellipses do not fix: the drift fit's covariance was exactly singular and
    its spread round raised LinAlgError. Now that fit has no spread, and the walk answers."""
    walk = _venue_walk(0, 60)
    report = align_session(walk.frames, None, location=walk.location)
    assert report.failure_reason in (None, FailureReason.INSUFFICIENT_EVIDENCE,
                                     FailureReason.AMBIGUOUS)


def test_a_frame_that_lost_its_matches_to_the_drift_does_not_contradict_the_tracker() -> None:
    """A venue walk with ``session_up`` (seed 0, walk 40; the tracker drifting 1 cm and 0.5°
    a frame) whose rigid fit leaves its first frame, of two objects, unmatched: that frame
    localizes alone where the answer puts it, which was taken for a tracker pose the image
    contradicts (``prior_inconsistent``). The answer is right."""
    walk = _venue_walk(0, 40)
    report = align_session(walk.frames, walk.session_up, location=walk.location)
    _assert_right(report, walk)


def test_a_neighbour_of_the_answer_that_explains_more_becomes_the_answer() -> None:
    """A venue walk with ``session_up`` (seed 0, walk 50): the refined winner leaves one
    detection of its oldest frame unmatched and sits 6.5 cm off; a rival refined to within
    4 cm of it matches all five detections and misfits less. That rival is the answer."""
    walk = _venue_walk(0, 50)
    report = align_session(walk.frames, walk.session_up, location=walk.location)
    _assert_right(report, walk)
    assert report.num_inliers == 5


def _walk_98_truly_matched() -> tuple[VenueWalk, _Frames, list[np.ndarray]]:
    """Venue seed 0's walk 98 (with drift), its frames, every detection matched to its
    true object."""
    walk = _venue_walk(0, 98)
    data = _Frames.of(walk.frames, walk.location)
    matches = [np.array([int(np.flatnonzero(index == o)[0]) for o in objects])
               for index, objects in zip(data.objects, walk.objects, strict=True)]
    return walk, data, matches


def test_the_drift_fit_ends_where_it_ends_whatever_its_start() -> None:
    """A venue walk with ``session_up`` (seed 0, walk 98), every detection matched to its
    true object: the fit with the tracker's drift started at the true alignment and at the
    rigid fit's optimum answers the same last camera (linearized once, at its start, it
    answered 1.2 cm and 5.7 cm off)."""
    walk, data, matches = _walk_98_truly_matched()
    up = data.frames[0].problem.up
    truth = walk.map_from_session
    rigid_R, rigid_t, _ = _refine(data, truth.R, truth.t, matches, up)
    cameras = []
    for R0, t0 in ((truth.R, truth.t), (rigid_R, rigid_t)):
        fit = _refine_with_drift(data, R0, t0, matches, up)
        R_cm, t_cm = (v[0] for v in data.drifted(fit.corrections).cameras(
            fit.R[None], fit.t[None], len(data.frames) - 1))
        cameras.append(Rigid3(R_cm, t_cm).inverse())
    assert np.linalg.norm(cameras[0].t - cameras[1].t) < 0.002
    assert rotation_angle_deg(cameras[0].R, cameras[1].R) < 0.05
    assert np.linalg.norm(cameras[0].t - walk.last_truth.t) < 0.05


@pytest.mark.parametrize("with_up", [True, False])
def test_the_compiled_drift_fit_differentiates_the_corrections_the_answer_applies(
        with_up: bool) -> None:
    """The compiled fit's residuals at parameters x are those of the frames that
    :meth:`_Frames.drifted` corrects (numpy, outside the kernel) under the alignment
    :func:`_params_to_alignment` gives, and its Jacobian is their central difference: the
    corrections the answer applies are the ones the fit found."""
    walk, data, matches = _walk_98_truly_matched()
    axis = data.frames[0].problem.up if with_up else None
    R0, t0 = walk.map_from_session.R, walk.map_from_session.t
    rows = _Rows.of(data, matches)
    assert rows is not None
    na = 4 if with_up else 6
    basis, _ = _drift_parameters(rows.S_t, None if axis is None else R0.T @ axis)
    fit = (R0, t0, np.zeros(3) if axis is None else axis, rows.frame, rows.K, rows.centers,
           rows.duals, rows.frames, rows.points)
    ones = np.ones(len(rows.frame))

    def expected(x: np.ndarray) -> np.ndarray:
        corrections = (basis @ x[na:]).reshape(len(data.frames), 6)
        moved = _Rows.of(data.drifted(corrections), matches)
        assert moved is not None
        R, t = _params_to_alignment(x[:na], R0, t0, axis)
        return np.asarray(moved.residuals(R, t, ones)[0])

    x = np.random.default_rng(2).normal(0.0, 2e-3, na + basis.shape[1])
    m = len(rows.frame) * rows.points.shape[1]
    got = _drift_residuals(x, np.zeros((1, basis.shape[1])), na, fit, rows.S_R, rows.S_t,
                           basis)
    assert np.allclose(got[:m], expected(x), atol=1e-9)
    # Forward differences of 1e-7, not the fit's 1e-6: a point of a small ellipse that the
    # drifted frame leaves near its projected centre has a pixel residual that curves by
    # ~2e7 px/rad², 0.2 % of its 6000 px/rad slope over 1e-6.
    r, J = _drift_linearized(x, na, fit, rows.S_R, rows.S_t, basis, 1e-7)
    assert np.allclose(r, got[:m], atol=1e-12)
    h = 1e-6
    numeric = np.stack([(expected(x + h * e) - expected(x - h * e)) / (2 * h)
                        for e in np.eye(len(x))], axis=1)
    assert np.abs(J - numeric).max() < 1e-3 * np.abs(numeric).max()


def test_a_venue_walk_without_up_aligns_from_three_pairs_across_frames() -> None:
    """A venue walk without ``session_up`` (seed 0, walk 2; detections 2, 1, 1, 1): its one
    frame of two objects, posed alone, cannot tell them from their ~40 namesakes in reach,
    and none of its 8 poses lifted was the right one (``insufficient_evidence``). Three
    pairs across frames, each placed at its size's depth, now give the alignment too."""
    walk = _venue_walk(0, 2)
    assert [f.problem.num_detections for f in walk.frames] == [2, 1, 1, 1]
    report = align_session(walk.frames, None, location=walk.location)
    _assert_right(report, walk)


def test_a_rough_winner_with_too_few_tight_matches_is_fitted_from_its_loose_ones() -> None:
    """A venue walk without ``session_up`` (seed 0, walk 14; detections 1, 2, 1): its best
    hypothesis (three pairs at their sizes' depths, 16 cm and 2.4° off) overlaps all four
    detections, but only two by ``min_inlier_iou``; fitted on those two it kept two
    (``insufficient_evidence``). Fitted from the four it overlaps by ``GROW_IOU``, it lands
    1 cm off and answers right."""
    walk = _venue_walk(0, 14)
    assert [f.problem.num_detections for f in walk.frames] == [1, 2, 1]
    report = align_session(walk.frames, None, location=walk.location)
    _assert_right(report, walk)


def test_a_venue_walk_aligns_with_a_location_prior(venue_walks: list[VenueWalk]) -> None:
    """A thousand objects, ~40 of each label: frames of 1-2 objects align with a 5 m prior,
    each detection matched to its own instance; the last camera within 10 cm."""
    right = 0
    for w in venue_walks:
        report = align_session(w.frames, w.session_up, location=w.location)
        if not report.success:
            continue
        assert report.last_cam_from_map is not None
        error = np.linalg.norm(report.last_cam_from_map.inverse().t - w.last_truth.t)
        assert error < 0.10, error  # never answered wrong
        for m, truth in zip(report.matches, w.objects, strict=True):
            assert all(a in (-1, b) for a, b in zip(m, truth, strict=True))
        right += 1
    assert right >= 3


def test_a_location_prior_the_evidence_contradicts_is_refused(
        venue_walks: list[VenueWalk]) -> None:
    """The same walks with a 1 m prior 2 m across the aisle from the last camera: the objects
    are in reach, the camera they place is not inside it (``prior_inconsistent``); 20 m away,
    nothing aligns."""
    for w in venue_walks:
        beside = LocationPrior(w.last_truth.t + np.array([0.0, 2.0, 0.0]), 1.0)
        report = align_session(w.frames, w.session_up, location=beside)
        assert report.failure_reason is FailureReason.PRIOR_INCONSISTENT
        far = LocationPrior(w.last_truth.t + np.array([0.0, 20.0, 0.0]), 5.0)
        assert not align_session(w.frames, w.session_up, location=far).success


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tracker_pose_the_image_contradicts_is_refused(seed: int) -> None:
    """One frame's session pose 40 cm off: its two objects localize it alone elsewhere."""
    _, frames, _, up = session(seed, n=6, per_frame=2)
    assert align_session(frames, up).success
    bad = list(frames)
    S = frames[3].session_from_cam
    bad[3] = SessionFrame(frames[3].problem, Rigid3(S.R, S.t + np.array([0.4, 0.0, 0.1])))
    for session_up in (up, None):
        report = align_session(bad, session_up)
        assert report.failure_reason is FailureReason.PRIOR_INCONSISTENT


def test_the_trackers_drift_is_refined_away() -> None:
    """Earlier frames' tracker positions drift (4.5 mm a frame, back from the last): the
    answer refined with the drift (the service's) beats the rigid fit of the same search: by
    a fifth in the median, and no session's orientation worse by a quarter of the 2° that
    counts as right (the drift prior frees each frame's rotation too, which this drift leaves
    alone)."""
    from service.pose.session.search import _aligned
    from service.pose.types import PoseOptions

    rigid: list[float] = []
    drift: list[float] = []
    for seed in range(8):
        views, frames, _, up = session(seed)
        step = np.array([0.004, 0.002, 0.0])
        drifted = [SessionFrame(f.problem, Rigid3(f.session_from_cam.R, f.session_from_cam.t
                                                  + step * (len(frames) - 1 - i)))
                   for i, f in enumerate(frames)]
        data = _Frames.of(drifted)
        for out, refine in ((rigid, False), (drift, True)):
            out.append(last_error(_aligned(data, up / np.linalg.norm(up), PoseOptions(),
                                           drift=refine)[0], views)[1])
    assert all(d <= r + 0.5 for d, r in zip(drift, rigid, strict=True))
    assert np.median(drift) < 0.8 * np.median(rigid)


def test_odometry_is_off_by_one_step_between_consecutive_frames() -> None:
    """The generators' tracker: each relative pose is the true one composed with its step, so
    that a frame's drift bounds consecutive frames' disagreement (the contract's 1 cm, 0.5°)
    and a turn carries into the positions of the frames after it."""
    rng = np.random.default_rng(3)
    truths = [Rigid3(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
              for _ in range(5)]
    session_from_map = Rigid3(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
    steps = [drift_step(rng, 0.01, 0.5) for _ in truths]
    odometry = Odometry(session_from_map)
    poses = [odometry.next(c, s) for c, s in zip(truths, steps, strict=True)]
    for k in range(1, len(poses)):
        given = poses[k - 1].inverse() * poses[k]
        error = (truths[k - 1] * truths[k].inverse()).inverse() * given
        assert np.allclose(error.R, steps[k].R, atol=1e-9)
        assert np.allclose(error.t, steps[k].t, atol=1e-9)
        assert np.linalg.norm(error.t) <= 0.01 and rotation_angle_deg(error.R, np.eye(3)) <= 0.5
    first = session_from_map * truths[0].inverse()
    assert rotation_angle_deg(poses[0].R, first.R) <= 0.5
    # the accumulated error grows with the motion: one turn moves the later cameras
    last = session_from_map * truths[-1].inverse()
    assert np.linalg.norm(poses[-1].t - last.t) > np.linalg.norm(poses[0].t - first.t)


def test_odometry_drift_is_refined_with_its_spread() -> None:
    """Sessions whose tracker drifts as odometry does (1 cm and 0.5° a frame at most): the
    drift-refined answer is right (5 cm, 2°) at least as often as the rigid fit, better in
    the median orientation, and its error within 5 times its yaw spread."""
    from service.pose.session.search import _aligned
    from service.pose.types import PoseOptions

    errors: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    ratios = []
    for seed in range(8):
        views, frames, session_from_map, up = session(seed)
        rng = np.random.default_rng(100 + seed)
        odometry = Odometry(session_from_map)
        drifted = [SessionFrame(f.problem, odometry.next(v.cam_from_world,
                                                         drift_step(rng, 0.01, 0.5)))
                   for v, f in zip(views, frames, strict=True)]
        data = _Frames.of(drifted)
        for refine in (False, True):
            report = _aligned(data, up / np.linalg.norm(up), PoseOptions(), drift=refine)[0]
            errors[refine].append(last_error(report, views))
            if refine and report.orientation_std_deg:
                ratios.append(errors[True][-1][1] / report.orientation_std_deg)

    def right(e: list[tuple[float, float]]) -> int:
        return sum(p <= 0.05 and a <= 2.0 for p, a in e)

    assert right(errors[True]) >= right(errors[False])
    assert right(errors[True]) >= 7
    assert np.median([a for _, a in errors[True]]) < np.median([a for _, a in errors[False]])
    assert max(ratios) < 5


def test_the_pair_searches_stay_bounded_on_rich_frames_without_a_prior(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Venue frames of 8-12 detections and no location prior: every detection has ~40
    namesakes, so thousands of pairs. The two- and three-pair searches place at most
    :data:`MAX_PLACED` of them (the detections of fewest candidates first), and give at
    most :data:`MAX_COUPLES` couples times the yaws and :data:`MAX_TRIPLES` triples (16
    such frames took 56 s with ``session_up`` before the bounds)."""
    venue = _venue(0)
    data = _Frames.of(crowded_session(np.random.default_rng(3), venue, 6))
    up = np.array([0.0, 0.0, 1.0])
    placed = _session_centres(data, up)
    assert len(placed.frame) > 4 * MAX_PLACED
    kept = placed.limited(MAX_PLACED)
    assert len(kept.frame) == MAX_PLACED
    key = placed.frame * 1000 + placed.detection
    candidates = dict(zip(*np.unique(key, return_counts=True), strict=True))
    fewest = [candidates[k] for k in kept.frame * 1000 + kept.detection]
    others = [candidates[k] for k in set(key) - set(kept.frame * 1000 + kept.detection)]
    assert max(fewest) <= min(others)
    assert len(_sized_centres(data).limited(MAX_PLACED).frame) == MAX_PLACED
    jitter = np.radians([-3.0, 0.0, 3.0])
    assert len(_two_pair_alignments(data, up, jitter)[0]) <= MAX_COUPLES * len(jitter)
    assert len(_three_pair_alignments(data)[0]) <= MAX_TRIPLES
    monkeypatch.setattr(hypotheses_module, "MAX_COUPLES", 100)  # ~1000 couples agree here
    assert 0 < len(_two_pair_alignments(data, up, jitter)[0]) <= 100 * len(jitter)


def test_the_ideal_estimator_answers_in_order_of_its_chance() -> None:
    """``make bench-session-limits``' evidence ceiling: the chance that a Gaussian error lies
    within a radius is χ²₃'s for an isotropic covariance and falls as it widens; the ideal
    estimator answers the likeliest sessions first while its expected wrong share stays
    within its bound, and an answer's rotation can only lower its chance."""
    from scipy.stats import chi2

    from bench.session_limits import chance_right, chance_within, ideal_shares

    for sigma in (0.01, 0.02, 0.04):
        expected = chi2.cdf((0.05 / sigma) ** 2, 3)
        assert abs(chance_within(np.eye(3) * sigma**2, 0.05) - expected) < 0.01
    narrow = np.diag([1e-4, 1e-4, 4e-4])
    assert chance_right(narrow, 0.5, True) <= chance_right(narrow, 0.5, False)
    assert chance_right(None, None, False) == 0.0
    at_1pct, every = ideal_shares([0.0, 1.0, 0.5, 0.99, 1.0], 0.01)
    assert np.isclose(at_1pct, 2.99 / 5) and np.isclose(every, 3.49 / 5)
    assert ideal_shares([0.5, 0.5], 0.01) == (0.0, 0.5)

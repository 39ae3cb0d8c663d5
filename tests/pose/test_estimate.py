"""End-to-end pose estimation on generated frames: exactness, inlier masks, failures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.iou import params_iou
from service.geometry.rigid import Quaternion, rotation_angle_deg
from service.pose.estimate import estimate_pose
from service.pose.scoring import FrameScorer, candidate_pairs, greedy_assignment
from service.pose.types import FailureReason, PoseOptions, PoseProblem, PoseReport, Solver
from tooling.cameras import VGA
from tooling.problems import Scene, SceneOptions, make_ellipsoid_scene, subset


def errors(report: PoseReport, scene: Scene) -> tuple[float, float]:
    est, gt = report.cam_from_world, scene.cam_from_world
    return (float(np.linalg.norm(est.origin_of_b_in_a - gt.origin_of_b_in_a)),
            rotation_angle_deg(est.R, gt.R))


@pytest.mark.parametrize("solver", ["p1e", "p3p"])
def test_exact_ellipses_give_the_exact_pose(solver: str, rng: np.random.Generator) -> None:
    for _ in range(3):
        scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=10))
        prior = scene.cam_from_world.R.T if solver == "p1e" else None
        report = estimate_pose(scene.problem, orientation_prior=prior)
        assert report.success and report.solver == Solver(solver) and report.refined
        position, angle = errors(report, scene)
        assert position < 1e-7 and angle < 1e-5
        np.testing.assert_array_equal(report.matches, scene.true_match)


def test_p2e_with_two_detections_is_exact_after_refinement(rng: np.random.Generator) -> None:
    done = 0
    while done < 3:
        scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=0, min_visible=2))
        keep = np.flatnonzero(scene.true_match >= 0)[:2]
        problem = subset(scene, keep).problem
        if len(set(problem.detection_labels)) < 2:
            continue  # keep the test about the solver, not about label ambiguity
        report = estimate_pose(problem)
        assert report.success and report.solver is Solver.P2E
        position, angle = errors(report, scene)
        assert position < 1e-6 and angle < 1e-4
        done += 1


def test_outliers_get_the_exact_inlier_mask(rng: np.random.Generator) -> None:
    for _ in range(3):
        scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=1.0, num_outliers=3))
        report = estimate_pose(scene.problem)
        assert report.success
        np.testing.assert_array_equal(report.inlier_mask, scene.true_match >= 0)
        np.testing.assert_array_equal(report.matches, scene.true_match)
        assert report.num_inliers == np.count_nonzero(scene.true_match >= 0)
        assert 0.8 < report.mean_iou <= 1.0


def test_orientation_prior_as_quaternion_and_with_spread(rng: np.random.Generator) -> None:
    scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=0.0))
    q = Quaternion.from_matrix(scene.cam_from_world.R.T).as_dict()
    exact = estimate_pose(scene.problem, orientation_prior=q)
    assert exact.success and errors(exact, scene)[0] < 1e-7
    # A prior 2° off: with a spread, the refinement corrects the orientation from the images.
    tilt = Quaternion(np.sin(np.radians(1)), 0.0, 0.0, np.cos(np.radians(1))).as_matrix()
    off = scene.cam_from_world.R.T @ tilt
    loose = estimate_pose(scene.problem, PoseOptions(orientation_prior_sigma_deg=5.0), off)
    held = estimate_pose(scene.problem, PoseOptions(orientation_prior_sigma_deg=0.0), off)
    assert loose.success and held.success
    assert errors(loose, scene)[1] < 0.2 < errors(held, scene)[1]
    assert errors(loose, scene)[0] < errors(held, scene)[0]


def test_degenerate_inputs_return_failure_reports(rng: np.random.Generator) -> None:
    scene = make_ellipsoid_scene(rng)
    one = subset(scene, np.flatnonzero(scene.true_match >= 0)[:1]).problem
    assert estimate_pose(one).failure_reason is FailureReason.TOO_FEW_CORRESPONDENCES
    zero_q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 0.0}
    report = estimate_pose(scene.problem, orientation_prior=zero_q)
    assert not report.success and report.failure_reason is FailureReason.INVALID_INPUT
    # Labels that match nothing in the map.
    p = scene.problem
    alien = PoseProblem(p.ellipses, p.detection_labels + 100, p.ellipsoids, p.object_labels, p.K)
    assert estimate_pose(alien).failure_reason is FailureReason.TOO_FEW_CORRESPONDENCES
    # Placeholder (NaN) and needle-thin ellipses are unusable, not fatal.
    weird = Ellipse([[np.nan, np.nan], [300.0, 200.0], [100.0, 100.0]],
                    [[np.nan, np.nan], [200.0, 1e-9], [5.0, 5.0]], [np.nan, 0.3, 0.0])
    bad = PoseProblem(weird, np.array([0, 0, 1]), p.ellipsoids, p.object_labels, p.K)
    assert not estimate_pose(bad).success
    # Collinear ellipsoid centres (P3P cannot resolve them) and an ellipsoid behind the camera.
    line = Ellipsoid(np.c_[np.linspace(-1, 1, 4), np.zeros((4, 2))], np.full((4, 3), 0.1),
                     np.eye(3))
    dets = Ellipse(np.c_[np.linspace(100, 500, 4), np.full(4, 240.0)], np.full((4, 2), 20.0),
                   np.zeros(4))
    collinear = PoseProblem(dets, np.arange(4), line, np.arange(4), VGA.K)
    assert isinstance(estimate_pose(collinear), PoseReport)
    for report in (estimate_pose(collinear), estimate_pose(bad)):
        assert report.inlier_mask.shape == (report.matches.shape[0],)


def test_greedy_assignment_is_one_to_one() -> None:
    # Detection 0 overlaps objects 0 and 1; detection 1 overlaps only object 0.
    pairs = np.array([[0, 0], [0, 1], [1, 0]])
    ious = np.array([[0.9, 0.8, 0.85]])
    matches, match_iou = greedy_assignment(ious, pairs, 2, 2, threshold=0.5)
    assert matches.tolist() == [[0, -1]]  # greedy: the best pair first, each used once
    assert match_iou.tolist() == [[0.9, 0.0]]
    ious = np.array([[0.9, 0.8, 0.95]])
    matches, _ = greedy_assignment(ious, pairs, 2, 2, threshold=0.5)
    assert matches.tolist() == [[1, 0]]
    matches, _ = greedy_assignment(np.array([[0.4, 0.3, 0.2]]), pairs, 2, 2, threshold=0.5)
    assert matches.tolist() == [[-1, -1]]


def test_invalid_options_raise() -> None:
    with pytest.raises(ValueError, match="min_inlier_iou"):
        PoseOptions(min_inlier_iou=0.0).validate()
    with pytest.raises(ValueError, match="solvers"):
        PoseOptions(solvers=(Solver.P1E,)).validate()
    with pytest.raises(ValueError, match="solvers"):
        PoseOptions(solvers=()).validate()


def test_the_solvers_option_poses_a_full_frame_with_p2e_alone(rng: np.random.Generator) -> None:
    # The paper's full pose: P2E on pairs, where the served choice would be P3P.
    scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=0, min_visible=5))
    assert estimate_pose(scene.problem).solver is Solver.P3P
    report = estimate_pose(scene.problem, PoseOptions(solvers=(Solver.P2E,)))
    assert report.success and report.solver is Solver.P2E
    position, angle = errors(report, scene)
    assert position < 1e-3 and angle < 0.1


def test_p2e_fallback_is_bounded(rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.pose.estimate as estimate_module

    calls = []
    real = getattr(estimate_module, "p2e")  # noqa: B009  (the name estimate calls)

    def counting(*args: object, **kwargs: object) -> object:
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(estimate_module, "p2e", counting)
    scene = make_ellipsoid_scene(rng, SceneOptions(num_objects=10, num_labels=2))
    p = scene.problem
    # Tiny detections scattered at random: objects that far apart cannot be seen together
    # (no three pairs are compatible), P3P finds nothing, P2E is the fallback.
    junk = Ellipse(rng.uniform(50, 600, (8, 2)), rng.uniform(1, 2, (8, 2)), np.zeros(8))
    problem = PoseProblem(junk, np.zeros(8, np.int64), p.ellipsoids, p.object_labels, p.K)
    report = estimate_pose(problem, PoseOptions(max_p2e_samples=5))
    assert not report.success and report.failure_reason is FailureReason.NO_CONSISTENT_POSE
    assert 1 <= len(calls) <= 5


def per_object_ellipses(scene: Scene) -> Ellipse:
    """(D, M): what one head per object predicts for each detection.

    The head of the detection's own object gives its exact outline; the head of any other
    object gives a different shape (scaled by 1.3, turned by 0.4 rad), as a network trained on
    another object would.
    """
    p = scene.problem
    D, M = p.num_detections, len(p.ellipsoids)
    params = np.repeat(scene.exact.as_params()[:, None], M, 1)  # (D, M, 5)
    other = np.arange(M)[None] != scene.true_match[:, None]
    params[..., 2:4] = np.where(other[..., None], params[..., 2:4] * 1.3, params[..., 2:4])
    params[..., 4] = np.where(other, params[..., 4] + 0.4, params[..., 4])
    assert params.shape == (D, M, 5)
    return Ellipse.from_params(params)


def test_per_object_ellipses_of_shared_labels_keep_the_pose_exact(
        rng: np.random.Generator) -> None:
    worse = 0
    for _ in range(4):
        scene = make_ellipsoid_scene(rng, SceneOptions(num_objects=8, num_labels=3))
        p = scene.problem
        pairs = per_object_ellipses(scene)
        with_pairs = PoseProblem(p.ellipses, p.detection_labels, p.ellipsoids, p.object_labels,
                                 p.K, p.up, pair_ellipses=pairs)
        report = estimate_pose(with_pairs)
        assert report.success
        assert errors(report, scene)[0] < 1e-7
        np.testing.assert_array_equal(report.matches, scene.true_match)
        # one ellipse per detection, the mean of its label's heads: no longer exact
        labels = p.detection_labels
        mean = np.stack([pairs[d, np.flatnonzero(p.object_labels == labels[d])].as_params()
                         .mean(0) for d in range(p.num_detections)])
        averaged = PoseProblem(Ellipse.from_params(mean), labels, p.ellipsoids,
                               p.object_labels, p.K, p.up)
        other = estimate_pose(averaged)
        worse += (not other.success) or errors(other, scene)[0] > 1e-4
    assert worse >= 3


def test_pair_ellipses_must_cover_every_pair() -> None:
    e = Ellipse([[1.0, 2.0]], [[3.0, 2.0]], [0.0])
    ellipsoids = Ellipsoid([[0, 0, 1.0], [0, 1, 1.0]], [[0.1, 0.1, 0.1]] * 2, [np.eye(3)] * 2)
    with pytest.raises(ValueError, match="pair_ellipses"):
        PoseProblem(e, np.array([0]), ellipsoids, np.array([0, 0]), VGA.K, pair_ellipses=e)


def test_scoring_cascade_matches_brute_force(rng: np.random.Generator) -> None:
    """Rows scored exactly equal the exact IoU of every pair + the greedy assignment."""
    scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=2.0, num_outliers=2))
    problem = scene.problem
    pairs = candidate_pairs(problem)
    scorer = FrameScorer.for_problem(problem, pairs)
    # Hypotheses around the truth: some explain the frame, some do not.
    R0, t0 = scene.cam_from_world.R, scene.cam_from_world.t
    tilt = Rotation.from_rotvec(rng.normal(scale=0.03, size=(60, 3))).as_matrix()
    R = tilt @ R0
    t = t0 + rng.normal(scale=0.05, size=(60, 3))
    scores = scorer.score(R, t, threshold=0.5, top_k=4)
    assert scores.exact.sum() == 4 and np.all(np.isinf(scores.score[~scores.exact]))
    projected = scorer.project(R, t)  # (H, M, 5)
    for h in np.flatnonzero(scores.exact):
        ious = np.nan_to_num(params_iou(scorer.det_params, projected[h, pairs[:, 1]]))
        matches, match_iou = greedy_assignment(ious[None], pairs, problem.num_detections,
                                               len(problem.ellipsoids), 0.5)
        np.testing.assert_array_equal(scores.matches[h], matches[0])
        np.testing.assert_allclose(scores.ious[h], match_iou[0], atol=1e-12)
        assert scores.score[h] == pytest.approx(match_iou[0].sum(), abs=1e-12)
    # The best exact row is at least as good as any other hypothesis scored brute force.
    brute = [greedy_assignment(np.nan_to_num(params_iou(scorer.det_params,
                                                        projected[h, pairs[:, 1]]))[None],
                               pairs, problem.num_detections, len(problem.ellipsoids),
                               0.5)[1].sum() for h in range(60)]
    assert np.max(scores.score) >= np.sort(brute)[-4] - 1e-12


def test_gravity_with_two_detections_is_exact_whatever_the_roll(rng: np.random.Generator) -> None:
    done = 0
    while done < 4:
        scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=35, min_visible=2))
        keep = np.flatnonzero(scene.true_match >= 0)[:2]
        problem = subset(scene, keep).problem
        if len(set(problem.detection_labels)) < 2:
            continue
        down = scene.cam_from_world.R @ np.array([0.0, 0.0, -1.0])
        report = estimate_pose(problem, gravity=3 * down)
        assert report.success and report.solver is Solver.GRAVITY
        position, angle = errors(report, scene)
        assert position < 1e-6 and angle < 1e-4
        done += 1


def test_bad_gravity_is_an_invalid_input_and_a_prior_overrides_it(
        rng: np.random.Generator) -> None:
    scene = make_ellipsoid_scene(rng)
    for bad in ([0.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [1.0, 2.0]):
        report = estimate_pose(scene.problem, gravity=bad)
        assert report.failure_reason is FailureReason.INVALID_INPUT
    wrong_gravity = [1.0, 0.0, 0.0]
    report = estimate_pose(scene.problem, orientation_prior=scene.cam_from_world.R.T,
                           gravity=wrong_gravity)
    assert report.success and report.solver is Solver.P1E


@pytest.mark.parametrize("case", ["p3p", "p1e-spread", "gravity"])
def test_the_reported_spread_matches_the_observed_errors(case: str) -> None:
    """RMS error over RMS reported 1-sigma radius within 1/1.5-1.5 over 60 noisy frames.

    ``make bench-pose`` measures the same on more frames and inputs (bench/results/pose.md).
    """
    rng = np.random.default_rng(11)
    err_p, std_p, err_r, std_r = [], [], [], []
    for _ in range(60):
        scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=1.0, roll_deg=20))
        truth = scene.cam_from_world
        prior = gravity = None
        options = PoseOptions()
        if case == "p1e-spread":
            tilt = Rotation.from_rotvec(np.radians(2.0) * rng.normal(size=3)).as_matrix()
            prior, options = truth.R.T @ tilt, PoseOptions(orientation_prior_sigma_deg=2.0)
        elif case == "gravity":
            tilt = Rotation.from_rotvec(np.radians(0.5) * rng.normal(size=3)).as_matrix()
            gravity = tilt @ truth.R @ np.array([0.0, 0.0, -1.0])
        report = estimate_pose(scene.problem, options, prior, gravity)
        assert report.success and report.covariance is not None
        position, angle = errors(report, scene)
        err_p.append(position)
        err_r.append(angle)
        std_p.append(report.covariance.position_std_m)
        std_r.append(report.covariance.orientation_std_deg)
    rms = [float(np.sqrt(np.mean(np.square(v)))) for v in (err_p, std_p, err_r, std_r)]
    assert 1 / 1.5 < rms[0] / rms[1] < 1.5
    assert 1 / 1.5 < rms[2] / rms[3] < 1.5


def test_an_exact_prior_reports_no_rotation_spread(rng: np.random.Generator) -> None:
    scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=1.0))
    report = estimate_pose(scene.problem, orientation_prior=scene.cam_from_world.R.T)
    assert report.covariance is not None
    assert report.covariance.orientation_std_deg == 0 and report.covariance.position_std_m > 0

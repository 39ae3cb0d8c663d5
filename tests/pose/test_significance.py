"""The a-contrario test: its pieces against brute force, and what it decides on frames."""

from __future__ import annotations

import math
from itertools import product

import numpy as np
import pytest

from service.geometry.ellipse import Ellipse
from service.geometry.iou import concentric_iou, params_iou
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.pose.estimate import estimate_pose
from service.pose.significance import implausible, log10_tail, log10_tests, offset_share
from service.pose.types import FailureReason, PoseOptions, PoseProblem
from tooling.problems import SceneOptions, make_ellipsoid_scene, subset

INF = PoseOptions(max_log10_nfa=float("inf"), verify=False)  # no test, no rival checks


def test_concentric_iou_is_the_exact_iou_at_a_common_centre(rng: np.random.Generator) -> None:
    n = 500
    a = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(1, 60, (n, 2)),
                         rng.uniform(-2, 2, n)])
    b = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(1, 60, (n, 2)),
                         rng.uniform(-2, 2, n)])
    moved = b.copy()
    moved[:, :2] = a[:, :2]
    np.testing.assert_allclose(concentric_iou(a, b), params_iou(a, moved), atol=1e-9)


@pytest.mark.parametrize("tau", [0.3, 0.5, 0.8])
def test_offset_share_is_where_identical_circles_reach_the_iou(tau: float) -> None:
    d = math.sqrt(offset_share(tau))  # offset in radii
    circles = np.array([[0.0, 0.0, 1.0, 1.0, 0.0], [d, 0.0, 1.0, 1.0, 0.0]])
    assert params_iou(circles[0], circles[1]) == pytest.approx(tau, abs=1e-9)


def test_the_tail_is_the_poisson_binomial_one(rng: np.random.Generator) -> None:
    p = rng.uniform(0, 0.4, 7)
    for k in range(8):
        brute = sum(np.prod([q if x else 1 - q for q, x in zip(p, xs, strict=True)])
                    for xs in product([0, 1], repeat=7) if sum(xs) >= k)
        assert log10_tail(p, k) == pytest.approx(math.log10(brute), abs=1e-9)
    assert log10_tests(10, 3) == pytest.approx(math.log10(120))


def random_frame(rng: np.random.Generator, count: int) -> PoseProblem:
    """Random ellipses with the scene's labels: no pose is behind them."""
    p = make_ellipsoid_scene(rng, SceneOptions()).problem
    ellipses = Ellipse(rng.uniform([0, 0], [640, 480], (count, 2)),
                       rng.uniform(8, 60, (count, 2)), rng.uniform(-np.pi / 2, np.pi / 2, count))
    return PoseProblem(ellipses, rng.integers(0, 6, count), p.ellipsoids, p.object_labels, p.K)


@pytest.mark.slow
@pytest.mark.parametrize("count", [20, 64, 256])
def test_random_detections_are_not_localized(rng: np.random.Generator, count: int) -> None:
    frames = [random_frame(rng, count) for _ in range(6 if count < 256 else 3)]
    without = [estimate_pose(f, INF) for f in frames]
    assert sum(r.success for r in without) >= 1  # the search alone does find "poses"
    for f in frames:
        report = estimate_pose(f)
        assert not report.success
        assert report.failure_reason in (FailureReason.INSUFFICIENT_EVIDENCE,
                                         FailureReason.NO_CONSISTENT_POSE)


@pytest.mark.parametrize("k", [3, 4, 5])
def test_few_true_detections_among_as_many_spurious_still_localize(
        rng: np.random.Generator, k: int) -> None:
    right_with, right_without = 0, 0
    for _ in range(15):
        scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=2.0, num_outliers=k,
                                                       min_visible=k))
        real = np.flatnonzero(scene.true_match >= 0)[:k]
        frame = subset(scene, np.r_[real, np.flatnonzero(scene.true_match < 0)])
        for options, counter in ((PoseOptions(), "with"), (INF, "without")):
            report = estimate_pose(frame.problem, options)
            if not report.success:
                continue
            pose, truth = report.cam_from_world, frame.cam_from_world
            right = int(np.linalg.norm(pose.origin_of_b_in_a - truth.origin_of_b_in_a) < 0.1
                        and rotation_angle_deg(pose.R, truth.R) < 5)
            if counter == "with":
                right_with += right
                assert report.log10_nfa <= PoseOptions().max_log10_nfa
            else:
                right_without += right
    assert right_with >= right_without - 1  # the test refuses (almost) only wrong poses


def test_a_camera_inside_an_object_is_implausible() -> None:
    centers = np.array([[0.0, 0.0, 0.0]])
    frames = np.eye(3)[None] / 0.5  # a sphere of radius 0.5 m
    inside = Rigid3(np.eye(3), np.array([0.0, 0.0, 0.2]))  # camera at -t = (0, 0, -0.2)
    assert implausible(inside.R, inside.t, centers, frames, np.array([], int)) is not None
    outside = Rigid3(np.eye(3), np.array([0.0, 0.0, 2.0]))
    assert implausible(outside.R, outside.t, centers, frames, np.array([0])) is None
    behind = Rigid3(np.eye(3), np.array([0.0, 0.0, -2.0]))
    assert "behind" in str(implausible(behind.R, behind.t, centers, frames, np.array([0])))


def numpy_log10_nfa(pairs: np.ndarray, projected: np.ndarray, inliers: np.ndarray,
                    ious: np.ndarray, size: tuple[float, float], s: int, fitted: bool) -> float:
    """The module's formula step by step in numpy (the reference for the kernel)."""
    from service.pose.significance import chance_probabilities

    k = int(inliers.sum())
    u = float(ious[inliers].min())
    p, q = chance_probabilities(pairs, projected, len(inliers), size, u, fitted)
    idx = np.flatnonzero(inliers)
    sample = idx[np.argsort(-q[idx], kind="stable")[:s]]
    others = np.ones(len(inliers), bool)
    others[sample] = False
    return (log10_tests(len(pairs), s) + float(np.sum(np.log10(q[sample])))
            + log10_tail(p[others], k - s))


@pytest.mark.parametrize("fitted", [False, True])
def test_the_compiled_nfa_is_the_numpy_one(rng: np.random.Generator, fitted: bool) -> None:
    from service.pose.scoring import FrameScorer, candidate_pairs
    from service.pose.significance import log10_nfa

    for _ in range(10):
        scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=1.0, num_outliers=3))
        problem = scene.problem
        pairs = candidate_pairs(problem)
        scorer = FrameScorer.for_problem(problem, pairs)
        R, t = scene.cam_from_world.R, scene.cam_from_world.t
        scores = scorer.score(R[None], t[None], 0.5, 1)
        inliers, ious = scores.matches[0] >= 0, scores.ious[0]
        projected = scorer.project(R[None], t[None])[0]
        got = log10_nfa(pairs, projected, inliers, ious, (640, 480), 3, fitted)
        want = numpy_log10_nfa(pairs, projected, inliers, ious, (640, 480), 3, fitted)
        assert got == pytest.approx(want, abs=1e-9)


def test_a_camera_below_the_floor_is_implausible() -> None:
    centers, frames = np.array([[0.0, 0.0, 0.0]]), np.eye(3)[None] / 0.1
    pose = Rigid3(np.eye(3), np.array([0.0, 0.0, 2.0]))  # camera at z = -2 (up = +z)
    up = np.array([0.0, 0.0, 1.0])
    assert implausible(pose.R, pose.t, centers, frames, np.array([0]), up, -1.0) == \
        "the camera is below the floor"
    assert implausible(pose.R, pose.t, centers, frames, np.array([0]), up, -3.0) is None


def test_the_map_floor_reaches_the_pose_through_the_service() -> None:
    import dataclasses
    import json
    from pathlib import Path

    from service.api.convert import to_query
    from service.api.schemas import LocalizeRequest
    from service.pipeline.localizer import Localizer
    from service.scene.scene_map import load_scene_map, parse_scene_map, scene_map_to_dict

    root = Path(__file__).resolve().parents[2]
    scene = load_scene_map(root / "scene_maps" / "tabletop.json")
    body = json.loads((root / "examples" / "localize_tabletop.json").read_text())
    query = to_query(LocalizeRequest.model_validate(body), None)
    eye_height = 0.723  # the example view's camera centre is (0.358, 0.358, 0.723)
    ok = Localizer({"tabletop": dataclasses.replace(scene, floor=0.0)}).localize(query)
    assert ok.localized
    high = dataclasses.replace(scene, floor=eye_height + 0.1)
    refused = Localizer({"tabletop": high}).localize(query)
    assert not refused.localized
    assert refused.report.failure_reason == FailureReason.IMPLAUSIBLE_POSE
    again = parse_scene_map(scene_map_to_dict(high), default_name="x")  # the file keeps it
    assert again.floor == pytest.approx(eye_height + 0.1)

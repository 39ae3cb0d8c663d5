"""A pose is a claim: refused where the evidence cannot decide, kept where it can.

Views of the bundled tabletop map from its mapping side (``tooling/views.py``), with the
inputs a hostile review sent (``make bench-trust`` counts them on more frames).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.pose.estimate import estimate_pose
from service.pose.types import FailureReason, PoseOptions, PoseReport
from service.scene.scene_map import load_scene_map
from tooling.views import Frame, frames_of, mirrored

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    assert scene.floor is not None  # map build recorded the side the cameras stood on
    return frames_of(scene, 8, np.random.default_rng(4))


def right(report: PoseReport, frame: Frame) -> bool:
    pose, truth = report.cam_from_world, frame.cam_from_world
    return bool(report.success and np.linalg.norm(pose.inverse().t - truth.inverse().t) < 0.05)


def test_genuine_frames_still_localize(frames: list[Frame]) -> None:
    for f in frames:
        assert right(estimate_pose(f.problem()), f)
        assert right(estimate_pose(f.problem(), None, f.cam_from_world.R.T), f)
        assert right(estimate_pose(f.problem(), None, None, f.gravity), f)


@pytest.mark.parametrize("horizontal", [True, False])
def test_a_mirrored_frame_is_not_posed_under_the_table(frames: list[Frame],
                                                        horizontal: bool) -> None:
    for f in frames:
        report = estimate_pose(f.problem(mirrored(f.ellipses, horizontal)))
        assert not report.success
    # without the map's floor the mirror pose under the table is what the geometry finds
    no_floor = [estimate_pose(replace(f.problem(mirrored(f.ellipses, horizontal)), floor=None))
                for f in frames]
    below = [r for r in no_floor if r.success and r.cam_from_world.inverse().t[2] < 0]
    assert below, "the check would have nothing to refuse"


def test_a_mirrored_frame_of_a_layout_with_depth_is_refused_above_the_floor() -> None:
    # The demo's objects stand at different heights: a mirrored view of them has no exact
    # pose, and a compromise one among the objects, above the floor, was significant
    # (frames 13, 21 and 58 of these 60). The same detections flipped back fit far better.
    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    frames = frames_of(scene, 60, np.random.default_rng(0))
    for f in (frames[13], frames[21], frames[58]):
        problem = f.problem(mirrored(f.ellipses, True))
        assert not estimate_pose(problem).success
        unchecked = estimate_pose(problem, PoseOptions(verify=False))
        assert unchecked.success and not right(unchecked, f)  # what the check refuses
        assert unchecked.cam_from_world.inverse().t[2] > scene.floor
        assert right(estimate_pose(f.problem()), f)


def test_a_flipped_gravity_or_a_turned_orientation_is_refused(frames: list[Frame]) -> None:
    for f in frames:
        report = estimate_pose(f.problem(), None, None, -f.gravity)
        assert report.failure_reason in (FailureReason.PRIOR_INCONSISTENT,
                                         FailureReason.IMPLAUSIBLE_POSE)
        for yaw in (180.0, 20.0):
            turn = Rotation.from_rotvec(np.radians(yaw) * f.scene.up).as_matrix()
            report = estimate_pose(f.problem(), None, turn @ f.cam_from_world.R.T)
            assert report.failure_reason is FailureReason.PRIOR_INCONSISTENT


def test_a_prior_within_its_spread_is_kept(frames: list[Frame]) -> None:
    rng = np.random.default_rng(0)
    for f in frames:
        tilt = Rotation.from_rotvec(np.radians(2.0) * rng.normal(size=3)).as_matrix()
        report = estimate_pose(f.problem(), PoseOptions(orientation_prior_sigma_deg=2.0),
                               f.cam_from_world.R.T @ tilt)
        assert right(report, f)


@pytest.mark.slow
def test_swapped_labels_never_give_a_confident_pose(frames: list[Frame]) -> None:
    swapped = 0
    for f in frames:
        labels = f.labels
        pairs = [(i, j) for i in range(len(labels)) for j in range(i + 1, len(labels))
                 if labels[i] != labels[j]]
        for i, j in pairs[:3]:
            keep = np.array([i, j])
            problem = f.problem(f.ellipses[keep], labels[keep][::-1].copy())
            report = estimate_pose(problem, None, None, f.gravity)
            assert not report.success or right(report, f)
            swapped += 1
    assert swapped >= 8


def test_checks_can_be_turned_off_and_then_answer_the_prior(frames: list[Frame]) -> None:
    f = frames[0]
    turn = Rotation.from_rotvec(np.pi * f.scene.up).as_matrix()
    loose = estimate_pose(f.problem(), PoseOptions(verify=False), turn @ f.cam_from_world.R.T)
    assert loose.success and not right(loose, f)  # what the review saw: obeyed, and wrong

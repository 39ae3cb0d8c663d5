"""Rubino's closed form and the box refinement, against ellipsoids the tests generate."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.geometry.camera import projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from tests.fixtures.mapping import boxed_scene
from tooling.cameras import VGA, random_camera_looking_at, random_ellipsoids
from tooling.mapping.build import BuildOptions, build_scene_map
from tooling.mapping.reconstruct import ellipsoid_from_ellipses


def volume_iou(a: Ellipsoid, b: Ellipsoid, rng: np.random.Generator, n: int = 400_000) -> float:
    return a.volume_iou(b, rng, n)


@given(st.integers(0, 2**32 - 1), st.integers(3, 6))
@settings(max_examples=40)
def test_exact_outlines_give_the_exact_ellipsoid(seed: int, n_views: int) -> None:
    rng = np.random.default_rng(seed)
    truth = random_ellipsoids(rng, 1, extent=0.5)[0]
    cams = [random_camera_looking_at(rng, truth.center, (0.8, 3.0)) for _ in range(n_views)]
    P = np.stack([projection_matrix(VGA.K, c) for c in cams])
    outlines = Ellipse.stack([project_ellipsoids(truth, VGA.K, c).ellipses for c in cams])
    got = ellipsoid_from_ellipses(outlines, P)
    scale = float(truth.axes.max())
    np.testing.assert_allclose(got.center, truth.center, atol=1e-6 * scale)
    np.testing.assert_allclose(got.shape_matrix(), truth.shape_matrix(), atol=1e-6 * scale**2)


def test_two_views_are_not_enough() -> None:
    e = Ellipse([[1.0, 1.0], [2.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]], [0.0, 0.0])
    with pytest.raises(ValueError, match="three views"):
        ellipsoid_from_ellipses(e, np.zeros((2, 3, 4)))


@pytest.mark.slow
def test_from_boxes_closed_form_is_close_and_refinement_is_exact(
        rng: np.random.Generator) -> None:
    # Measured over 30 draws of 4 views: the closed form from the inscribed ellipses has a
    # centre error of 1.3 % of the largest semi-axis (median; max 4.9 %) and a volume IoU of
    # 0.78 (median; down to 0.2 for thin objects), because the inscribed ellipse is not the
    # outline. Refining the projected boxes against the annotated ones, freely, recovers the
    # ellipsoid (centre error 1e-12 of the size, volume IoU 1.0 every time); the default
    # refinement's prior toward the closed form (which wins on mesh objects, bench-mapping)
    # costs a little of that on true ellipsoids but still beats the closed form.
    for _ in range(4):
        truth, images, boxes = boxed_scene(rng, 4)
        closed_map, closed_rep, _ = build_scene_map(images, boxes, "t", BuildOptions(refine=False))
        refined_map, refined_rep, _ = build_scene_map(images, boxes, "t",
                                                      BuildOptions(shape_prior=None))
        default_map, _, _ = build_scene_map(images, boxes, "t")
        d = default_map.objects[0].ellipsoid
        assert volume_iou(d, truth, rng) > volume_iou(closed_map.objects[0].ellipsoid, truth,
                                                     rng)
        assert min(closed_rep[0].box_iou) < 0.9999  # the closed form alone does not fit
        c, r = closed_map.objects[0].ellipsoid, refined_map.objects[0].ellipsoid
        scale = float(truth.axes.max())
        assert np.linalg.norm(c.center - truth.center) < 0.08 * scale  # seen: up to 6.1 %
        assert volume_iou(c, truth, rng) > 0.1
        assert np.linalg.norm(r.center - truth.center) < 1e-6 * scale
        assert volume_iou(r, truth, rng) > 0.995
        assert min(refined_rep[0].box_iou) > 0.9999
        assert np.mean(refined_rep[0].box_iou) > np.mean(refined_rep[0].closed_form_box_iou)


def test_held_out_box_iou_predicts_each_view_from_the_others(rng: np.random.Generator) -> None:
    _, images, boxes = boxed_scene(rng, 5)
    _, reports, _ = build_scene_map(images, boxes, "t", BuildOptions(shape_prior=None,
                                                                      select=True))
    report = reports[0]
    # True ellipsoid boxes: the refinement on any four views still predicts the fifth.
    assert report.fit == "refined" and report.held_out_box_iou is not None
    assert min(report.held_out_box_iou) > 0.999
    assert report.closed_form_held_out_box_iou is not None
    assert np.mean(report.closed_form_held_out_box_iou) < np.mean(report.held_out_box_iou)
    # The figure is what it says: view 2 predicted by the closed form of the other four.
    others = [b for k, b in enumerate(boxes) if k != 2]
    alone, _, _ = build_scene_map([im for k, im in enumerate(images) if k != 2], others, "t",
                                  BuildOptions(refine=False))
    e = alone.objects[0].ellipsoid
    box = project_ellipsoids(e, images[2].camera.K, images[2].cam_from_world).ellipses.box()
    x1, y1, x2, y2 = boxes[2].box
    inter = max(0.0, min(box[2], x2) - max(box[0], x1)) * max(0.0, min(box[3], y2)
                                                               - max(box[1], y1))
    union = (box[2] - box[0]) * (box[3] - box[1]) + (x2 - x1) * (y2 - y1) - inter
    assert report.closed_form_held_out_box_iou[2] == pytest.approx(inter / union, abs=1e-9)
    doc = report.as_dict()
    assert doc["fit"] == "refined" and doc["mean_held_out_box_iou"] > 0.999
    _, few, _ = build_scene_map(images[:3], boxes[:3], "t")  # three views: nothing held out
    assert few[0].held_out_box_iou is None and few[0].as_dict()["mean_held_out_box_iou"] is None

"""Depth-from-size compatibility of candidate pairs and the guided samples built on it."""

from __future__ import annotations

from itertools import combinations

import numpy as np

from service.pose.consistency import compatible_pairs, depth_bounds, guided_samples
from service.pose.scoring import FrameScorer, candidate_pairs
from tooling.venue import make_venue, venue_frame


def test_true_pairs_are_always_compatible_and_most_others_are_not() -> None:
    rng = np.random.default_rng(11)
    venue = make_venue(rng)
    density = []
    for _ in range(12):
        frame = venue_frame(rng, venue)
        pairs = candidate_pairs(frame.problem)
        rays = FrameScorer.for_problem(frame.problem, pairs).pair_rays
        ok = compatible_pairs(frame.problem, pairs, rays)
        assert (ok == ok.T).all() and not ok.diagonal().any()
        true = np.flatnonzero(frame.true_match[pairs[:, 0]] == pairs[:, 1])
        block = ok[np.ix_(true, true)]
        assert block[~np.eye(len(true), dtype=bool)].all()  # every true couple kept
        near, far = depth_bounds(frame.problem, pairs[true])
        depth = frame.cam_from_world.apply(frame.problem.ellipsoids.center[pairs[true, 1]])[:, 2]
        assert ((near <= depth) & (depth <= far)).all()
        density.append(ok.mean())
    assert np.median(density) < 0.2  # ~0.1 measured: the filter has teeth


def test_guided_triples_are_every_compatible_triangle_in_a_seeded_order() -> None:
    rng = np.random.default_rng(12)
    venue = make_venue(rng)
    for _ in range(5):
        frame = venue_frame(rng, venue)
        pairs = candidate_pairs(frame.problem)[:120]
        ok = compatible_pairs(frame.problem, pairs,
                              FrameScorer.for_problem(frame.problem, pairs).pair_rays)
        samples = guided_samples(ok, 3, seed=4)
        expected = {(i, j, k) for i, j, k in combinations(range(len(pairs)), 3)
                    if ok[i, j] and ok[i, k] and ok[j, k]}
        assert set(map(tuple, samples.tolist())) == expected and len(samples) == len(expected)
        assert (guided_samples(ok, 3, seed=4) == samples).all()
        couples = guided_samples(ok, 2, seed=0)
        assert len(couples) == ok.sum() // 2


def test_an_ellipse_at_the_border_bounds_only_how_far_its_object_is() -> None:
    rng = np.random.default_rng(13)
    frame = venue_frame(rng, make_venue(rng))
    pairs = candidate_pairs(frame.problem)
    near, far = depth_bounds(frame.problem, pairs)
    assert (near > 0).all() and (far > near).all()  # the fixture's objects are whole
    shifted = frame.problem.ellipses.as_params()
    shifted[:, 0] = 1.0  # every centre on the left border
    from dataclasses import replace

    from service.geometry.ellipse import Ellipse

    cut = replace(frame.problem, ellipses=Ellipse.from_params(shifted))
    near_cut, far_cut = depth_bounds(cut, pairs)
    assert (near_cut == 0).all() and np.allclose(far_cut, far)

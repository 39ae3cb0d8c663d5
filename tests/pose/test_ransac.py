"""The RANSAC loop on a mock estimator (no geometry): enumeration, stopping rule, reports."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
import pytest

from service.pose.ransac import (
    RansacOptions,
    ransac,
    required_iterations,
    required_samples_without_replacement,
)


@dataclass
class LineEstimator:
    """1-D 'models': the mean of a sample of values; inliers are values within ``tol``.

    Records every sample it was asked to solve, so tests can check the loop's behaviour.
    """

    values: np.ndarray
    sample_size: int = 2
    tol: float = 0.1
    seen: list[tuple[int, ...]] = field(default_factory=list)
    guided: np.ndarray | None = None

    @property
    def num_data(self) -> int:
        return len(self.values)

    def valid_samples(self, samples: np.ndarray) -> np.ndarray:
        return np.ones(len(samples), bool)

    def generate(self, samples: np.ndarray) -> np.ndarray:
        self.seen.extend(tuple(sorted(s)) for s in samples.tolist())
        return np.asarray(self.values[samples].mean(1))

    def score(self, models: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inliers = np.abs(self.values[None, :] - models[:, None]) < self.tol
        counts = inliers.sum(1)
        return counts - 1e-3 * np.abs(models - 0.0), counts

    def select(self, models: np.ndarray, index: int) -> np.ndarray:
        return models[index : index + 1]


def test_required_iterations_formula() -> None:
    assert required_iterations(1.0, 3, 0.99) == 1.0
    assert required_iterations(0.0, 3, 0.99) == math.inf
    w, s, p = 0.3, 2, 0.999
    assert required_iterations(w, s, p) == pytest.approx(math.log(1 - p) / math.log(1 - w**s))


def test_exhaustive_enumeration_visits_every_sample_once() -> None:
    est = LineEstimator(np.array([0.0, 0.01, -0.02, 5.0, 7.0, 0.03]))
    report = ransac(est, RansacOptions(max_exhaustive=100, batch_size=4))
    assert report.exhaustive and report.success
    assert sorted(est.seen) == list(combinations(range(6), 2))
    assert report.num_samples == 15 and report.num_inliers == 4
    assert report.model is not None and abs(float(report.model[0])) < 0.1


def test_random_sampling_stops_by_the_rule() -> None:
    rng = np.random.default_rng(1)
    inliers = rng.normal(scale=0.01, size=60)
    values = np.concatenate([inliers, rng.uniform(10, 100, 40)])  # 60 % inliers
    est = LineEstimator(values)
    options = RansacOptions(max_exhaustive=0, max_enumerated=0, batch_size=1, confidence=0.999,
                            seed=3)
    report = ransac(est, options)
    assert not report.exhaustive and report.success and report.num_inliers == 60
    # Once a 60 %-inlier model is known, the rule asks for log(0.001)/log(1 - 0.36) ≈ 16
    # samples: the loop stops at that count, or right after the first all-inlier sample if
    # that came later.
    first_good = next(i for i, s in enumerate(est.seen) if max(s) < 60)
    expected = max(first_good + 1, math.ceil(required_iterations(0.6, 2, 0.999)))
    assert report.num_samples == expected


def test_shuffled_enumeration_draws_distinct_samples_and_stops_by_the_rule() -> None:
    rng = np.random.default_rng(2)
    values = np.concatenate([rng.normal(scale=0.01, size=12), rng.uniform(10, 100, 8)])
    est = LineEstimator(values)  # 12 inliers of 20: 66 of the 190 pairs are all-inlier
    options = RansacOptions(max_exhaustive=0, max_enumerated=1000, batch_size=1, seed=5)
    report = ransac(est, options)
    assert not report.exhaustive and report.success and report.num_inliers == 12
    assert len(set(est.seen)) == len(est.seen)  # without replacement
    first_good = next(i for i, s in enumerate(est.seen) if max(s) < 12)
    rule = required_samples_without_replacement(12, 20, 2, 0.999)
    assert rule == pytest.approx(math.log(0.001) / math.log(1 - 66 / 190))
    assert report.num_samples == max(first_good + 1, math.ceil(rule))
    # Without a consistent model it visits every sample once, then stops.
    est = LineEstimator(np.arange(12, dtype=float) * 10, tol=0.01)
    report = ransac(est, RansacOptions(max_exhaustive=0, max_enumerated=1000, batch_size=7))
    assert report.num_samples == 66 and sorted(est.seen) == list(combinations(range(12), 2))


def test_random_sampling_respects_max_iterations_without_inliers() -> None:
    est = LineEstimator(np.arange(50, dtype=float) * 10, tol=0.01)  # every model explains 0-1
    report = ransac(est, RansacOptions(max_exhaustive=0, max_iterations=37, batch_size=10))
    assert report.num_samples == 37


def test_too_little_data_is_a_report_not_an_error() -> None:
    report = ransac(LineEstimator(np.array([1.0]), sample_size=2), RansacOptions())
    assert not report.success and report.model is None and report.num_samples == 0


def test_invalid_options() -> None:
    with pytest.raises(ValueError, match="confidence"):
        ransac(LineEstimator(np.zeros(3)), RansacOptions(confidence=1.0))


def test_guided_samples_are_visited_in_their_order_and_stopped_by_the_rule() -> None:
    rng = np.random.default_rng(3)
    values = np.concatenate([rng.normal(scale=0.01, size=6), rng.uniform(10, 100, 14)])
    ranked = [(0, 1), (2, 3)] + [(i, j) for i in range(6, 20) for j in range(i + 1, 20)]
    est = LineEstimator(values, guided=np.array(ranked, dtype=np.int64))
    report = ransac(est, RansacOptions(max_exhaustive=0, batch_size=1))
    assert report.success and report.num_inliers == 6
    assert est.seen[:2] == [(0, 1), (2, 3)]  # in the given order, none drawn at random
    assert set(est.seen) <= set(ranked)
    # 6 inliers: C(6, 2) = 15 good samples among the T listed -> the rule's count.
    rule = math.log(0.001) / math.log(1 - 15 / len(ranked))
    assert report.num_samples == math.ceil(rule) < len(ranked)

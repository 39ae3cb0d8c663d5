"""A generic, batched RANSAC loop over an estimator contract (PoseLib / COLMAP style).

Knows nothing about ellipses: an estimator turns minimal samples of data indices into a batch
of models and scores them. Samples are processed in batches so that estimators can vectorize.

Four ways to draw minimal samples, by how many there are (``C(n, s)``) and what the estimator
knows:

* at most ``max_exhaustive``: every sample, in lexicographic order (deterministic, and the
  usual case for a handful of detections);
* at most ``max_enumerated``: every sample in a seeded random order (sampling without
  replacement), stopped by the adaptive rule below, at the latest when all were drawn;
* more: samples drawn at random with replacement, stopped by the rule;
* or, when the estimator lists ``guided`` samples (those it knows can be right, in a random
  order), those in their order, stopped by the rule with ``C(n, s)`` replaced by their
  number ``T``.

The rule: once the best model explains ``I`` of the ``n`` data, a sample is all-inlier with
probability ``w = C(I, s) / C(n, s)`` without replacement (``(I / n)^s`` with), and
``N = log(1 - p) / log(1 - w)`` samples make the chance of never drawing one at most ``1 - p``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from typing import Generic, Protocol, TypeVar

import numpy as np

from service.pose.types import IntArray

ModelBatch = TypeVar("ModelBatch")
ModelBatch_co = TypeVar("ModelBatch_co", covariant=True)


class Estimator(Protocol[ModelBatch]):
    """What the loop needs from a problem.

    ``generate`` may return any number of models per sample (zero to several); ``score``
    returns one score and one inlier count per model of the batch; ``select`` picks one model
    of a batch (as a batch of one).
    """

    @property
    def num_data(self) -> int:
        """How many data points (here: candidate ellipse–ellipsoid pairs)."""
        ...

    @property
    def sample_size(self) -> int:
        """Data points per minimal sample."""
        ...

    @property
    def guided(self) -> IntArray | None:
        """Minimal samples (T, s) to visit in this order instead of drawing (None: draw)."""
        ...

    def valid_samples(self, samples: IntArray) -> np.ndarray:
        """Mask (B,) of the samples (B, s) worth solving."""
        ...

    def generate(self, samples: IntArray) -> ModelBatch:
        """Models from valid samples (B, s)."""
        ...

    def score(self, models: ModelBatch) -> tuple[np.ndarray, np.ndarray]:
        """Scores (H,) (higher is better) and inlier counts (H,) of H models."""
        ...

    def select(self, models: ModelBatch, index: int) -> ModelBatch:
        """Model ``index`` of a batch."""
        ...


#: First and least batch over guided samples: every one is worth solving (none is refused
#: by ``valid_samples``), so a batch takes only what the stopping rule still asks for, down
#: to this many.
GUIDED_BATCH = 64


@dataclass(frozen=True)
class RansacOptions:
    """Loop options; see the module docstring for the stopping rule."""

    max_exhaustive: int = 20000
    max_enumerated: int = 20000
    max_iterations: int = 5000
    min_iterations: int = 0
    confidence: float = 0.999
    batch_size: int = 256
    seed: int = 0

    def validate(self) -> None:
        """Raise ``ValueError`` for options out of range."""
        if not 0 < self.confidence < 1:
            raise ValueError("RansacOptions: confidence must be in (0, 1)")
        if self.max_iterations < 1 or self.batch_size < 1 or self.min_iterations < 0:
            raise ValueError("RansacOptions: iteration counts must be positive")


@dataclass(frozen=True)
class RansacReport(Generic[ModelBatch]):
    """Result of the loop.

    Attributes:
        success: a model with a finite score was found.
        model: the best model (a batch of one), or None when not successful.
        score, num_inliers: of the best model.
        num_samples: minimal samples drawn (valid or not); num_models: models scored.
        exhaustive: whether every minimal sample was enumerated.
    """

    success: bool
    model: ModelBatch | None
    score: float
    num_inliers: int
    num_samples: int
    num_models: int
    exhaustive: bool


def required_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Samples needed so that one is all-inlier with probability ``confidence``.

    Samples drawn with replacement, a share ``inlier_ratio`` of the data being inliers.

    >>> math.ceil(required_iterations(0.5, 3, 0.99))
    35
    """
    return _samples_for(inlier_ratio**sample_size if inlier_ratio > 0 else 0.0, confidence)


def required_samples_without_replacement(num_inliers: int, num_data: int, sample_size: int,
                                         confidence: float) -> float:
    """:func:`required_iterations` for distinct samples (drawn without replacement).

    The share of all-inlier samples is then ``C(I, s) / C(n, s)``.

    >>> math.ceil(required_samples_without_replacement(6, 13, 3, 0.999))
    96
    """
    good = math.comb(num_inliers, sample_size) / math.comb(num_data, sample_size)
    return _samples_for(good, confidence)


def _samples_for(p_good: float, confidence: float) -> float:
    if p_good <= 0:
        return math.inf
    if p_good >= 1:
        return 1.0
    return math.log(1 - confidence) / math.log(1 - p_good)


@lru_cache(maxsize=16)
def _combinations(n: int, s: int) -> IntArray:
    """Every s-subset of range(n) (C(n, s), s), lexicographic; cached (frames repeat sizes)."""
    out = np.array(list(combinations(range(n), s)), dtype=np.int64).reshape(-1, s)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _shuffled_combinations(n: int, s: int, seed: int) -> IntArray:
    """:func:`_combinations` in a random order fixed by ``seed`` (cached like it)."""
    out = _combinations(n, s)[np.random.default_rng(seed).permutation(math.comb(n, s))]
    out.setflags(write=False)
    return out


def _random_samples(n: int, s: int, batch: int, rng: np.random.Generator) -> IntArray:
    keys = rng.random((batch, n))
    return np.argsort(keys, 1)[:, :s].astype(np.int64)


def _sample_list(estimator: Estimator[ModelBatch], options: RansacOptions
                 ) -> tuple[IntArray | None, bool]:
    """The samples to visit in order (None: draw at random) and whether they are all."""
    n, s = estimator.num_data, estimator.sample_size
    if estimator.guided is not None:
        return estimator.guided, False
    total = math.comb(n, s)
    if total <= options.max_exhaustive:
        return _combinations(n, s), True
    if total <= options.max_enumerated:
        return _shuffled_combinations(n, s, options.seed), False
    return None, False


def ransac(estimator: Estimator[ModelBatch], options: RansacOptions) -> RansacReport[ModelBatch]:
    """Run the loop; never raises for lack of data (the report says so)."""
    options.validate()
    n, s = estimator.num_data, estimator.sample_size
    if n < s:
        return RansacReport(False, None, -math.inf, 0, 0, 0, False)
    listed, exhaustive = _sample_list(estimator, options)
    best: tuple[float, int, ModelBatch | None] = (-math.inf, 0, None)
    drawn = scored = position = 0
    rng = np.random.default_rng(options.seed)
    while True:
        if listed is not None:
            # Without replacement: C(I, s) of the listed samples are all-inlier.
            needed = _samples_for(math.comb(best[1], s) / max(len(listed), 1),
                                  options.confidence)
            if not exhaustive and drawn >= max(options.min_iterations,
                                               min(options.max_iterations, needed)):
                break
            if position >= len(listed):
                break
            take = options.batch_size
            if estimator.guided is not None:  # small first, then what the rule asks for
                take = min(take, GUIDED_BATCH if not math.isfinite(needed)
                           else max(GUIDED_BATCH, math.ceil(needed) - drawn))
            # A copy: numba dispatches read-only (cached) arrays slowly.
            samples = listed[position:position + take].copy()
            position += len(samples)
            if not exhaustive:
                samples = samples[: options.max_iterations - drawn]
        else:
            limit = max(options.min_iterations, min(
                options.max_iterations, required_iterations(best[1] / n, s, options.confidence)))
            if drawn >= limit:
                break
            samples = _random_samples(n, s, min(options.batch_size, options.max_iterations - drawn),
                                      rng)
        drawn += len(samples)
        samples = samples[estimator.valid_samples(samples)]
        if len(samples) == 0:
            continue
        models = estimator.generate(samples)
        scores, inliers = estimator.score(models)
        scored += len(scores)
        if len(scores) and np.max(scores) > best[0]:
            i = int(np.argmax(scores))
            best = (float(scores[i]), int(inliers[i]), estimator.select(models, i))
    return RansacReport(best[2] is not None and math.isfinite(best[0]), best[2], best[0],
                        best[1], drawn, scored, exhaustive)

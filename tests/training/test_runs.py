"""What every training run shares: epochs of a small set, the schedule, the quality gate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.runs import (
    epoch_order,
    held_out_images,
    held_out_split,
    learning_rate_factor,
    quality_warnings,
)


def test_a_small_set_is_repeated_up_to_the_epoch_minimum() -> None:
    rng = np.random.default_rng(0)
    order = epoch_order(rng, 7, 30)
    assert len(order) == 30 and set(order.tolist()) == set(range(7))
    counts = np.bincount(order, minlength=7)
    assert counts.max() - counts.min() <= 1  # whole permutations, the last one cut
    assert len(epoch_order(rng, 50, 30)) == 50  # a large set is one pass


def test_the_learning_rate_warms_up_then_anneals() -> None:
    total, warmup = 1000, 50
    factors = [learning_rate_factor(s, total, warmup) for s in range(total)]
    assert factors[0] == pytest.approx(1 / warmup) and factors[warmup - 1] == pytest.approx(1)
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1:], strict=False))
    assert factors[-1] == pytest.approx(0.01, abs=1e-3)


def test_the_split_is_by_frame_among_all_images() -> None:
    # frames 0..9; only some hold an annotation: the split must not follow those
    images = [Path(f"im/{k:03d}.jpg") for k in range(10)]
    held = held_out_images(images, 5)
    assert held == {images[0], images[5]}
    items = [(images[k], j) for k in (1, 2, 5, 6, 7) for j in range(2)]
    train, test = held_out_split(items, lambda i: i[0], 5, images)
    assert {i[0] for i in test} == {images[5]}
    assert not {i[0] for i in train} & {i[0] for i in test}
    # counted among the annotated frames only, the stride would have held out 1 and 7
    _, drifted = held_out_split(items, lambda i: i[0], 2)
    assert {i[0] for i in drifted} != {i[0] for i in test}


def test_useless_models_are_named_and_good_ones_are_not() -> None:
    assert quality_warnings({"val_recall": 0.95, "val_precision": 0.97, "val_count": 60}) == []
    (dead,) = quality_warnings({"val_recall": 0.0, "val_precision": 0.0, "val_count": 60})
    assert "recall 0.00" in dead and "--epochs" in dead
    assert quality_warnings({"val_iou": 0.95, "val_inscribed_iou": 0.91, "val_count": 9}) == []
    (worse,) = quality_warnings({"val_iou": 0.85, "val_inscribed_iou": 0.92, "val_count": 9})
    assert "inscribed" in worse
    (empty,) = quality_warnings({"val_recall": 0.0, "val_precision": 0.0, "val_count": 0})
    assert "nothing was held out" in empty

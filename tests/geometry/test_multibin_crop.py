"""MultiBin angle encoding and the predictor's crop map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.geometry.crop import crop_from_image
from service.geometry.ellipse import Ellipse
from service.geometry.multibin import MultiBin

angles = st.floats(-np.pi / 2, np.pi / 2 - 1e-9, allow_nan=False)


@given(angles, st.integers(1, 8), st.floats(0.0, 0.9))
def test_encode_then_decode_is_the_identity(theta: float, n: int, overlap: float) -> None:
    mb = MultiBin(n, overlap)
    covering, target, best = mb.encode(np.array(theta))
    assert 1 <= covering.sum() <= 2 and covering[best]
    scores = np.zeros(n)
    scores[best] = 1.0
    back = float(mb.decode(scores, target))
    assert np.angle(np.exp(2j * (back - theta))) == pytest.approx(0.0, abs=1e-9)


def test_bins_layout_overlap_and_wrap() -> None:
    mb = MultiBin(4, 0.2)
    np.testing.assert_allclose(mb.centers, [-3 * np.pi / 8, -np.pi / 8, np.pi / 8, 3 * np.pi / 8])
    assert mb.covering(np.array(0.0)).tolist() == [False, True, True, False]  # a border
    assert mb.covering(np.array(np.pi / 8)).tolist() == [False, False, True, False]
    # -π/2 (= π/2) is covered by the first and the last bin: neighbours through the wrap.
    assert mb.covering(np.array(-np.pi / 2)).tolist() == [True, False, False, True]
    no_overlap = MultiBin(4, 0.0)
    assert no_overlap.covering(np.array(0.1)).sum() == 1
    with pytest.raises(ValueError):
        MultiBin(0)


def test_decode_uses_the_most_confident_bin_and_normalizes() -> None:
    mb = MultiBin(2, 0.1)  # centres -π/4 and +π/4
    corrections = np.array([[3.0, 0.0], [2.0, 2.0]])  # bin 1: +45° (unnormalized)
    # π/4 + π/4 = π/2, which is -π/2 in the canonical range.
    assert float(mb.decode(np.array([0.2, 0.8]), corrections)) == pytest.approx(-np.pi / 2)
    assert float(mb.decode(np.array([0.9, 0.1]), corrections)) == pytest.approx(-np.pi / 4)


def test_crop_map_sends_the_square_to_the_crop() -> None:
    box = np.array([100.0, 50.0, 180.0, 110.0])  # 80 × 60: the square is 80 × 80
    H = crop_from_image(box, 64)
    corners = np.array([[100.0, 40.0, 1.0], [180.0, 120.0, 1.0]])  # the square's extent
    np.testing.assert_allclose((corners @ H.T)[:, :2], [[-0.5, -0.5], [63.5, 63.5]])
    e = Ellipse([140.0, 80.0], [40.0, 30.0], 0.2)
    out = e.transform(H)
    np.testing.assert_allclose(out.center, [31.5, 31.5])
    np.testing.assert_allclose(out.axes, [32.0, 24.0])  # scaled by 64 / 80
    with_margin = crop_from_image(box, 64, margin=0.25)
    assert with_margin[0, 0] == pytest.approx(64 / 100)
    assert crop_from_image(np.tile(box, (3, 1)), 32).shape == (3, 3, 3)

"""MultiBin encoding of the ellipse angle (the paper §4.2–4.3, after Mousavian et al. 2017).

The canonical angle θ ∈ [-π/2, π/2) is π-periodic. ``n`` bins of width ``w = π/n`` are centred
at ``σ_i = -π/2 + (i + ½) w``; bin i *covers* θ when ``|wrap_π(θ - σ_i)| <= (w/2)(1 + overlap)``
(so with an overlap, an angle near a border is covered by two bins; bins 0 and n-1 are
neighbours through the wrap). A prediction is a confidence per bin and a correction
``Δ_i = (cos, sin)`` per bin; the angle is ``σ_{i*} + atan2(sin, cos)`` of the most confident
bin, wrapped to the canonical range.

Targets for training: the covering mask ``o_i`` and the offsets ``θ - σ_i`` (wrapped), with
which the loss ``-(1/n_θ) Σ o_i cos(θ - σ_i - Δ_i)`` is computed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry.ellipse import wrap_half_pi
from service.geometry.types import BoolArray, FloatArray


@dataclass(frozen=True)
class MultiBin:
    """Bin layout.

    Attributes:
        num_bins: n.
        overlap: extra coverage of each bin, as a fraction of its width (0 = disjoint).
    """

    num_bins: int = 4
    overlap: float = 0.2

    def __post_init__(self) -> None:
        if self.num_bins < 1 or not 0 <= self.overlap < 1:
            raise ValueError("MultiBin: need num_bins >= 1 and 0 <= overlap < 1")

    @property
    def width(self) -> float:
        """Bin width π/n (radians)."""
        return float(np.pi / self.num_bins)

    @property
    def centers(self) -> FloatArray:
        """Bin centres σ_i (n,)."""
        return np.asarray(-np.pi / 2 + (np.arange(self.num_bins) + 0.5) * self.width, float)

    def offsets(self, angle: FloatArray) -> FloatArray:
        """``wrap_π(θ - σ_i)`` (..., n) in [-π/2, π/2)."""
        return wrap_half_pi(np.asarray(angle, dtype=float)[..., None] - self.centers)

    def covering(self, angle: FloatArray) -> BoolArray:
        """Mask (..., n) of the bins that cover each angle (one or two)."""
        half = self.width / 2 * (1 + self.overlap)
        return np.asarray(np.abs(self.offsets(angle)) <= half + 1e-12)

    def encode(self, angle: FloatArray) -> tuple[BoolArray, FloatArray, FloatArray]:
        """Training targets: covering mask (..., n), correction cos/sin (..., n, 2), bin id (...).

        The bin id is the nearest bin (the classification target).
        """
        off = self.offsets(angle)
        target = np.stack([np.cos(off), np.sin(off)], -1)
        return self.covering(angle), target, np.argmin(np.abs(off), -1)

    def decode(self, scores: FloatArray, corrections: FloatArray) -> FloatArray:
        """Angles (...) from bin scores (..., n) and corrections (..., n, 2) (any norm)."""
        best = np.argmax(scores, -1)
        c = np.take_along_axis(corrections, best[..., None, None], -2)[..., 0, :]
        delta = np.arctan2(c[..., 1], c[..., 0])
        return wrap_half_pi(self.centers[best] + delta)

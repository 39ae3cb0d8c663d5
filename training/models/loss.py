"""The paper's loss (§4.3): ``α (L_center + L_dim) + (L_bin + β L_correction)``, α = 0.01, β = 1.

``L_center``, ``L_dim``: squared errors (mean over the batch) of the centre and the axes in
crop pixels (the network predicts crop-size fractions; ``scale`` = the crop side turns them
into pixels). The paper leaves the unit open; with fractions, α = 0.01 makes these terms
~10⁻⁶ of the angle terms and the backbone learns almost nothing for the centre and axes
(measured: held-out IoU 0.87 after 9 epochs against 0.92 for the inscribed baseline), while
in pixels a 3 px error weighs 0.09, the order of the angle terms — the balance α was meant to
strike; ``L_bin``: cross-entropy on the nearest bin; ``L_correction``:
``-(1/n_θ) Σ_i o_i cos(θ - σ_i - Δθ_i)`` over the bins covering the target angle, computed as
``-Σ o_i (cos Δ*_i cos Δθ_i + sin Δ*_i sin Δθ_i) / n_θ`` with ``Δ*_i = θ - σ_i``.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def multibin_loss(pred: tuple[torch.Tensor, ...], target_center: torch.Tensor,
                  target_axes: torch.Tensor, covering: torch.Tensor, target_corr: torch.Tensor,
                  target_bin: torch.Tensor, alpha: float = 0.01, beta: float = 1.0,
                  scale: float = 1.0) -> dict[str, torch.Tensor]:
    """Loss terms and total for predictions of one object per sample.

    Args:
        pred: centre (B, 2), axes (B, 2), bin logits (B, n), corrections (B, n, 2).
        target_center: (B, 2) crop-size fractions.
        target_axes: (B, 2) crop-size fractions.
        covering: (B, n) bool, the bins covering the target angle.
        target_corr: (B, n, 2) cos/sin of the target offsets from each bin centre.
        target_bin: (B,) nearest bin.
        alpha: weight of the centre and axes terms (the paper: 0.01).
        beta: weight of the correction term (the paper: 1.0).
        scale: crop side in px: centre and axes errors are measured in crop pixels.
    """
    center, axes, bins, corr = pred
    l_center = ((scale * (center - target_center)) ** 2).sum(-1).mean()
    l_dim = ((scale * (axes - target_axes)) ** 2).sum(-1).mean()
    l_bin = F.cross_entropy(bins, target_bin)
    cos = (corr * target_corr).sum(-1)  # cos(Δ* - Δθ) per bin
    o = covering.float()
    l_corr = -((o * cos).sum(-1) / o.sum(-1).clamp_min(1.0)).mean()
    total = alpha * (l_center + l_dim) + (l_bin + beta * l_corr)
    return {"total": total, "center": l_center, "dim": l_dim, "bin": l_bin,
            "correction": l_corr}

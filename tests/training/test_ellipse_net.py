"""The ellipse predictor: shapes, a loss that decreases on a tiny set, ONNX parity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from service.geometry.multibin import MultiBin
from training.export.onnx_export import export_ellipse_net
from training.models.ellipse_net import EllipseNet, EllipseNetConfig
from training.models.loss import multibin_loss


def tiny_set(rng: np.random.Generator, n: int, size: int) -> tuple[torch.Tensor, ...]:
    """Crops with one drawn ellipse each and its exact targets."""
    import cv2

    mb = MultiBin(4, 0.2)
    crops, centers, axes, angles = [], [], [], []
    for _ in range(n):
        c = rng.uniform(0.35, 0.65, 2) * size
        a = np.sort(rng.uniform(0.15, 0.4, 2) * size)[::-1]
        t = rng.uniform(-np.pi / 2, np.pi / 2)
        img = np.zeros((size, size, 3), np.uint8)
        cv2.ellipse(img, (int(c[0]), int(c[1])), (int(a[0]), int(a[1])), float(np.degrees(t)),
                    0, 360, (255, 200, 100), -1)
        crops.append(img)
        centers.append(c / size)
        axes.append(a / size)
        angles.append(t)
    covering, corr, best = mb.encode(np.array(angles))
    x = torch.tensor(np.stack(crops)).permute(0, 3, 1, 2).float() / 255
    return (x, torch.tensor(np.array(centers)).float(), torch.tensor(np.array(axes)).float(),
            torch.tensor(covering), torch.tensor(corr).float(), torch.tensor(best))


def test_shapes_per_object() -> None:
    net = EllipseNet(EllipseNetConfig(input_size=64, num_objects=3, num_bins=5, width=8))
    with torch.no_grad():
        center, axes, bins, corr = net(torch.rand(4, 3, 64, 64))
    assert center.shape == (4, 3, 2) and axes.shape == (4, 3, 2)
    assert bins.shape == (4, 3, 5) and corr.shape == (4, 3, 5, 2)
    assert torch.allclose(corr.norm(dim=-1), torch.ones(4, 3, 5), atol=1e-5)
    assert float(center.min()) >= 0 and float(center.max()) <= 1


def test_vgg19_backbone_shapes_and_size_rule() -> None:
    net = EllipseNet(EllipseNetConfig(input_size=64, backbone="vgg19", num_objects=2))
    with torch.no_grad():
        center, axes, bins, corr = net(torch.rand(1, 3, 64, 64))
    assert center.shape == axes.shape == (1, 2, 2)
    assert bins.shape == (1, 2, 4) and corr.shape == (1, 2, 4, 2)
    import pytest

    with pytest.raises(ValueError, match="multiple of 32"):
        EllipseNet(EllipseNetConfig(input_size=100))


@pytest.mark.slow
def test_loss_falls_when_fitting_a_tiny_set(rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    x, c, a, cov, corr, best = tiny_set(rng, 16, 64)
    net = EllipseNet(EllipseNetConfig(input_size=64, width=8, head_width=64))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def loss() -> torch.Tensor:
        center, axes, bins, cr = net(x)
        terms = multibin_loss((center[:, 0], axes[:, 0], bins[:, 0], cr[:, 0]), c, a, cov, corr,
                              best)
        return terms["total"]

    net.train()
    first = loss().item()
    for _ in range(60):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    assert loss().item() < 0.5 * first


def test_onnx_export_matches_torch_and_carries_metadata(tmp_path: Path) -> None:
    torch.manual_seed(1)
    net = EllipseNet(EllipseNetConfig(input_size=64, num_objects=2, width=8)).eval()
    path = export_ellipse_net(net, tmp_path / "ellipse_net" / "1",
                              {"object_ids": [3, 5], "labels": ["mug", "mug"], "commit": "test"})
    pixels = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)  # as the server has them
    with torch.no_grad():
        expected = [t.numpy() for t in net(pixels.permute(0, 3, 1, 2).float() / 255)]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"crops": pixels.numpy()})
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_allclose(g, e, atol=1e-4)
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}
    assert meta["object_ids"] == [3, 5] and meta["num_bins"] == 4 and meta["input_size"] == 64
    assert meta["input_format"] == "uint8_nhwc" and meta["backbone"] == "lite"
    assert json.loads((path.parent / "model.json").read_text()) == meta

"""Training the ellipse predictor on an annotated dataset: a resumable run folder.

    python -m training.train_predictor --dataset annotated.json --map map.json
        --output runs/predictor [--epochs 30] [--size 128] [--val-every 5]

The run folder holds ``config.json``, ``checkpoint.pt`` (model, optimizer, epoch: a new call
with the same folder resumes), ``metrics.jsonl`` (one line per epoch: losses, and on held-out
views the mean IoU of the predicted ellipses with the ground truth next to the IoU of the
inscribed-ellipse baseline on the same boxes) and, at the end, the ONNX export.

Held-out views: every ``val_every``-th image of the dataset.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.geometry.ellipse import Ellipse
from service.geometry.iou import ellipse_iou
from service.geometry.multibin import MultiBin
from service.scene.scene_map import load_scene_map
from training.data.augment import AugmentOptions
from training.data.crops import CropTargets, Sample, make_crop, samples
from training.export.onnx_export import export_ellipse_net
from training.models.ellipse_net import EllipseNet, EllipseNetConfig
from training.models.loss import multibin_loss


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run (saved as ``config.json``)."""

    dataset: str
    map: str
    epochs: int = 30
    size: int = 128
    batch: int = 32
    lr: float = 1e-3
    num_bins: int = 4
    overlap: float = 0.2
    width: int = 32
    val_every: int = 5
    margin: float = 0.1
    seed: int = 0


def _batch(items: list[CropTargets]) -> tuple[torch.Tensor, ...]:
    x = torch.tensor(np.stack([c.crop for c in items])).permute(0, 3, 1, 2).float() / 255
    return (x, torch.tensor(np.stack([c.center for c in items])).float(),
            torch.tensor(np.stack([c.axes for c in items])).float(),
            torch.tensor(np.stack([c.covering for c in items])),
            torch.tensor(np.stack([c.corrections for c in items])).float(),
            torch.tensor([c.bin for c in items]), torch.tensor([c.object_index for c in items]))


def _pick(pred: tuple[torch.Tensor, ...], obj: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each sample's own object head: (B, M, ...) → (B, ...)."""
    rows = torch.arange(obj.shape[0])
    return tuple(t[rows, obj] for t in pred)


def evaluate(net: EllipseNet, items: list[Sample], config: TrainConfig) -> dict[str, float]:
    """Mean IoU with the ground truth of predicted vs inscribed ellipses, in the crops."""
    mb = MultiBin(config.num_bins, config.overlap)
    crops = [c for c in (make_crop(s, config.size, mb, None, margin=config.margin)
                         for s in items) if c is not None]
    if not crops:
        return {"val_iou": float("nan"), "val_inscribed_iou": float("nan"), "val_count": 0}
    net.eval()
    x, *_, obj = _batch(crops)
    with torch.no_grad():
        center, axes, bins, corr = _pick(net(x), obj)
    angle = mb.decode(bins.numpy(), corr.numpy())
    s = config.size
    pred = Ellipse(center.numpy() * s, np.maximum(axes.numpy() * s, 1e-3), angle)
    truth = Ellipse(np.stack([c.center for c in crops]) * s, np.stack([c.axes for c in crops]) * s,
                    np.array([c.angle for c in crops]))
    inscribed = Ellipse.inscribed_in_box(truth.box())
    return {"val_iou": float(np.mean(ellipse_iou(pred, truth))),
            "val_inscribed_iou": float(np.mean(ellipse_iou(inscribed, truth))),
            "val_count": len(crops)}


def train(config: TrainConfig, output: Path, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) training; returns the last metrics line."""
    output.mkdir(parents=True, exist_ok=True)
    (output / "config.json").write_text(json.dumps(asdict(config), indent=2) + "\n")
    scene = load_scene_map(config.map)
    ids = scene.object_ids.tolist()
    every = samples(Path(config.dataset), ids)
    names = sorted({s.image for s in every})
    held = set(names[:: config.val_every])
    train_set = [s for s in every if s.image not in held]
    val_set = [s for s in every if s.image in held]
    torch.manual_seed(config.seed)
    net = EllipseNet(EllipseNetConfig(config.size, "small", config.num_bins, len(ids),
                                      config.width))
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    start = 0
    ckpt = output / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=True)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start = int(state["epoch"])
    mb = MultiBin(config.num_bins, config.overlap)
    augment = AugmentOptions()
    last: dict[str, Any] = {}
    for epoch in range(start, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(len(train_set))
        net.train()
        losses, t0 = [], time.perf_counter()
        for i in range(0, len(order), config.batch):
            crops = [c for c in (make_crop(train_set[j], config.size, mb, rng, augment,
                                           config.margin) for j in order[i : i + config.batch])
                     if c is not None]
            if len(crops) < 2:
                continue
            x, center, axes, cov, corr, best, obj = _batch(crops)
            terms = multibin_loss(_pick(net(x), obj), center, axes, cov, corr, best)
            opt.zero_grad()
            terms["total"].backward()
            opt.step()
            losses.append(float(terms["total"]))
        last = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else float("nan"),
                "seconds": round(time.perf_counter() - t0, 2), **evaluate(net, val_set, config)}
        with (output / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(last) + "\n")
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(),
                    "epoch": epoch + 1}, ckpt)
        if progress:
            sys.stderr.write(f"epoch {epoch + 1}/{config.epochs}: loss {last['loss']:.4f} "
                             f"val IoU {last['val_iou']:.3f} (inscribed "
                             f"{last['val_inscribed_iou']:.3f})\n")
    labels = [scene.label(o.category_id) for o in scene.objects]
    export_ellipse_net(net, output / "ellipse_net", {"object_ids": ids, "labels": labels,
                                                     "scene": scene.name,
                                                     "margin": config.margin,
                                                     "overlap": config.overlap})
    return last


def main(argv: list[str] | None = None) -> int:
    """Command line of this module."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="annotated dataset (reloc map annotate)")
    p.add_argument("--map", required=True, help="the scene map the annotations come from")
    p.add_argument("--output", required=True, help="run folder (resumed if it exists)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--val-every", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    config = TrainConfig(a.dataset, a.map, a.epochs, a.size, a.batch, a.lr, val_every=a.val_every,
                         seed=a.seed)
    train(config, Path(a.output))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Training the ellipse predictor on an annotated dataset (``reloc train predictor``).

The run folder (see :mod:`training.runs`) gets ``config.json``, ``checkpoint.pt``,
``metrics.jsonl``, ``curves.png`` and, at the end, the ONNX export in ``ellipse_net/``.

Held-out views are every ``val_every``-th image of the dataset (by name, among all its
images: :func:`training.runs.held_out_split`). Each epoch reports, on them,
the mean IoU in the image between the ground-truth ellipse and (a) the predicted ellipse,
(b) the axis-aligned ellipse inscribed in the same box (the paper's baseline), both for the
exact box of the ground-truth ellipse and for a detector-like box (each side moved by
N(0, ``val_jitter`` × the box size), fixed draws). An epoch is a pass over the training
crops, or ``min_epoch_items`` draws from them when there are fewer. At the end, a predictor
no better than the inscribed ellipses is announced as unfit
(:func:`training.runs.quality_warnings`), and its ``model.json`` says so.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from service.geometry.ellipse import Ellipse
from service.geometry.iou import ellipse_iou
from service.geometry.multibin import MultiBin
from service.inference.predictor import decode_ellipses
from service.scene.dataset import load_dataset
from service.scene.scene_map import load_scene_map
from training.data.augment import AugmentOptions
from training.data.crops import CropTargets, ImageCache, Sample, jitter_box, make_crop, samples
from training.export.onnx_export import export_ellipse_net
from training.models.blocks import in_memory_format
from training.models.ellipse_net import EllipseNet, EllipseNetConfig
from training.models.loss import multibin_loss
from training.runs import (
    announce,
    fit,
    git_commit,
    held_out_split,
    quality_warnings,
    write_config,
)


@dataclass(frozen=True)
class PredictorConfig:
    """Everything that defines a predictor run (saved as ``config.json``)."""

    dataset: str
    map: str
    epochs: int = 30
    size: int = 128
    backbone: str = "lite"
    batch: int = 32
    lr: float = 2e-3
    num_bins: int = 4
    overlap: float = 0.2
    width: int = 32
    val_every: int = 5
    val_jitter: float = 0.05
    margin: float = 0.1
    seed: int = 0
    min_epoch_items: int = 2048
    crop_boxes: str = "ellipse"  # or "annotation" (:func:`training.data.crops.samples`)

    #: What settings added since meant for the runs written before them.
    LEGACY: ClassVar[dict[str, Any]] = {"crop_boxes": "ellipse"}


def _batch(items: list[CropTargets]) -> tuple[torch.Tensor, ...]:
    x = torch.tensor(np.stack([c.crop for c in items])).permute(0, 3, 1, 2).float() / 255
    x = x.contiguous(memory_format=torch.channels_last)
    return (x, torch.tensor(np.stack([c.center for c in items])).float(),
            torch.tensor(np.stack([c.axes for c in items])).float(),
            torch.tensor(np.stack([c.covering for c in items])),
            torch.tensor(np.stack([c.corrections for c in items])).float(),
            torch.tensor([c.bin for c in items]), torch.tensor([c.object_index for c in items]))


def _pick(pred: tuple[torch.Tensor, ...], obj: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each sample's own object head: (B, M, ...) → (B, ...)."""
    rows = torch.arange(obj.shape[0])
    return tuple(t[rows, obj] for t in pred)


def predict_in_image(net: EllipseNet, crops: list[CropTargets], multibin: MultiBin,
                     chunk: int = 64) -> Ellipse:
    """The network's ellipse of each crop's own object, mapped back to image pixels (B,)."""
    net.eval()
    out = []
    for i in range(0, len(crops), chunk):
        part = crops[i : i + chunk]
        x, *_, obj = _batch(part)
        with torch.no_grad():
            center, axes, bins, corr = (t.numpy() for t in _pick(net(x), obj))
        H = np.stack([c.crop_from_image for c in part])
        out.append(decode_ellipses(center, axes, bins, corr, H, net.config.input_size,
                                   multibin))
    return Ellipse.concatenate(out)


def evaluate(net: EllipseNet, items: list[Sample], config: PredictorConfig,
             images: ImageCache) -> dict[str, float]:
    """Held-out IoUs (image frame) of predicted and inscribed ellipses, exact and noisy boxes."""
    mb = MultiBin(config.num_bins, config.overlap)
    rng = np.random.default_rng(12345)
    out: dict[str, float] = {"val_count": float(len(items))}
    if not items:
        return out
    truth = Ellipse.stack([s.ellipse for s in items])
    for tag, jitter in (("", 0.0), ("_jittered", config.val_jitter)):
        boxes = [jitter_box(s.crop_box(), rng, jitter) if jitter else s.crop_box()
                 for s in items]
        crops = [make_crop(s, config.size, mb, None, margin=config.margin, box=b, images=images)
                 for s, b in zip(items, boxes, strict=True)]
        pred = predict_in_image(net, [c for c in crops if c is not None], mb)
        keep = np.array([c is not None for c in crops])
        iou = np.zeros(len(items))
        iou[keep] = np.nan_to_num(ellipse_iou(pred, truth[keep]))
        inscribed = Ellipse.inscribed_in_box(np.stack(boxes))
        out[f"val_iou{tag}"] = float(np.mean(iou))
        out[f"val_inscribed_iou{tag}"] = float(np.mean(ellipse_iou(inscribed, truth)))
    return out


def train_predictor(config: PredictorConfig, output: Path, show_progress: bool = True
                    ) -> dict[str, Any]:
    """Run (or resume) a predictor run; returns the last metrics line."""
    scene = load_scene_map(config.map)
    ids = scene.object_ids.tolist()
    images = load_dataset(Path(config.dataset))
    train_set, val_set = held_out_split(samples(images, ids, crop_boxes=config.crop_boxes),
                                        lambda s: s.image,
                                        config.val_every, [im.path for im in images])
    if not train_set:
        raise ValueError(f"{config.dataset}: no usable annotation of the map's objects")
    output.mkdir(parents=True, exist_ok=True)
    write_config(output, config)
    torch.manual_seed(config.seed)
    net = in_memory_format(build_net(config, len(ids)), torch.channels_last)
    mb = MultiBin(config.num_bins, config.overlap)
    augment, cache = AugmentOptions(), ImageCache()

    def loss_of(rng: np.random.Generator, indices: np.ndarray) -> torch.Tensor | None:
        crops = [c for c in (make_crop(train_set[j], config.size, mb, rng, augment,
                                       config.margin, images=cache) for j in indices)
                 if c is not None]
        if len(crops) < 2:  # batch norm needs two
            return None
        x, center, axes, cov, corr, best, obj = _batch(crops)
        return multibin_loss(_pick(net(x), obj), center, axes, cov, corr, best,
                             scale=config.size)["total"]

    last = fit(output, net, torch.optim.Adam(net.parameters(), lr=config.lr), config.epochs,
               config.seed, len(train_set), config.batch, loss_of,
               lambda: evaluate(net, val_set, config, cache), describe_epoch, show_progress,
               config.min_epoch_items)
    path = export_predictor(net, config, output / "ellipse_net", last)
    if show_progress:
        sys.stderr.write(f"wrote {path}\n")
    return last


def build_net(config: PredictorConfig, num_objects: int) -> EllipseNet:
    """The network a run's configuration describes (fresh weights)."""
    return EllipseNet(EllipseNetConfig(config.size, config.backbone, config.num_bins,
                                       num_objects, config.width))


def export_predictor(net: EllipseNet, config: PredictorConfig, folder: Path,
                     metrics: dict[str, Any]) -> Path:
    """ONNX export with the metadata the server reads (objects, bins, margin, commit).

    The held-out metrics go with it, and the warnings of a model unfit to serve
    (:func:`training.runs.quality_warnings`), which are also announced on stderr.
    """
    scene = load_scene_map(config.map)
    warnings = quality_warnings(metrics)
    announce(warnings, f"the ellipse predictor in {folder}")
    return export_ellipse_net(in_memory_format(net, torch.contiguous_format), folder, {
        "object_ids": scene.object_ids.tolist(),
        "labels": [scene.label(o.category_id) for o in scene.objects], "scene": scene.name,
        "margin": config.margin, "overlap": config.overlap, "training_commit": git_commit(),
        "metrics": {k: v for k, v in metrics.items() if k.startswith("val")},
        "warnings": warnings})


def describe_epoch(line: dict[str, Any]) -> str:
    """One epoch's progress line."""
    nan = float("nan")
    return (f"loss {line['loss']:.4f}  held-out IoU {line.get('val_iou', nan):.3f} (inscribed "
            f"{line.get('val_inscribed_iou', nan):.3f}), noisy boxes "
            f"{line.get('val_iou_jittered', nan):.3f} (inscribed "
            f"{line.get('val_inscribed_iou_jittered', nan):.3f})  {line['seconds']} s")

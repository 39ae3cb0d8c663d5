"""Training the object detector on an annotated dataset (``reloc train detector``).

Same run folder as the predictor (:mod:`training.runs`): ``config.json``, ``checkpoint.pt``
(resumable), ``metrics.jsonl``, ``curves.png`` and the ONNX export in ``detector/``. Each
epoch reports on the held-out views (every ``val_every``-th image) the recall and precision
at box IoU 0.5 of the decoded detections above the score threshold.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from service.scene.dataset import load_dataset
from service.scene.scene_map import SceneMap, load_scene_map
from training.data.augment import AugmentOptions
from training.data.crops import ImageCache
from training.data.detections import (
    DetectionSample,
    DetectionTargets,
    balanced_pool,
    detection_samples,
    make_example,
    make_mosaic,
)
from training.evaluate import match_boxes
from training.export.onnx_export import export_detector
from training.models.blocks import in_memory_format
from training.models.detector import (
    CenterDetector,
    DetectorConfig,
    DetectorWithDecoding,
    LiteDetector,
    build_detector,
    detector_loss,
)
from training.runs import (
    announce,
    fit,
    git_commit,
    held_out_split,
    quality_warnings,
    write_config,
)


@dataclass(frozen=True)
class DetectorTrainConfig:
    """Everything that defines a detector run (saved as ``config.json``)."""

    dataset: str
    map: str
    epochs: int = 30
    input_width: int = 320
    input_height: int = 240
    width: int = 64
    batch: int = 16
    lr: float = 4e-3
    val_every: int = 5
    min_visible: float = 0.3
    score_threshold: float = 0.3
    seed: int = 0
    arch: str = "lite"
    min_epoch_items: int = 512
    #: The random zoom about an object (log-uniform, :func:`training.data.augment.random_zoom`).
    #: 0.2 was tried for near_far_hard (far objects 8-24 px): far recall 0.605 against 0.614
    #: at 0.4, near held-out recall 0.868 against 0.912, so 0.4 stays the default.
    zoom_min: float = 0.4
    zoom_max: float = 2.5
    #: Draw the frames of rare labels more often (:func:`training.data.detections.balanced_pool`).
    #: Off by default: on near_far_hard (3 seeds) it found the rare labels (bunny 32-36 of 60
    #: instead of 0-16, can 6-10 of 34 instead of 0) but cost precision (640x480: 0.70 against
    #: 0.78 on average) and the pose (predicted median 3.32 cm against 3.02).
    balance: bool = False
    #: The share of examples that are a mosaic of four frames
    #: (:func:`training.data.detections.make_mosaic`): objects at a quarter to three quarters
    #: of their zoomed size, among real neighbours. On near_far_hard (3 seeds, balanced) 0.5
    #: found 0.70-0.78 of the far objects at 320x240 and 0.75 found 0.79-0.81, instead of
    #: 0.58-0.68, at a precision of 0.80-0.81 and 0.83-0.85; near held-out precision 0.73-0.82
    #: at 0.75 against 0.82-0.89. Off by default until the bundled scenes' models and the
    #: recipe are retrained with it.
    mosaic: float = 0.0

    #: What settings added since meant for the runs written before them.
    LEGACY: ClassVar[dict[str, Any]] = {"arch": "centernet-small", "zoom_min": 0.4,
                                        "zoom_max": 2.5, "mosaic": 0.0}

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> DetectorTrainConfig:
        """A run folder's ``config.json``, older runs' settings filled in (:data:`LEGACY`)."""
        return cls(**{**cls.LEGACY, **raw})


def _batch(items: list[DetectionTargets]
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Images (B, 3, H, W) in [0, 1], channels-last, then heatmap, size, offset, mask."""
    x = torch.tensor(np.stack([t.image for t in items])).permute(0, 3, 1, 2).float() / 255
    x = x.contiguous(memory_format=torch.channels_last)
    heatmap, size, offset, mask = (torch.tensor(np.stack([getattr(t, k) for t in items]))
                                   for k in ("heatmap", "size", "offset", "mask"))
    return x, heatmap, size, offset, mask


def match_counts(pred_boxes: np.ndarray, pred_classes: np.ndarray, true_boxes: np.ndarray,
                 true_classes: np.ndarray, iou: float = 0.5) -> tuple[int, int, int]:
    """(true positives, detections, ground-truth boxes) of one frame (:func:`match_boxes`)."""
    matches = match_boxes(pred_boxes, list(pred_classes), true_boxes, list(true_classes), iou)
    return len(matches), len(pred_boxes), len(true_boxes)


def evaluate(model: DetectorWithDecoding, items: list[DetectionSample],
             config: DetectorTrainConfig, num_classes: int, images: ImageCache
             ) -> dict[str, float]:
    """Held-out recall and precision at IoU 0.5 (boxes in network-input px)."""
    size = (config.input_width, config.input_height)
    model.eval()
    tp = n_pred = n_true = 0
    for s in items:
        ex = make_example(s, size, num_classes, None, images)
        with torch.no_grad():
            boxes, scores, labels = (t[0].numpy() for t in model(_batch([ex])[0]))
        keep = scores >= config.score_threshold
        a, b, c = match_counts(boxes[keep], labels[keep], ex.boxes, ex.classes)
        tp, n_pred, n_true = tp + a, n_pred + b, n_true + c
    return {"val_recall": tp / max(n_true, 1), "val_precision": tp / max(n_pred, 1),
            "val_count": float(n_true)}


def train_detector(config: DetectorTrainConfig, output: Path, show_progress: bool = True
                   ) -> dict[str, Any]:
    """Run (or resume) a detector run; returns the last metrics line."""
    scene = load_scene_map(config.map)
    labels = scene_labels(scene)
    images = load_dataset(Path(config.dataset))
    train_set, val_set = held_out_split(
        detection_samples(images, labels, scene.category_id_to_label, config.min_visible),
        lambda s: s.image, config.val_every, [im.path for im in images])
    if not train_set:
        raise ValueError(f"{config.dataset}: no frames to train on")
    output.mkdir(parents=True, exist_ok=True)
    write_config(output, config)
    torch.manual_seed(config.seed)
    net = in_memory_format(build_net(config, len(labels)), torch.channels_last)
    size = (config.input_width, config.input_height)
    augment, cache = AugmentOptions(zoom=(config.zoom_min, config.zoom_max)), ImageCache()

    pool = (balanced_pool(train_set, len(labels)) if config.balance
            else np.arange(len(train_set)))

    def example(rng: np.random.Generator, j: int) -> DetectionTargets:
        """The training example of pool item ``j``: a mosaic with it, or it alone."""
        if config.mosaic > 0 and rng.random() < config.mosaic:
            others = rng.integers(len(pool), size=3)
            return make_mosaic([train_set[pool[k]] for k in (j, *others)], size, len(labels),
                               rng, cache, augment)
        return make_example(train_set[pool[j]], size, len(labels), rng, cache, augment)

    def loss_of(rng: np.random.Generator, indices: np.ndarray) -> torch.Tensor:
        items = [example(rng, int(j)) for j in indices]
        x, heatmap, size_t, offset, mask = _batch(items)
        return detector_loss(net(x), heatmap, size_t, offset, mask)["total"]

    def describe(line: dict[str, Any]) -> str:
        return (f"loss {line['loss']:.3f}  held-out recall {line['val_recall']:.3f} "
                f"precision {line['val_precision']:.3f}  {line['seconds']} s")

    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=1e-4)
    last = fit(output, net, opt, config.epochs, config.seed, len(pool), config.batch,
               loss_of, lambda: evaluate(DetectorWithDecoding(net), val_set, config,
                                         len(labels), cache), describe, show_progress,
               config.min_epoch_items)
    path = export(net, config, output / "detector", last)
    if show_progress:
        sys.stderr.write(f"wrote {path}\n")
    return last


def scene_labels(scene: SceneMap) -> list[str]:
    """The detector's classes: the map's labels, sorted."""
    return sorted(set(scene.category_id_to_label.values()))


def build_net(config: DetectorTrainConfig, num_classes: int
              ) -> LiteDetector | CenterDetector:
    """The network a run's configuration describes (fresh weights)."""
    return build_detector(DetectorConfig(config.input_width, config.input_height, num_classes,
                                         config.width, arch=config.arch))


def export(net: LiteDetector | CenterDetector, config: DetectorTrainConfig, folder: Path,
           metrics: dict[str, Any]) -> Path:
    """ONNX export (decoding included) with the metadata of the detector contract.

    The held-out metrics go with it, and the warnings of a model unfit to serve
    (:func:`training.runs.quality_warnings`), which are also announced on stderr.
    """
    scene = load_scene_map(config.map)
    warnings = quality_warnings(metrics)
    announce(warnings, f"the detector in {folder}")
    return export_detector(DetectorWithDecoding(in_memory_format(net, torch.contiguous_format)),
                           folder, {
        "labels": scene_labels(scene), "scene": scene.name,
        "score_threshold": config.score_threshold, "training_commit": git_commit(),
        "metrics": {k: v for k, v in metrics.items() if k.startswith("val")},
        "warnings": warnings})

"""Evaluation of exported models on an annotated dataset (``reloc eval``); no torch needed.

It runs the ONNX models through the server's own code (:mod:`service.inference`,
:class:`service.pipeline.localizer.Localizer`) on held-out views, so the figures are those a
client would get:

* detector: recall and precision at box IoU 0.5 (same label) against the boxes of the
  projected ellipses of objects at least ``min_visible`` in the frame, and the recall by
  label and by box size (:data:`SIZE_BANDS`);
* predictor: mean IoU with the ground-truth ellipse of the predicted ellipse and of the
  inscribed ellipse (the paper's baseline) on the same boxes — the exact boxes of the
  ground truth, and the detector's boxes matched to it;
* pose: the whole pipeline on the image (detector → predictor → pose) and the baseline
  (detector → inscribed ellipses → pose), without and with an exact orientation prior:
  share of frames with a pose, share within 10 cm and 5° of the truth, median and p90
  position errors, median orientation error, median time per frame.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.iou import box_iou, ellipse_iou
from service.geometry.rigid import rotation_angle_deg
from service.inference.detector import Detector
from service.inference.predictor import EllipsePredictor
from service.inference.preprocess import to_rgb
from service.pipeline.localizer import EllipseMode, LocalizeQuery, Localizer
from service.pipeline.models import SceneModels
from service.scene.dataset import PosedImage, load_dataset
from service.scene.scene_map import SceneMap, load_scene_map
from training.data.crops import ImageCache
from training.runs import held_out_split


@dataclass(frozen=True)
class EvalOptions:
    """Which views and objects count."""

    val_every: int = 5
    min_visible: float = 0.3
    match_iou: float = 0.5


def held_out(images: list[PosedImage], val_every: int) -> list[PosedImage]:
    """Every ``val_every``-th image by file name: the views training held out."""
    _, held = held_out_split(images, lambda im: im.path, val_every)
    return sorted(held, key=lambda im: im.path)


def _truth(scene: SceneMap, im: PosedImage, min_visible: float
           ) -> tuple[np.ndarray, list[str], list[Ellipse], list[int]]:
    boxes, labels, ellipses, ids = [], [], [], []
    for a in im.annotations:
        if a.ellipse is None or float(a.extra.get("visible_fraction", 1.0)) < min_visible:
            continue
        boxes.append(a.bbox)
        labels.append(scene.label(a.category_id))
        ellipses.append(a.ellipse)
        ids.append(-1 if a.object_id is None else a.object_id)
    return np.array(boxes, float).reshape(-1, 4), labels, ellipses, ids


def match_boxes(pred: np.ndarray, pred_labels: Sequence[Any], truth: np.ndarray,
                truth_labels: Sequence[Any], iou: float = 0.5) -> list[tuple[int, int]]:
    """Greedy one-to-one matches ``(prediction, truth)`` at box IoU >= ``iou``, same label.

    Predictions must come best first; each takes the unused truth box it overlaps most.
    """
    truth_array = np.asarray(truth_labels)
    used = np.zeros(len(truth), bool)
    out = []
    for i, (b, label) in enumerate(zip(pred, pred_labels, strict=True)):
        if not len(truth):
            break
        overlap = np.where((truth_array == label) & ~used, box_iou(b[None], truth), 0.0)
        j = int(np.argmax(overlap))
        if overlap[j] >= iou:
            used[j] = True
            out.append((i, j))
    return out


def evaluate_models(scene: SceneMap, images: list[PosedImage], detector: Detector | None,
                    predictor: EllipsePredictor | None, options: EvalOptions = EvalOptions(),
                    pose: bool = True) -> dict[str, Any]:
    """The figures of the module docstring over ``images``; a JSON-ready dict.

    Each frame is read once (kept in memory for the pose passes); ``pose=False`` skips them.
    """
    frames = ImageCache()
    tp = n_pred = n_true = 0
    by_label: dict[str, list[int]] = {}
    by_size: dict[str, list[int]] = {band: [0, 0] for band in SIZE_BANDS}
    iou_pred: dict[str, list[float]] = {"exact": [], "detector": []}
    iou_insc: dict[str, list[float]] = {"exact": [], "detector": []}
    for im in images:
        rgb = to_rgb(frames(im.path))
        boxes, labels, ellipses, ids = _truth(scene, im, options.min_visible)
        det_pairs: list[tuple[np.ndarray, int]] = []
        if detector is not None:
            found = detector.detect(rgb)
            pairs = match_boxes(found.boxes, found.labels, boxes, labels, options.match_iou)
            tp, n_pred, n_true = tp + len(pairs), n_pred + len(found.boxes), n_true + len(boxes)
            det_pairs = [(found.boxes[i], j) for i, j in pairs]
            hit = {j for _, j in pairs}
            for j, (box, label) in enumerate(zip(boxes, labels, strict=True)):
                for counts in (by_label.setdefault(label, [0, 0]),
                               by_size[size_band(box)]):
                    counts[0] += j in hit
                    counts[1] += 1
        if not len(boxes):
            continue
        sets = {"exact": [(boxes[j], j) for j in range(len(boxes))], "detector": det_pairs}
        for name, items in sets.items():
            if not items:
                continue
            b = np.stack([x[0] for x in items])
            truth = Ellipse.stack([ellipses[x[1]] for x in items])
            iou_insc[name] += ellipse_iou(Ellipse.inscribed_in_box(b), truth).tolist()
            if predictor is not None:
                pred = predictor.predict(rgb, b, [ids[x[1]] for x in items])
                iou_pred[name] += np.nan_to_num(ellipse_iou(pred, truth)).tolist()
    out: dict[str, Any] = {"views": len(images)}
    if detector is not None:
        out["detector"] = {"recall": tp / max(n_true, 1), "precision": tp / max(n_pred, 1),
                           "boxes": n_true, "detections": n_pred,
                           # [found, boxes]: which objects it misses
                           "by_label": dict(sorted(by_label.items())),
                           "by_size_px": {k: v for k, v in by_size.items() if v[1]}}
    out["ellipses"] = {
        name: {"count": len(iou_insc[name]),
               "inscribed_iou": _mean(iou_insc[name]),
               **({"predicted_iou": _mean(iou_pred[name])} if predictor is not None else {})}
        for name in iou_insc}
    if detector is not None and pose:
        out["pose"] = evaluate_pose(scene, images, SceneModels(detector, predictor), frames)
    return out


#: Bands of a true box's size (the geometric mean of its sides, frame px) in the recall by size.
SIZE_BANDS = ("0-16", "16-32", "32-64", "64-128", "128+")


def size_band(box: np.ndarray) -> str:
    """The :data:`SIZE_BANDS` entry of an ``[x1, y1, x2, y2]`` box (px)."""
    side = float(np.sqrt(max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0)))
    for band in SIZE_BANDS[:-1]:
        if side < float(band.split("-")[1]):
            return band
    return SIZE_BANDS[-1]


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def evaluate_pose(scene: SceneMap, images: list[PosedImage], models: SceneModels,
                  frames: ImageCache | None = None) -> dict[str, Any]:
    """Pipeline pose accuracy on images, predicted vs inscribed ellipses, without/with prior."""
    frames = frames or ImageCache()
    localizer = Localizer({scene.name: scene}, models={scene.name: models})
    modes = [EllipseMode.INSCRIBED] + ([EllipseMode.PREDICTED] if models.predictor else [])
    out: dict[str, Any] = {}
    for mode in modes:
        for prior in (False, True):
            pos, rot, ms = [], [], []
            for im in images:
                frame = frames(im.path)
                truth = im.cam_from_world
                query = LocalizeQuery(im.camera, None, scene.name,
                                      truth.inverse().R if prior else None,
                                      ellipse_mode=mode, image=frame)
                result = localizer.localize(query)
                ms.append(sum(result.timings_ms.values()))
                if result.world_from_cam is None:
                    continue
                est = result.world_from_cam  # OpenCV axes: the query did not ask for OpenGL
                pos.append(float(np.linalg.norm(est.t - truth.inverse().t)))
                rot.append(rotation_angle_deg(est.R, truth.inverse().R))
            key = f"{mode.value}{'_prior' if prior else ''}"
            close = sum(p < 0.10 and r < 5.0 for p, r in zip(pos, rot, strict=True))
            out[key] = {"localized": len(pos) / max(len(images), 1),
                        "within_10cm_5deg": close / max(len(images), 1),
                        "median_position_cm": 100 * float(np.median(pos)) if pos else None,
                        "median_orientation_deg": float(np.median(rot)) if rot else None,
                        "p90_position_cm": 100 * float(np.percentile(pos, 90)) if pos else None,
                        "median_ms": float(np.median(ms))}
    return out


def run_evaluation(map_path: Path, dataset: Path, detector: Path | None,
                   predictor: Path | None, options: EvalOptions, threads: int = 0
                   ) -> dict[str, Any]:
    """Load everything from files and evaluate on the held-out views.

    Models not given are the map's own (``models`` of a map that ``reloc map attach`` wrote).
    """
    scene = load_scene_map(map_path)
    detector = detector or scene.models.get("detector")
    predictor = predictor or scene.models.get("predictor")
    det = Detector(detector, threads) if detector else None
    pred = EllipsePredictor(predictor, threads) if predictor else None
    if det is None and pred is None:
        raise ValueError(f"{map_path} names no model: give --detector, --predictor, or both")
    images = held_out(load_dataset(dataset), options.val_every)
    # Inputs named relative to the dataset's folder, never by this machine's absolute paths.
    return {"map": os.path.relpath(map_path, dataset.parent), "dataset": dataset.name,
            **evaluate_models(scene, images, det, pred, options)}

"""The ONNX models of a scene, loaded once and shared by every request.

A scene map names its models (``"models": {"detector": ..., "predictor": ...}``, paths
relative to the map). :func:`load_scene_models` creates one ONNX Runtime session per file;
:func:`warm_up` runs each once on a blank frame so the first request does not pay for the
graph's lazy initialisation (the server reports ready only after it).
"""

from __future__ import annotations

import logging
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np

from service.inference.detector import Detector
from service.inference.predictor import EllipsePredictor
from service.inference.runtime import busy
from service.scene.scene_map import SceneMap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneModels:
    """The detector and ellipse predictor of one scene (either may be absent)."""

    detector: Detector | None = None
    predictor: EllipsePredictor | None = None


def load_scene_models(scene: SceneMap, threads: int = 0) -> SceneModels:
    """Load the models a scene map names; a broken or missing file is an error.

    Raises:
        ValueError: a model file is missing, not ONNX, or its metadata do not fit the scene.
    """
    detector = predictor = None
    try:
        if "detector" in scene.models:
            detector = Detector(scene.models["detector"], threads)
        if "predictor" in scene.models:
            predictor = EllipsePredictor(scene.models["predictor"], threads)
    except FileNotFoundError as exc:
        raise ValueError(f"scene {scene.name!r}: {exc}") from exc
    known = set(scene.category_id_to_label.values())
    if detector is not None and not set(detector.info.labels) & known:
        raise ValueError(f"scene {scene.name!r}: the detector's labels "
                         f"{sorted(detector.info.labels)} are not the map's {sorted(known)}")
    if predictor is not None:
        unknown = set(predictor.info.object_ids) - {int(i) for i in scene.object_ids}
        if unknown:
            raise ValueError(f"scene {scene.name!r}: the predictor has heads for objects "
                             f"{sorted(unknown)} that the map does not have")
    return SceneModels(detector, predictor)


def warm_up(models: SceneModels, width: int = 640, height: int = 480) -> None:
    """Run every model on a blank frame (the predictor on one box), alone and overlapped.

    The second pass runs while another run counts as under way, so that the one-thread
    sessions of adaptive models (:mod:`service.inference.runtime`) are warm too.
    """
    frame = np.full((height, width, 3), 127, np.uint8)
    for overlapped in (False, True):
        with busy() if overlapped else nullcontext():
            if models.detector is not None:
                models.detector.detect(frame)
            if models.predictor is not None:
                box = np.array([[width * 0.4, height * 0.4, width * 0.6, height * 0.6]])
                models.predictor.predict(frame, box, [models.predictor.info.object_ids[0]])

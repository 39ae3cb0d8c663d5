"""Exporting a run folder's checkpoint again (``reloc export RUN --output DIR``)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch

from service.scene.scene_map import load_scene_map
from training import train_detector, train_predictor
from training.runs import read_metrics


def export_run(run: Path, output: Path, input_size: tuple[int, int] | None = None) -> Path:
    """Rebuild the run's network, load ``checkpoint.pt`` and export it to ``output``.

    The kind (predictor or detector) is read from the run's ``config.json``. ``input_size``
    (W, H; detectors only): export the same weights for another input size — the network
    is fully convolutional, so a larger input sees small objects at more pixels.

    Raises:
        ValueError: not a run folder, or ``input_size`` for a predictor.
    """
    config_path, ckpt = run / "config.json", run / "checkpoint.pt"
    if not config_path.exists() or not ckpt.exists():
        raise ValueError(f"{run} is not a training run folder (config.json, checkpoint.pt)")
    raw = json.loads(config_path.read_text())
    metrics = (read_metrics(run) or [{}])[-1]
    state = torch.load(ckpt, weights_only=True)["model"]
    scene = load_scene_map(raw["map"])
    if "num_bins" in raw:
        if input_size is not None:
            raise ValueError("--input-size is for detectors: a predictor's crops are its own")
        pconf = train_predictor.PredictorConfig(**raw)
        net = train_predictor.build_net(pconf, len(scene.objects))
        net.load_state_dict(state)
        return train_predictor.export_predictor(net, pconf, output, metrics)
    dconf = train_detector.DetectorTrainConfig.from_json(raw)
    if input_size is not None:
        dconf = replace(dconf, input_width=input_size[0], input_height=input_size[1])
    det = train_detector.build_net(dconf, len(train_detector.scene_labels(scene)))
    det.load_state_dict(state)
    return train_detector.export(det, dconf, output, metrics)

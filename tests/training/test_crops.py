"""From a rendered, mapped and annotated dataset to predictor crops and targets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.cli import main
from service.geometry.ellipse import Ellipse
from service.geometry.multibin import MultiBin
from service.scene.scene_map import load_scene_map
from tooling.synth import tabletop
from tooling.synth.world import RenderOptions, generate
from training.data.augment import AugmentOptions
from training.data.crops import make_crop, samples


@pytest.fixture(scope="module")
def annotated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[int]]:
    root = tmp_path_factory.mktemp("pipeline")
    options = tabletop.TabletopOptions(num_views=12, num_objects=3, seed=21)
    dataset = generate(tabletop.build_world(options), tabletop.views(options),
                       RenderOptions(width=320, height=240, focal=290.0, seed=21), root / "t",
                       progress=False)
    assert main(["synth", "boxes", "--dataset", str(dataset), "--output",
                 str(root / "boxes.json")]) == 0
    assert main(["map", "build", "--dataset", str(dataset), "--boxes", str(root / "boxes.json"),
                 "--output", str(root / "map.json")]) == 0
    assert main(["map", "annotate", "--map", str(root / "map.json"), "--dataset", str(dataset),
                 "--output", str(root / "t" / "annotated.json")]) == 0
    ids = load_scene_map(root / "map.json").object_ids.tolist()
    return root / "t" / "annotated.json", ids


def test_samples_and_exact_targets(annotated: tuple[Path, list[int]],
                                   rng: np.random.Generator) -> None:
    path, ids = annotated
    found = samples(path, ids)
    assert len(found) >= 12 and {s.object_index for s in found} == set(range(len(ids)))
    mb = MultiBin(4, 0.2)
    plain = make_crop(found[0], 96, mb, None)
    assert plain is not None and plain.crop.shape == (96, 96, 3) and plain.crop.dtype == np.uint8
    # Without augmentation the square crop centres the ellipse's box and keeps its aspect.
    a, b = found[0].ellipse.axes
    half_w = np.sqrt(found[0].ellipse.shape_matrix()[0, 0])
    half_h = np.sqrt(found[0].ellipse.shape_matrix()[1, 1])
    scale = 96 / (2 * max(half_w, half_h) * 1.1)
    np.testing.assert_allclose(plain.center, [(95 / 2) / 96] * 2, atol=1e-9)
    np.testing.assert_allclose(plain.axes, np.array([a, b]) * scale / 96, rtol=1e-9)
    back = MultiBin(4, 0.2).decode(np.eye(4)[plain.bin], plain.corrections)
    assert float(np.angle(np.exp(2j * (back - plain.angle)))) == pytest.approx(0.0, abs=1e-9)
    # With augmentation the target moves with the pixels: the crop's centre pixel shifts.
    augmented = [make_crop(s, 96, mb, rng, AugmentOptions(p=1.0)) for s in found[:8]]
    kept = [c for c in augmented if c is not None]
    assert len(kept) >= 6
    assert max(np.abs(c.center - 0.5 * 95 / 96).max() for c in kept) > 0.01


def test_annotated_ellipses_came_from_the_map(annotated: tuple[Path, list[int]]) -> None:
    path, _ = annotated
    doc = json.loads(path.read_text())
    e = doc[0]["annotations"][0]["ellipse"]
    Ellipse(e["center"], e["axes"], e["angle"])  # a valid canonical ellipse
    assert "visible_fraction" in doc[0]["annotations"][0]


@pytest.mark.slow
def test_a_short_training_run_learns_and_resumes(annotated: tuple[Path, list[int]],
                                                 tmp_path: Path) -> None:
    import onnx

    from training.train_predictor import PredictorConfig, train_predictor

    path, _ = annotated
    config = PredictorConfig(str(path), str(path.parent.parent / "map.json"), epochs=2,
                             size=64, batch=16, lr=3e-3, width=8, val_every=4,
                             min_epoch_items=0)
    run = tmp_path / "run"
    first = train_predictor(config, run, show_progress=False)
    assert first["epoch"] == 2 and np.isfinite(first["loss"]) and first["val_count"] > 0
    assert 0.0 <= first["val_iou"] <= 1.0 and first["val_inscribed_iou"] > 0.5
    assert first["val_inscribed_iou_jittered"] < first["val_inscribed_iou"]  # noisy boxes
    assert (run / "curves.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="other settings"):
        train_predictor(PredictorConfig(**{**config.__dict__, "lr": 1e-4}), run)
    again = train_predictor(PredictorConfig(**{**config.__dict__, "epochs": 4}), run,
                            show_progress=False)
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2, 3, 4]  # resumed, not redone
    assert again["epoch"] == 4
    model = onnx.load(str(run / "ellipse_net" / "model.onnx"))
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    assert meta["input_size"] == 64 and len(meta["object_ids"]) == 3
    # `reloc export` rebuilds the network from the run folder: the same graph outputs
    import onnxruntime as ort

    assert main(["export", str(run), "--output", str(tmp_path / "again")]) == 0
    x = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    first, second = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(
        None, {"crops": x}) for p in (run / "ellipse_net" / "model.onnx",
                                      tmp_path / "again" / "model.onnx"))
    for a, b in zip(first, second, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert main(["export", str(tmp_path), "--output", str(tmp_path / "x")]) == 1  # no run


@pytest.mark.slow
def test_a_detector_run_exports_for_another_input_size(annotated: tuple[Path, list[int]],
                                                       tmp_path: Path) -> None:
    """``reloc export RUN --input-size``: the same weights for a larger input (small, far
    objects seen at more pixels); a predictor run refuses it."""
    import onnx

    from service.inference.detector import Detector
    from training.train_detector import DetectorTrainConfig, train_detector

    path, _ = annotated
    run = tmp_path / "det"
    train_detector(DetectorTrainConfig(str(path), str(path.parent.parent / "map.json"),
                                       epochs=1, input_width=96, input_height=64, width=16,
                                       min_epoch_items=0), run, show_progress=False)
    assert main(["export", str(run), "--output", str(tmp_path / "big"),
                 "--input-size", "192x128"]) == 0
    graph = onnx.load(str(tmp_path / "big" / "model.onnx")).graph
    assert [d.dim_value for d in graph.input[0].type.tensor_type.shape.dim] == [1, 128, 192, 3]
    assert Detector(tmp_path / "big" / "model.onnx").info.input_size == (192, 128)
    assert main(["export", str(run), "--output", str(tmp_path / "bad"),
                 "--input-size", "190x128"]) == 1  # not a multiple of 4

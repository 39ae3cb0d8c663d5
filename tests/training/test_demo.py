"""The demo recipe end to end in quick mode: every step runs, the result serves."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli import main
from service.inference.preprocess import read_image
from service.pipeline.localizer import LocalizeQuery, Localizer
from service.pipeline.models import load_scene_models
from service.scene.dataset import load_dataset
from service.scene.scene_map import load_scene_map

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out


def test_quick_recipe_installs_models_a_map_and_a_sample(tmp_path: Path,
                                                        capsys: object) -> None:
    work, install = tmp_path / "work", tmp_path / "install"
    assert main(["train", "demo", "--quick", "--work", str(work), "--install",
                 str(install)]) == 0
    report = json.loads((work / "eval.json").read_text())
    assert 0 <= report["detector"]["recall"] <= 1 and report["views"] >= 4
    assert report["ellipses"]["exact"]["count"] > 0
    scene = load_scene_map(install / "scene_maps" / "demo.json")
    assert set(scene.models) == {"detector", "predictor"}
    models = load_scene_models(scene, threads=1)
    assert models.detector is not None and models.predictor is not None
    card = (install / "models" / "demo" / "README.md").read_text()
    assert f"{report['detector']['recall']:.3f}" in card
    # the sample frame is a held-out view of the dataset and the pipeline runs on it
    request = json.loads((install / "examples" / "localize_demo.json").read_text())
    truth = json.loads((install / "examples" / "demo_frame_truth.json").read_text())
    views = {im.file_name: im for im in load_dataset(work / "annotated.json")}
    assert truth["source"] in views
    frame = read_image(install / "examples" / "demo_frame.jpg", cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(frame, read_image(views[truth["source"]].path, cv2.IMREAD_COLOR))
    result = Localizer({"demo": scene}, models={"demo": models}).localize(
        LocalizeQuery(views[truth["source"]].camera, None, request["scene"], image=frame))
    assert {"detect", "ellipses", "pose"} <= set(result.timings_ms)
    # `reloc eval` on the installed models gives the recipe's own evaluation
    out = tmp_path / "eval_again.json"
    assert main(["eval", "--map", str(work / "map.json"), "--dataset",
                 str(work / "annotated.json"), "--detector",
                 str(install / "models" / "demo" / "detector" / "model.onnx"), "--predictor",
                 str(install / "models" / "demo" / "predictor" / "model.onnx"), "--output",
                 str(out)]) == 0
    again = json.loads(out.read_text())
    assert again["detector"] == report["detector"] and again["ellipses"] == report["ellipses"]
    # a second call resumes: every step is skipped
    assert main(["train", "demo", "--quick", "--work", str(work), "--install",
                 str(install)]) == 0

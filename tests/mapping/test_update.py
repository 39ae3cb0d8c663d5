"""``reloc map update``: a moved object rebuilt from the scene's own models (paper §6.4.4).

The demo world (the one the bundled demo models were trained on) is rendered again with
one object moved; a few posed frames of the new layout go through ``reloc map update``,
which must find the object where it now is, leave the others alone, and give a map that
localizes frames of the new layout.
"""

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

pytest.importorskip("moderngl")

ROOT = Path(__file__).resolve().parents[2]
MOVE = np.array([0.06, -0.08, 0.0])  # the lego brick slides 10 cm across the board
OBJECT = 0


@pytest.fixture(scope="module")
def new_layout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 posed frames of the demo world with object 0 moved (the demo's recipe: seed 7)."""
    from tooling.synth import tabletop
    from training.paper.demo import render_demo

    cameras = tabletop.views(tabletop.TabletopOptions(12, seed=21))
    out = tmp_path_factory.mktemp("moved") / "render"
    render_demo(cameras, out, {OBJECT: MOVE})
    return out / "dataset.json"


def test_a_moved_object_is_found_where_it_now_is(new_layout: Path, tmp_path: Path) -> None:
    old_map = ROOT / "scene_maps" / "demo.json"
    out, report = tmp_path / "demo.json", tmp_path / "report.json"
    assert main(["map", "update", "--map", str(old_map), "--dataset", str(new_layout),
                 "--objects", str(OBJECT), "--output", str(out), "--report", str(report)]) == 0
    old, new = load_scene_map(old_map), load_scene_map(out)
    moved = json.loads(report.read_text())["objects"]
    assert [m["object_id"] for m in moved] == [OBJECT] and len(moved[0]["views"]) >= 3
    expected = old.objects[OBJECT].ellipsoid.center + MOVE
    found = new.objects[OBJECT].ellipsoid.center
    print(f"moved object: {100 * np.linalg.norm(found - expected):.2f} cm from where it went; "
          f"reported move {100 * moved[0]['moved_m']:.1f} cm "
          f"(true {100 * np.linalg.norm(MOVE):.1f}); axes x{moved[0]['axes_ratio']}")
    assert np.linalg.norm(found - expected) < 0.02
    assert abs(moved[0]["moved_m"] - np.linalg.norm(MOVE)) < 0.02
    for a, b in zip(old.objects, new.objects, strict=True):
        if a.object_id != OBJECT:
            np.testing.assert_array_equal(a.ellipsoid.center, b.ellipsoid.center)
    assert new.models == old.models  # the same models, found from the new file's folder

    # Frames of the new layout localize against the updated map (image mode, no prior).
    localizer = Localizer({new.name: new}, models={new.name: load_scene_models(new, 1)})
    image = load_dataset(new_layout)[-1]
    frame = read_image(image.path, cv2.IMREAD_UNCHANGED)
    result = localizer.localize(LocalizeQuery(image.camera, None, new.name, image=frame))
    assert result.localized and result.world_from_cam is not None
    assert np.linalg.norm(result.world_from_cam.t - image.cam_from_world.origin_of_b_in_a) < 0.05


def test_the_moved_object_is_found_without_being_named(new_layout: Path, tmp_path: Path) -> None:
    from tooling.mapping.update import find_moved

    old = load_scene_map(ROOT / "scene_maps" / "demo.json")
    images = load_dataset(new_layout)
    evidence = find_moved(old, load_scene_models(old, 1), images)
    print(f"found moved (object: median best ellipse IoU): {evidence}")
    assert sorted(evidence) == [OBJECT]
    out = tmp_path / "demo.json"
    assert main(["map", "update", "--map", str(ROOT / "scene_maps" / "demo.json"),
                 "--dataset", str(new_layout), "--output", str(out)]) == 0
    found = load_scene_map(out).objects[OBJECT].ellipsoid.center
    assert np.linalg.norm(found - old.objects[OBJECT].ellipsoid.center - MOVE) < 0.02


def test_one_detector_pass_serves_finding_and_rebuilding(new_layout: Path) -> None:
    """``update_objects`` without named objects detects each frame once, not twice."""
    from dataclasses import replace
    from typing import cast

    from service.inference.detector import Detector
    from tooling.mapping.update import update_objects

    old = load_scene_map(ROOT / "scene_maps" / "demo.json")
    models = load_scene_models(old, 1)
    assert models.detector is not None
    calls = []
    detect = models.detector.detect

    class Counted:
        def __getattr__(self, name: str) -> object:
            return getattr(models.detector, name)

        def detect(self, rgb: np.ndarray) -> object:
            calls.append(1)
            return detect(rgb)

    images = load_dataset(new_layout)
    counted = cast(Detector, Counted())  # a Detector in all but the counting
    _, moved = update_objects(old, replace(models, detector=counted), images)
    assert [m.object_id for m in moved] == [OBJECT] and len(calls) == len(images)


def test_bad_requests_are_data_errors(tmp_path: Path) -> None:
    demo = str(ROOT / "scene_maps" / "demo.json")
    tabletop = str(ROOT / "scene_maps" / "tabletop.json")
    dataset = str(ROOT / "scene_maps" / "sources" / "tabletop" / "dataset.json")
    out = str(tmp_path / "x.json")
    assert main(["map", "update", "--map", demo, "--dataset", dataset, "--objects", "99",
                 "--output", out]) == 1  # no such object
    assert main(["map", "update", "--map", tabletop, "--dataset", dataset, "--objects", "0",
                 "--output", out]) == 1  # no models
    assert main(["map", "update", "--map", demo, "--dataset", dataset, "--objects", "a,b",
                 "--output", out]) == 1

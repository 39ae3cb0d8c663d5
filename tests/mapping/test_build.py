"""reloc map build / annotate / show: clear errors, reports, flags, the PNG, the demo map."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli import main
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.rigid import Rigid3
from service.inference.preprocess import read_image
from service.scene.dataset import PosedImage, load_dataset
from service.scene.scene_map import SceneMap, SceneObject, load_scene_map
from service.scene.validation import DocumentError
from tests.fixtures import tabletop
from tests.fixtures.compare import assert_json_close
from tests.fixtures.mapping import boxed_scene
from tooling.cameras import VGA, look_at
from tooling.mapping.annotate import annotate_image, visible_fraction
from tooling.mapping.build import (
    BoxAnnotation,
    BuildOptions,
    MapBuildError,
    build_scene_map,
    parse_box_annotations,
)
from tooling.mapping.show import show_map

ROOT = Path(__file__).resolve().parents[2]


def test_fewer_than_three_views_is_a_clear_error(rng: np.random.Generator) -> None:
    _, images, boxes = boxed_scene(rng, 2)
    with pytest.raises(MapBuildError, match=r"object 0 \(thing\): boxed in 2 view\(s\)"):
        build_scene_map(images, boxes, "t")


def test_nearly_parallel_views_are_rejected() -> None:
    target = np.zeros(3)
    images, boxes = [], []
    for k, d in enumerate((1.5, 2.0, 2.5)):  # one viewing direction, three distances
        cam = look_at(np.array([0.0, -d, 0.3]), target)
        name = f"{k}.jpg"
        images.append(PosedImage(name, Path(name), VGA, cam))
        half = 60 / d
        boxes.append(BoxAnnotation(name, "mug", 0, (319.5 - half, 239.5 - half, 319.5 + half,
                                                     239.5 + half)))
    with pytest.raises(MapBuildError, match="too nearly parallel"):
        build_scene_map(images, boxes, "t")


def test_boxes_outside_the_image_and_unknown_images(rng: np.random.Generator) -> None:
    _, images, boxes = boxed_scene(rng, 3)
    bad = [replace(boxes[0], box=(700.0, 10.0, 800.0, 50.0)), *boxes[1:]]
    with pytest.raises(MapBuildError, match=r"outside image 0\.jpg"):
        build_scene_map(images, bad, "t")
    stranger = [*boxes, replace(boxes[0], file_name="nowhere.jpg")]
    with pytest.raises(MapBuildError, match=r"not in the dataset.*nowhere\.jpg \(boxes of "
                       r"object 0\).*--skip-bad"):
        build_scene_map(images, stranger, "t")
    # --skip-bad builds without them, and says so
    scene, _, skipped = build_scene_map(images, stranger, "t", BuildOptions(skip_bad=True))
    assert len(scene.objects) == 1 and "nowhere.jpg" in skipped[0]
    mixed = [*boxes[:2], replace(boxes[2], label="other")]
    with pytest.raises(MapBuildError, match="several labels"):
        build_scene_map(images, mixed, "t")


@pytest.mark.slow
def test_inconsistent_boxes_are_rejected(rng: np.random.Generator) -> None:
    _, images, boxes = boxed_scene(rng, 5)
    corner = (5.0, 5.0, 45.0, 35.0)  # in one view, a box around something else entirely
    bad = [*boxes[:2], replace(boxes[2], box=corner), *boxes[3:]]
    # The bad box spoils the fit everywhere, so the worst view need not be the bad one.
    with pytest.raises(MapBuildError, match=r"object 0 \(thing\): its box in \d\.jpg is "):
        build_scene_map(images, bad, "t")


def test_box_annotation_file_errors() -> None:
    with pytest.raises(DocumentError) as exc:
        parse_box_annotations([{"file_name": "a.jpg", "label": "", "object_id": True,
                                "box": [0, 0, -1, 5]}, "x"])
    assert [p for p, _ in exc.value.problems] == ["[0].box", "[0].label", "[0].object_id", "[1]"]


def test_annotate_flags_behind_truncated_and_visible_fraction() -> None:
    scene = SceneMap("t", (
        SceneObject(0, 0, Ellipsoid([0.0, 0.0, 3.0], [0.2, 0.2, 0.2], np.eye(3))),   # centred
        SceneObject(1, 0, Ellipsoid([0.0, 0.0, -3.0], [0.2, 0.2, 0.2], np.eye(3))),  # behind
        SceneObject(2, 0, Ellipsoid([1.6, 0.0, 3.0], [0.2, 0.2, 0.2], np.eye(3))),   # at border
        SceneObject(3, 0, Ellipsoid([40.0, 0.0, 3.0], [0.2, 0.2, 0.2], np.eye(3))),  # off-image
    ), {0: "ball"})
    image = PosedImage("a.jpg", Path("a.jpg"), VGA, Rigid3.identity())
    out = annotate_image(scene, image, keep_hidden=True)
    by_id = {a.object_id: a for a in out.annotations if a.object_id is not None}
    assert sorted(by_id) == [0, 1, 2] and len(by_id) == len(out.annotations)
    assert by_id[0].extra == {"behind_camera": False, "truncated": False, "visible_fraction": 1.0}
    assert by_id[1].extra == {"behind_camera": True} and by_id[1].ellipse is None
    assert by_id[2].extra["truncated"] and 0.3 < by_id[2].extra["visible_fraction"] < 0.7
    assert not any(a.object_id == 1 for a in annotate_image(scene, image).annotations)
    # A circle centred on the left border is half inside.
    half = visible_fraction(Ellipse([[-0.5, 240.0]], [[50.0, 50.0]], [0.0]), 640, 480)
    assert half[0] == pytest.approx(0.5, abs=0.02)


def test_show_writes_a_png_with_both_panels(tmp_path: Path) -> None:
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    images = load_dataset(ROOT / "scene_maps" / "sources" / "tabletop" / "dataset.json")
    photo = replace(images[0], path=tmp_path / "000.jpg")
    cv2.imwrite(str(photo.path), np.full((480, 640, 3), 200, np.uint8))
    out = show_map(scene, tmp_path / "map.png", images, photo)
    png = read_image(out, cv2.IMREAD_COLOR)
    assert png is not None and png.shape[0] == 700 and png.shape[1] > 900
    # Something was drawn in both panels: colours other than the backgrounds.
    assert np.count_nonzero(np.any(png[:, :900] != 255, axis=2)) > 2000
    assert np.count_nonzero(np.any(png[:, 900:] != 200, axis=2)) > 2000


def test_the_demo_map_rebuilds_from_its_sources(tmp_path: Path) -> None:
    sources = tmp_path / "tabletop"
    dataset, boxes = tabletop.write_sources(sources)
    committed = ROOT / "scene_maps" / "sources" / "tabletop"
    # computed poses and boxes: equal to the committed ones within float noise of any CPU
    assert_json_close(json.loads(dataset.read_text()),
                      json.loads((committed / "dataset.json").read_text()))
    assert_json_close(json.loads(boxes.read_text()),
                      json.loads((committed / "boxes.json").read_text()))
    out = tmp_path / "tabletop.json"
    code = main(["map", "build", "--dataset", str(dataset), "--boxes", str(boxes),
                 "--output", str(out), "--report", str(tmp_path / "report.json")])
    assert code == 0
    rebuilt, bundled = load_scene_map(out), load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    np.testing.assert_allclose(rebuilt.ellipsoids.center, bundled.ellipsoids.center, atol=1e-9)
    # shape matrices (m², diagonal ~2e-3): an AMD EPYC and an Intel Xeon differ by up to 1e-9
    # in the off-diagonal entries after the refinement
    np.testing.assert_allclose(rebuilt.ellipsoids.shape_matrix(),
                               bundled.ellipsoids.shape_matrix(), rtol=1e-5, atol=1e-8)
    # The map is close to the objects the boxes came from (1 px box jitter).
    _, truth = tabletop.ground_truth()
    assert np.max(np.linalg.norm(bundled.ellipsoids.center - truth.center, axis=1)) < 0.01
    report = json.loads((tmp_path / "report.json").read_text())
    assert all(o["mean_box_iou"] > 0.95 for o in report["objects"])
    # every mapping camera stood above the table: the floor is just under the objects
    assert report["support"]["side"] == "above" and rebuilt.ceiling is None
    assert rebuilt.floor == pytest.approx(bundled.floor, abs=1e-6)
    assert rebuilt.floor is not None
    assert report["support"]["object_bottom_m"] - 0.06 < rebuilt.floor < 0.0


def test_cli_annotate_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dataset = ROOT / "scene_maps" / "sources" / "tabletop" / "dataset.json"
    out = tmp_path / "annotated.json"
    assert main(["map", "annotate", "--map", str(ROOT / "scene_maps" / "tabletop.json"),
                 "--dataset", str(dataset), "--output", str(out)]) == 0
    images = load_dataset(out)
    assert len(images) == 24 and all(len(im.annotations) >= 4 for im in images)
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"format_version": 1, "category_id_to_label": {"0": "a"},
                                  "objects": [{"object_id": 0, "category_id": 0,
                                               "ellipsoid": {"center": [0, 0, 0],
                                                             "axes": [1, -1, 1],
                                                             "R": np.eye(3).tolist()}}]}))
    assert main(["map", "show", "--map", str(broken), "--output", str(tmp_path / "x.png")]) == 1
    assert "objects[0].ellipsoid.axes[1]: must be > 0" in capsys.readouterr().err


def test_near_orthonormal_poses_are_fixed_and_reported(tmp_path: Path,
                                                       rng: np.random.Generator) -> None:
    # Real poses (rigs, SLAM, ARKit) are orthonormal to ~1e-5, not 1e-6.
    from service.scene.dataset import ROTATION_TOLERANCE, parse_dataset

    entry = {"file_name": "a.jpg", "width": 640, "height": 480, "t": [0, 0, 1],
             "K": [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]]}
    R = np.eye(3) + rng.normal(scale=3e-5, size=(3, 3))
    image = parse_dataset([{**entry, "R": R.tolist()}], tmp_path)[0]
    assert 0 < image.rotation_fix < 1e-4
    np.testing.assert_allclose(image.cam_from_world.R @ image.cam_from_world.R.T, np.eye(3),
                               atol=1e-12)
    far = np.eye(3) + np.diag([0.0, 0.0, 0.02])
    with pytest.raises(DocumentError) as exc:
        parse_dataset([{**entry, "R": far.tolist()}], tmp_path)
    text = str(exc.value)
    assert f"tolerance {ROTATION_TOLERANCE:g}" in text and "0.04" in text  # the error's size


def test_boxes_past_the_border_are_truncated_not_fatal(rng: np.random.Generator) -> None:
    truth, images, boxes = boxed_scene(rng, 5)
    # The object is cut by the border in one view: its box there ends at the border, and
    # the annotator's box even goes 5 px past it.
    b = boxes[0].box
    cut = (b[0], b[1], b[0] + 0.6 * (b[2] - b[0]), b[3])
    shifted = replace(images[0], camera=replace(images[0].camera, width=int(cut[2] + 0.5)))
    past = replace(boxes[0], box=(cut[0], cut[1], cut[2] + 5.0, cut[3]))
    scene, reports, skipped = build_scene_map([shifted, *images[1:]], [past, *boxes[1:]], "t")
    assert not skipped and reports[0].truncated_views == ("0.jpg",)
    built = scene.objects[0].ellipsoid
    assert np.linalg.norm(built.center - truth.center) < 0.05 * truth.axes.max()


def test_every_problem_of_every_object_is_reported_and_skip_bad_builds_the_rest(
        rng: np.random.Generator, tmp_path: Path) -> None:
    _, images, boxes = boxed_scene(rng, 4)
    other = [replace(b, object_id=1, label="other") for b in boxes[:2]]  # 2 views only
    third = [replace(b, object_id=2, label="third", box=(700.0, 10.0, 800.0, 50.0))
             for b in boxes[:3]]  # outside the image
    annotations = [*boxes, *other, *third]
    with pytest.raises(MapBuildError) as exc:
        build_scene_map(images, annotations, "t")
    text = str(exc.value)
    assert "2 of 3 objects" in text and "object 1 (other)" in text and "object 2 (third)" in text
    from tooling.mapping.build import BuildOptions

    scene, _, skipped = build_scene_map(images, annotations, "t", BuildOptions(skip_bad=True))
    assert [o.object_id for o in scene.objects] == [0] and len(skipped) == 2
    assert set(scene.category_id_to_label.values()) == {"thing"}


def test_data_errors_and_usage_errors_exit_differently(tmp_path: Path) -> None:
    assert main(["map", "show", "--map", str(tmp_path / "none.json"), "--output",
                 str(tmp_path / "x.png")]) == 1
    with pytest.raises(SystemExit) as exc:
        main(["map", "show", "--output", "x.png"])  # --map missing: usage
    assert exc.value.code == 2

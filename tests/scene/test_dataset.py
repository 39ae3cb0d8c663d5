"""Posed-image dataset files: relative paths, annotations, validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3
from service.scene.dataset import Annotation, PosedImage, load_dataset, save_dataset
from service.scene.validation import DocumentError
from tooling.cameras import VGA

ENTRY = {"file_name": "images/000.jpg", "width": 640, "height": 480,
         "K": [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]],
         "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 2],
         "annotations": [{"category_id": 1, "object_id": 3, "bbox": [10, 20, 110, 80],
                          "ellipse": {"center": [60, 50], "axes": [50, 30], "angle": 0.1},
                          "truncated": False}]}


def test_reference_entries_load_and_paths_resolve(tmp_path: Path) -> None:
    path = tmp_path / "data" / "train.json"
    path.parent.mkdir()
    path.write_text(json.dumps([ENTRY, {k: v for k, v in ENTRY.items() if k != "annotations"}]))
    images = load_dataset(path)
    assert images[0].path == tmp_path / "data" / "images" / "000.jpg"
    assert images[0].camera.fx == 600 and images[0].cam_from_world.t.tolist() == [0, 0, 2]
    ann = images[0].annotations[0]
    assert ann.object_id == 3 and ann.bbox == (10.0, 20.0, 110.0, 80.0)
    assert ann.extra == {"truncated": False}
    assert ann.ellipse is not None and float(ann.ellipse.angle) == pytest.approx(0.1)
    assert images[1].annotations == ()


def test_save_writes_paths_relative_to_the_new_file(tmp_path: Path) -> None:
    image = PosedImage("a.jpg", tmp_path / "imgs" / "a.jpg", VGA,
                       Rigid3(np.eye(3), np.array([0.1, 0.2, 3.0])),
                       (Annotation(0, (1.0, 2.0, 3.0, 4.0), 5,
                                   Ellipse([2.0, 3.0], [1.0, 1.0], 0.0)),))
    out = save_dataset([image], tmp_path / "sets" / "d.json")
    doc = json.loads(out.read_text())
    assert doc[0]["file_name"] == "../imgs/a.jpg"
    back = load_dataset(out)
    assert back[0].path.resolve() == (tmp_path / "imgs" / "a.jpg").resolve()
    np.testing.assert_allclose(back[0].cam_from_world.t, [0.1, 0.2, 3.0])
    assert back[0].annotations[0].object_id == 5


@pytest.mark.parametrize(
    ("field", "value", "where"),
    [("width", 0, "[0].width"), ("K", [[600, 1, 0], [0, 600, 0], [0, 0, 1]], "[0].K"),
     ("R", [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "[0].R"), ("t", [0, 0], "[0].t"),
     ("file_name", "", "[0].file_name")],
)
def test_validation_errors(tmp_path: Path, field: str, value: object, where: str) -> None:
    entry = dict(ENTRY, **{field: value})
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry]))
    with pytest.raises(DocumentError) as exc:
        load_dataset(path)
    assert any(p == where for p, _ in exc.value.problems), exc.value.problems


def test_annotation_errors_have_paths(tmp_path: Path) -> None:
    entry = json.loads(json.dumps(ENTRY))
    entry["annotations"][0]["bbox"] = [10, 20, 5, 80]
    entry["annotations"][0]["ellipse"]["axes"] = [50, -1]
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry]))
    with pytest.raises(DocumentError) as exc:
        load_dataset(path)
    paths = [p for p, _ in exc.value.problems]
    assert "[0].annotations[0].bbox" in paths
    assert "[0].annotations[0].ellipse.axes[1]" in paths

"""Scene-map files: round trips, the reference format, and every validation error."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.scene.scene_map import load_scene_map, parse_scene_map, save_scene_map
from service.scene.validation import DocumentError

ROOT = Path(__file__).resolve().parents[2]

# the shape of the reference implementation's files (no format_version)
REFERENCE: dict[str, Any] = {
    "category_id_to_label": {"0": "0", "1": "1"},
    "objects": [
        {"category_id": 0, "object_id": 0,
         "ellipsoid": {"axes": [0.17, 0.41, 0.34],
                       "R": [[0.6265048551007313, -0.720591209564343, 0.2970521422811295],
                             [-0.712602874538981, -0.6839553939233161, -0.1562119147887997],
                             [0.31573534761567823, -0.11381268743773053, -0.9419967422683628]],
                       "center": [-0.64, 1.67, 0.45]}},
        {"category_id": 1, "object_id": 1,
         "ellipsoid": {"axes": [0.1, 0.2, 0.3], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                       "center": [0.9, 1.9, 0.4]}},
    ],
}


def current() -> dict[str, Any]:
    doc = copy.deepcopy(REFERENCE)
    doc.update({"format_version": 1, "name": "chess", "units": "m", "up": [0, 0, 2],
                "models": {"detector": "../models/det/1/model.onnx"}})
    return doc


def test_reference_format_loads_with_defaults(tmp_path: Path) -> None:
    path = tmp_path / "7-Scenes_Chess_scene.json"
    path.write_text(json.dumps(REFERENCE))
    scene = load_scene_map(path)
    assert scene.name == "7-Scenes_Chess_scene" and scene.models == {}
    np.testing.assert_array_equal(scene.up, [0, 0, 1])
    assert scene.object_ids.tolist() == [0, 1] and scene.category_ids.tolist() == [0, 1]
    np.testing.assert_allclose(scene.ellipsoids.axes[0], [0.17, 0.41, 0.34])


def test_round_trip_and_relative_model_paths(tmp_path: Path) -> None:
    maps = tmp_path / "scene_maps"
    maps.mkdir()
    (maps / "chess.json").write_text(json.dumps(current()))
    scene = load_scene_map(maps / "chess.json")
    assert scene.models["detector"] == (tmp_path / "models/det/1/model.onnx").resolve()
    np.testing.assert_allclose(scene.up, [0, 0, 1])  # normalized
    saved = save_scene_map(scene, tmp_path / "elsewhere" / "copy.json")
    doc = json.loads(saved.read_text())
    assert doc["models"]["detector"] == "../models/det/1/model.onnx"
    again = load_scene_map(saved)
    assert again.name == "chess"
    np.testing.assert_allclose(again.ellipsoids.center, scene.ellipsoids.center)
    np.testing.assert_allclose(again.ellipsoids.R, scene.ellipsoids.R)
    assert again.category_id_to_label == scene.category_id_to_label


def mutate(path: str, value: Any) -> dict[str, Any]:
    """A current-format document with the field at a dotted path replaced (or deleted)."""
    doc = current()
    *parents, last = path.split(".")
    node: Any = doc
    for part in parents:
        node = node[int(part)] if part.isdigit() else node[part]
    key: Any = int(last) if last.isdigit() else last
    if value is DELETE:
        del node[key]
    else:
        node[key] = value
    return doc


DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "where", "message"),
    [
        ("objects.1.ellipsoid.axes.1", -0.2, "objects[1].ellipsoid.axes[1]", "must be > 0"),
        ("objects.0.ellipsoid.center.2", float("nan"), "objects[0].ellipsoid.center[2]",
         "finite"),
        ("objects.0.ellipsoid.center", [1, 2], "objects[0].ellipsoid.center", "3 numbers"),
        ("objects.1.ellipsoid.R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "objects[1].ellipsoid.R",
         "determinant +1"),
        ("objects.1.ellipsoid.R", [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]], "objects[1].ellipsoid.R",
         "orthonormal"),
        ("objects.1.object_id", 0, "objects[1].object_id", "duplicate object id 0"),
        ("objects.1.category_id", 7, "objects[1].category_id", "unknown category 7"),
        ("objects.1.category_id", "1", "objects[1].category_id", "integer"),
        ("objects.0.ellipsoid", DELETE, "objects[0].ellipsoid", "is required"),
        ("objects", [], "objects", "non-empty list"),
        ("category_id_to_label", {"x": "mug"}, "category_id_to_label.x", "integer"),
        ("up", [0, 0, 0], "up", "non-zero"),
        ("units", "ft", "units", '"m"'),
        ("format_version", 9, "format_version", "unsupported version 9"),
        ("name", "", "name", "non-empty string"),
        ("models", {"tracker": "x.onnx"}, "models.tracker", "unknown model kind"),
        ("floor", "low", "floor", "finite number"),
        ("floor", float("inf"), "floor", "finite number"),
    ],
)
def test_each_validation_error_names_its_path(path: str, value: Any, where: str,
                                              message: str) -> None:
    with pytest.raises(DocumentError) as exc:
        parse_scene_map(mutate(path, value), default_name="x")
    assert any(p == where and message in m for p, m in exc.value.problems), exc.value.problems
    assert where in str(exc.value)


def test_all_problems_are_reported_at_once() -> None:
    doc = mutate("objects.1.ellipsoid.axes.0", 0)
    doc["objects"][0]["ellipsoid"]["axes"][2] = -1
    with pytest.raises(DocumentError) as exc:
        parse_scene_map(doc, default_name="x")
    assert [p for p, _ in exc.value.problems] == ["objects[0].ellipsoid.axes[2]",
                                                  "objects[1].ellipsoid.axes[0]"]


def test_not_json_and_not_an_object(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scene_map(bad)
    with pytest.raises(DocumentError, match="JSON object"):
        parse_scene_map([1, 2], default_name="x")


def test_bundled_demo_map_loads() -> None:
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    assert scene.name == "tabletop" and len(scene.objects) == 6
    assert sorted(scene.category_id_to_label.values()) == ["book", "bottle", "bowl", "can", "mug"]

"""COCO JSON and LabelMe boxes into ``reloc map build``: the same map as the project's list."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.cli import main
from service.scene.scene_map import load_scene_map
from service.scene.validation import DocumentError
from tooling.mapping.formats import load_boxes, parse_coco

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ROOT / "scene_maps" / "sources" / "tabletop"
BOXES = json.loads((SOURCES / "boxes.json").read_text())


def as_coco(with_object_ids: bool = True) -> dict[str, object]:
    """The tabletop boxes as CVAT exports COCO: corner-based xywh, base names, attributes."""
    names = sorted({b["file_name"] for b in BOXES})
    labels = sorted({b["label"] for b in BOXES})
    anns = []
    for i, b in enumerate(BOXES):
        x1, y1, x2, y2 = b["box"]
        ann = {"id": i + 1, "image_id": names.index(b["file_name"]) + 1,
               "category_id": labels.index(b["label"]) + 1,
               "bbox": [x1 + 0.5, y1 + 0.5, x2 - x1, y2 - y1], "area": 0, "iscrowd": 0}
        if with_object_ids:
            ann["attributes"] = {"object_id": b["object_id"], "occluded": False}
        anns.append(ann)
    return {"images": [{"id": k + 1, "file_name": Path(n).name, "width": 640, "height": 480}
                       for k, n in enumerate(names)],
            "categories": [{"id": k + 1, "name": n} for k, n in enumerate(labels)],
            "annotations": anns}


def write_labelme(folder: Path) -> None:
    folder.mkdir()
    for name in sorted({b["file_name"] for b in BOXES}):
        shapes = [{"label": b["label"], "group_id": b["object_id"], "shape_type": "rectangle",
                   "points": [[b["box"][0] + 0.5, b["box"][1] + 0.5],
                              [b["box"][2] + 0.5, b["box"][3] + 0.5]], "flags": {}}
                  for b in BOXES if b["file_name"] == name]
        doc = {"version": "5.4.1", "imagePath": name, "imageWidth": 640, "imageHeight": 480,
               "shapes": shapes, "imageData": None}
        (folder / (Path(name).stem + ".json")).write_text(json.dumps(doc))


def build(tmp_path: Path, boxes: Path) -> np.ndarray:
    out = tmp_path / f"{boxes.stem}-map.json"
    assert main(["map", "build", "--dataset", str(SOURCES / "dataset.json"), "--boxes",
                 str(boxes), "--output", str(out)]) == 0
    return load_scene_map(out).ellipsoids.center


@pytest.mark.slow
def test_coco_and_labelme_give_the_map_of_the_project_list(tmp_path: Path) -> None:
    reference = load_scene_map(ROOT / "scene_maps" / "tabletop.json").ellipsoids.center
    coco = tmp_path / "coco.json"
    coco.write_text(json.dumps(as_coco()))
    np.testing.assert_allclose(build(tmp_path, coco), reference, atol=1e-9)
    write_labelme(tmp_path / "labelme")
    np.testing.assert_allclose(build(tmp_path, tmp_path / "labelme"), reference, atol=1e-9)


def test_coco_without_object_ids_is_one_object_per_category(tmp_path: Path) -> None:
    boxes = parse_coco(as_coco(with_object_ids=False))
    mugs = {b.object_id for b in boxes if b.label == "mug"}
    assert len(mugs) == 1  # the two mugs become one object: say so with attributes.object_id


def test_bad_files_say_where(tmp_path: Path) -> None:
    doc = as_coco()
    doc["annotations"][3]["bbox"] = [1, 2, 0, 5]  # type: ignore[index]
    doc["annotations"][5]["category_id"] = 99  # type: ignore[index]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(DocumentError) as exc:
        load_boxes(bad)
    text = str(exc.value)
    assert "annotations[3].bbox" in text and "annotations[5].category_id" in text
    (tmp_path / "lm").mkdir()
    (tmp_path / "lm" / "a.json").write_text(json.dumps({"shapes": []}))
    with pytest.raises(DocumentError, match="not a LabelMe file"):
        load_boxes(tmp_path / "lm")

"""Box annotations from the formats annotation tools export: COCO JSON and LabelMe.

``reloc map build --boxes`` takes the project's own list (``[{file_name, label, object_id,
box}]``), a COCO JSON file (what CVAT, Label Studio and FiftyOne export; recognised by its
``images``, ``annotations`` and ``categories``) or a folder of LabelMe files. One step each:

* **COCO**: ``bbox`` is ``[x, y, width, height]`` with ``(0, 0)`` the top-left *corner* of the
  image, so the project's box (pixel centres at integers, ``docs/conventions.md``) is
  ``[x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5]``. The label is the category's ``name``;
  boxes of one object are tied by ``attributes.object_id`` (CVAT's per-box attributes), and
  without it each category is one object.
* **LabelMe**: one JSON file per image (``imagePath``, ``shapes``); a ``rectangle`` (or any
  polygon: its bounding box) per object, corner-based coordinates like COCO's. Boxes are tied
  by ``group_id``, and without it each label is one object.

File names are the images' as the dataset has them: a name that is not in the dataset is
matched by its base name when that is unambiguous (tools often keep base names only).
Problems are reported with their path in the file, all at once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.scene.validation import Checker, read_json
from tooling.mapping.build import BoxAnnotation, parse_box_annotations


def load_boxes(path: str | Path, dataset_names: list[str] | None = None) -> list[BoxAnnotation]:
    """Box annotations from the project's list, a COCO file or a folder of LabelMe files.

    Args:
        path: the file or folder.
        dataset_names: the dataset's file names, to match base names against.

    Raises:
        service.scene.validation.DocumentError: every problem, with its path.
    """
    path = Path(path)
    if path.is_dir():
        boxes = parse_labelme([(p.name, read_json(p)) for p in sorted(path.glob("*.json"))])
    else:
        data = read_json(path)
        if isinstance(data, dict) and {"images", "annotations", "categories"} <= data.keys():
            boxes = parse_coco(data)
        else:
            boxes = parse_box_annotations(data)
    return _match_names(boxes, dataset_names) if dataset_names is not None else boxes


def _corner_box(x1: float, y1: float, x2: float, y2: float) -> tuple[float, ...]:
    """Corner-based image coordinates to the project's (pixel centres at integers)."""
    return (x1 - 0.5, y1 - 0.5, x2 - 0.5, y2 - 0.5)


def parse_coco(data: dict[str, Any]) -> list[BoxAnnotation]:
    """A COCO document's boxes (see the module for the conversion)."""
    check = Checker()
    images = _by_id(check, data, "images", "file_name")
    labels = _by_id(check, data, "categories", "name")
    out = []
    for i, ann in enumerate(data.get("annotations") or []):
        with check.at("annotations"), check.at(i):
            if not isinstance(ann, dict):
                check.fail("must be an object")
                continue
            image, category = ann.get("image_id"), ann.get("category_id")
            with check.at("bbox"):
                bbox = check.vector(ann.get("bbox"), 4)
                if bbox is not None and (bbox[2] <= 0 or bbox[3] <= 0):
                    check.fail("width and height must be > 0")
                    bbox = None
            if image not in images:
                with check.at("image_id"):
                    check.fail(f"no image with id {image!r}")
            if category not in labels:
                with check.at("category_id"):
                    check.fail(f"no category with id {category!r}")
            raw_attrs = ann.get("attributes")
            attrs: dict[str, Any] = raw_attrs if isinstance(raw_attrs, dict) else {}
            oid: Any = attrs.get("object_id", category)
            with check.at("attributes"), check.at("object_id"):
                oid = check.integer(oid)
            if bbox is None or image not in images or category not in labels or oid is None:
                continue
            x, y, w, h = bbox
            box = _corner_box(x, y, x + w, y + h)
            out.append(BoxAnnotation(images[image], labels[category], oid,
                                     (box[0], box[1], box[2], box[3])))
    check.raise_if_any("COCO annotations")
    return out


def _by_id(check: Checker, data: dict[str, Any], section: str, field: str) -> dict[Any, str]:
    """``{id: entry[field]}`` of a COCO section (``images``, ``categories``)."""
    out = {}
    for i, entry in enumerate(data.get(section) or []):
        with check.at(section), check.at(i):
            if isinstance(entry, dict) and isinstance(entry.get(field), str) and "id" in entry:
                out[entry["id"]] = entry[field]
            else:
                check.fail(f"needs an id and a {field}")
    return out


def parse_labelme(files: list[tuple[str, Any]]) -> list[BoxAnnotation]:
    """The boxes of LabelMe documents ``(file name, decoded JSON)``, one per image."""
    check = Checker()
    out: list[BoxAnnotation] = []
    label_ids: dict[str, int] = {}
    for name, doc in files:
        with check.at(name):
            if not isinstance(doc, dict) or not isinstance(doc.get("imagePath"), str):
                check.fail("is not a LabelMe file (no imagePath)")
                continue
            for i, shape in enumerate(doc.get("shapes") or []):
                with check.at("shapes"), check.at(i):
                    box = _labelme_shape(check, shape)
                    if box is None:
                        continue
                    label = shape["label"]
                    group = shape.get("group_id")
                    oid = group if isinstance(group, int) and not isinstance(group, bool) \
                        else -1 - label_ids.setdefault(label, len(label_ids))
                    out.append(BoxAnnotation(doc["imagePath"], label, oid, box))
    check.raise_if_any("LabelMe annotations")
    return out


def _labelme_shape(check: Checker, shape: Any) -> tuple[float, float, float, float] | None:
    """The project's box of one LabelMe shape (a rectangle, or a polygon's bounding box)."""
    if not isinstance(shape, dict) or not isinstance(shape.get("label"), str) \
            or not shape["label"]:
        check.fail("needs a non-empty label")
        return None
    points = shape.get("points")
    if not isinstance(points, list) or len(points) < 2:
        check.fail("needs at least two points")
        return None
    coords = [check.vector(p, 2) for p in points]
    if any(c is None for c in coords):
        return None
    xs = [c[0] for c in coords if c is not None]
    ys = [c[1] for c in coords if c is not None]
    if max(xs) <= min(xs) or max(ys) <= min(ys):
        check.fail("the points span no area")
        return None
    box = _corner_box(min(xs), min(ys), max(xs), max(ys))
    return (box[0], box[1], box[2], box[3])


def _match_names(boxes: list[BoxAnnotation], names: list[str]) -> list[BoxAnnotation]:
    """Boxes whose file name is a dataset name's base name renamed to it (when unique)."""
    known = set(names)
    by_base: dict[str, list[str]] = {}
    for n in names:
        by_base.setdefault(Path(n).name, []).append(n)
    out = []
    for b in boxes:
        candidates = by_base.get(Path(b.file_name).name, [])
        if b.file_name not in known and len(candidates) == 1:
            b = BoxAnnotation(candidates[0], b.label, b.object_id, b.box)
        out.append(b)
    return out

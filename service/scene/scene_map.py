"""Scene-map files (``scene_maps/*.json``): the ellipsoid cloud of a scene.

The format is ``docs/conventions.md``'s, a superset of the reference implementation's scene model::

    {"format_version": 1, "name": "tabletop", "units": "m", "up": [0, 0, 1], "floor": -0.75,
     "category_id_to_label": {"0": "mug"},
     "objects": [{"object_id": 7, "category_id": 0,
                  "ellipsoid": {"center": [..3], "axes": [..3], "R": [[..3] x 3]}}],
     "models": {"detector": "../models/...", "predictor": "../models/..."}}

A file without ``format_version`` is the reference format: ``name`` defaults to the file
stem, ``up`` to ``[0, 0, 1]`` and there are no models. Model paths are relative to the map
file. ``floor`` and ``ceiling`` (optional, extensions of ``docs/conventions.md``'s format) are
heights along ``up``, metres, of the side the objects are seen from: no camera is below the
floor (nor above the ceiling), and a pose that puts one there is refused as implausible —
seen from the far side of their support, objects on a table look exactly like their mirror
image. ``reloc map build`` infers them from where the mapping cameras stood. Loading
validates everything and reports each problem with its JSON path.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.ellipsoid import Ellipsoid
from service.geometry.types import FloatArray
from service.scene.validation import Checker, read_json

FORMAT_VERSION = 1
_ORTHONORMAL_TOL = 1e-6
#: Coordinates, axes and heights of a map are within this many metres of its origin (a
#: continent; beyond it squares overflow nothing, but nothing real is that large).
MAX_EXTENT_M = 1e7


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One object of the map: an id, a category and its ellipsoid (world frame, metres)."""

    object_id: int
    category_id: int
    ellipsoid: Ellipsoid


@dataclass(frozen=True, eq=False)
class SceneMap:
    """An ellipsoid cloud with labels.

    Attributes:
        name: the scene's name (what requests refer to).
        objects: the objects, in file order.
        category_id_to_label: label of each category id.
        up: (3,) unit vertical of the world.
        units: length unit of the world (always ``"m"`` today).
        models: optional model paths (``detector``, ``predictor``), absolute once loaded.
        floor: optional height along ``up`` of the floor plane (m); cameras are above it.
        ceiling: optional height along ``up`` that cameras are below (m).
    """

    name: str
    objects: tuple[SceneObject, ...]
    category_id_to_label: dict[int, str]
    up: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    units: str = "m"
    models: dict[str, Path] = field(default_factory=dict)
    floor: float | None = None
    ceiling: float | None = None

    @property
    def ellipsoids(self) -> Ellipsoid:
        """All ellipsoids as one batch (M,)."""
        return Ellipsoid.stack([o.ellipsoid for o in self.objects])

    @property
    def category_ids(self) -> np.ndarray:
        """(M,) category id of each object."""
        return np.array([o.category_id for o in self.objects], dtype=np.int64)

    @property
    def object_ids(self) -> np.ndarray:
        """(M,) object ids."""
        return np.array([o.object_id for o in self.objects], dtype=np.int64)

    def label(self, category_id: int) -> str:
        """The label of a category id."""
        return self.category_id_to_label[category_id]


def parse_scene_map(data: Any, *, default_name: str, base_dir: Path | None = None) -> SceneMap:
    """Validate a decoded JSON document and build the map.

    Args:
        data: the decoded JSON.
        default_name: the name of a reference-format file (its stem).
        base_dir: folder that relative model paths are resolved against.

    Raises:
        service.scene.validation.DocumentError: listing every problem with its JSON path.
    """
    check = Checker()
    if not isinstance(data, dict):
        check.fail("must be a JSON object")
        check.raise_if_any("scene map")
    version = data.get("format_version")
    reference = version is None
    if not reference and version != FORMAT_VERSION:
        with check.at("format_version"):
            check.fail(f"unsupported version {version!r} (this build reads {FORMAT_VERSION})")
    name = default_name if reference else _name(check, data, default_name)
    up = _up(check, data)
    units = data.get("units", "m")
    if units != "m":
        with check.at("units"):
            check.fail('must be "m"')
    labels = _labels(check, data)
    objects = _objects(check, data, labels)
    models = {} if reference else _models(check, data, base_dir)
    floor, ceiling = _height(check, data, "floor"), _height(check, data, "ceiling")
    if floor is not None and ceiling is not None and ceiling <= floor:
        with check.at("ceiling"):
            check.fail(f"must be above the floor ({floor})")
    check.raise_if_any("scene map")
    return SceneMap(name, tuple(objects), labels, up, units, models, floor, ceiling)


def _height(check: Checker, data: dict[str, Any], key: str) -> float | None:
    value = data.get(key)
    if value is None:
        return None
    if (isinstance(value, bool) or not isinstance(value, int | float)
            or not np.isfinite(value) or abs(value) > MAX_EXTENT_M):
        with check.at(key):
            check.fail(f"must be a finite number of metres along up, within ±{MAX_EXTENT_M:g}")
        return None
    return float(value)


def _name(check: Checker, data: dict[str, Any], default: str) -> str:
    name = data.get("name", default)
    if not isinstance(name, str) or not name.strip():
        with check.at("name"):
            check.fail("must be a non-empty string")
        return default
    return name


def _up(check: Checker, data: dict[str, Any]) -> FloatArray:
    with check.at("up"):
        up = check.vector(data.get("up", [0.0, 0.0, 1.0]), 3)
        if up is not None:
            v = np.asarray(up, float)
            scale = float(np.abs(v).max())
            if scale < 1e-9:
                check.fail("must be a non-zero vector")
                up = None
            else:
                up = list(v / scale)  # scaled first: [1e308, ...] must not overflow the norm
    return np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up) / np.linalg.norm(up)


def _labels(check: Checker, data: dict[str, Any]) -> dict[int, str]:
    raw = check.field(data, "category_id_to_label")
    labels: dict[int, str] = {}
    if raw is None:
        return labels
    with check.at("category_id_to_label"):
        if not isinstance(raw, dict):
            check.fail("must be an object mapping category ids to labels")
            return labels
        for key, value in raw.items():
            with check.at(str(key)):
                try:
                    cid = int(key)
                except ValueError:
                    check.fail("category id must be an integer")
                    continue
                if not isinstance(value, str) or not value:
                    check.fail("label must be a non-empty string")
                    continue
                labels[cid] = value
    return labels


def _objects(check: Checker, data: dict[str, Any], labels: dict[int, str]) -> list[SceneObject]:
    raw = check.field(data, "objects")
    out: list[SceneObject] = []
    if raw is None:
        return out
    with check.at("objects"):
        if not isinstance(raw, list) or not raw:
            check.fail("must be a non-empty list")
            return out
        seen: set[int] = set()
        for i, obj in enumerate(raw):
            with check.at(i):
                parsed = _object(check, obj, labels, seen)
            if parsed is not None:
                out.append(parsed)
    return out


def _object(check: Checker, obj: Any, labels: dict[int, str], seen: set[int]
            ) -> SceneObject | None:
    if not isinstance(obj, dict):
        check.fail("must be an object")
        return None
    ids = []
    for key in ("object_id", "category_id"):
        value = check.field(obj, key)
        with check.at(key):
            ids.append(None if value is None else check.integer(value))
    object_id, category_id = ids
    with check.at("object_id"):
        if object_id is not None and object_id in seen:
            check.fail(f"duplicate object id {object_id}")
    with check.at("category_id"):
        if category_id is not None and category_id not in labels:
            check.fail(f"unknown category {category_id} (not in category_id_to_label)")
    raw = check.field(obj, "ellipsoid")
    ellipsoid = None
    if raw is not None:
        with check.at("ellipsoid"):
            ellipsoid = parse_ellipsoid(check, raw)
    if object_id is None or category_id is None or ellipsoid is None:
        return None
    seen.add(object_id)
    return SceneObject(object_id, category_id, ellipsoid)


def parse_ellipsoid(check: Checker, raw: Any) -> Ellipsoid | None:
    """``{"center", "axes", "R"}`` → :class:`Ellipsoid`, recording problems at their paths."""
    if not isinstance(raw, dict):
        check.fail("must be an object with center, axes and R")
        return None
    with check.at("center"):
        center = _bounded(check, check.vector(raw.get("center"), 3))
    with check.at("axes"):
        axes = _bounded(check, check.vector(raw.get("axes"), 3, positive=True))
    with check.at("R"):
        R = check.matrix(raw.get("R"), 3, 3)
        if R is not None:
            Rm = np.asarray(R)
            if not np.allclose(Rm @ Rm.T, np.eye(3), atol=_ORTHONORMAL_TOL):
                check.fail("must be orthonormal")
                R = None
            elif np.linalg.det(Rm) < 0:
                check.fail("must have determinant +1 (a rotation, not a reflection)")
                R = None
    if center is None or axes is None or R is None:
        return None
    return Ellipsoid(center, axes, R)


def _bounded(check: Checker, values: list[float] | None) -> list[float] | None:
    """``values`` if every one is within :data:`MAX_EXTENT_M` metres, else None (recorded)."""
    if values is not None and max(abs(v) for v in values) > MAX_EXTENT_M:
        check.fail(f"must be within ±{MAX_EXTENT_M:g} m")
        return None
    return values


def _models(check: Checker, data: dict[str, Any], base_dir: Path | None) -> dict[str, Path]:
    raw = data.get("models")
    if raw is None:
        return {}
    out: dict[str, Path] = {}
    with check.at("models"):
        if not isinstance(raw, dict):
            check.fail("must be an object with optional detector and predictor paths")
            return out
        for key, value in raw.items():
            with check.at(key):
                if key not in ("detector", "predictor"):
                    check.fail("unknown model kind (expected detector or predictor)")
                elif not isinstance(value, str) or not value:
                    check.fail("must be a path")
                else:
                    path = Path(value)
                    out[key] = path if path.is_absolute() or base_dir is None else (
                        base_dir / path).resolve()
    return out


def load_scene_map(path: str | Path) -> SceneMap:
    """Read and validate a scene-map file (either format)."""
    path = Path(path)
    return parse_scene_map(read_json(path), default_name=path.stem, base_dir=path.parent)


def scene_map_to_dict(scene: SceneMap, base_dir: Path | None = None) -> dict[str, Any]:
    """The current-format document of a map; model paths relative to ``base_dir`` if given."""
    models = {}
    for key, p in scene.models.items():
        models[key] = os.path.relpath(p, base_dir) if base_dir else str(p)
    doc: dict[str, Any] = {
        "format_version": FORMAT_VERSION, "name": scene.name, "units": scene.units,
        "up": scene.up.tolist(),
        "category_id_to_label": {str(k): v for k, v in sorted(scene.category_id_to_label.items())},
        "objects": [{"object_id": o.object_id, "category_id": o.category_id,
                     "ellipsoid": {"center": o.ellipsoid.center.tolist(),
                                   "axes": o.ellipsoid.axes.tolist(),
                                   "R": o.ellipsoid.R.tolist()}} for o in scene.objects],
    }
    if scene.floor is not None:
        doc["floor"] = scene.floor
    if scene.ceiling is not None:
        doc["ceiling"] = scene.ceiling
    if models:
        doc["models"] = models
    return doc


def save_scene_map(scene: SceneMap, path: str | Path) -> Path:
    """Write a map in the current format (model paths relative to the file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = scene_map_to_dict(scene, base_dir=path.parent.resolve())
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path

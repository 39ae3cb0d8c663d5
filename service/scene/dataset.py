"""Posed-image dataset files: calibrated images with their poses and optional annotations.

The reference implementation's format, extended (``docs/conventions.md``): a JSON list of::

    {"file_name": "images/000.jpg", "width": 640, "height": 480,
     "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "R": [[..3] x 3], "t": [..3],
     "annotations": [{"category_id": 0, "object_id": 7, "bbox": [x1, y1, x2, y2],
                      "ellipse": {"center": [cx, cy], "axes": [a, b], "angle": θ}}]}

``R, t`` are ``cam_from_world``. An optional ``"distortion": [k1, k2, p1, p2(, k3)]`` (OpenCV's
model, what ``reloc capture sfm`` keeps of COLMAP's radial camera) goes with the camera.
``file_name`` is relative to the dataset file's folder (an absolute path is kept as is).
``annotations`` and their ``ellipse`` are optional; ``object_id`` may be omitted in
annotations that only a detector uses. Extra annotation fields written by ``reloc map
annotate`` (``behind_camera``, ``truncated``, ``visible_fraction``) and by ``reloc synth``
(``mask_pixels``) round-trip.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3
from service.scene.validation import Checker, read_json

#: How far from orthonormal a pose's rotation may be (max |R Rᵀ - I|) and still be accepted:
#: it is then replaced by the nearest rotation (SVD) and the change is recorded. Calibration
#: rigs, SLAM and ARKit give rotations orthonormal to ~1e-5.
ROTATION_TOLERANCE = 1e-3

#: Extra per-annotation fields kept verbatim (flags written by ``reloc map annotate``).
EXTRA_FIELDS = ("behind_camera", "truncated", "visible_fraction", "score", "mask_pixels")


@dataclass(frozen=True)
class Annotation:
    """One object in one image."""

    category_id: int
    bbox: tuple[float, float, float, float]
    object_id: int | None = None
    ellipse: Ellipse | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class PosedImage:
    """A calibrated image: its file, camera, ``cam_from_world`` pose and annotations."""

    file_name: str
    path: Path
    camera: CameraIntrinsics
    cam_from_world: Rigid3
    annotations: tuple[Annotation, ...] = ()
    rotation_fix: float = 0.0  # max |change| of an entry of the file's R, made a rotation


def parse_dataset(data: Any, base_dir: Path) -> list[PosedImage]:
    """Validate a decoded dataset document; every problem is reported with its JSON path."""
    check = Checker()
    if not isinstance(data, list):
        check.fail("must be a JSON list of images")
        check.raise_if_any("dataset")
    images = []
    for i, entry in enumerate(data):
        with check.at(i):
            image = _image(check, entry, base_dir)
        if image is not None:
            images.append(image)
    check.raise_if_any("dataset")
    return images


def unique_names(check: Checker, images: list[PosedImage]) -> None:
    """Record a problem for every ``file_name`` listed twice (poses would be ambiguous)."""
    seen: set[str] = set()
    for image in images:
        if image.file_name in seen:
            check.fail(f"file_name {image.file_name!r} is listed twice")
        seen.add(image.file_name)


def image_header(check: Checker, entry: dict[str, Any]
                 ) -> tuple[str | None, int | None, int | None]:
    """An image entry's ``file_name``, ``width`` and ``height`` (None where reported bad).

    Shared by every format that lists posed images (this one, AR poses).
    """
    name = check.field(entry, "file_name")
    if name is not None:
        with check.at("file_name"):
            name = _file_name(check, name)
    size = []
    for key in ("width", "height"):
        value = check.field(entry, key)
        with check.at(key):
            number = None if value is None else check.integer(value, positive=True)
            if number is not None and number > MAX_IMAGE_SIDE:
                check.fail(f"must be at most {MAX_IMAGE_SIDE} px")
                number = None
            size.append(number)
    return name, size[0], size[1]


#: The widest image a dataset may describe (px).
MAX_IMAGE_SIDE = 65535


def _file_name(check: Checker, name: Any) -> str | None:
    """A usable ``file_name``: a non-empty string without a NUL character."""
    if not isinstance(name, str) or not name:
        check.fail("must be a non-empty string")
        return None
    if "\x00" in name:
        check.fail("must not contain a NUL character")
        return None
    return name


def image_path(name: str, base_dir: Path) -> Path:
    """Where an entry's image is: ``file_name`` relative to the file's folder, or absolute."""
    return Path(name) if Path(name).is_absolute() else base_dir / name


def _distortion(check: Checker, raw: Any) -> tuple[float, ...] | None:
    """An entry's optional ``distortion`` (OpenCV ``k1 k2 p1 p2 [k3]``); None when bad."""
    if raw is None:
        return ()
    with check.at("distortion"):
        if not isinstance(raw, list) or len(raw) not in (4, 5):
            check.fail("must be 4 or 5 numbers: OpenCV's k1, k2, p1, p2 [, k3]")
            return None
        values = check.vector(raw, len(raw))
        if values is None:
            return None
        if max(abs(v) for v in values) > 10:
            check.fail("coefficients beyond ±10 describe no lens")
            return None
    return tuple(values)


def camera_from_K(check: Checker, K: np.ndarray, width: int, height: int,
                  distortion: tuple[float, ...] = ()) -> CameraIntrinsics | None:
    """The intrinsics of a (3, 3) ``K`` and an image size, or a reported problem.

    Focal lengths beyond 100 times the image's larger side (a field of view under 0.6°)
    and principal points more than a whole image outside it are refused as mistakes.
    """
    side = max(width, height)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not (0 < fx <= 100 * side and 0 < fy <= 100 * side):
        check.fail(f"focal lengths {fx:g}, {fy:g} px: must be in (0, {100 * side}] for a "
                   f"{width}x{height} image")
        return None
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        check.fail(f"principal point ({cx:g}, {cy:g}) lies far outside the {width}x{height} "
                   "image")
        return None
    try:
        return CameraIntrinsics.from_K(K, width, height, distortion)
    except ValueError as exc:
        check.fail(str(exc))
        return None


def _image(check: Checker, entry: Any, base_dir: Path) -> PosedImage | None:
    if not isinstance(entry, dict):
        check.fail("must be an object")
        return None
    name, width, height = image_header(check, entry)
    with check.at("K"):
        K = check.matrix(entry.get("K"), 3, 3)
    with check.at("R"):
        R = check.matrix(entry.get("R"), 3, 3)
    with check.at("t"):
        t = check.vector(entry.get("t"), 3)
    camera = pose = None
    fix = 0.0
    distortion = _distortion(check, entry.get("distortion"))
    if K is not None and width is not None and height is not None and distortion is not None:
        with check.at("K"):
            camera = camera_from_K(check, np.asarray(K), width, height, distortion)
    if R is not None and t is not None:
        with check.at("R"):
            rotation, fix = nearest_rotation(check, np.asarray(R, float))
            if rotation is not None:
                pose = Rigid3(rotation, np.asarray(t, float))
    annotations = _annotations(check, entry.get("annotations", []))
    if name is None or camera is None or pose is None or annotations is None:
        return None
    return PosedImage(name, image_path(name, base_dir), camera, pose, tuple(annotations), fix)


def nearest_rotation(check: Checker, R: np.ndarray) -> tuple[np.ndarray | None, float]:
    """``R`` (3, 3) as a rotation and how far it moved (max |change| of an entry).

    Within :data:`ROTATION_TOLERANCE` of orthonormal (and det > 0), ``R`` is replaced by the
    nearest rotation (``U Vᵀ`` of its SVD); beyond, the problem states the error and the
    tolerance.
    """
    error = float(np.max(np.abs(R @ R.T - np.eye(3))))
    det = float(np.linalg.det(R))
    if error > ROTATION_TOLERANCE or det <= 0:
        check.fail(f"must be a rotation (orthonormal, det +1): max |R Rᵀ - I| = {error:.2g} "
                   f"(tolerance {ROTATION_TOLERANCE:g}), det = {det:.4g}")
        return None, 0.0
    if error <= 1e-9:  # a rotation already: kept bit for bit
        return R, 0.0
    U, _, Vt = np.linalg.svd(R)
    fixed = U @ Vt
    return fixed, float(np.max(np.abs(fixed - R)))


def _annotations(check: Checker, raw: Any) -> list[Annotation] | None:
    with check.at("annotations"):
        if not isinstance(raw, list):
            check.fail("must be a list")
            return None
        out = []
        before = len(check.problems)
        for j, ann in enumerate(raw):
            with check.at(j):
                parsed = parse_annotation(check, ann)
            if parsed is not None:
                out.append(parsed)
        return out if len(check.problems) == before else None


def parse_annotation(check: Checker, ann: Any) -> Annotation | None:
    """One ``{category_id, object_id?, bbox, ellipse?}`` entry."""
    if not isinstance(ann, dict):
        check.fail("must be an object")
        return None
    ids: list[int | None] = []
    for key, required in (("category_id", True), ("object_id", False)):
        value = check.field(ann, key, required)
        with check.at(key):
            ids.append(None if value is None else check.integer(value))
    with check.at("bbox"):
        box = check.vector(ann.get("bbox"), 4)
        if box is not None and (box[2] <= box[0] or box[3] <= box[1]):
            check.fail("must be [x1, y1, x2, y2] with x2 > x1 and y2 > y1")
            box = None
    ellipse = None
    if "ellipse" in ann and ann["ellipse"] is not None:
        with check.at("ellipse"):
            ellipse = parse_ellipse(check, ann["ellipse"])
            if ellipse is None:
                return None
    if ids[0] is None or box is None:
        return None
    extra = {k: ann[k] for k in EXTRA_FIELDS if k in ann}
    return Annotation(ids[0], (box[0], box[1], box[2], box[3]), ids[1], ellipse, extra)


def parse_ellipse(check: Checker, raw: Any) -> Ellipse | None:
    """``{"center": [cx, cy], "axes": [a, b], "angle": θ}`` (px, radians)."""
    if not isinstance(raw, dict):
        check.fail("must be an object with center, axes and angle")
        return None
    with check.at("center"):
        center = check.vector(raw.get("center"), 2)
    with check.at("axes"):
        axes = check.vector(raw.get("axes"), 2, positive=True)
    with check.at("angle"):
        angle = check.number(raw.get("angle"))
    if center is None or axes is None or angle is None:
        return None
    return Ellipse(center, axes, angle)


def ellipse_to_dict(e: Ellipse) -> dict[str, Any]:
    """The JSON form of one ellipse."""
    return {"center": e.center.tolist(), "axes": e.axes.tolist(), "angle": float(e.angle)}


def load_dataset(path: str | Path) -> list[PosedImage]:
    """Read and validate a dataset file; image paths resolve against its folder."""
    path = Path(path)
    return parse_dataset(read_json(path), path.parent)


def image_to_dict(image: PosedImage, base_dir: Path | None = None) -> dict[str, Any]:
    """The JSON form of one posed image; ``file_name`` relative to ``base_dir`` if given."""
    name = os.path.relpath(image.path, base_dir) if base_dir else image.file_name
    doc: dict[str, Any] = {"file_name": name, "width": image.camera.width,
                           "height": image.camera.height, "K": image.camera.K.tolist(),
                           "R": image.cam_from_world.R.tolist(),
                           "t": image.cam_from_world.t.tolist()}
    if image.camera.has_distortion:
        doc["distortion"] = [float(v) for v in image.camera.distortion]
    anns = []
    for a in image.annotations:
        ann: dict[str, Any] = {"category_id": a.category_id, "bbox": list(a.bbox)}
        if a.object_id is not None:
            ann["object_id"] = a.object_id
        if a.ellipse is not None:
            ann["ellipse"] = ellipse_to_dict(a.ellipse)
        ann.update(a.extra)
        anns.append(ann)
    if anns:
        doc["annotations"] = anns
    return doc


def save_dataset(images: list[PosedImage], path: str | Path) -> Path:
    """Write a dataset file with image paths relative to its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    base = path.parent.resolve()
    doc = [image_to_dict(im, base) for im in images]
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path

"""Plain photos to a posed-image dataset: structure from motion with pycolmap (COLMAP).

``reloc capture sfm --images DIR --output DATASET.json`` runs COLMAP's own pipeline on a
folder of photos — SIFT features, exhaustive matching, incremental mapping — and writes the
largest reconstruction as a posed-image dataset; ``reloc capture colmap --model DIR`` converts
a model COLMAP already made (``cameras``, ``images`` in binary or text). Both then:

* **up**: the reconstruction's frame is arbitrary; the world is turned so that ``+z`` is
  the direction most orthogonal to every camera's x axis (photos are taken roughly upright,
  so their x axis is horizontal whatever the pitch; :func:`up_frame`);
* **origin**: the median of the sparse 3D points (the scene, not the first camera);
* **scale**: COLMAP's is arbitrary. ``--scale-object ID:METRES`` builds the map of that
  object from ``--boxes`` (any format ``reloc map build`` takes) and scales the world so that
  its longest ellipsoid diameter is METRES (the object's longest dimension: the ellipsoid of
  a map is the one whose outlines fill the boxes); ``--scale-distance A,B:METRES`` makes the
  distance between the centres of the cameras of images A and B METRES (a tape measure
  between two shooting positions). Without either, the reconstruction's own unit stays and
  the report says so.

Intrinsics: with ``--focal F`` the camera is ``SIMPLE_PINHOLE`` with that focal length and the
principal point at the image centre, held fixed; without it COLMAP estimates a
``SIMPLE_RADIAL`` camera per folder from the images (its ``k`` becomes the dataset's
``distortion [k, 0, 0, 0]``). pycolmap is the ``sfm`` extra: it is imported only here.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.rigid import Rigid3, basis_with_last
from service.geometry.types import FloatArray
from service.scene.dataset import PosedImage

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class SfmOptions:
    """Options of :func:`reconstruct`.

    Attributes:
        focal_px: known focal length (px), or None to let COLMAP estimate the camera.
        num_threads: feature extraction and matching threads (-1: all cores).
        seed: COLMAP's random seed (for repeatable runs).
    """

    focal_px: float | None = None
    num_threads: int = -1
    seed: int = 0


@dataclass(frozen=True)
class SfmReport:
    """What the reconstruction did: images registered, errors, the frame it was put in."""

    images: int
    registered: int
    unregistered: list[str]
    points: int
    mean_reprojection_error_px: float
    scale: str
    roll_spread_deg: float
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {"images": self.images, "registered": self.registered,
                "unregistered": self.unregistered, "points": self.points,
                "mean_reprojection_error_px": round(self.mean_reprojection_error_px, 4),
                "scale": self.scale, "roll_spread_deg": round(self.roll_spread_deg, 3),
                "notes": self.notes}


def _pycolmap() -> Any:
    """The pycolmap module, quiet (its log goes to stderr only for warnings and errors)."""
    import pycolmap

    pycolmap.logging.minloglevel = 1
    return pycolmap


def image_names(folder: Path) -> list[str]:
    """The photos of a folder (JPEG/PNG, sorted), relative to it; ValueError if none."""
    names = sorted(p.name for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise ValueError(f"{folder}: no .jpg/.jpeg/.png images")
    return names


def run_colmap(folder: Path, names: list[str], options: SfmOptions, work: Path) -> Any:
    """COLMAP's feature extraction, exhaustive matching and incremental mapping.

    ``names`` are the photos of ``folder`` to use (:func:`image_names`). Returns the largest
    reconstruction (a ``pycolmap.Reconstruction``); ValueError when COLMAP registers fewer
    than two images (too little overlap or texture).
    """
    pycolmap = _pycolmap()
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    if options.focal_px is not None:
        import cv2

        first = cv2.imread(str(folder / names[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise ValueError(f"{folder / names[0]}: not a readable image")
        h, w = first.shape[:2]
        reader.camera_model = "SIMPLE_PINHOLE"
        # COLMAP's pixel centres are at +0.5: its image centre is (w/2, h/2), ours
        # ((w - 1)/2, (h - 1)/2).
        reader.camera_params = f"{options.focal_px},{w / 2},{h / 2}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    pycolmap.extract_features(database, folder, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.random_seed = options.seed
    pipeline.num_threads = options.num_threads
    if options.focal_px is not None:
        pipeline.ba_refine_focal_length = False
        pipeline.ba_refine_principal_point = False
        pipeline.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(database, folder, work / "sparse", pipeline)
    if not models:
        raise ValueError(f"{folder}: COLMAP registered no images (too little overlap or "
                         "texture between the photos)")
    return max(models.values(), key=lambda r: r.num_reg_images())


def _camera(cam: Any) -> CameraIntrinsics:
    """Our intrinsics of a COLMAP camera (pinhole models and SIMPLE_RADIAL/RADIAL/OPENCV)."""
    model, p = str(cam.model.name), list(cam.params)
    w, h = int(cam.width), int(cam.height)
    # COLMAP's pixel centres are at +0.5; ours at 0 (``docs/conventions.md``).
    if model == "SIMPLE_PINHOLE":
        return CameraIntrinsics(w, h, p[0], p[0], p[1] - 0.5, p[2] - 0.5)
    if model == "PINHOLE":
        return CameraIntrinsics(w, h, p[0], p[1], p[2] - 0.5, p[3] - 0.5)
    if model == "SIMPLE_RADIAL":
        return CameraIntrinsics(w, h, p[0], p[0], p[1] - 0.5, p[2] - 0.5, (p[3], 0.0, 0.0, 0.0))
    if model == "RADIAL":
        return CameraIntrinsics(w, h, p[0], p[0], p[1] - 0.5, p[2] - 0.5,
                                (p[3], p[4], 0.0, 0.0))
    if model == "OPENCV":
        return CameraIntrinsics(w, h, p[0], p[1], p[2] - 0.5, p[3] - 0.5,
                                (p[4], p[5], p[6], p[7]))
    raise ValueError(f"COLMAP camera model {model} is not supported (use a pinhole, "
                     "SIMPLE_RADIAL, RADIAL or OPENCV camera)")


def posed_images(reconstruction: Any, folder: Path) -> tuple[list[PosedImage], FloatArray]:
    """The registered images (sorted by name) and the sparse points (N, 3), COLMAP's frame."""
    out = []
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=float)
        t = np.asarray(pose.translation, dtype=float)
        out.append(PosedImage(image.name, folder / image.name, _camera(image.camera),
                              Rigid3(R, t)))
    out.sort(key=lambda im: im.file_name)
    points = np.array([p.xyz for p in reconstruction.points3D.values()], dtype=float)
    return out, points.reshape(-1, 3)



def up_frame(images: list[PosedImage], points: FloatArray) -> tuple[Rigid3, float]:
    """``new_from_colmap`` rotation + translation: the world's up to +z, points' median to 0.

    Photos are taken roughly upright: each camera's x axis (right) is then horizontal,
    whatever its pitch, so up is the direction most orthogonal to all of them (the smallest
    eigenvector of ``Σ xᵢ xᵢᵀ``), signed like the cameras' mean ``-y``. Also returns the RMS
    angle (deg) of the x axes out of the horizontal plane found — the cameras' roll spread:
    large when the photos were not taken upright, and ``up`` is then a guess.
    """
    rights = np.stack([im.cam_from_world.R[0] for im in images])  # x of each camera, world
    _, vectors = np.linalg.eigh(rights.T @ rights)
    up = vectors[:, 0]
    if up @ np.mean([-im.cam_from_world.R[1] for im in images], axis=0) < 0:
        up = -up
    spread = float(np.sqrt(np.mean(np.degrees(np.arcsin(np.clip(rights @ up, -1, 1))) ** 2)))
    R = basis_with_last(up)  # rows: the new axes in COLMAP's frame
    centre = np.median(points, axis=0) if len(points) else np.zeros(3)
    return Rigid3(R, -R @ centre), spread


def transformed(images: list[PosedImage], new_from_old: Rigid3, scale: float
                ) -> list[PosedImage]:
    """The images with the world changed by ``x_new = scale · new_from_old(x_old)``."""
    out = []
    for im in images:
        cam_from_new = im.cam_from_world * new_from_old.inverse()
        out.append(replace(im, cam_from_world=Rigid3(cam_from_new.R, scale * cam_from_new.t)))
    return out


def scale_from_distance(images: list[PosedImage], spec: str) -> float:
    """The factor that makes the camera centres of ``A,B:METRES`` that far apart."""
    try:
        pair, metres = spec.rsplit(":", 1)
        a, b = pair.split(",")
        value = float(metres)
    except ValueError as exc:
        raise ValueError(f"--scale-distance must be A,B:METRES, got {spec!r}") from exc
    by_name = {im.file_name: im for im in images}
    missing = [n for n in (a, b) if n not in by_name]
    if missing:
        raise ValueError(f"--scale-distance: {', '.join(missing)} not among the registered "
                         "images")
    d = float(np.linalg.norm(by_name[a].cam_from_world.origin_of_b_in_a
                             - by_name[b].cam_from_world.origin_of_b_in_a))
    if not (value > 0 and d > 0):
        raise ValueError("--scale-distance: the distance and the two centres' distance must "
                         "be > 0")
    return value / d


def scale_from_object(images: list[PosedImage], boxes_path: Path, spec: str) -> float:
    """The factor that makes the ellipsoid of object ``ID:METRES`` METRES long."""
    from service.mapping.build import build_scene_map
    from service.mapping.formats import load_boxes

    try:
        oid_text, metres = spec.split(":")
        oid, value = int(oid_text), float(metres)
    except ValueError as exc:
        raise ValueError(f"--scale-object must be ID:METRES, got {spec!r}") from exc
    if not value > 0:
        raise ValueError("--scale-object: the size must be > 0")
    boxes = [b for b in load_boxes(boxes_path, [im.file_name for im in images])
             if b.object_id == oid]
    if not boxes:
        raise ValueError(f"--scale-object: no boxes of object {oid} in {boxes_path} on the "
                         "registered images")
    scene, _, _ = build_scene_map(images, boxes, "scale")
    return value / (2.0 * float(np.max(scene.ellipsoids.axes[0])))


def to_dataset(reconstruction: Any, folder: Path, names: list[str] | None = None, *,
               boxes: Path | None = None, scale_object: str | None = None,
               scale_distance: str | None = None) -> tuple[list[PosedImage], SfmReport]:
    """The posed images of a reconstruction in a z-up, scene-centred (and scaled) world.

    ``names``: the photos the reconstruction was asked to register (None: its own images),
    for the report's ``unregistered``. The scale is measured in COLMAP's frame (a rigid
    change of frame keeps sizes and distances), then one transform applies both.
    """
    images, points = posed_images(reconstruction, folder)
    if len(images) < 2:
        raise ValueError("fewer than two images registered: no dataset")
    frame, spread = up_frame(images, points)
    notes = []
    if scale_object and scale_distance:
        raise ValueError("give --scale-object or --scale-distance, not both")
    if scale_object:
        if boxes is None:
            raise ValueError("--scale-object needs --boxes (the object's boxes)")
        factor, scale = scale_from_object(images, boxes, scale_object), f"object {scale_object}"
    elif scale_distance:
        factor, scale = scale_from_distance(images, scale_distance), f"distance {scale_distance}"
    else:
        factor, scale = 1.0, "the reconstruction's own (not metric)"
        notes.append("no --scale-object or --scale-distance: the unit is COLMAP's, not metres")
    images = transformed(images, frame, factor)
    if spread > 15:
        notes.append(f"the cameras' roll spreads {spread:.0f}° (RMS) about the up found: "
                     "'up' is a guess (photos not taken upright?)")
    all_names = sorted(names if names is not None
                       else (str(im.name) for im in reconstruction.images.values()))
    registered = {im.file_name for im in images}
    report = SfmReport(len(all_names), len(images),
                       [n for n in all_names if n not in registered], len(points),
                       float(reconstruction.compute_mean_reprojection_error()), scale, spread,
                       notes)
    return images, report


def capture_sfm(folder: Path, options: SfmOptions, **scaling: Any
                ) -> tuple[list[PosedImage], SfmReport]:
    """:func:`run_colmap` then :func:`to_dataset` (COLMAP's files in a temporary folder)."""
    names = image_names(folder)
    work = Path(tempfile.mkdtemp(prefix="reloc-sfm-"))
    try:
        return to_dataset(run_colmap(folder, names, options, work), folder, names, **scaling)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def import_colmap(model: Path, folder: Path, **scaling: Any
                  ) -> tuple[list[PosedImage], SfmReport]:
    """An existing COLMAP model (binary or text) as a dataset (same frame rules)."""
    pycolmap = _pycolmap()
    if not model.is_dir():
        raise ValueError(f"{model}: not a folder (a COLMAP sparse model: cameras, images, "
                         "points3D .bin or .txt)")
    try:
        reconstruction = pycolmap.Reconstruction(model)
    except Exception as exc:
        raise ValueError(f"{model}: not a readable COLMAP model ({exc})") from exc
    return to_dataset(reconstruction, folder, **scaling)

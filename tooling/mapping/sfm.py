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
``distortion [k, 0, 0, 0]``, kept in the dataset). pycolmap is the ``sfm`` extra: it is
imported only here.

**Checked before it is trusted** (:func:`capture_sfm`). COLMAP can register photos of a
scene with repeated or nearly planar texture on the wrong side — a pose turned 180° about
the vertical, with a sub-pixel reprojection error (measured on rendered tabletops: 4 of 48
photos). So the mapping runs twice, with two seeds, on the same features, and the two must
agree (every common camera centre within 0.5 % of the rig after a similarity); with
``--boxes``, the map of the boxed objects is built on the result, and every box must be
reproduced: the photos whose boxes disagree are left out and the mapping runs once more
without them, then it is checked again. What cannot be verified is refused (a non-zero
exit and the reason), never reported as a success; without ``--boxes`` only the seeds'
agreement is checked, and the report says so. The flags are checked before COLMAP runs,
each step says what it does, and the unscaled dataset and the report are written whatever
the scale fit does.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.rigid import Rigid3, basis_with_last
from service.geometry.types import FloatArray
from service.inference.preprocess import read_image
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
    verified: bool = True
    refused_because: str = ""
    seeds_apart: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        apart = self.seeds_apart
        return {"images": self.images, "registered": self.registered,
                "unregistered": self.unregistered, "points": self.points,
                "mean_reprojection_error_px": round(self.mean_reprojection_error_px, 4),
                "scale": self.scale, "roll_spread_deg": round(self.roll_spread_deg, 3),
                "verified": self.verified, "refused_because": self.refused_because or None,
                "seeds_apart_of_rig": (None if apart is None or not np.isfinite(apart)
                                       else round(apart, 5)),
                "notes": self.notes}


@dataclass(frozen=True)
class Scaling:
    """How to make the reconstruction metric, checked before COLMAP runs.

    Attributes:
        boxes: box annotations (``--boxes``): they also verify the reconstruction.
        object_id, metres: ``--scale-object ID:METRES``.
        distance: ``--scale-distance A,B:METRES`` as (A, B, METRES).
    """

    boxes: Path | None = None
    object_id: int | None = None
    metres: float | None = None
    distance: tuple[str, str, float] | None = None

    @classmethod
    def parse(cls, boxes: Path | None, scale_object: str | None,
              scale_distance: str | None, photos: list[str] | None = None) -> Scaling:
        """The flags, validated (ValueError naming the flag and what it accepts)."""
        if scale_object and scale_distance:
            raise ValueError("give --scale-object or --scale-distance, not both")
        if boxes is not None and not boxes.exists():
            raise ValueError(f"--boxes {boxes}: no such file or folder")
        object_id, metres = _object_spec(scale_object) if scale_object else (None, None)
        if object_id is not None and boxes is None:
            raise ValueError("--scale-object needs --boxes (the object's boxes)")
        distance = _distance_spec(scale_distance, photos) if scale_distance else None
        scaling = cls(boxes, object_id, metres, distance)
        if boxes is not None and photos is not None:
            found = scaling.load_boxes(photos)
            if object_id is not None and not any(b.object_id == object_id for b in found):
                raise ValueError(f"--scale-object: no boxes of object {object_id} in {boxes}")
        return scaling

    def load_boxes(self, names: list[str]) -> list[Any]:
        """The boxes, matched to these photo names (none without ``--boxes``)."""
        from tooling.mapping.formats import load_boxes

        return [] if self.boxes is None else load_boxes(self.boxes, names)


def _object_spec(spec: str) -> tuple[int, float]:
    """``--scale-object ID:METRES``."""
    try:
        oid_text, metres_text = spec.split(":")
        oid, metres = int(oid_text), float(metres_text)
    except ValueError as exc:
        raise ValueError(f"--scale-object must be ID:METRES (an object id of the boxes and "
                         f"its longest size, e.g. 3:0.12), got {spec!r}") from exc
    if not metres > 0:
        raise ValueError("--scale-object: the size must be > 0 metres")
    return oid, metres


def _distance_spec(spec: str, photos: list[str] | None) -> tuple[str, str, float]:
    """``--scale-distance A,B:METRES``, A and B among ``photos`` when they are known."""
    try:
        pair, metres_text = spec.rsplit(":", 1)
        a, b = pair.split(",")
        metres = float(metres_text)
    except ValueError as exc:
        raise ValueError(f"--scale-distance must be A,B:METRES (two photos and the distance "
                         f"between where they were taken), got {spec!r}") from exc
    if not metres > 0:
        raise ValueError("--scale-distance: the distance must be > 0 metres")
    missing = [n for n in (a, b) if photos is not None and n not in photos]
    if missing:
        raise ValueError(f"--scale-distance: {', '.join(missing)} not among the photos")
    return a, b, metres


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


def extract_and_match(folder: Path, names: list[str], options: SfmOptions, work: Path
                      ) -> Path:
    """COLMAP's SIFT features and exhaustive matching into ``work/database.db``."""
    pycolmap = _pycolmap()
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    if options.focal_px is not None:
        import cv2

        first = read_image(folder / names[0], cv2.IMREAD_UNCHANGED)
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
    return Path(database)


def incremental_map(database: Path, folder: Path, names: list[str], options: SfmOptions,
                    work: Path, seed: int) -> Any:
    """COLMAP's incremental mapping of ``names`` with ``seed``: the largest reconstruction.

    ValueError when COLMAP registers no images (too little overlap or texture).
    """
    pycolmap = _pycolmap()
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.random_seed = seed
    pipeline.num_threads = options.num_threads
    pipeline.image_names = list(names)
    if options.focal_px is not None:
        pipeline.ba_refine_focal_length = False
        pipeline.ba_refine_principal_point = False
        pipeline.ba_refine_extra_params = False
    out = Path(tempfile.mkdtemp(prefix="sparse-", dir=work))
    models = pycolmap.incremental_mapping(database, folder, out, pipeline)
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


def scale_factor(images: list[PosedImage], scaling: Scaling) -> tuple[float, str]:
    """The factor that makes the dataset metric, and how it was found.

    ``--scale-distance A,B:METRES`` makes the centres of those two cameras METRES apart;
    ``--scale-object ID:METRES`` makes that object's map ellipsoid METRES long; neither: 1.
    """
    if scaling.distance is not None:
        a, b, value = scaling.distance
        by_name = {Path(im.file_name).name: im for im in images}
        missing = [n for n in (a, b) if n not in by_name]
        if missing:
            raise ValueError(f"--scale-distance: {', '.join(missing)} not among the registered "
                             "images")
        d = float(np.linalg.norm(by_name[a].cam_from_world.origin_of_b_in_a
                                 - by_name[b].cam_from_world.origin_of_b_in_a))
        if not d > 0:
            raise ValueError("--scale-distance: the two cameras are at the same place")
        return value / d, f"distance {a},{b}:{value}"
    if scaling.object_id is not None and scaling.metres is not None:
        from tooling.mapping.build import build_scene_map

        boxes = [b for b in scaling.load_boxes([im.file_name for im in images])
                 if b.object_id == scaling.object_id]
        if not boxes:
            raise ValueError(f"--scale-object: no boxes of object {scaling.object_id} on the "
                             "registered images")
        scene, _, _ = build_scene_map(images, boxes, "scale")
        return (scaling.metres / (2.0 * float(np.max(scene.ellipsoids.axes[0]))),
                f"object {scaling.object_id}:{scaling.metres}")
    return 1.0, "the reconstruction's own (not metric)"


def centred(reconstruction: Any, folder: Path) -> tuple[list[PosedImage], float, int]:
    """A reconstruction's registered images in the z-up, scene-centred frame (unscaled).

    Also the cameras' roll spread (deg) and the number of sparse points.
    """
    images, points = posed_images(reconstruction, folder)
    if len(images) < 2:
        raise ValueError("fewer than two images registered: no dataset")
    frame, spread = up_frame(images, points)
    return transformed(images, frame, 1.0), spread, len(points)


def disagreement(a: list[PosedImage], b: list[PosedImage]) -> float:
    """How far two reconstructions' common cameras lie apart after the best similarity.

    The largest distance between a camera centre of ``a`` (mapped onto ``b``) and its own in
    ``b``, over the size of ``b``'s rig (twice its largest distance to the rig's centre);
    ``inf`` when fewer than three cameras are common.
    """
    ours = {im.file_name: im for im in a}
    common = [im for im in b if im.file_name in ours]
    if len(common) < 3:
        return float("inf")
    x = np.stack([ours[im.file_name].cam_from_world.origin_of_b_in_a for im in common])
    y = np.stack([im.cam_from_world.origin_of_b_in_a for im in common])
    mx, my = x.mean(axis=0), y.mean(axis=0)
    U, S, Vt = np.linalg.svd((y - my).T @ (x - mx))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    scale = float(np.sum(S * np.diag(D)) / max(np.sum((x - mx) ** 2), 1e-12))
    err = np.linalg.norm(scale * (x - mx) @ R.T + my - y, axis=1)
    rig = 2.0 * float(np.max(np.linalg.norm(y - my, axis=1)))
    return float(err.max() / rig) if rig > 0 else float("inf")


def boxes_disagree(images: list[PosedImage], boxes: list[Any]) -> list[str]:
    """The photos whose boxes the map built on these poses cannot reproduce (file names).

    Each object is built alone from its boxes on the registered photos; a box reproduced
    with an IoU under :data:`VERIFY_MIN_BOX_IOU` names its photo.
    """
    from tooling.mapping.build import BuildOptions, MapBuildError, build_object

    by_name = {im.file_name: im for im in images}
    groups: dict[int, list[Any]] = {}
    for b in boxes:
        if b.file_name in by_name:
            groups.setdefault(b.object_id, []).append(b)
    options = BuildOptions(min_box_iou=VERIFY_MIN_BOX_IOU, support=False)
    bad: set[str] = set()
    for oid, anns in groups.items():
        if len({a.file_name for a in anns}) < options.min_views:
            continue  # too few registered views to judge
        try:
            build_object(oid, anns[0].label, anns, by_name, options)
        except MapBuildError as exc:
            bad |= set(exc.views)
    return sorted(bad)


#: Cameras of two seeds' reconstructions must agree to this share of the rig's size.
AGREEMENT = 0.005
#: Every box of a verified reconstruction is reproduced at least this well by its map (the
#: map build's own threshold).
VERIFY_MIN_BOX_IOU = 0.5
#: A verified reconstruction registers at least this share of the photos.
MIN_REGISTERED = 0.8
#: ... and each registered photo sees at least this many of its points on average (real
#: photos see thousands; a pose from a few dozen is fragile).
MIN_OBSERVATIONS = 150


def verify(names: list[str], images: list[PosedImage], apart: float, boxes: list[Any],
           observations: float) -> str:
    """Why a reconstruction cannot be trusted, or "" (see the module).

    ``observations``: the sparse points seen per registered photo, on average.
    """
    if len(images) < MIN_REGISTERED * len(names):
        return (f"COLMAP registered only {len(images)} of {len(names)} photos (too little "
                "overlap between them)")
    if observations < MIN_OBSERVATIONS:
        return (f"each photo sees {observations:.0f} reconstructed points on average (under "
                f"{MIN_OBSERVATIONS}): too little texture for reliable poses")
    if apart > AGREEMENT:
        return (f"two seeds' reconstructions disagree: cameras {100 * apart:.1f} % of the "
                "rig apart (repeated or nearly planar texture?)")
    bad = boxes_disagree(images, boxes)
    if bad:
        return (f"the objects' boxes disagree with the poses of {len(bad)} photos "
                f"({', '.join(bad[:6])}{', ...' if len(bad) > 6 else ''}): COLMAP registered "
                "some photos on the wrong side (repeated or nearly planar texture)")
    return ""


def capture_sfm(folder: Path, options: SfmOptions, scaling: Scaling | None = None,
                progress: Any = None) -> tuple[list[PosedImage], list[PosedImage], SfmReport]:
    """Photos to (unscaled, scaled) posed images and the report, verified as the module says.

    Raises:
        SfmRefused: the reconstruction could not be verified (``.report`` and
            ``.images`` hold what was found, unscaled, for inspection).
    """
    say = progress or (lambda text: None)
    scaling = scaling or Scaling()
    names = image_names(folder)
    boxes = scaling.load_boxes(names)
    work = Path(tempfile.mkdtemp(prefix="reloc-sfm-"))
    notes: list[str] = []
    try:
        say(f"features: SIFT on {len(names)} photos, exhaustive matching (the slow part)")
        database = extract_and_match(folder, names, options, work)
        runs = []
        for k in range(2):
            seed = options.seed + k
            say(f"mapping with seed {seed} ...")
            reconstruction = incremental_map(database, folder, names, options, work, seed)
            images, spread, points = centred(reconstruction, folder)
            runs.append((reconstruction, images, spread, points))
            say(f"  {len(images)} of {len(names)} photos registered, reprojection error "
                f"{reconstruction.compute_mean_reprojection_error():.2f} px")
        apart = disagreement(runs[0][1], runs[1][1])
        reconstruction, images, spread, points = runs[0]
        seen = sum(p.track.length() for p in reconstruction.points3D.values()) / len(images)
        reason = verify(names, images, apart, boxes, seen)
        if not reason and not boxes:
            notes.append("verified by two seeds only: give --boxes to check the poses "
                         "against the objects (symmetric scenes can fool both seeds)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report = _report(names, images, points, reconstruction, spread, notes, not reason, reason,
                     apart)
    if reason:
        raise SfmRefused(reason, images, report)
    factor, how = scale_factor(images, scaling)
    scaled = transformed(images, Rigid3.identity(), factor) if factor != 1.0 else images
    return images, scaled, replace(report, scale=how, notes=[
        *report.notes, *([] if factor != 1.0 else
                         ["no --scale-object or --scale-distance: the unit is COLMAP's, "
                          "not metres"])])


class SfmRefused(ValueError):
    """A reconstruction that could not be verified: what was found, and why it is refused."""

    def __init__(self, reason: str, images: list[PosedImage], report: SfmReport) -> None:
        super().__init__(f"the reconstruction could not be verified: {reason}; the unscaled "
                         "dataset and the report are written for inspection (try --focal, "
                         "more photos with overlap, or --boxes on more photos)")
        self.images, self.report = images, report


def _report(names: list[str], images: list[PosedImage], points: int, reconstruction: Any,
            spread: float, notes: list[str], verified: bool, reason: str, apart: float | None
            ) -> SfmReport:
    registered = {Path(im.file_name).name for im in images}
    if spread > 15:
        notes = [*notes, f"the cameras' roll spreads {spread:.0f}° (RMS) about the up found: "
                 "'up' is a guess (photos not taken upright?)"]
    return SfmReport(len(names), len(images), [n for n in names if n not in registered],
                     points, float(reconstruction.compute_mean_reprojection_error()),
                     "the reconstruction's own (not metric)", spread, notes, verified,
                     reason, apart)


def import_colmap(model: Path, folder: Path, scaling: Scaling | None = None
                  ) -> tuple[list[PosedImage], list[PosedImage], SfmReport]:
    """An existing COLMAP model (binary or text) as (unscaled, scaled) images and a report.

    The same frame rules as :func:`capture_sfm`; with ``--boxes`` the model is checked
    against the objects (SfmRefused when a box disagrees).
    """
    pycolmap = _pycolmap()
    scaling = scaling or Scaling()
    if not model.is_dir():
        raise ValueError(f"{model}: not a folder (a COLMAP sparse model: cameras, images, "
                         "points3D .bin or .txt)")
    try:
        reconstruction = pycolmap.Reconstruction(model)
    except Exception as exc:
        raise ValueError(f"{model}: not a readable COLMAP model ({exc})") from exc
    images, spread, points = centred(reconstruction, folder)
    names = sorted(str(im.name) for im in reconstruction.images.values())
    # a model made elsewhere: only the objects' boxes can check it
    reason = verify(names, images, 0.0, scaling.load_boxes(names), math.inf)
    bad = bool(reason)
    notes = [] if scaling.boxes else ["not verified: give --boxes to check the poses"]
    report = _report(names, images, points, reconstruction, spread, notes, not bad, reason,
                     None)
    if bad:
        raise SfmRefused(reason, images, report)
    factor, how = scale_factor(images, scaling)
    return images, transformed(images, Rigid3.identity(), factor), replace(report, scale=how)

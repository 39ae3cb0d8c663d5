"""``reloc map update``: objects that moved, re-estimated without retraining (paper §6.4.4).

The scene's own models see the moved objects in a few posed frames: its detector boxes
them, and its 3D-aware predictor gives, for each box, the ellipse *that object's* ellipsoid
projects to — the outline, not the inscribed ellipse — so Rubino's closed form
(:mod:`tooling.mapping.reconstruct`) on those ellipses rebuilds each moved ellipsoid
directly, with no box refinement and no new training. The other objects stay as they are.

Which objects moved (:func:`find_moved`), unless the caller names them: in each frame, every
object whose projection lies whole in the image is compared with the detections of its
label — the predictor's ellipse for that object on each box, against the object's projected
ellipse; an object whose best ellipse IoU has a median under ``min_iou`` over those frames,
or that no detection matches in most of them, has moved (or turned: the 3D-aware ellipse
follows the object's outline, which a turned object changes even where its box stays).

Which detection is the moved object, in each frame: a box of its label that no unmoved
object of that label explains (box IoU >= 0.5 with its projection), the best-scored one.
``from_boxes=True`` rebuilds from the ellipses inscribed in those boxes instead of the
predicted ones: the box-based update (Gaudillière et al.'s ellipsoids from boxes), the
baseline the paper compares with.
The report gives, per object, the views used and how far its centre moved; the output is a
new scene-map file that the service picks up on reload (``SIGHUP`` or ``--watch``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.geometry.camera import projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids, visibility
from service.geometry.iou import box_iou
from service.inference.detector import Detections
from service.inference.preprocess import read_image, to_rgb
from service.pipeline.models import SceneModels
from service.scene.dataset import PosedImage
from service.scene.scene_map import SceneMap
from tooling.mapping.reconstruct import ellipsoid_from_ellipses


@dataclass(frozen=True)
class MovedObject:
    """How one object was re-estimated."""

    object_id: int
    label: str
    views: tuple[str, ...]
    moved_m: float
    axes_ratio: tuple[float, float, float]

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {"object_id": self.object_id, "label": self.label, "views": list(self.views),
                "moved_m": round(self.moved_m, 6),
                "axes_ratio": [round(v, 4) for v in self.axes_ratio]}


def _unexplained(boxes: np.ndarray, labels: tuple[str, ...], label: str, scene: SceneMap,
                 still: list[int], image: PosedImage) -> list[int]:
    """Detections of ``label`` that no unmoved object of that label explains (best first)."""
    picks = [i for i, lab in enumerate(labels) if lab == label]
    others = [k for k in still if scene.label(scene.objects[k].category_id) == label]
    if not picks or not others:
        return picks
    proj = project_ellipsoids(scene.ellipsoids[others], image.camera.K, image.cam_from_world)
    known = proj.ellipses.box()[np.asarray(proj.valid, bool)]
    return [i for i in picks
            if not len(known) or box_iou(np.repeat(boxes[i][None], len(known), 0),
                                         known).max() < 0.5]


def _whole_in_view(scene: SceneMap, image: PosedImage) -> tuple[np.ndarray, Ellipse]:
    """Indices of the objects projected whole inside ``image``, and their ellipses."""
    proj = project_ellipsoids(scene.ellipsoids, image.camera.K, image.cam_from_world)
    seen = visibility(proj, image.camera.width, image.camera.height)
    return np.flatnonzero(seen.in_image & ~seen.truncated), proj.ellipses


def detect_all(models: SceneModels, images: list[PosedImage]) -> dict[Path, Detections]:
    """The scene detector's boxes of every frame, by image path (one pass, to share)."""
    if models.detector is None:
        raise ValueError("map update needs the scene's detector")
    return {im.path: models.detector.detect(to_rgb(read_image(im.path, cv2.IMREAD_COLOR)))
            for im in images}


def _detections(models: SceneModels, images: list[PosedImage],
                detections: dict[Path, Detections] | None) -> dict[Path, Detections]:
    """``detections`` when given (every frame must be in it), else :func:`detect_all`'s."""
    if detections is None:
        return detect_all(models, images)
    missing = [im.file_name for im in images if im.path not in detections]
    if missing:
        raise ValueError(f"no detections given for {missing[:5]}")
    return detections


def find_moved(scene: SceneMap, models: SceneModels, images: list[PosedImage],
               min_iou: float = 0.6, detections: dict[Path, Detections] | None = None
               ) -> dict[int, float]:
    """Object id -> median best ellipse IoU, for the objects that moved (see the module).

    An object seen whole in fewer than three frames is not judged (it stays).
    ``detections``: :func:`detect_all`'s, when the caller has them already.
    """
    from service.geometry.iou import ellipse_iou

    if models.detector is None or models.predictor is None:
        raise ValueError(f"scene {scene.name!r}: map update needs its detector and predictor")
    detected = _detections(models, images, detections)
    best: dict[int, list[float]] = {k: [] for k in range(len(scene.objects))}
    for im in images:
        rgb = to_rgb(read_image(im.path, cv2.IMREAD_COLOR))
        found = detected[im.path]
        seen, projected = _whole_in_view(scene, im)
        for k in seen:
            obj = scene.objects[k]
            picks = [i for i, lab in enumerate(found.labels)
                     if lab == scene.label(obj.category_id)]
            if not picks:
                best[int(k)].append(0.0)
                continue
            ellipses = models.predictor.predict(rgb, found.boxes[picks],
                                                [int(obj.object_id)] * len(picks))
            if im.camera.has_distortion:
                ellipses = Ellipse.stack([im.camera.undistort_ellipse(ellipses[j])
                                          for j in range(len(picks))])
            ious = ellipse_iou(ellipses, projected[int(k)])
            best[int(k)].append(float(np.max(ious)))
    return {int(scene.objects[k].object_id): float(np.median(v)) for k, v in best.items()
            if len(v) >= 3 and float(np.median(v)) < min_iou}


def update_objects(scene: SceneMap, models: SceneModels, images: list[PosedImage],
                   object_ids: list[int] | None = None, from_boxes: bool = False,
                   detections: dict[Path, Detections] | None = None
                   ) -> tuple[SceneMap, list[MovedObject]]:
    """The scene with ``object_ids`` (None: :func:`find_moved`'s) rebuilt from ``images``.

    From the predictor's ellipses, or with ``from_boxes`` from the ellipses inscribed in the
    detector's boxes (the box-based baseline). ``detections``: :func:`detect_all`'s, when the
    caller has them already (the detector then does not run again).

    Raises:
        ValueError: an unknown object, a scene without detector or predictor, or an object
            found in fewer than three frames.
    """
    if models.detector is None or models.predictor is None:
        raise ValueError(f"scene {scene.name!r}: map update needs its detector and predictor")
    detected = _detections(models, images, detections)
    if object_ids is None:
        object_ids = sorted(find_moved(scene, models, images, detections=detected))
    index = {int(o.object_id): k for k, o in enumerate(scene.objects)}
    unknown = sorted(set(object_ids) - set(index))
    if unknown:
        raise ValueError(f"scene {scene.name!r} has no objects {unknown}")
    moving = [index[i] for i in object_ids]
    still = [k for k in range(len(scene.objects)) if k not in moving]
    seen: dict[int, list[tuple[PosedImage, Ellipse]]] = {k: [] for k in moving}
    for im in images:
        rgb = to_rgb(read_image(im.path, cv2.IMREAD_COLOR))
        found = detected[im.path]
        taken: set[int] = set()
        for k in moving:
            label = scene.label(scene.objects[k].category_id)
            free = [i for i in _unexplained(found.boxes, found.labels, label, scene, still, im)
                    if i not in taken]
            if not free:
                continue
            taken.add(free[0])
            ellipse = (Ellipse.inscribed_in_box(found.boxes[free[0]][None]) if from_boxes
                       else models.predictor.predict(rgb, found.boxes[free[0]][None],
                                                     [int(scene.objects[k].object_id)]))
            if im.camera.has_distortion:
                ellipse = Ellipse.stack([im.camera.undistort_ellipse(ellipse[0])])
            seen[k].append((im, ellipse))
    objects, reports = list(scene.objects), []
    for k in moving:
        obj = scene.objects[k]
        views = seen[k]
        if len(views) < 3:
            raise ValueError(f"object {obj.object_id}: found in {len(views)} frame(s); the "
                             "closed form needs at least 3")
        P = np.stack([projection_matrix(im.camera.K, im.cam_from_world) for im, _ in views])
        try:
            new = ellipsoid_from_ellipses(Ellipse.stack([e[0] for _, e in views]), P)
        except ValueError as exc:
            raise ValueError(f"object {obj.object_id}: no real ellipsoid fits its predicted "
                             f"ellipses in {len(views)} frames ({exc}): more frames, from "
                             "more varied directions") from exc
        old: Ellipsoid = obj.ellipsoid
        ratio = np.sort(new.axes) / np.sort(old.axes)
        objects[k] = replace(obj, ellipsoid=new)
        reports.append(MovedObject(int(obj.object_id), scene.label(obj.category_id),
                                   tuple(im.file_name for im, _ in views),
                                   float(np.linalg.norm(new.center - old.center)),
                                   (float(ratio[0]), float(ratio[1]), float(ratio[2]))))
    return replace(scene, objects=tuple(objects)), reports

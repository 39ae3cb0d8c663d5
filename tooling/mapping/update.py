"""``reloc map update``: objects that moved, re-estimated without retraining (paper §6.4.4).

The scene's own models see the moved objects in a few posed frames: its detector boxes
them, and its 3D-aware predictor gives, for each box, the ellipse *that object's* ellipsoid
projects to — the outline, not the inscribed ellipse — so Rubino's closed form
(:mod:`tooling.mapping.reconstruct`) on those ellipses rebuilds each moved ellipsoid
directly, with no box refinement and no new training. The other objects stay as they are.

Which detection is the moved object, in each frame: a box of its label that no unmoved
object of that label explains (box IoU >= 0.5 with its projection), the best-scored one.
The report gives, per object, the views used and how far its centre moved; the output is a
new scene-map file that the service picks up on reload (``SIGHUP`` or ``--watch``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from service.geometry.camera import projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from service.geometry.iou import box_iou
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


def update_objects(scene: SceneMap, models: SceneModels, images: list[PosedImage],
                   object_ids: list[int]) -> tuple[SceneMap, list[MovedObject]]:
    """The scene with ``object_ids`` rebuilt from the predictor's ellipses in ``images``.

    Raises:
        ValueError: an unknown object, a scene without detector or predictor, or an object
            found in fewer than three frames.
    """
    if models.detector is None or models.predictor is None:
        raise ValueError(f"scene {scene.name!r}: map update needs its detector and predictor")
    index = {int(o.object_id): k for k, o in enumerate(scene.objects)}
    unknown = sorted(set(object_ids) - set(index))
    if unknown:
        raise ValueError(f"scene {scene.name!r} has no objects {unknown}")
    moving = [index[i] for i in object_ids]
    still = [k for k in range(len(scene.objects)) if k not in moving]
    seen: dict[int, list[tuple[PosedImage, Ellipse]]] = {k: [] for k in moving}
    for im in images:
        bgr = read_image(im.path, cv2.IMREAD_COLOR)
        rgb = to_rgb(bgr)
        found = models.detector.detect(rgb)
        taken: set[int] = set()
        for k in moving:
            label = scene.label(scene.objects[k].category_id)
            free = [i for i in _unexplained(found.boxes, found.labels, label, scene, still, im)
                    if i not in taken]
            if not free:
                continue
            taken.add(free[0])
            ellipse = models.predictor.predict(rgb, found.boxes[free[0]][None],
                                               [int(scene.objects[k].object_id)])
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

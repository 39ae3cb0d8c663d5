"""``reloc map annotate``: ground truth for every image by reprojecting the ellipsoid cloud.

The paper's steps (v)–(vi): each ellipsoid's outline in each image is the ground-truth
ellipse (what the predictor learns), its box is the detector's ground-truth box. Per object and
image this writes the ellipse, its box (not clipped: it may extend past the border), and
flags: ``behind_camera`` (no outline: not entirely in front or camera inside),
``truncated`` (the box crosses the image border) and ``visible_fraction`` (share of the
ellipse's area inside the image, sampled on a fixed 64×64 grid of the unit disc).
Objects whose outline misses the image are left out, as are those behind the camera unless
``keep_hidden``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import project_ellipsoids, visibility
from service.geometry.types import FloatArray
from service.scene.dataset import Annotation, PosedImage
from service.scene.scene_map import SceneMap

_GRID = (np.arange(64) + 0.5) / 64 * 2 - 1
_DISC = np.stack(np.meshgrid(_GRID, _GRID), -1).reshape(-1, 2)
_DISC = _DISC[np.sum(_DISC**2, 1) <= 1.0]  # fixed sample of the unit disc (~3200 points)


def visible_fraction(ellipses: Ellipse, width: int, height: int) -> FloatArray:
    """Share (N,) of each ellipse's area inside the ``width × height`` image."""
    unit = _DISC[None] * ellipses.axes[:, None, :]
    pts = unit @ np.swapaxes(ellipses.rotation(), -1, -2) + ellipses.center[:, None, :]
    inside = ((pts[..., 0] >= -0.5) & (pts[..., 0] <= width - 0.5)
              & (pts[..., 1] >= -0.5) & (pts[..., 1] <= height - 0.5))
    return np.asarray(inside.mean(1))


def annotate_image(scene: SceneMap, image: PosedImage, keep_hidden: bool = False) -> PosedImage:
    """The image with its annotations replaced by the reprojected ground truth."""
    proj = project_ellipsoids(scene.ellipsoids, image.camera.K, image.cam_from_world)
    vis = visibility(proj, image.camera.width, image.camera.height)
    fraction = np.zeros(len(scene.objects))
    if proj.valid.any():
        fraction[proj.valid] = visible_fraction(proj.ellipses[proj.valid], image.camera.width,
                                                image.camera.height)
    annotations = []
    for i, obj in enumerate(scene.objects):
        if not proj.valid[i]:
            if keep_hidden:
                annotations.append(Annotation(obj.category_id, (0.0, 0.0, 1.0, 1.0), obj.object_id,
                                              None, {"behind_camera": True}))
            continue
        if not vis.in_image[i]:
            continue
        box = tuple(float(v) for v in vis.box[i])
        extra = {"behind_camera": False, "truncated": bool(vis.truncated[i]),
                 "visible_fraction": round(float(fraction[i]), 4)}
        annotations.append(Annotation(obj.category_id, (box[0], box[1], box[2], box[3]),
                                      obj.object_id, proj.ellipses[i], extra))
    return replace(image, annotations=tuple(annotations))


def annotate_dataset(scene: SceneMap, images: list[PosedImage],
                     keep_hidden: bool = False) -> list[PosedImage]:
    """Every image annotated by reprojection."""
    return [annotate_image(scene, im, keep_hidden) for im in images]

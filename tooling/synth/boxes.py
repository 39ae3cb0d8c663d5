"""``reloc synth boxes``: the box annotations a person would draw, from a synthetic dataset.

The paper's map-building steps (i)–(ii) on synthetic data: for each object pick a few views
where it is seen whole — not cut by the image border, not occluded — and spread around it,
and take its mask box there (optionally jittered like a human annotator). The output is the
box-annotation file of ``reloc map build``.

"Seen whole" compares the mask area with the area of the convex hull of the object's
projected mesh vertices (its silhouette without occlusion, up to concavities); a view counts
when that ratio reaches ``min_visible`` of the object's best ratio over all views. Views are
then chosen by farthest-point sampling of the viewing directions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.geometry.rigid import Rigid3
from service.scene.dataset import load_dataset
from tooling.synth.world import world_vertices


@dataclass(frozen=True)
class BoxOptions:
    """Attributes: views per object, visibility threshold, border margin (px), jitter (px)."""

    views_per_object: int = 4
    min_visible: float = 0.9
    border_px: float = 2.0
    jitter_px: float = 0.0
    seed: int = 0


def _hull_area(points: np.ndarray) -> float:
    hull = cv2.convexHull(points.astype(np.float32))
    return float(cv2.contourArea(hull))


def well_seen_views(dataset: Path, world: dict[str, Any], options: BoxOptions
                ) -> dict[int, list[tuple[str, tuple[float, ...], np.ndarray, float]]]:
    """Per object: (file_name, box, viewing direction, visible ratio) of usable views.

    Usable: the mask box is off the border by ``border_px`` and the object is in front.
    """
    vertices = world_vertices(dataset.parent, world)
    poses = {o["object_id"]: Rigid3.from_matrix(np.array(o["world_from_object"]))
             for o in world["objects"]}
    found: dict[int, list[tuple[str, tuple[float, ...], np.ndarray, float]]] = {}
    for im in load_dataset(dataset):
        w, h = im.camera.width, im.camera.height
        for a in im.annotations:
            oid = a.object_id
            x1, y1, x2, y2 = a.bbox
            m = options.border_px
            if oid is None or x1 < m or y1 < m or x2 > w - 1 - m or y2 > h - 1 - m:
                continue
            x_cam = im.cam_from_world.apply(vertices[oid])
            if np.any(x_cam[:, 2] <= 0):
                continue
            hull = _hull_area(im.camera.project(x_cam))
            ratio = float(a.extra.get("mask_pixels", 0)) / max(hull, 1.0)
            direction = poses[oid].t - im.cam_from_world.origin_of_b_in_a
            found.setdefault(oid, []).append((im.file_name, a.bbox, direction /
                                              np.linalg.norm(direction), ratio))
    return found


def spread_directions(directions: np.ndarray, k: int) -> list[int]:
    """Farthest-point sampling of unit directions (N, 3): k indices, the first arbitrary."""
    chosen = [0]
    while len(chosen) < min(k, len(directions)):
        cos = directions @ directions[chosen].T
        chosen.append(int(np.argmin(cos.max(1))))
    return chosen


def pick_boxes(dataset: Path, options: BoxOptions | None = None) -> list[dict[str, Any]]:
    """The box annotations (``reloc map build``'s format) for every object of a dataset."""
    options = options or BoxOptions()
    world = json.loads((dataset.parent / "world.json").read_text())
    labels = {o["object_id"]: o["label"] for o in world["objects"]}
    rng = np.random.default_rng(options.seed)
    out = []
    for oid, views in sorted(well_seen_views(dataset, world, options).items()):
        best = max(v[3] for v in views)
        whole = [v for v in views if v[3] >= options.min_visible * best]
        for i in spread_directions(np.array([v[2] for v in whole]), options.views_per_object):
            name, box, _, _ = whole[i]
            jittered = np.asarray(box) + rng.normal(scale=options.jitter_px, size=4) * (
                options.jitter_px > 0)
            out.append({"file_name": name, "label": labels[oid], "object_id": oid,
                        "box": [round(float(v), 2) for v in jittered]})
    return out

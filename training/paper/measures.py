"""What the paper's experiments measure.

Which objects a frame shows whole, a frame's pose errors, their summary, and the paired
predicted-minus-inscribed differences. Every experiment compares methods on the same
frames, so its errors are paired: per frame, one error per method.
:func:`paired_differences` resamples the frames (bootstrap, 2000 draws, seeded) for a 95 %
interval on each difference of medians and of rates.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from service.geometry.rigid import rotation_angle_deg
from service.pipeline.localizer import Detection, EllipseMode, LocalizeQuery, Localizer
from service.scene.dataset import Annotation, PosedImage
from service.scene.scene_map import SceneMap

#: An object's mask must cover this many pixels for the object to be tested.
MIN_MASK_PIXELS = 400
#: Share of an object's silhouette a frame must show for the object to count as seen whole.
MIN_VISIBLE = 0.9
BOOTSTRAP_DRAWS = 2000


def seen_whole(a: Annotation) -> bool:
    """Whether an annotation (``reloc map annotate``'s, by reprojection) shows its object whole.

    At least :data:`MIN_VISIBLE` of it visible, and not cut by the image border.
    """
    return (float(a.extra.get("visible_fraction", 0.0)) >= MIN_VISIBLE
            and not a.extra.get("truncated", False))


def elevations_deg(scene: SceneMap, images: list[PosedImage]) -> dict[str, float]:
    """Percentiles (5 ... 95) of the angle (deg) under the horizon at which frames see objects.

    From the camera centre to the centre of every object of the map annotated at least 30 %
    visible (the detector's count). What a near and a far capture differ in besides
    distance: from one eye height, near views look down on the objects, far ones from the
    side.
    """
    centres = {int(o.object_id): o.ellipsoid.center for o in scene.objects}
    angles = []
    for im in images:
        eye = im.cam_from_world.inverse().t
        for a in im.annotations:
            if (a.object_id is not None and int(a.object_id) in centres
                    and float(a.extra.get("visible_fraction", 1.0)) >= 0.3):
                d = centres[int(a.object_id)] - eye
                angles.append(float(np.degrees(np.arcsin(-d @ scene.up / np.linalg.norm(d)))))
    if not angles:
        return {}
    return {f"p{q}": round(float(np.percentile(angles, q)), 1) for q in (5, 25, 50, 75, 95)}


def whole_mask_boxes(im: PosedImage) -> list[tuple[int, tuple[float, float, float, float]]]:
    """(object id, mask box) of the objects a rendered frame shows whole and large enough.

    A rendered frame's annotations are its masks' boxes: whole means not touching the image
    border and at least :data:`MIN_MASK_PIXELS` of mask.
    """
    w, h = im.camera.width, im.camera.height
    out = []
    for a in im.annotations:
        x1, y1, x2, y2 = a.bbox
        if (a.object_id is None or a.extra.get("mask_pixels", 0) < MIN_MASK_PIXELS
                or x1 < 1 or y1 < 1 or x2 > w - 2 or y2 > h - 2):
            continue
        out.append((int(a.object_id), (x1, y1, x2, y2)))
    return out


def frame_errors(localizer: Localizer, scene: SceneMap, im: PosedImage, image: np.ndarray,
                 detections: tuple[Detection, ...] | None, mode: EllipseMode,
                 orientation: np.ndarray | None = None) -> tuple[float, float]:
    """Position (cm) and orientation (deg) errors of one frame; inf when not localized.

    ``detections`` None: the scene's detector boxes the image, as when served;
    ``orientation``: a ``world_from_cam`` rotation prior (3, 3), held exact.
    """
    result = localizer.localize(LocalizeQuery(im.camera, detections, scene.name, orientation,
                                              ellipse_mode=mode, image=image))
    if result.world_from_cam is None:
        return float("inf"), float("inf")
    truth = im.cam_from_world
    return (100 * float(np.linalg.norm(result.world_from_cam.t - truth.origin_of_b_in_a)),
            rotation_angle_deg(result.world_from_cam.R, truth.R.T))


def summary(errors: list[tuple[float, float]]) -> dict[str, Any]:
    """Median / std (of the localized) / rates of a method's (position cm, orientation deg)."""
    pos = np.array([e[0] for e in errors])
    rot = np.array([e[1] for e in errors])
    ok = np.isfinite(pos)

    def std(v: np.ndarray) -> float | None:
        return float(np.std(v[ok])) if ok.sum() > 1 else None

    def rate(hit: np.ndarray) -> float | None:
        return float(np.mean(hit)) if len(hit) else None  # no frames: no rate (not NaN)

    def median(v: np.ndarray) -> float | None:
        """The median; None without frames or when half of them were not localized."""
        m = float(np.median(v)) if len(v) else math.inf
        return m if math.isfinite(m) else None

    return {"frames": len(errors), "localized": float(ok.mean()) if len(ok) else 0.0,
            "median_position_cm": median(pos),
            "std_position_cm": std(pos),
            "median_orientation_deg": median(rot),
            "std_orientation_deg": std(rot),
            **{f"within_{c}cm": rate(pos < c) for c in (5, 10, 15, 20)},
            "within_10cm_5deg": rate((pos < 10) & (rot < 5))}


def per_frame(errors: list[tuple[float, float]]) -> list[list[float | None]]:
    """Per-frame (position cm, orientation deg) as JSON values: None where not localized."""
    return [[None if not math.isfinite(p) else round(p, 4),
             None if not math.isfinite(r) else round(r, 4)] for p, r in errors]


def paired_differences(predicted: list[tuple[float, float]],
                       inscribed: list[tuple[float, float]], seed: int = 0
                       ) -> dict[str, dict[str, float | None]]:
    """Predicted minus inscribed on the same frames, each with a bootstrap 95 % interval.

    Differences of the median position error (cm; negative: predicted better), of the median
    orientation error (deg) and of the shares within 5 and 10 cm (positive: predicted
    better). A frame not localized has an infinite error (it counts as a miss in the rates,
    and moves a median only if half the frames are misses: then the difference is None).
    """
    if len(predicted) != len(inscribed):
        raise ValueError("paired differences need the same frames for both methods")
    a, b = np.array(predicted, float).reshape(-1, 2), np.array(inscribed, float).reshape(-1, 2)
    n = len(a)
    if n == 0:
        return {}
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, n, (BOOTSTRAP_DRAWS, n))

    def measure(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(draws, 4): the four differences for stacks of resampled frames (draws, n, 2)."""
        return np.stack([np.median(x[..., 0], -1) - np.median(y[..., 0], -1),
                         np.median(x[..., 1], -1) - np.median(y[..., 1], -1),
                         np.mean(x[..., 0] < 5, -1) - np.mean(y[..., 0] < 5, -1),
                         np.mean(x[..., 0] < 10, -1) - np.mean(y[..., 0] < 10, -1)], -1)

    with np.errstate(invalid="ignore"):
        point = measure(a[None], b[None])[0]
        boot = measure(a[draws], b[draws])
    names = ("median_position_cm", "median_orientation_deg", "within_5cm", "within_10cm")
    out: dict[str, dict[str, float | None]] = {}
    for k, name in enumerate(names):
        col = boot[:, k]
        col = col[np.isfinite(col)]
        finite = bool(np.isfinite(point[k]))
        out[name] = {"difference": float(point[k]) if finite else None,
                     "low": float(np.percentile(col, 2.5)) if finite and len(col) else None,
                     "high": float(np.percentile(col, 97.5)) if finite and len(col) else None}
    return out

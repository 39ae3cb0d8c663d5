"""``reloc map build``: a scene map from box annotations in a posed-image dataset.

The paper's steps (i)–(iv) (§5.1): a user boxes each object in >= 3 calibrated images; the
axis-aligned ellipses inscribed in the boxes give Rubino's closed form
(:mod:`tooling.mapping.reconstruct`); a nonlinear refinement then fits the boxes of the
ellipsoid's projections to the annotated boxes in every view (the box is what was actually
observed; the inscribed ellipse is only an approximation of the outline). Checks: a real
ellipsoid, in front of every annotating camera, and the boxes reproduced (IoU reported).

Box annotations file — a JSON list, one entry per box::

    [{"file_name": "images/000.jpg", "label": "mug", "object_id": 0,
      "box": [x1, y1, x2, y2]}, ...]

``file_name`` must name an image of the dataset; ``object_id`` ties the boxes of one object
together; labels become category ids in sorted order.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from service.geometry.camera import projection_matrix
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids
from service.geometry.iou import box_iou
from service.scene.dataset import PosedImage
from service.scene.scene_map import SceneMap, SceneObject
from service.scene.validation import Checker, read_json
from tooling.mapping.reconstruct import ellipsoid_from_ellipses


class MapBuildError(ValueError):
    """The annotations cannot give a map; the message says which object and why.

    ``views`` names the images whose boxes the object's ellipsoid could not reproduce, when
    that is the reason.
    """

    def __init__(self, message: str, views: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.views = views


@dataclass(frozen=True)
class BoxAnnotation:
    """One box of one object in one image."""

    file_name: str
    label: str
    object_id: int
    box: tuple[float, float, float, float]


#: Box misfit (relative to the box size) where the refinement's robust loss turns linear.
F_SCALE = 0.05


@dataclass(frozen=True)
class ShapePrior:
    """How far the refinement may move from its start (the closed form), as 1-sigma spreads.

    Each is a residual added to the box residuals (which are relative to the box size):
    ``log(axes / axes₀) / axes``, ``rotation angle (rad) / rotation`` and
    ``|centre - centre₀| / (centre · largest semi-axis₀)``. None: no such term.
    """

    axes: float | None = None
    rotation: float | None = None
    centre: float | None = None

    def residuals(self, x: np.ndarray, x0: np.ndarray, size: float) -> np.ndarray:
        """The prior's residuals of parameters x = [centre, log-axes, rotation vector]."""
        out = []
        if self.centre is not None:
            out.append((x[:3] - x0[:3]) / (self.centre * size))
        if self.axes is not None:
            out.append((x[3:6] - x0[3:6]) / self.axes)
        if self.rotation is not None:
            out.append(x[6:] / self.rotation)
        return np.concatenate(out) if out else np.zeros(0)


#: The refinement's default prior (axes 20 %, rotation 20°, centre 10 % of the size): the
#: best mean 3D IoU on 44 mesh objects with clean and noisy mask boxes (bench/results/mapping.md).
DEFAULT_PRIOR = ShapePrior(0.2, float(np.radians(20.0)), 0.1)


@dataclass(frozen=True)
class BuildOptions:
    """Options of :func:`build_scene_map`.

    Attributes:
        min_views: views needed per object (Rubino's closed form needs 3).
        min_view_angle_deg: the largest angle between two viewing rays of an object must
            reach this, otherwise the views are too nearly parallel to triangulate it.
        border_tolerance_px: a box side this close to the image border (or past it) is
            *truncated*: the box is clipped to the image, and that side only says the object
            reaches at least the border (a one-sided constraint, not an extent).
        refine: fit the projected boxes to the annotated ones after the closed form.
        shape_prior: keep the refinement near the closed form (None: free). The default,
            :data:`DEFAULT_PRIOR`, was the best fit in 3D on mesh objects
            (``make bench-mapping``); a free refinement fitted the boxes better and the
            objects worse than the closed form.
        select: with more than ``min_views`` views, keep whichever of the closed form and
            the refinement predicts the views it was not fitted to better (leave-one-out
            box IoU). Measured in ``make bench-mapping``: it rescues a free refinement
            but does not improve on the prior, so it is off.
        min_box_iou: every annotated box must be reproduced at least this well by the
            ellipsoid's projected box; below it the boxes disagree (wrong object id, wrong
            pose, a box of another object) and the build fails naming the view.
        skip_bad: build the objects that can be built and report the others, instead of
            failing (every problem of every object is reported either way).
        support: record the side the mapping cameras saw the objects from as the map's
            ``floor`` (or ``ceiling``) (:func:`infer_support`), so that a pose on the far
            side of the objects' support — where a planar layout looks exactly like its
            mirror image — is refused.
        support_margin_m: how far past the lowest object's bottom (or the highest one's top)
            that plane lies.
    """

    min_views: int = 3
    min_view_angle_deg: float = 10.0
    border_tolerance_px: float = 1.0
    refine: bool = True
    min_box_iou: float = 0.5
    skip_bad: bool = False
    shape_prior: ShapePrior | None = field(default_factory=lambda: DEFAULT_PRIOR)
    select: bool = False
    support: bool = True
    support_margin_m: float = 0.05


@dataclass(frozen=True)
class ObjectReport:
    """How one object was built: its views and how well its boxes are reproduced."""

    object_id: int
    label: str
    views: tuple[str, ...]
    box_iou: tuple[float, ...]
    closed_form_box_iou: tuple[float, ...]
    max_view_angle_deg: float
    truncated_views: tuple[str, ...] = ()
    held_out_box_iou: tuple[float, ...] | None = None
    closed_form_held_out_box_iou: tuple[float, ...] | None = None
    fit: str = "refined"

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""

        def rounded(values: tuple[float, ...] | None) -> list[float] | None:
            return None if values is None else [round(v, 6) for v in values]

        held = self.held_out_box_iou
        return {"object_id": self.object_id, "label": self.label, "views": list(self.views),
                "truncated_views": list(self.truncated_views), "fit": self.fit,
                "box_iou": rounded(self.box_iou),
                "closed_form_box_iou": rounded(self.closed_form_box_iou),
                "mean_box_iou": round(float(np.mean(self.box_iou)), 6),
                "held_out_box_iou": rounded(held),
                "closed_form_held_out_box_iou": rounded(self.closed_form_held_out_box_iou),
                "mean_held_out_box_iou": None if held is None
                else round(float(np.mean(held)), 6),
                "max_view_angle_deg": round(self.max_view_angle_deg, 3)}


def parse_box_annotations(data: Any) -> list[BoxAnnotation]:
    """Validate the box-annotation document (problems reported with their JSON paths)."""
    check = Checker()
    out: list[BoxAnnotation] = []
    if not isinstance(data, list):
        check.fail("must be a JSON list of boxes")
    for i, entry in enumerate(data if isinstance(data, list) else []):
        with check.at(i):
            if not isinstance(entry, dict):
                check.fail("must be an object")
                continue
            name, label = check.field(entry, "file_name"), check.field(entry, "label")
            oid = check.field(entry, "object_id")
            with check.at("box"):
                box = check.vector(entry.get("box"), 4)
                if box is not None and (box[2] <= box[0] or box[3] <= box[1]):
                    check.fail("must be [x1, y1, x2, y2] with x2 > x1 and y2 > y1")
                    box = None
            bad = [k for k, v in (("file_name", name), ("label", label)) if v is not None
                   and not (isinstance(v, str) and v)]
            for key in bad:
                with check.at(key):
                    check.fail("must be a non-empty string")
            if oid is not None:
                with check.at("object_id"):
                    oid = check.integer(oid)
            if None not in (name, label, oid, box) and not bad and box is not None:
                out.append(BoxAnnotation(name, label, oid, (box[0], box[1], box[2], box[3])))
    check.raise_if_any("box annotations")
    return out


def load_box_annotations(path: str | Path) -> list[BoxAnnotation]:
    """Read a box-annotation file."""
    return parse_box_annotations(read_json(path))


def _view_angle_deg(ellipses: Ellipse, images: list[PosedImage]) -> float:
    """Largest angle between the world rays through the ellipse centres of an object."""
    rays = []
    for i, im in enumerate(images):
        d = np.linalg.inv(im.camera.K) @ np.r_[ellipses.center[i], 1.0]
        rays.append(im.cam_from_world.R.T @ (d / np.linalg.norm(d)))
    r = np.stack(rays)
    cos = np.clip(r @ r.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def _sphere_from_boxes(ellipses: Ellipse, images: list[PosedImage]) -> Ellipsoid:
    """A sphere at the least-squares intersection of the rays through the box centres.

    Its radius is the mean over views of depth × box half-size / focal length. Used to start
    the refinement when the closed form does not give a real ellipsoid.
    """
    A, b, rays = np.zeros((3, 3)), np.zeros(3), []
    for i, im in enumerate(images):
        d = im.cam_from_world.R.T @ (np.linalg.inv(im.camera.K) @ np.r_[ellipses.center[i], 1.0])
        d /= np.linalg.norm(d)
        c = im.cam_from_world.origin_of_b_in_a
        proj = np.eye(3) - np.outer(d, d)
        A += proj
        b += proj @ c
        rays.append((c, d))
    center = np.linalg.solve(A, b)
    radius = np.mean([float((center - c) @ d) * float(ellipses.axes[i].mean()) / images[i].camera.fx
                      for i, (c, d) in enumerate(rays)])
    return Ellipsoid(center, np.full(3, max(radius, 1e-3)), np.eye(3))


def projected_boxes(ellipsoid: Ellipsoid, images: list[PosedImage]) -> np.ndarray:
    """Boxes (n, 4) of the ellipsoid's outline in each image (NaN where not projectable)."""
    out = []
    for im in images:
        proj = project_ellipsoids(ellipsoid, im.camera.K, im.cam_from_world)
        out.append(proj.ellipses.box() if proj.valid else np.full(4, np.nan))
    return np.stack(out)


def _refine(e0: Ellipsoid, boxes: np.ndarray, images: list[PosedImage],
            truncated: np.ndarray | None = None, prior: ShapePrior | None = None) -> Ellipsoid:
    """Fit centre, log-axes and rotation so the projected boxes match the annotated ones.

    ``truncated`` (n, 4) marks box sides at the image border: there the projected side need
    only reach the border (a residual only when it falls short of it). ``prior`` keeps the
    fit near its start.
    """
    P = np.stack([projection_matrix(im.camera.K, im.cam_from_world) for im in images])
    size = np.maximum(boxes[:, 2:] - boxes[:, :2], 1.0)
    scale = np.concatenate([size, size], 1)  # residuals relative to each box's size
    cut = np.zeros(boxes.shape, bool) if truncated is None else truncated
    outward = np.array([-1.0, -1.0, 1.0, 1.0])  # x1, y1 may lie further left/up, x2, y2 on

    def unpack(x: np.ndarray) -> Ellipsoid:
        return Ellipsoid(x[:3], np.exp(x[3:6]), Rotation.from_rotvec(x[6:]).as_matrix() @ e0.R)

    def residuals(x: np.ndarray) -> np.ndarray:
        Q = unpack(x).as_dual_quadric()
        dual = P @ Q @ np.swapaxes(P, -1, -2)
        e = Ellipse.from_dual(dual, strict=False)
        r = (e.box() - boxes) / scale
        r = np.where(cut, np.minimum(r * outward, 0.0), r)  # past the border costs nothing
        r = np.nan_to_num(r, nan=10.0).ravel()
        if prior is not None:  # 1 sigma of the prior costs what a 5 % box misfit does
            r = np.r_[r, F_SCALE * prior.residuals(x, x0, float(e0.axes.max()))]
        return np.asarray(r)

    x0 = np.r_[e0.center, np.log(e0.axes), np.zeros(3)]
    result = least_squares(residuals, x0, method="trf", loss="soft_l1", f_scale=F_SCALE,
                           max_nfev=200)
    return unpack(result.x)


def _closed_form(boxes: np.ndarray, images: list[PosedImage], truncated: np.ndarray,
                 options: BuildOptions) -> Ellipsoid:
    """Rubino's closed form from the inscribed ellipses (whole boxes first).

    The closed form takes inscribed ellipses as outlines: truncated boxes would shrink the
    object, so it uses the whole boxes only, when there are enough of them. When no real
    ellipsoid fits, the refinement (if on) starts from a sphere instead.
    """
    inscribed = Ellipse.inscribed_in_box(boxes)
    whole = ~truncated.any(axis=1)
    use = whole if whole.sum() >= options.min_views else np.ones(len(boxes), bool)
    P = np.stack([projection_matrix(im.camera.K, im.cam_from_world) for im in images])
    try:
        return ellipsoid_from_ellipses(inscribed[np.flatnonzero(use)], P[use])
    except ValueError:
        if not options.refine:
            raise
        return _sphere_from_boxes(inscribed, images)


def _fits(boxes: np.ndarray, images: list[PosedImage], truncated: np.ndarray,
          options: BuildOptions) -> tuple[Ellipsoid, Ellipsoid]:
    """The closed form and its refinement (the closed form again without refinement)."""
    closed = _closed_form(boxes, images, truncated, options)
    if not options.refine:
        return closed, closed
    return closed, _refine(closed, boxes, images, truncated, options.shape_prior)


def _box_ious(ellipsoid: Ellipsoid, boxes: np.ndarray, images: list[PosedImage]) -> np.ndarray:
    """IoU (n,) of the ellipsoid's projected boxes, clipped as annotations are, with boxes."""
    return np.nan_to_num(box_iou(_clipped(projected_boxes(ellipsoid, images), images), boxes))


def _held_out(boxes: np.ndarray, images: list[PosedImage], truncated: np.ndarray,
              options: BuildOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """Leave-one-out box IoU (n,) of the closed form and of the refinement.

    Each view is predicted by the fits to the other views: how well the ellipsoid explains a
    view it was not fitted to, which tracks its 3D accuracy where the fit's own box IoU does
    not (``make bench-mapping``). None with only ``min_views`` views.
    """
    n = len(boxes)
    if n <= options.min_views:
        return None
    closed_iou, refined_iou = np.zeros(n), np.zeros(n)
    for i in range(n):
        rest = np.arange(n) != i
        try:
            closed, refined = _fits(boxes[rest], [im for k, im in enumerate(images) if k != i],
                                    truncated[rest], options)
        except ValueError:
            continue  # the others alone give no ellipsoid: this view is not predicted (0)
        closed_iou[i] = _box_ious(closed, boxes[i:i + 1], [images[i]])[0]
        refined_iou[i] = _box_ious(refined, boxes[i:i + 1], [images[i]])[0]
    return closed_iou, refined_iou


def build_object(oid: int, label: str, anns: list[BoxAnnotation],
                 by_name: dict[str, PosedImage], options: BuildOptions
                 ) -> tuple[Ellipsoid, ObjectReport]:
    """One object's ellipsoid from its boxes (MapBuildError naming why it cannot be)."""
    images = [by_name[a.file_name] for a in anns]
    if len({a.file_name for a in anns}) < options.min_views:
        views = len({a.file_name for a in anns})
        raise MapBuildError(f"object {oid} ({label}): boxed in {views} view(s); at least "
                            f"{options.min_views} are needed")
    boxes, truncated = _clip_to_images(oid, label, anns, images, options.border_tolerance_px)
    angle = _view_angle_deg(Ellipse.inscribed_in_box(boxes), images)
    if angle < options.min_view_angle_deg:
        raise MapBuildError(f"object {oid} ({label}): viewing directions span only {angle:.1f}°"
                            f" (< {options.min_view_angle_deg}°): views too nearly parallel")
    try:
        closed, ellipsoid = _fits(boxes, images, truncated, options)
    except ValueError as exc:
        raise MapBuildError(f"object {oid} ({label}): no real ellipsoid fits the boxes "
                            f"({exc})") from exc
    held = _held_out(boxes, images, truncated, options)
    fit = "refined" if options.refine else "closed form"
    if options.select and held is not None and held[0].mean() > held[1].mean():
        ellipsoid, fit = closed, "closed form"  # it predicts unseen views better
    projected = projected_boxes(ellipsoid, images)
    if np.any(np.isnan(projected)):
        raise MapBuildError(f"object {oid} ({label}): the ellipsoid is not entirely in front of "
                            f"every annotating camera")
    ious = box_iou(_clipped(projected, images), boxes)
    worst = int(np.argmin(ious))
    if ious[worst] < options.min_box_iou:
        bad = tuple(anns[k].file_name for k in np.flatnonzero(ious < options.min_box_iou))
        raise MapBuildError(f"object {oid} ({label}): its box in {anns[worst].file_name} is "
                            f"reproduced with IoU {ious[worst]:.2f} only (< "
                            f"{options.min_box_iou}): the boxes of this object disagree", bad)

    def floats(values: np.ndarray) -> tuple[float, ...]:
        return tuple(float(v) for v in values)

    chosen_held = None if held is None else held[0] if fit == "closed form" else held[1]
    report = ObjectReport(oid, label, tuple(a.file_name for a in anns), floats(ious),
                          floats(_box_ious(closed, boxes, images)), angle,
                          tuple(a.file_name for a, t in zip(anns, truncated, strict=True)
                                if t.any()),
                          None if chosen_held is None else floats(chosen_held),
                          None if held is None else floats(held[0]), fit)
    return ellipsoid, report


def _clip_to_images(oid: int, label: str, anns: list[BoxAnnotation], images: list[PosedImage],
                    tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (n, 4) clipped to their images and which sides (n, 4) are truncated.

    Raises:
        MapBuildError: a box that does not overlap its image at all.
    """
    boxes, truncated = [], []
    for a, im in zip(anns, images, strict=True):
        lo, hi = np.array([-0.5, -0.5]), np.array([im.camera.width, im.camera.height]) - 0.5
        box = np.asarray(a.box, float)
        clipped = np.r_[np.maximum(box[:2], lo), np.minimum(box[2:], hi)]
        if np.any(clipped[2:] - clipped[:2] < 1.0):
            shown = [round(float(v), 1) for v in a.box]
            raise MapBuildError(f"object {oid} ({label}): box {shown} lies outside image "
                                f"{a.file_name} ({im.camera.width}x{im.camera.height})")
        boxes.append(clipped)
        truncated.append(np.r_[clipped[:2] <= lo + tolerance, clipped[2:] >= hi - tolerance])
    return np.array(boxes), np.array(truncated)


def _clipped(boxes: np.ndarray, images: list[PosedImage]) -> np.ndarray:
    """Projected boxes (n, 4) clipped to their images, as annotated boxes are."""
    out = boxes.copy()
    for i, im in enumerate(images):
        out[i, :2] = np.maximum(out[i, :2], -0.5)
        out[i, 2:] = np.minimum(out[i, 2:], [im.camera.width - 0.5, im.camera.height - 0.5])
    return out


def build_scene_map(images: list[PosedImage], annotations: list[BoxAnnotation], name: str,
                    options: BuildOptions | None = None
                    ) -> tuple[SceneMap, list[ObjectReport], list[str]]:
    """Build the map, a report per built object and the problems of the skipped ones.

    Every object is tried; the problems of all that fail are reported together.

    Raises:
        MapBuildError: listing every object that cannot be built (unless
        ``options.skip_bad``, which builds the others; it still raises when none can be).
    """
    options = options or BuildOptions()
    by_name = {im.file_name: im for im in images}
    unknown = sorted({a.file_name for a in annotations} - by_name.keys())
    skipped_views = []
    if unknown:
        where = {name: sorted({a.object_id for a in annotations if a.file_name == name})
                 for name in unknown}
        text = "; ".join(f"{name} (boxes of object{'s' if len(ids) > 1 else ''} "
                         f"{', '.join(map(str, ids))})" for name, ids in list(where.items())[:5])
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        if not options.skip_bad:
            raise MapBuildError(f"annotated images not in the dataset (not registered?): "
                                f"{text}{more}; --skip-bad builds without their boxes")
        annotations = [a for a in annotations if a.file_name in by_name]
        skipped_views.append(f"boxes on images not in the dataset left out: {text}{more}")
    labels = sorted({a.label for a in annotations})
    if not labels:
        raise MapBuildError("no box annotations")
    category = {label: i for i, label in enumerate(labels)}
    groups: dict[int, list[BoxAnnotation]] = {}
    for a in annotations:
        groups.setdefault(a.object_id, []).append(a)
    objects: list[SceneObject] = []
    reports: list[ObjectReport] = []
    problems: list[str] = list(skipped_views)
    for oid in sorted(groups):
        anns = groups[oid]
        obj_labels = {a.label for a in anns}
        try:
            if len(obj_labels) > 1:
                raise MapBuildError(f"object {oid}: boxes carry several labels "
                                    f"{sorted(obj_labels)}")
            label = anns[0].label
            ellipsoid, report = build_object(oid, label, anns, by_name, options)
        except MapBuildError as exc:
            problems.append(str(exc))
            continue
        objects.append(SceneObject(oid, category[label], ellipsoid))
        reports.append(report)
    failed = len(problems) - len(skipped_views)
    if failed and (not options.skip_bad or not objects):
        raise MapBuildError(f"{failed} of {len(groups)} objects cannot be built:\n  "
                            + "\n  ".join(problems))
    used = sorted({category[anns[0].label] for anns in (groups[o.object_id] for o in objects)})
    scene = SceneMap(name, tuple(objects), {i: labels[i] for i in used})
    if options.support:
        support = infer_support(scene, mapping_images(scene, images, annotations),
                                options.support_margin_m)
        scene = replace(scene, floor=support.floor, ceiling=support.ceiling)
    return scene, reports, problems


def mapping_images(scene: SceneMap, images: list[PosedImage],
                   annotations: list[BoxAnnotation]) -> list[PosedImage]:
    """The images whose boxes built the map's objects (the mapping cameras)."""
    built = {o.object_id for o in scene.objects}
    names = {a.file_name for a in annotations if a.object_id in built}
    return [im for im in images if im.file_name in names]


@dataclass(frozen=True)
class Support:
    """Where the mapping cameras stood relative to the objects, along the map's ``up``.

    Attributes:
        side: ``"above"`` (every camera above the lowest object's bottom: objects on a table
            or a floor), ``"below"`` (every camera below the highest object's top: objects
            overhead), or ``"both"`` (no side can be told; nothing is recorded).
        floor: the height cameras must stay above (``side`` above), else None.
        ceiling: the height cameras must stay below (``side`` below), else None.
        camera_heights: (lowest, highest) mapping camera centre along ``up`` (m).
        object_bottom: the lowest point of any object along ``up`` (m).
        object_top: the highest point of any object along ``up`` (m).
    """

    side: str
    floor: float | None
    ceiling: float | None
    camera_heights: tuple[float, float]
    object_bottom: float
    object_top: float

    def as_dict(self) -> dict[str, Any]:
        """The report's ``support`` entry."""
        return {"side": self.side, "floor": self.floor, "ceiling": self.ceiling,
                "camera_heights_m": list(self.camera_heights),
                "object_bottom_m": self.object_bottom, "object_top_m": self.object_top}


def infer_support(scene: SceneMap, cameras: list[PosedImage], margin_m: float = 0.05
                  ) -> Support:
    """The side of its objects that a map was seen from (:class:`Support`).

    An ellipsoid's extent along a unit ``u`` is ``sqrt(uᵀ R diag(a²) Rᵀ u)``; the floor lies
    ``margin_m`` under the lowest object's bottom. A camera under it would see the objects
    through their support — and a planar layout seen from below is exactly its mirror
    image, so the geometry alone could not refuse that pose.
    """
    up = scene.up
    e = scene.ellipsoids
    along = np.einsum("mij,j->mi", np.swapaxes(e.R, -1, -2), up)  # up in each object's axes
    extent = np.sqrt(np.sum((along * e.axes) ** 2, axis=1))
    heights = e.center @ up
    bottom, top = float(np.min(heights - extent)), float(np.max(heights + extent))
    if not cameras:
        return Support("both", None, None, (np.nan, np.nan), bottom, top)
    eyes = np.array([im.cam_from_world.inverse().t @ up for im in cameras])
    low, high = float(eyes.min()), float(eyes.max())
    if low > bottom:
        return Support("above", round(bottom - margin_m, 4), None, (low, high), bottom, top)
    if high < top:
        return Support("below", None, round(top + margin_m, 4), (low, high), bottom, top)
    return Support("both", None, None, (low, high), bottom, top)

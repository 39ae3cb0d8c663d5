"""The paper's experiments on the demo world (§6.2–6.4): the tabletop the demo models know.

Data: the demo scene (``scene_maps/demo.json`` and its models, trained by ``reloc train
demo`` on ``reloc synth tabletop --views 400 --seed 7``). Its held-out views — every 5th of
the recipe's 400 cameras, which training never saw — are rendered again here, with their
instance masks. Boxes are the objects' mask boxes (the paper used the boxes of the
reprojected objects too, §6.2), whole objects only
(:func:`training.paper.measures.whole_mask_boxes`). Every method of an experiment runs on the
same frames, the same boxes and the same solver; a frame the service does not localize
counts as a failure (its error is infinite for the medians and rates).

Here: ``position_prior_2deg`` (§6.2), ``full_6dof`` (§6.3), ``box_noise`` (§6.4.1),
``ellipsoid_choice`` (§6.4.2: a predictor trained per ellipsoid, on the demo's training
views rendered again), ``mask_fit`` (§6.4.3) and ``new_configuration`` (§6.4.4).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3
from service.inference.predictor import EllipsePredictor
from service.inference.preprocess import read_image
from service.pipeline.localizer import Detection, EllipseMode, Localizer
from service.pipeline.models import SceneModels, load_scene_models
from service.pose.types import PoseOptions, Solver
from service.scene.dataset import PosedImage, load_dataset
from service.scene.scene_map import SceneMap, load_scene_map
from tooling.mapping.update import update_objects
from training.paper.context import Context
from training.paper.measures import (
    frame_errors,
    paired_differences,
    per_frame,
    summary,
    whole_mask_boxes,
)
from training.paper.report import plot_cdf, plot_noise

#: The bundled demo scene, relative to the working directory (the checkout), as the server's
#: ``scenes_dir`` is.
DEMO_MAP = Path("scene_maps") / "demo.json"
DEMO_VIEWS, DEMO_SEED, HELD_OUT_EVERY = 400, 7, 5

#: The paper's own figures, where it has one for an experiment (its tables, §6).
PAPER = {
    "full_6dof": {"source": "Table 3 (T-LESS, 6 objects, 250 test images)",
                  "why_different": "ours are synthetic renders (exact calibration, no sensor "
                  "noise, mask boxes) of textured objects, several of them whole in most "
                  "frames, and the networks are light ones trained from scratch; T-LESS is "
                  "real and texture-less, the paper's backbone VGG-19, and it poses with P2E "
                  "where the served solver here is P3P on the ellipse centres, refined on "
                  "every ellipse (the P2E rows run the paper's)",
                  "inscribed": {"median_position_cm": 4.09, "std_position_cm": 2.42,
                                "median_orientation_deg": 3.15, "std_orientation_deg": 1.96},
                  "predicted": {"median_position_cm": 2.23, "std_position_cm": 2.05,
                                "median_orientation_deg": 2.65, "std_orientation_deg": 1.40}},
    "position_prior_2deg": {
        "source": "Tables 1-2 and Fig. 6 (LINEMOD, the means over its 12 objects)",
        "why_different": "LINEMOD is real RGB-D with one object per sequence and a cluttered "
        "background; ours are rendered views with several objects, each tested alone. The "
        "paper's rates are averaged over its objects; ours over every (frame, object) test",
        "inscribed": {"reprojection_within_5px": 0.568, "add_within_10pct": 0.224,
                      "add_within_25pct": 0.514},
        "predicted": {"reprojection_within_5px": 0.958, "add_within_10pct": 0.654,
                      "add_within_25pct": 0.916}},
    "ellipsoid_choice": {
        "source": "Table 4 (LINEMOD, one object; reprojection 5 px, position 5 cm, ADD 10 %)",
        "why_different": "the paper's is one LINEMOD object (real images, VGG-19); ours every "
        "object of the demo tabletop, rendered, each predictor trained alike, 40 epochs (the "
        "demo's own predictor trains 60); the paper's third ellipsoid is stretched by hand, "
        "ours by fixed factors and a turn. Each variant's predictor learns from crops around the "
        "objects' mask boxes, the boxes of the main rows (the paper's setup); on each "
        "ellipsoid's own boxes (what a detector trained on that map's annotations gives) its "
        "crops are unlike its training ones, while the box itself holds the ellipse's centre "
        "and extent, which helps the inscribed ellipse there. The demo's own predictor learnt "
        "from the reconstructed ellipses' own boxes, hence the reverse",
        "reconstructed": {"reprojection_within_5px": 0.9677, "position_within_5cm": 0.9447,
                          "add_within_10pct": 0.8479},
        "mesh_fit": {"reprojection_within_5px": 0.9677, "position_within_5cm": 0.9493,
                     "add_within_10pct": 0.8433},
        "stretched_rotated": {"reprojection_within_5px": 0.9631, "position_within_5cm": 0.9217,
                              "add_within_10pct": 0.8249}},
    "mask_fit": {"source": "Table 5 (LINEMOD driller, position within 5 / 10 / 15 cm)",
                 "why_different": "the paper's figure is one LINEMOD object with the "
                 "orientation known (position only); ours is the full pose from every object "
                 "of the frame, with masks rendered exactly — the ranking is the same",
                 "mask_fit": {"within_5cm": 0.7465, "within_10cm": 1.0, "within_15cm": 1.0},
                 "predicted": {"within_5cm": 0.9447, "within_10cm": 1.0, "within_15cm": 1.0}},
}


def prepare(output: Path, quick: bool) -> Context:
    """The scene, its models and the held-out frames (rendered once into ``output``)."""
    scene = load_scene_map(DEMO_MAP)
    held = demo_cameras()[::HELD_OUT_EVERY]
    frames = render_demo(held[:12] if quick else held, output / "held_out")
    return Context(output, quick, scene, load_scene_models(scene, 0), frames)


#: An object's move: a translation (m, world) and a turn (deg) about the vertical through its
#: origin; a bare translation is accepted too.
Move = tuple[np.ndarray, float] | np.ndarray


def _move(move: Move) -> Rigid3:
    """The world-frame motion of a :data:`Move` about the object's origin (its rotation, shift)."""
    from scipy.spatial.transform import Rotation

    shift, yaw = (move, 0.0) if isinstance(move, np.ndarray) else move
    return Rigid3(Rotation.from_euler("z", yaw, degrees=True).as_matrix(),
                  np.asarray(shift, np.float64))


def _demo_world() -> Any:
    """The demo recipe's world (``reloc synth tabletop --views 400 --seed 7``)."""
    from tooling.synth import tabletop

    return tabletop.build_world(tabletop.TabletopOptions(DEMO_VIEWS, seed=DEMO_SEED))


def render_demo(cameras: list[Rigid3], out: Path, moved: dict[int, Move] | None = None
                ) -> list[PosedImage]:
    """The demo world (objects moved by ``moved``: id -> :data:`Move`) seen from cameras."""
    from tooling.synth.world import RenderOptions, generate

    if not (out / "dataset.json").exists():
        world = _demo_world()
        for oid, move in (moved or {}).items():
            o = world.objects[oid]
            pose, motion = o.world_from_object, _move(move)
            world.objects[oid] = replace(o, world_from_object=Rigid3(
                motion.R @ pose.R, pose.t + motion.t))
        generate(world, cameras, RenderOptions(640, 480, 580.0, seed=DEMO_SEED), out,
                 progress=False)
    return load_dataset(out / "dataset.json")


def demo_split(tests: int) -> dict[str, list[str]]:
    """The demo models' frames, ids ``demo/NNNNNN`` (the recipe's view index).

    Trained on the recipe's views but every 5th, tested on the first ``tests`` of those.
    """
    return {"train": [f"demo/{i:06d}" for i in range(DEMO_VIEWS) if i % HELD_OUT_EVERY],
            "test": [f"demo/{i:06d}" for i in range(0, DEMO_VIEWS, HELD_OUT_EVERY)][:tests]}


def demo_cameras() -> list[Rigid3]:
    """The demo recipe's cameras (``reloc synth tabletop --views 400 --seed 7``)."""
    from tooling.synth import tabletop

    return tabletop.views(tabletop.TabletopOptions(DEMO_VIEWS, seed=DEMO_SEED))


def _label(scene: SceneMap, oid: int) -> str:
    obj = next(o for o in scene.objects if int(o.object_id) == oid)
    return scene.label(obj.category_id)


Errors = dict[str, list[tuple[float, float]]]


def _box_methods(ctx: Context, frames: list[PosedImage], noise_px: float = 0.0,
                 seed: int = 0, localizer: Localizer | None = None
                 ) -> dict[str, dict[str, Any]]:
    """Predicted and inscribed ellipses on the same (optionally shifted) mask boxes.

    Also ``centre_only``, the ablation: the predicted ellipse's centre (the head of the box's
    true object) with the inscribed ellipse's axes and angle — what the predicted shape adds
    beyond a better centre. ``per_frame`` holds every frame's errors per method, and
    ``differences`` predicted minus inscribed with bootstrap intervals. ``localizer``: the
    context's (the served pose options) unless given.
    """
    return _summarized(_box_errors(ctx, frames, noise_px, seed, localizer), seed)


def _summarized(out: Errors, seed: int) -> dict[str, dict[str, Any]]:
    """:func:`_box_errors`' lists as summaries, per-frame values and paired differences."""
    return {**{k: summary(v) for k, v in out.items()},
            "per_frame": {k: per_frame(v) for k, v in out.items()},
            "differences": paired_differences(out["predicted"], out["inscribed"], seed),
            "differences_centre_only": paired_differences(out["predicted"],
                                                          out["centre_only"], seed)}


def _box_errors(ctx: Context, frames: list[PosedImage], noise_px: float = 0.0,
                seed: int = 0, localizer: Localizer | None = None) -> Errors:
    """Each frame's (position cm, orientation deg) per method of :func:`_box_methods`."""
    from service.inference.preprocess import to_rgb

    rng = np.random.default_rng(seed)
    predictor = ctx.models.predictor
    assert predictor is not None
    localizer = localizer or ctx.localizer
    out: dict[str, list[tuple[float, float]]] = {"predicted": [], "inscribed": [],
                                                  "centre_only": []}
    for im in frames:
        dets, oids = [], []
        for oid, box in whole_mask_boxes(im):
            shifted = np.asarray(box) + rng.uniform(-noise_px, noise_px, 4)
            if shifted[2] - shifted[0] < 2 or shifted[3] - shifted[1] < 2:
                shifted = np.asarray(box)
            x0, y0, x1, y1 = (float(v) for v in shifted)
            dets.append(Detection(_label(ctx.scene, oid), (x0, y0, x1, y1)))
            oids.append(oid)
        image = read_image(im.path, cv2.IMREAD_UNCHANGED)
        for mode in (EllipseMode.PREDICTED, EllipseMode.INSCRIBED):
            out[mode.value].append(frame_errors(localizer, ctx.scene, im, image, tuple(dets),
                                                mode))
        mixed: tuple[Detection, ...] = ()
        if dets:
            boxes = np.array([d.box for d in dets])
            centres = predictor.predict(to_rgb(image), boxes, oids).center
            boxed = Ellipse.inscribed_in_box(boxes)
            mixed = tuple(Detection(d.label, d.box, Ellipse(centres[i], boxed.axes[i],
                                                             boxed.angle[i]))
                          for i, d in enumerate(dets))
        out["centre_only"].append(frame_errors(localizer, ctx.scene, im, image, mixed,
                                               EllipseMode.PREDICTED))
    return out


def full_6dof(ctx: Context) -> dict[str, Any]:
    """§6.3: the full pose, no prior, predicted vs inscribed ellipses on the mask boxes.

    Twice: with the served solvers (P3P on the centres, then P2E), and under ``p2e`` with
    P2E alone, the paper's solver (every pair of detections up to 64 pairs a frame).
    """
    p2e = Localizer({ctx.scene.name: ctx.scene},
                    PoseOptions(solvers=(Solver.P2E,), max_p2e_samples=64),
                    {ctx.scene.name: ctx.models})
    return {**_box_methods(ctx, ctx.frames), "p2e": _box_methods(ctx, ctx.frames,
                                                                 localizer=p2e),
            "paper": PAPER["full_6dof"]}


NOISE_LEVELS = (0.0, 2.0, 5.0, 10.0, 15.0, 20.0)


def box_noise(ctx: Context) -> dict[str, Any]:
    """§6.4.1: each box corner shifted by U(-h, h) px horizontally and vertically."""
    levels = NOISE_LEVELS[::2] if ctx.quick else NOISE_LEVELS
    rows = [{"noise_px": h, **_box_methods(ctx, ctx.frames, h, seed=int(h))} for h in levels]
    (ctx.output / "paper").mkdir(parents=True, exist_ok=True)
    plot_noise(rows, ctx.output / "paper" / "box_noise.png")
    return {"levels": rows, "plot": "paper/box_noise.png"}


def _mask_ellipse(mask: np.ndarray, oid: int) -> Ellipse | None:
    """The ellipse fitted (OpenCV, least squares) to an object's mask contour."""
    binary = (mask == oid + 1).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    contour = max(contours, key=len)
    if len(contour) < 5:
        return None
    (cx, cy), (w, h), angle = cv2.fitEllipse(contour)
    return Ellipse([cx, cy], [max(w, h) / 2, min(w, h) / 2],
                   np.radians(angle + (90.0 if h > w else 0.0)))


def mask_fit(ctx: Context) -> dict[str, Any]:
    """§6.4.3: ellipses fitted to the ground-truth masks vs predicted vs inscribed."""
    localizer = ctx.localizer
    fitted: list[tuple[float, float]] = []
    for im in ctx.frames:
        mask = cv2.imread(str(im.path.parent.parent / "masks" / (im.path.stem + ".png")),
                          cv2.IMREAD_UNCHANGED)
        dets = []
        for oid, _ in whole_mask_boxes(im):
            e = None if mask is None else _mask_ellipse(mask, oid)
            if e is not None:
                dets.append(Detection(_label(ctx.scene, oid), None, e))
        image = read_image(im.path, cv2.IMREAD_UNCHANGED)
        fitted.append(frame_errors(localizer, ctx.scene, im, image, tuple(dets),
                              EllipseMode.PREDICTED))
    return {**_box_methods(ctx, ctx.frames), "mask_fit": summary(fitted),
            "paper": PAPER["mask_fit"]}


def position_prior_2deg(ctx: Context) -> dict[str, Any]:
    """§6.2, the LINEMOD protocol: one object per frame, orientation known to ±2°.

    Each whole object of each frame is one test: its mask box, the orientation prior off by
    a uniform ±2° on each Euler angle, P1E with the rotation held, predicted vs inscribed
    ellipse (:func:`linemod_tests`), and the position-error curve.
    """
    predictor = ctx.models.predictor
    assert predictor is not None
    out: dict[str, Any] = {"paper": PAPER["position_prior_2deg"],
                           **linemod_tests(ctx, ctx.scene, predictor)}
    plot_cdf(out, ctx.output / "paper" / "position_prior_2deg.png")
    out["plot"] = "paper/position_prior_2deg.png"
    return out


def linemod_tests(ctx: Context, scene: SceneMap, predictor: EllipsePredictor,
                  own_boxes: bool = False) -> dict[str, dict[str, Any]]:
    """The LINEMOD protocol's rates for ``predicted`` (this predictor) and ``inscribed``.

    One test per whole object of each of the context's frames, on ``scene``'s ellipsoids;
    the box is the object's mask box, or with ``own_boxes`` the box of its ellipsoid's
    projection (what a detector trained on that map's annotations is taught to give).
    The paper's method has no significance test, and one ellipse is weak evidence for it
    (``docs/api.md``): the figures are with the test off; ``answered_as_served`` says how
    many the service itself would answer. Metrics: the position error (5 cm), the 2D
    reprojection error (mean distance of the mesh's vertices projected with the estimated
    and the true pose, px; 5/10/15 px) and ADD (mean 3D distance of the vertices moved by the
    estimated and the true pose, as a share of the object's diameter; 10/15/25 %).
    """
    from scipy.spatial.transform import Rotation

    from service.geometry.ellipsoid import project_ellipsoids
    from service.pose.estimate import estimate_pose
    from service.pose.types import PoseOptions, PoseProblem
    from tooling.synth.world import world_vertices

    rng = np.random.default_rng(2)
    meshes = world_vertices(ctx.frames[0].path.parent.parent)
    labels = np.array([o.category_id for o in scene.objects])
    by_id = {int(o.object_id): k for k, o in enumerate(scene.objects)}
    off = PoseOptions(max_log10_nfa=float("inf"), verify=False)
    rows: dict[str, list[dict[str, float]]] = {"predicted": [], "inscribed": []}
    served = {"predicted": 0, "inscribed": 0}
    for im in ctx.frames:
        rgb = cv2.cvtColor(read_image(im.path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        truth = im.cam_from_world
        for oid, box in whole_mask_boxes(im):
            tilt = Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()
            prior = truth.R.T @ tilt
            k = by_id[oid]
            if own_boxes:
                projected = project_ellipsoids(scene.ellipsoids[[k]], im.camera.K, truth)
                x0, y0, x1, y1 = (float(v) for v in projected.ellipses.box()[0])
                box = (x0, y0, x1, y1)
            ellipses = {"predicted": predictor.predict(rgb, np.array([box]), [oid]),
                        "inscribed": Ellipse.inscribed_in_box(np.array([box]))}
            vertices = meshes[oid]
            diameter = float(np.max(np.linalg.norm(vertices - vertices.mean(0), axis=1))) * 2
            for method, e in ellipses.items():
                problem = PoseProblem(e, labels[[k]], scene.ellipsoids, labels, im.camera.K)
                served[method] += estimate_pose(problem, orientation_prior=prior).success
                report = estimate_pose(problem, off, orientation_prior=prior)
                if not report.success:
                    rows[method].append({"position_cm": np.inf, "reprojection_px": np.inf,
                                         "add_share": np.inf})
                    continue
                est = report.cam_from_world
                true_px = im.camera.project(truth.apply(vertices))
                est_px = im.camera.project(est.apply(vertices))
                add = np.linalg.norm(est.apply(vertices) - truth.apply(vertices), axis=1)
                rows[method].append({
                    "position_cm": 100 * float(np.linalg.norm(est.origin_of_b_in_a
                                                              - truth.origin_of_b_in_a)),
                    "reprojection_px": float(np.mean(np.linalg.norm(est_px - true_px, axis=1))),
                    "add_share": float(np.mean(add)) / diameter})
    out: dict[str, dict[str, Any]] = {}
    for method, values in rows.items():
        pos = np.array([v["position_cm"] for v in values])
        rep = np.array([v["reprojection_px"] for v in values])
        add = np.array([v["add_share"] for v in values])
        out[method] = {"tests": len(values), "median_position_cm": float(np.median(pos)),
                       "answered_as_served": served[method] / max(len(values), 1),
                       "position_within_5cm": float(np.mean(pos < 5)),
                       **{f"reprojection_within_{t}px": float(np.mean(rep < t))
                          for t in (5, 10, 15)},
                       **{f"add_within_{t}pct": float(np.mean(add < t / 100))
                          for t in (10, 15, 25)},
                       "position_cdf_cm": [float(np.mean(pos < c)) for c in range(0, 21)]}
    return out


#: The new layout: two objects slid across the board, the bunny turned 90° where it sits
#: (its footprint is twice as long as it is wide, so its outline changes; the book's, nearly
#: square, would hardly change).
MOVED: dict[int, Move] = {0: (np.array([0.06, -0.08, 0.0]), 0.0),
                          4: (np.array([-0.05, 0.07, 0.0]), 0.0),
                          7: (np.zeros(3), 90.0)}


def _true_centres(scene: SceneMap) -> dict[int, np.ndarray]:
    """Where the map's old ellipsoid centre of each moved object went (m, world)."""
    world = _demo_world()
    by_id = {int(o.object_id): o for o in scene.objects}
    out = {}
    for oid, move in MOVED.items():
        origin, motion = world.objects[oid].world_from_object.t, _move(move)
        out[oid] = motion.R @ (by_id[oid].ellipsoid.center - origin) + origin + motion.t
    return out


def _single_object(scene: SceneMap, models: SceneModels, frames: list[PosedImage], oid: int,
                   mode: EllipseMode) -> dict[str, Any]:
    """One moved object alone per frame (its mask box), the orientation exact: P1E's errors."""
    localizer = Localizer({scene.name: scene}, PoseOptions(max_log10_nfa=float("inf"),
                                                           verify=False),
                          {scene.name: models})
    errors = []
    for im in frames:
        boxes = dict(whole_mask_boxes(im))
        if oid not in boxes:
            continue
        x0, y0, x1, y1 = (float(v) for v in boxes[oid])
        det = (Detection(_label(scene, oid), (x0, y0, x1, y1)),)
        errors.append(frame_errors(localizer, scene, im, read_image(im.path), det, mode,
                                   orientation=im.cam_from_world.R.T))
    return summary(errors)


def new_configuration(ctx: Context) -> dict[str, Any]:
    """§6.4.4: objects moved after training; the map updated from the predictor, no retraining.

    The demo world with two objects slid and one turned (:data:`MOVED`). ``reloc map update``
    on posed frames of the new layout (training views of the recipe) finds by itself which
    objects moved (:func:`~tooling.mapping.update.find_moved`) and rebuilds them from the
    predicted ellipses; the baseline's map is rebuilt from the detector's boxes (their
    inscribed ellipses), as a box-based method would. Held-out views of the new layout are
    localized with the old map and with each rebuilt one; the experiment's rows pair the
    predicted ellipses on the predictor-rebuilt map with the inscribed ones on the
    box-rebuilt map. ``single_object``: each moved object alone, orientation exact.
    """
    from tooling.mapping.update import detect_all, find_moved

    cameras = demo_cameras()
    train = [c for i, c in enumerate(cameras) if i % HELD_OUT_EVERY][: 16 if ctx.quick else 24]
    held = cameras[::HELD_OUT_EVERY][: 12 if ctx.quick else 80]
    posed = render_demo(train, ctx.output / "moved_layout_update", MOVED)
    test = render_demo(held, ctx.output / "moved_layout_test", MOVED)
    detected = detect_all(ctx.models, posed)  # one detector pass for all three steps
    found = find_moved(ctx.scene, ctx.models, posed, detections=detected)
    updated, moves = update_objects(ctx.scene, ctx.models, posed, sorted(found),
                                    detections=detected)
    boxed, box_moves = update_objects(ctx.scene, ctx.models, posed, sorted(found),
                                      from_boxes=True, detections=detected)
    truth = _true_centres(ctx.scene)
    old_centres = {int(o.object_id): o.ellipsoid.center for o in ctx.scene.objects}

    def centre_error_cm(scene: SceneMap, oid: int) -> float:
        centre = next(o.ellipsoid.center for o in scene.objects if int(o.object_id) == oid)
        return round(100 * float(np.linalg.norm(centre - truth[oid])), 2)

    out: dict[str, Any] = {
        "truly_moved": sorted(MOVED), "found_moved": {str(k): round(v, 3)
                                                      for k, v in found.items()},
        "moved": [m.as_dict() for m in moves], "moved_from_boxes": [m.as_dict()
                                                                    for m in box_moves],
        "true_moves_m": {str(k): float(np.linalg.norm(truth[k] - old_centres[k]))
                         for k in MOVED},
        "centre_error_cm": {str(k): {"predicted": centre_error_cm(updated, k),
                                     "from_boxes": centre_error_cm(boxed, k),
                                     "old_map": centre_error_cm(ctx.scene, k)}
                            for k in MOVED}}
    errors = {name: _box_errors(Context(ctx.output, ctx.quick, scene, ctx.models, test), test)
              for name, scene in (("old_map", ctx.scene), ("updated_map", updated),
                                  ("box_rebuilt_map", boxed))}
    for name, e in errors.items():
        out[name] = {k: summary(v) for k, v in e.items()}
    paired = {"predicted": errors["updated_map"]["predicted"],
              "inscribed": errors["box_rebuilt_map"]["inscribed"],
              "centre_only": errors["updated_map"]["centre_only"]}
    out.update(_summarized(paired, 0))
    out["single_object"] = {str(k): {
        "predicted": _single_object(updated, ctx.models, test, k, EllipseMode.PREDICTED),
        "inscribed": _single_object(boxed, ctx.models, test, k, EllipseMode.INSCRIBED),
        "predicted_old_map": _single_object(ctx.scene, ctx.models, test, k,
                                            EllipseMode.PREDICTED)} for k in MOVED}
    return out


#: The deliberately wrong ellipsoid of ``ellipsoid_choice``: axes scaled, then turned.
STRETCH, TURN_DEG, TURN_AXIS = np.array([1.3, 1.0, 0.75]), 25.0, np.array([1.0, 1.0, 0.0])


def ellipsoid_variants(scene: SceneMap, render: Path) -> dict[str, SceneMap]:
    """§6.4.2's three ellipsoids per object, as three maps of the same objects.

    ``reconstructed``: the scene's own (from 4 boxes per object); ``mesh_fit``: the convex
    hull's solid second moments of the object's mesh (:func:`~tooling.synth.world.
    hull_ellipsoid`); ``stretched_rotated``: the reconstructed one with its axes scaled by
    :data:`STRETCH` and turned by :data:`TURN_DEG` about :data:`TURN_AXIS` (its own frame).
    """
    from scipy.spatial.transform import Rotation

    from service.geometry.ellipsoid import Ellipsoid
    from tooling.synth.world import hull_ellipsoid, world_vertices

    meshes = world_vertices(render)
    turn = Rotation.from_rotvec(np.radians(TURN_DEG) * TURN_AXIS / np.linalg.norm(TURN_AXIS))

    def with_ellipsoids(make: Callable[[Any], Ellipsoid]) -> SceneMap:
        return replace(scene, objects=tuple(replace(o, ellipsoid=make(o))
                                            for o in scene.objects))

    return {"reconstructed": scene,
            "mesh_fit": with_ellipsoids(lambda o: hull_ellipsoid(meshes[int(o.object_id)])),
            "stretched_rotated": with_ellipsoids(lambda o: Ellipsoid(
                o.ellipsoid.center, o.ellipsoid.axes * STRETCH,
                o.ellipsoid.R @ turn.as_matrix()))}


#: Epochs of each ``ellipsoid_choice`` predictor (the demo's own trains 60): the lite
#: predictor takes ~7 min for them here; at 10 it stayed below the inscribed ellipses'
#: held-out IoU.
CHOICE_EPOCHS = 40


#: Training seeds of each ``ellipsoid_choice`` predictor beyond the first (the spread that
#: training alone gives); the six cost ~45 min of 2 cores here.
CHOICE_SEEDS = (1, 2)


def _variant_work(ctx: Context, name: str, seed: int = 0) -> Path:
    """Where ``ellipsoid_choice``'s predictor of variant ``name`` (and ``seed``) trains."""
    return ctx.output / "ellipsoid_choice" / "mask_boxes" / (
        name if not seed else f"{name}_seed{seed}")


def _training_seconds(ctx: Context, name: str, seed: int = 0) -> int:
    """The logged epoch times of a variant's predictor run (whichever run trained it)."""
    return _logged_seconds(_variant_work(ctx, name, seed) / "predictor")


def _logged_seconds(run: Path) -> int:
    """The sum of a training run's logged epoch times (s)."""
    from training.runs import read_metrics

    return round(sum(float(m.get("seconds", 0.0)) for m in read_metrics(run)))


def _variant_predictor(ctx: Context, name: str, scene: SceneMap, seed: int = 0
                       ) -> EllipsePredictor:
    """A predictor trained as the demo's (same views, split, crop size; CHOICE_EPOCHS).

    Its crops are taken around the objects' mask boxes (the boxes it is tested on:
    :func:`with_mask_boxes`), its targets are the ellipses of ``scene``'s ellipsoids.
    ``seed`` > 0: another training (initial weights, batches, augmentation) on the same
    frames, in ``mask_boxes/NAME_seedN/``.
    """
    return _demo_views_predictor(ctx, scene, _variant_work(ctx, name, seed), seed,
                                 mask_boxes=True)


def _demo_views_predictor(ctx: Context, scene: SceneMap, work: Path, seed: int,
                          mask_boxes: bool) -> EllipsePredictor:
    """A predictor trained in ``work`` on the demo recipe's views, its held-out split.

    The views are rendered again (once, ``output/demo_views``) and annotated with ``scene``'s
    ellipses. ``mask_boxes``: crops around the objects' mask boxes, :data:`CHOICE_EPOCHS`
    epochs (``ellipsoid_choice``); otherwise exactly the recipe's training (``reloc train
    demo``: crops around the ellipses' boxes, its epochs). A finished run is reused.
    """
    from service.scene.dataset import save_dataset
    from service.scene.scene_map import save_scene_map
    from tooling.mapping.annotate import annotate_dataset
    from training.demo import DemoOptions
    from training.train_predictor import train_predictor

    recipe = DemoOptions.quick() if ctx.quick else DemoOptions()
    model = work / "predictor" / "ellipse_net" / "model.onnx"
    if not model.exists():
        images = render_demo(demo_cameras()[: recipe.views], ctx.output / "demo_views")
        map_path, annotated = work / "map.json", work / "annotated.json"
        work.mkdir(parents=True, exist_ok=True)
        save_scene_map(scene, map_path)
        frames = annotate_dataset(scene, images)
        save_dataset(with_mask_boxes(frames, images) if mask_boxes else frames, annotated)
        config = replace(recipe.predictor_config(annotated, map_path),
                         val_every=HELD_OUT_EVERY, seed=seed)
        if mask_boxes:
            config = replace(config, crop_boxes="annotation",
                             epochs=recipe.predictor_epochs if ctx.quick else CHOICE_EPOCHS)
        train_predictor(config, work / "predictor", show_progress=False)
    return EllipsePredictor(model)


def with_mask_boxes(annotated: list[PosedImage], rendered: list[PosedImage]
                    ) -> list[PosedImage]:
    """Each annotated frame with its boxes replaced by the rendered objects' mask boxes.

    Only the objects a frame shows whole (:func:`whole_mask_boxes`, the tests' own rule)
    keep an annotation: the ellipse of the map, the box of the object's pixels.
    """
    by_path = {im.path: dict(whole_mask_boxes(im)) for im in rendered}
    out = []
    for im in annotated:
        boxes = by_path.get(im.path, {})
        kept = tuple(replace(a, bbox=boxes[int(a.object_id)]) for a in im.annotations
                     if a.object_id is not None and int(a.object_id) in boxes)
        out.append(replace(im, annotations=kept))
    return out


def ellipsoid_choice(ctx: Context) -> dict[str, Any]:
    """§6.4.2: the same protocol (LINEMOD's) with three ellipsoids per object.

    One predictor per ellipsoid, each trained alike (``reloc train demo``'s views, held-out
    split and crop size, :data:`CHOICE_EPOCHS` epochs) on crops around the objects' mask
    boxes with the ellipses of its own ellipsoid as targets (the paper's setup: the crops are
    defined as the test boxes are); each is tested with the ellipsoids it learnt, on the
    same frames, boxes and orientation draws: the objects' mask boxes, and
    (``*_own_boxes``) the boxes of each ellipsoid's own projection, which for an ellipsoid
    larger than its object are larger than the object's box. ``demo_predictor`` is the
    demo's own (60 epochs, reconstructed ellipsoids, crops around the ellipses' boxes), for
    scale.
    """
    predictor = ctx.models.predictor
    assert predictor is not None
    variants = ellipsoid_variants(ctx.scene, ctx.frames[0].path.parent.parent)
    out: dict[str, Any] = {"paper": PAPER["ellipsoid_choice"], "variants": {}}
    runs = [(name, scene, _variant_predictor(ctx, name, scene))
            for name, scene in variants.items()]
    for name, scene, trained in [*runs, ("demo_predictor", ctx.scene, predictor)]:
        tests = linemod_tests(ctx, scene, trained)
        own = linemod_tests(ctx, scene, trained, own_boxes=True)
        tests.update({f"{m}_own_boxes": own[m] for m in ("predicted", "inscribed")})
        for method in tests.values():
            method.pop("position_cdf_cm")
        out["variants"][name] = {
            **tests, "mean_volume_ratio": float(np.mean(
                np.prod(scene.ellipsoids.axes, axis=1)
                / np.prod(ctx.scene.ellipsoids.axes, axis=1)))}
    out["training_seconds"] = {name: _training_seconds(ctx, name) for name in variants}
    out["predicted"] = out["variants"]["reconstructed"]["predicted"]
    out["inscribed"] = out["variants"]["reconstructed"]["inscribed"]
    return out




#: Training seeds of the demo's predictor beyond its own (``demo_seeds``: the spread that
#: training alone gives to the experiments that test it); each took 12 min of 2 cores here.
DEMO_SEEDS = (1, 2)


def demo_seeds(ctx: Context) -> dict[str, Any]:
    """The demo's predictor retrained with :data:`DEMO_SEEDS`, exactly as ``reloc train demo``.

    Same views, held-out split, map and settings, another seed (initial weights, batches,
    augmentation), in ``output/demo_seeds/seedN``. Per seed: ``full_6dof``'s predicted and
    centre-only rows (served solver; the inscribed rows do not depend on training: they are
    ``full_6dof``'s) with their paired differences from inscribed, and
    ``position_prior_2deg``'s predicted rates.
    """
    seeds, seconds = [], {}
    for seed in DEMO_SEEDS:
        work = ctx.output / "demo_seeds" / f"seed{seed}"
        predictor = _demo_views_predictor(ctx, ctx.scene, work, seed, mask_boxes=False)
        trained = replace(ctx, models=replace(ctx.models, predictor=predictor))
        six = _box_methods(trained, trained.frames)
        prior = linemod_tests(trained, trained.scene, predictor)["predicted"]
        prior.pop("position_cdf_cm")
        seeds.append({"seed": seed, "full_6dof": {
            "predicted": six["predicted"], "centre_only": six["centre_only"],
            "differences": six["differences"]}, "position_prior_2deg": prior})
        seconds[f"seed{seed}"] = _logged_seconds(work / "predictor")
    return {"seeds": seeds, "training_seconds": seconds}


def ellipsoid_choice_seeds(ctx: Context) -> dict[str, Any]:
    """``ellipsoid_choice`` with each variant's predictor retrained with :data:`CHOICE_SEEDS`.

    Each seed's predicted rows on the objects' mask boxes, per variant (the inscribed rows do
    not depend on training: they are ``ellipsoid_choice``'s).
    """
    variants = ellipsoid_variants(ctx.scene, ctx.frames[0].path.parent.parent)
    seeds, seconds = [], {}
    for seed in CHOICE_SEEDS:
        rows = {}
        for name, scene in variants.items():
            trained = _variant_predictor(ctx, name, scene, seed)
            row = linemod_tests(ctx, scene, trained)["predicted"]
            row.pop("position_cdf_cm")
            rows[name] = row
            seconds[f"{name}_seed{seed}"] = _training_seconds(ctx, name, seed)
        seeds.append({"seed": seed, "variants": rows})
    return {"seeds": seeds, "training_seconds": seconds}

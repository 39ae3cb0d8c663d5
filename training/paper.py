"""``reloc eval paper``: the paper's experiments (§6) on the project's own worlds, resumable.

Each experiment is a function of a :class:`Context` returning a JSON-able result; the runner
stores each in ``DIR/experiments/NAME.json`` as it finishes (a second run skips those) and
writes ``DIR/paper.json`` (``{"experiments": {NAME: {...}}}``), ``DIR/paper.md`` and PNG
plots (``DIR/paper/*.png``, linked from ``paper.md`` as ``paper/...``, so that the three
can be copied into ``bench/results/`` as they are). ``--quick`` uses a few frames: it
checks the code, not the method. The renders and per-experiment files stay in ``DIR``.

Data: the demo scene (``scene_maps/demo.json`` and its models, trained by ``reloc train
demo`` on ``reloc synth tabletop --views 400 --seed 7``). Its held-out views — every 5th of
the recipe's 400 cameras, which training never saw — are rendered again here, with their
instance masks. Boxes are the objects' mask boxes (the paper used the boxes of the
reprojected objects too, §6.2), whole objects only (not cut by the border, ≥ 400 px of
mask). Every method of an experiment runs on the same frames, the same boxes and the same
solver; a frame the service does not localize counts as a failure (its error is infinite
for the medians and rates).

Here: ``position_prior_2deg`` (§6.2), ``full_6dof`` (§6.3), ``box_noise`` (§6.4.1),
``ellipsoid_choice`` (§6.4.2: a predictor trained per ellipsoid, on the demo's training
views rendered again), ``mask_fit`` (§6.4.3) and ``new_configuration`` (§6.4.4); the room
world's ``near_far_easy`` / ``near_far_hard`` (§6.5) are in :mod:`training.paper_room`.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.inference.predictor import EllipsePredictor
from tooling.mapping.update import update_objects
from service.pipeline.localizer import Detection, EllipseMode, LocalizeQuery, Localizer
from service.pipeline.models import SceneModels, load_scene_models
from service.scene.dataset import PosedImage, load_dataset
from service.scene.scene_map import SceneMap, load_scene_map
from training.paper_room import near_far

ROOT = Path(__file__).resolve().parents[1]
DEMO_VIEWS, DEMO_SEED, HELD_OUT_EVERY = 400, 7, 5
MIN_MASK_PIXELS = 400

#: The paper's own figures, where it has one for an experiment (its tables, §6).
PAPER = {
    "full_6dof": {"source": "Table 5 (T-LESS, 6 objects, 250 test images)",
                  "why_different": "ours are synthetic renders (exact calibration, no sensor "
                  "noise, mask boxes) of textured objects, 7 whole objects per frame (median), "
                  "with a small 5-conv backbone; T-LESS is real, texture-less, 6 objects, "
                  "VGG-19: both methods are about twice as accurate here, and the ratio of "
                  "predicted to inscribed is close to the paper's",
                  "inscribed": {"median_position_cm": 4.09, "std_position_cm": 2.42,
                                "median_orientation_deg": 3.15, "std_orientation_deg": 1.96},
                  "predicted": {"median_position_cm": 2.23, "std_position_cm": 2.05,
                                "median_orientation_deg": 2.65, "std_orientation_deg": 1.40}},
    "position_prior_2deg": {
        "source": "Tables 1-2 (LINEMOD, the means over its 12 objects)",
        "why_different": "LINEMOD is real RGB-D with one object per sequence and a cluttered "
        "background; ours are rendered views with several objects, each tested alone. The "
        "paper's rates are averaged over its objects; ours over every (frame, object) test",
        "inscribed": {"reprojection_within_5px": 0.568, "add_within_10pct": 0.224,
                      "add_within_25pct": 0.514},
        "predicted": {"reprojection_within_5px": 0.958, "add_within_10pct": 0.654,
                      "add_within_25pct": 0.916}},
    "ellipsoid_choice": {
        "source": "Table 6 (LINEMOD, one object; reprojection 5 px, position 5 cm, ADD 10 %)",
        "why_different": "the paper's is one LINEMOD object (real images, VGG-19); ours every "
        "object of the demo tabletop, rendered, each predictor trained 10 epochs; the paper's "
        "third ellipsoid is stretched by hand, ours by 1.3 / 1.0 / 0.75 and turned 25°. On "
        "the objects' mask boxes the stretched one fails (47 % within 5 px): its predictor "
        "learnt from crops around its own, larger projection, which the object's box does "
        "not reproduce. On each ellipsoid's own boxes (what a detector trained on its map's "
        "annotations gives) the three are alike, as in the paper; there the inscribed "
        "ellipse is close too, as such a box has the ellipse's exact centre and extent",
        "reconstructed": {"reprojection_within_5px": 0.9677, "position_within_5cm": 0.9447,
                          "add_within_10pct": 0.8479},
        "mesh_fit": {"reprojection_within_5px": 0.9677, "position_within_5cm": 0.9493,
                     "add_within_10pct": 0.8433},
        "stretched_rotated": {"reprojection_within_5px": 0.9631, "position_within_5cm": 0.9217,
                              "add_within_10pct": 0.8249}},
    "mask_fit": {"source": "Table 7 (LINEMOD driller, position within 5 / 10 / 15 cm)",
                 "why_different": "the paper's figure is one LINEMOD object with the "
                 "orientation known (position only); ours is the full pose from every object "
                 "of the frame, with masks rendered exactly — the ranking is the same",
                 "mask_fit": {"within_5cm": 0.7465, "within_10cm": 1.0, "within_15cm": 1.0},
                 "predicted": {"within_5cm": 0.9447, "within_10cm": 1.0, "within_15cm": 1.0}},
}


@dataclass
class Context:
    """What every experiment uses: the scene, its models, the frames, the output folder."""

    output: Path
    quick: bool
    scene: SceneMap
    models: SceneModels
    frames: list[PosedImage]

    @property
    def localizer(self) -> Localizer:
        """A localizer of the context's scene and models."""
        return Localizer({self.scene.name: self.scene}, models={self.scene.name: self.models})


def render_demo(cameras: list[Rigid3], out: Path, moved: dict[int, np.ndarray] | None = None
                ) -> list[PosedImage]:
    """The demo world (objects moved by ``moved``: id -> translation) seen from cameras."""
    from tooling.synth import tabletop
    from tooling.synth.world import RenderOptions, generate

    if not (out / "dataset.json").exists():
        world = tabletop.build_world(tabletop.TabletopOptions(DEMO_VIEWS, seed=DEMO_SEED))
        for oid, shift in (moved or {}).items():
            o = world.objects[oid]
            pose = o.world_from_object
            world.objects[oid] = replace(o, world_from_object=Rigid3(pose.R, pose.t + shift))
        generate(world, cameras, RenderOptions(640, 480, 580.0, seed=DEMO_SEED), out,
                 progress=False)
    return load_dataset(out / "dataset.json")


def demo_cameras() -> list[Rigid3]:
    """The demo recipe's cameras (``reloc synth tabletop --views 400 --seed 7``)."""
    from tooling.synth import tabletop

    return tabletop.views(tabletop.TabletopOptions(DEMO_VIEWS, seed=DEMO_SEED))


def prepare(output: Path, quick: bool) -> Context:
    """The scene, its models and the held-out frames (rendered once into ``output``)."""
    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    held = demo_cameras()[::HELD_OUT_EVERY]
    frames = render_demo(held[:12] if quick else held, output / "held_out")
    return Context(output, quick, scene, load_scene_models(scene, 0), frames)


def _whole_boxes(im: PosedImage) -> list[tuple[int, tuple[float, float, float, float]]]:
    """(object id, mask box) of the objects seen whole and large enough in a frame."""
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

    return {"frames": len(errors), "localized": float(ok.mean()) if len(ok) else 0.0,
            "median_position_cm": float(np.median(pos)) if len(pos) else None,
            "std_position_cm": std(pos),
            "median_orientation_deg": float(np.median(rot)) if len(rot) else None,
            "std_orientation_deg": std(rot),
            **{f"within_{c}cm": rate(pos < c) for c in (5, 10, 15, 20)},
            "within_10cm_5deg": rate((pos < 10) & (rot < 5))}


def _label(scene: SceneMap, oid: int) -> str:
    obj = next(o for o in scene.objects if int(o.object_id) == oid)
    return scene.label(obj.category_id)


def _box_methods(ctx: Context, frames: list[PosedImage], noise_px: float = 0.0,
                 seed: int = 0) -> dict[str, dict[str, Any]]:
    """Predicted and inscribed ellipses on the same (optionally shifted) mask boxes."""
    rng = np.random.default_rng(seed)
    localizer, out = ctx.localizer, {"predicted": [], "inscribed": []}
    for im in frames:
        dets = []
        for oid, box in _whole_boxes(im):
            shifted = np.asarray(box) + rng.uniform(-noise_px, noise_px, 4)
            if shifted[2] - shifted[0] < 2 or shifted[3] - shifted[1] < 2:
                shifted = np.asarray(box)
            dets.append(Detection(_label(ctx.scene, oid), tuple(float(v) for v in shifted)))
        image = cv2.imread(str(im.path), cv2.IMREAD_UNCHANGED)
        for mode in (EllipseMode.PREDICTED, EllipseMode.INSCRIBED):
            out[mode.value].append(frame_errors(localizer, ctx.scene, im, image, tuple(dets), mode))
    return {k: summary(v) for k, v in out.items()}


def full_6dof(ctx: Context) -> dict[str, Any]:
    """§6.3: the full pose, no prior, predicted vs inscribed ellipses on the mask boxes."""
    return {**_box_methods(ctx, ctx.frames), "paper": PAPER["full_6dof"]}


NOISE_LEVELS = (0.0, 2.0, 5.0, 10.0, 15.0, 20.0)


def box_noise(ctx: Context) -> dict[str, Any]:
    """§6.4.1: each box corner shifted by U(-h, h) px horizontally and vertically."""
    levels = NOISE_LEVELS[::2] if ctx.quick else NOISE_LEVELS
    rows = [{"noise_px": h, **_box_methods(ctx, ctx.frames, h, seed=int(h))} for h in levels]
    (ctx.output / "paper").mkdir(parents=True, exist_ok=True)
    _plot_noise(rows, ctx.output / "paper" / "box_noise.png")
    return {"levels": rows, "plot": "paper/box_noise.png"}


def _plot_noise(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    x = [r["noise_px"] for r in rows]
    for method, style in (("predicted", "o-"), ("inscribed", "s--")):
        axes[0].plot(x, [r[method]["median_orientation_deg"] for r in rows], style,
                     label=method)
        axes[1].plot(x, [r[method]["median_position_cm"] for r in rows], style, label=method)
    axes[0].set(xlabel="box noise half-range (px)", ylabel="median orientation error (deg)")
    axes[1].set(xlabel="box noise half-range (px)", ylabel="median position error (cm)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
        for oid, _ in _whole_boxes(im):
            e = None if mask is None else _mask_ellipse(mask, oid)
            if e is not None:
                dets.append(Detection(_label(ctx.scene, oid), None, e))
        image = cv2.imread(str(im.path), cv2.IMREAD_UNCHANGED)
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
    _plot_cdf(out, ctx.output / "paper" / "position_prior_2deg.png")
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
        rgb = cv2.cvtColor(cv2.imread(str(im.path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        truth = im.cam_from_world
        for oid, box in _whole_boxes(im):
            tilt = Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()
            prior = truth.R.T @ tilt
            k = by_id[oid]
            if own_boxes:
                projected = project_ellipsoids(scene.ellipsoids[[k]], im.camera.K, truth)
                box = tuple(float(v) for v in projected.ellipses.box()[0])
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


def _plot_cdf(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method, style in (("predicted", "o-"), ("inscribed", "s--")):
        ax.plot(range(0, 21), result[method]["position_cdf_cm"], style, label=method)
    ax.set(xlabel="position error threshold (cm)", ylabel="share of tests within",
           ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


MOVED = {0: np.array([0.06, -0.08, 0.0]), 4: np.array([-0.05, 0.07, 0.0])}


def new_configuration(ctx: Context) -> dict[str, Any]:
    """§6.4.4: objects moved after training; the map updated from the predictor, no retraining.

    The demo world with two objects moved; ``reloc map update`` on a few posed frames of the
    new layout (training views of the recipe), then held-out views of the new layout
    localized with the old map and with the updated one, predicted vs inscribed.
    """
    cameras = demo_cameras()
    train = [c for i, c in enumerate(cameras) if i % HELD_OUT_EVERY][: 16 if ctx.quick else 24]
    held = cameras[::HELD_OUT_EVERY][: 12 if ctx.quick else 80]
    posed = render_demo(train, ctx.output / "moved_update", MOVED)
    test = render_demo(held, ctx.output / "moved_test", MOVED)
    updated, moves = update_objects(ctx.scene, ctx.models, posed, sorted(MOVED))
    out: dict[str, Any] = {"moved": [m.as_dict() for m in moves],
                           "true_moves_m": {str(k): float(np.linalg.norm(v))
                                            for k, v in MOVED.items()}}
    for name, scene in (("old_map", ctx.scene), ("updated_map", updated)):
        sub = Context(ctx.output, ctx.quick, scene, ctx.models, test)
        out[name] = _box_methods(sub, test)
    out["predicted"], out["inscribed"] = out["updated_map"]["predicted"], \
        out["updated_map"]["inscribed"]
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


#: Epochs of each ``ellipsoid_choice`` predictor (the demo's 40 would take ~30 min each on
#: this machine; the three are trained alike, so they stay comparable with each other).
CHOICE_EPOCHS = 10


def _variant_predictor(ctx: Context, name: str, scene: SceneMap) -> EllipsePredictor:
    """A predictor trained as the demo's (same views, split, crop size; CHOICE_EPOCHS)."""
    from tooling.mapping.annotate import annotate_dataset
    from service.scene.dataset import save_dataset
    from service.scene.scene_map import save_scene_map
    from training.demo import DemoOptions
    from training.train_predictor import train_predictor

    recipe = DemoOptions.quick() if ctx.quick else DemoOptions()
    work = ctx.output / "ellipsoid_choice" / name
    model = work / "predictor" / "ellipse_net" / "model.onnx"
    if not model.exists():
        cameras = demo_cameras()[: recipe.views]
        images = render_demo(cameras, ctx.output / "demo_views")
        map_path, annotated = work / "map.json", work / "annotated.json"
        save_scene_map(scene, map_path)
        save_dataset(annotate_dataset(scene, images), annotated)
        epochs = recipe.predictor_epochs if ctx.quick else CHOICE_EPOCHS
        config = replace(recipe.predictor_config(annotated, map_path), epochs=epochs,
                         val_every=HELD_OUT_EVERY)
        train_predictor(config, work / "predictor", show_progress=False)
    return EllipsePredictor(model)


def ellipsoid_choice(ctx: Context) -> dict[str, Any]:
    """§6.4.2: the same protocol (LINEMOD's) with three ellipsoids per object.

    One predictor per ellipsoid, each trained alike (``reloc train demo``'s views, held-out
    split and crop size, :data:`CHOICE_EPOCHS` epochs) on the ellipses of its own
    ellipsoid; each is tested with the ellipsoids it learnt, on the same frames, boxes and
    orientation draws: the objects' mask boxes, and (``*_own_boxes``) the boxes of each
    ellipsoid's own projection — the predictors learn from crops around those, which for an
    ellipsoid larger than its object are larger than the object's box. ``demo_predictor``
    is the demo's own (40 epochs, reconstructed ellipsoids), for scale.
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
    from training.runs import read_metrics

    out["training_seconds"] = {name: round(sum(
        m.get("seconds", 0.0) for m in read_metrics(ctx.output / "ellipsoid_choice" / name
                                                    / "predictor"))) for name in variants}
    out["predicted"] = out["variants"]["reconstructed"]["predicted"]
    out["inscribed"] = out["variants"]["reconstructed"]["inscribed"]
    return out


EXPERIMENTS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "position_prior_2deg": position_prior_2deg, "full_6dof": full_6dof,
    "box_noise": box_noise, "mask_fit": mask_fit,
    "new_configuration": new_configuration,
    **{name: (lambda ctx, name=name: near_far(ctx.output, ctx.quick, name))
       for name in ("near_far_easy", "near_far_hard")},
    "ellipsoid_choice": ellipsoid_choice,
}


def _cell(m: dict[str, Any]) -> str:
    pos, rot = m.get("median_position_cm"), m.get("median_orientation_deg")
    return (f"{pos:.2f} cm / {rot:.2f}° ({100 * m['within_10cm_5deg']:.0f} %)"
            if pos is not None and np.isfinite(pos) else "—")


def _paper_lines(paper: dict[str, Any]) -> list[str]:
    """The paper's own figures of an experiment and why ours differ."""
    return ["", f"The paper ({paper['source']}): " + json.dumps(
        {k: v for k, v in paper.items() if k not in ("source", "why_different")}),
        "", f"Why ours differ: {paper.get('why_different', '—')}."]


def _rate_table(rows: dict[str, dict[str, Any]], keys: list[str],
                paper: dict[str, Any] | None = None) -> list[str]:
    """Rows of rates (``median_position_cm`` in cm, the rest in %), the paper's beside."""
    def fmt(k: str, v: float | None) -> str:
        if v is None:
            return "—"
        return f"{v:.2f}" if k == "median_position_cm" else f"{100 * v:.1f} %"

    lines = ["| row | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for row, m in rows.items():
        lines.append(f"| {row} | " + " | ".join(fmt(k, m.get(k)) for k in keys) + " |")
        if paper and row in paper:
            lines.append(f"| {row}, paper | " + " | ".join(fmt(k, paper[row].get(k))
                                                           for k in keys) + " |")
    return lines


LINEMOD_KEYS = ["median_position_cm", "position_within_5cm", "reprojection_within_5px",
                "reprojection_within_10px", "reprojection_within_15px", "add_within_10pct",
                "add_within_15pct", "add_within_25pct", "answered_as_served"]
NEAR_FAR_KEYS = ["localized", "median_position_cm", "within_5cm", "within_10cm",
                 "within_15cm", "within_20cm", "within_10cm_5deg"]


def _section(name: str, r: dict[str, Any]) -> list[str]:
    """One experiment's markdown section (after its heading)."""
    lines: list[str] = []
    if name == "position_prior_2deg":
        lines += _rate_table({m: r[m] for m in ("predicted", "inscribed")}, LINEMOD_KEYS)
        lines += ["", f"![position error curve]({r['plot']})"]
    elif name == "ellipsoid_choice":
        rows = {f"{v}, {m.replace('_', ' ')}": r["variants"][v][m] for v in r["variants"]
                for m in ("predicted", "inscribed", "predicted_own_boxes",
                          "inscribed_own_boxes") if m in r["variants"][v]}
        lines += _rate_table(rows, LINEMOD_KEYS[:3] + ["add_within_10pct"], {
            f"{v}, predicted": figures for v, figures in r["paper"].items()
            if isinstance(figures, dict)})
        lines += ["", "Volume of each ellipsoid over the reconstructed one (mean): " + ", ".join(
            f"{v} {r['variants'][v]['mean_volume_ratio']:.2f}" for v in r["variants"]) + "."]
    elif name.startswith("near_far"):
        rows = {k.replace("_", " ", 1).replace("_", " "): v for k, v in r.items()
                if k.startswith(("predicted", "inscribed"))}
        for capture, part in r.get("by_capture", {}).items():
            rows.update({f"{m.replace('_', ' ')}, {capture} frames": part[m] for m in part
                         if "_" not in m})
        lines += _rate_table(rows, NEAR_FAR_KEYS, {
            k: v for k, v in r["paper"].items() if isinstance(v, dict)})
        det, ell = r.get("detector") or {}, r["ellipses"]["detector"]
        lines += ["", f"Test frames {r['test_frames']}, trained on `{r['trained_on']}`; "
                  f"{r['objects']} objects, {r['labels']} labels. Detector recall "
                  f"{det.get('recall', 0):.3f}, precision {det.get('precision', 0):.3f}; "
                  f"ellipse IoU on its boxes: predicted {ell.get('predicted_iou') or 0:.3f}, "
                  f"inscribed {ell.get('inscribed_iou') or 0:.3f}."]
    elif name == "box_noise":
        lines += ["| noise half-range px | predicted | inscribed |", "|---:|---|---|"]
        lines += [f"| {row['noise_px']:g} | {_cell(row['predicted'])} | "
                  f"{_cell(row['inscribed'])} |" for row in r["levels"]]
        lines += ["", f"![box noise]({r['plot']})"]
    else:
        methods = [m for m in ("predicted", "inscribed", "mask_fit") if m in r]
        lines += ["| " + " | ".join(methods) + " |", "|" + "---|" * len(methods),
                  "| " + " | ".join(_cell(r[m]) for m in methods) + " |"]
        if name == "new_configuration":
            lines += ["", "With the old map: predicted " + _cell(r["old_map"]["predicted"])
                      + ", inscribed " + _cell(r["old_map"]["inscribed"]) + ". Moved: "
                      + ", ".join(f"object {m['object_id']} by {100 * m['moved_m']:.1f} cm"
                                  for m in r["moved"]) + "."]
    if "paper" in r:
        lines += _paper_lines(r["paper"])
    return lines


def markdown(results: dict[str, dict[str, Any]], quick: bool) -> str:
    """paper.md: one section per experiment, the paper's figures and why ours differ."""
    lines = ["# The paper's experiments on the project's worlds" + (" (quick)" if quick else ""),
             "", "Cells of the pose tables: median position error / median orientation error "
             "(share within 10 cm and 5°); rate tables: medians in cm, rates in %; every "
             "method of a table on the same frames and boxes.", ""]
    for name, r in results.items():
        lines += [f"## {name}", "", *_section(name, r), ""]
    return "\n".join(lines)


def _machine() -> dict[str, Any]:
    """Where it ran: CPU model and count, Python, the date."""
    import os
    import platform

    model = "unknown"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"cpu": model, "cpus": os.cpu_count(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def run_paper(output: Path, quick: bool = False) -> dict[str, Any]:
    """Every implemented experiment (resumed from ``output/experiments``), then the files."""
    start = time.perf_counter()
    output.mkdir(parents=True, exist_ok=True)
    ctx = prepare(output, quick)
    results: dict[str, dict[str, Any]] = {}
    for name, experiment in EXPERIMENTS.items():
        path = output / "experiments" / f"{name}.json"
        if path.exists():
            results[name] = json.loads(path.read_text())
            continue
        t0 = time.perf_counter()
        result = experiment(ctx)
        result["seconds"] = round(time.perf_counter() - t0, 1)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
        results[name] = result
    doc = {"experiments": results, "quick": quick,
           "command": "reloc eval paper --output DIR" + (" --quick" if quick else ""),
           "machine": _machine(),
           "frames": len(ctx.frames), "scene": "scene_maps/demo.json",
           "seconds_this_run": round(time.perf_counter() - start, 1),
           "experiment_seconds": round(sum(r.get("seconds", 0.0) for r in results.values()), 1),
           # The training loops' logged epoch times (each run resumes; its held-out
           # evaluation per epoch comes on top), whichever run of the command trained them.
           "training_seconds": sum(sum(r.get("training_seconds", {}).values())
                                   for r in results.values()),
           "median_objects_per_frame": statistics.median([len(_whole_boxes(im))
                                                          for im in ctx.frames])}
    (output / "paper.json").write_text(json.dumps(doc, indent=2) + "\n")
    (output / "paper.md").write_text(markdown(results, quick))
    return doc

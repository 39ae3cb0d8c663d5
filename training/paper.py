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

Implemented so far: ``position_prior_2deg`` (§6.2), ``full_6dof`` (§6.3), ``box_noise``
(§6.4.1), ``mask_fit`` (§6.4.3) and ``new_configuration`` (§6.4.4). Not yet:
``ellipsoid_choice`` (§6.4.2, which needs a predictor trained per ellipsoid) and
``near_far_easy`` / ``near_far_hard`` (§6.5, which need a detector and predictor trained on
the room world).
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
from service.mapping.update import update_objects
from service.pipeline.localizer import Detection, EllipseMode, LocalizeQuery, Localizer
from service.pipeline.models import SceneModels, load_scene_models
from service.scene.dataset import PosedImage, load_dataset
from service.scene.scene_map import SceneMap, load_scene_map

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
    from service.synth import tabletop
    from service.synth.world import RenderOptions, generate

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
    from service.synth import tabletop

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


def _errors(localizer: Localizer, scene: SceneMap, im: PosedImage, image: np.ndarray,
            detections: tuple[Detection, ...], mode: EllipseMode) -> tuple[float, float]:
    """Position (cm) and orientation (deg) errors of one frame; inf when not localized."""
    result = localizer.localize(LocalizeQuery(im.camera, detections, scene.name,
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

    return {"frames": len(errors), "localized": float(ok.mean()) if len(ok) else 0.0,
            "median_position_cm": float(np.median(pos)) if len(pos) else None,
            "std_position_cm": std(pos),
            "median_orientation_deg": float(np.median(rot)) if len(rot) else None,
            "std_orientation_deg": std(rot),
            **{f"within_{c}cm": float(np.mean(pos < c)) for c in (5, 10, 15, 20)},
            "within_10cm_5deg": float(np.mean((pos < 10) & (rot < 5)))}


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
            out[mode.value].append(_errors(localizer, ctx.scene, im, image, tuple(dets), mode))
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
        fitted.append(_errors(localizer, ctx.scene, im, image, tuple(dets),
                              EllipseMode.PREDICTED))
    return {**_box_methods(ctx, ctx.frames), "mask_fit": summary(fitted),
            "paper": PAPER["mask_fit"]}


def position_prior_2deg(ctx: Context) -> dict[str, Any]:
    """§6.2, the LINEMOD protocol: one object per frame, orientation known to ±2°.

    Each whole object of each frame is one test: its mask box, the orientation prior off by
    a uniform ±2° on each Euler angle, P1E with the rotation held, predicted vs inscribed
    ellipse. The paper's method has no significance test, and one ellipse is weak evidence
    for it (``docs/api.md``): the figures are with the test off; ``answered_as_served`` says
    how many the service itself would answer. Metrics: the position error, the 2D
    reprojection error (mean distance of the mesh's vertices projected with the estimated
    and the true pose, px; 5/10/15 px) and ADD (mean 3D distance of the vertices moved by the
    estimated and the true pose, as a share of the object's diameter; 10/15/25 %).
    """
    from scipy.spatial.transform import Rotation

    from service.pose.estimate import estimate_pose
    from service.pose.types import PoseOptions, PoseProblem
    from service.synth.world import world_vertices

    rng = np.random.default_rng(2)
    render = ctx.frames[0].path.parent.parent
    meshes = world_vertices(render)
    predictor = ctx.models.predictor
    assert predictor is not None
    scene = ctx.scene
    labels = np.array([o.category_id for o in scene.objects])
    by_id = {int(o.object_id): k for k, o in enumerate(scene.objects)}
    off = PoseOptions(max_log10_nfa=float("inf"))
    rows: dict[str, list[dict[str, float]]] = {"predicted": [], "inscribed": []}
    served = {"predicted": 0, "inscribed": 0}
    for im in ctx.frames:
        rgb = cv2.cvtColor(cv2.imread(str(im.path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        truth = im.cam_from_world
        for oid, box in _whole_boxes(im):
            tilt = Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()
            prior = truth.R.T @ tilt
            k = by_id[oid]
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
    out: dict[str, Any] = {"paper": PAPER["position_prior_2deg"]}
    for method, values in rows.items():
        pos = np.array([v["position_cm"] for v in values])
        rep = np.array([v["reprojection_px"] for v in values])
        add = np.array([v["add_share"] for v in values])
        out[method] = {"tests": len(values), "median_position_cm": float(np.median(pos)),
                       "answered_as_served": served[method] / max(len(values), 1),
                       **{f"reprojection_within_{t}px": float(np.mean(rep < t))
                          for t in (5, 10, 15)},
                       **{f"add_within_{t}pct": float(np.mean(add < t / 100))
                          for t in (10, 15, 25)},
                       "position_cdf_cm": [float(np.mean(pos < c)) for c in range(0, 21)]}
    _plot_cdf(out, ctx.output / "paper" / "position_prior_2deg.png")
    out["plot"] = "paper/position_prior_2deg.png"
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


EXPERIMENTS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "position_prior_2deg": position_prior_2deg, "full_6dof": full_6dof,
    "box_noise": box_noise, "mask_fit": mask_fit,
    "new_configuration": new_configuration,
}


def _cell(m: dict[str, Any]) -> str:
    pos, rot = m.get("median_position_cm"), m.get("median_orientation_deg")
    return (f"{pos:.2f} cm / {rot:.2f}° ({100 * m['within_10cm_5deg']:.0f} %)"
            if pos is not None and np.isfinite(pos) else "—")


def markdown(results: dict[str, dict[str, Any]], quick: bool) -> str:
    """The tables of paper.md (median position / orientation, share within 10 cm and 5°)."""
    lines = ["# The paper's experiments on the project's worlds" + (" (quick)" if quick else ""),
             "", "Cells: median position error / median orientation error (share within "
             "10 cm and 5°); every method of a row on the same frames and boxes.", ""]
    for name, r in results.items():
        lines += [f"## {name}", ""]
        if name == "position_prior_2deg":
            keys = ["median_position_cm", "reprojection_within_5px", "reprojection_within_10px",
                    "reprojection_within_15px", "add_within_10pct", "add_within_15pct",
                    "add_within_25pct", "answered_as_served"]
            lines += ["| method | tests | " + " | ".join(keys) + " |",
                      "|---|---:|" + "---:|" * len(keys)]
            for m in ("predicted", "inscribed"):
                lines.append(f"| {m} | {r[m]['tests']} | " + " | ".join(
                    f"{r[m][k]:.2f}" if k == "median_position_cm" else f"{100 * r[m][k]:.1f} %"
                    for k in keys) + " |")
            lines += ["", f"![position error curve]({r['plot']})"]
            paper = r["paper"]
            lines += ["", f"The paper ({paper['source']}): " + json.dumps(
                {k: v for k, v in paper.items() if k not in ("source", "why_different")}),
                "", f"Why ours differ: {paper['why_different']}."]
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
                paper = r["paper"]
                lines += ["", f"The paper ({paper['source']}): " + json.dumps(
                    {k: v for k, v in paper.items() if k not in ("source", "why_different")}),
                    "", f"Why ours differ: {paper.get('why_different', '—')}."]
        lines.append("")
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
           "median_objects_per_frame": statistics.median([len(_whole_boxes(im))
                                                          for im in ctx.frames])}
    (output / "paper.json").write_text(json.dumps(doc, indent=2) + "\n")
    (output / "paper.md").write_text(markdown(results, quick))
    return doc

"""The WatchPose experiments of the paper (§6.5) on the room world: ``near_far_easy``/``_hard``.

The paper's WatchPose captures are hand-held phone videos of objects seen "near" (~60 cm)
and "far" (~1.4 m). Here: one room world (:mod:`tooling.synth.room`, 12 objects of 9 kinds,
so several objects share a label), two hand-held trajectories touring every object, one at
0.45–0.75 m (horizontal distance to the aimed object) and one at 1.25–1.55 m. The map is
built as a user would (``reloc synth boxes`` on the near capture: 4 well-seen views per
object, 1 px annotator jitter → ``reloc map build``), both captures are annotated by
reprojection, and a detector and a predictor are trained twice:

* ``near_far_easy``: on near + far (every 5th frame of each held out), tested on the held-out
  frames of both;
* ``near_far_hard``: on near only (the same frames as the easy run's near part), tested on the
  far capture — every far frame, none of which it saw.

WatchPose's images each show one object, and the paper's comparison is with Gaudillière et
al.'s P1E (the orientation known), in position error only; so here each test frame is boxed
by the scene's detector once, then posed on those boxes with predicted or inscribed
ellipses (the same boxes, the same solver) three ways (:data:`SETTINGS`): the orientation
known and no significance test (the paper's protocol, the main rows), the same as served
(with the test, ``_as_served``), and the full pose without a prior (``_no_prior``); and, to
take the detector out, on the boxes of the projected ellipsoids of the objects the frame
shows whole, with the paper's protocol (``_true_boxes``). Results
also hold the detector's recall and the ellipse IoUs on the test frames
(:func:`training.evaluate.evaluate_models`). Every step writes into ``DIR/room/`` and is
skipped when its output exists; the training runs resume from their checkpoints.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2

from service.inference.preprocess import read_image
from service.pipeline.localizer import Detection, EllipseMode, Localizer, box_detections
from service.pipeline.models import SceneModels
from service.scene.dataset import PosedImage, load_dataset, save_dataset
from service.scene.scene_map import SceneMap, load_scene_map, save_scene_map
from training.evaluate import EvalOptions, evaluate_models
from training.paper.context import Context
from training.paper.measures import (
    elevations_deg,
    frame_errors,
    paired_differences,
    per_frame,
    seen_whole,
    summary,
)
from training.runs import held_out_split, read_metrics

ROOM_SEED, ROOM_OBJECTS = 3, 12
CAPTURES = {"near": (0.45, 0.75), "far": (1.25, 1.55)}  # horizontal eye-object distance, m
VAL_EVERY = 5

#: The paper's Tables 7-8 (WatchPose; position error, mm and share within 5/10/15/20 cm).
PAPER = {
    "near_far_easy": {
        "source": "Table 7 (WatchPose, easy: trained on near + far)",
        "inscribed": {"median_position_cm": 8.411, "within_5cm": 0.2787,
                      "within_10cm": 0.5738, "within_15cm": 0.7705, "within_20cm": 0.8361},
        "predicted": {"median_position_cm": 3.075, "within_5cm": 0.7627,
                      "within_10cm": 0.9661, "within_15cm": 0.9831, "within_20cm": 1.0}},
    "near_far_hard": {
        "source": "Table 8 (WatchPose, hard: trained on near, tested on far)",
        "inscribed": {"median_position_cm": 12.031, "within_5cm": 0.1461,
                      "within_10cm": 0.3820, "within_15cm": 0.6629, "within_20cm": 0.8539},
        "predicted": {"median_position_cm": 6.390, "within_5cm": 0.3401,
                      "within_10cm": 0.75, "within_15cm": 0.9091, "within_20cm": 0.9659}},
}
WHY = ("WatchPose is real phone video of industrial objects, one object per image, with a "
       "detector fine-tuned from a large pre-trained one and VGG-19 features; ours is a "
       "rendered room of a dozen objects whose labels are shared, where hand-held "
       "trajectories also pass between objects (frames showing none are left out of the "
       "tests), with a light detector and predictor trained from scratch on a few hundred "
       "frames. The true-box rows take the detector out: with the orientation known, two "
       "ellipse centres fix the position, and the box of a projected ellipse holds that "
       "ellipse's exact centre, which favours the inscribed ellipse there. The paper's "
       "inscribed baseline is Gaudillière et al.'s (the same ellipses, its own solver); ours "
       "runs our solver on both")


@dataclass(frozen=True)
class RoomPlan:
    """Sizes of the room experiments (``quick``: a code check, not the method)."""

    views: int = 250
    predictor_epochs: int = 30
    predictor_size: int = 128
    detector_epochs: int = 40
    skip_bad: bool = False  # objects boxed in too few views left out of the map
    min_epoch_items: bool = True  # the trainers' default minimum draws per epoch

    @classmethod
    def quick(cls) -> RoomPlan:
        """A few frames and one epoch each."""
        return cls(views=40, predictor_epochs=1, predictor_size=64, detector_epochs=1,
                   skip_bad=True, min_epoch_items=False)


def render_captures(root: Path, plan: RoomPlan) -> dict[str, Path]:
    """Both captures of the room world, rendered once (``root/near``, ``root/far``)."""
    from tooling.synth import room
    from tooling.synth.world import RenderOptions, generate

    world = room.build_world(room.RoomOptions(num_objects=ROOM_OBJECTS, seed=ROOM_SEED))
    out = {}
    for capture, distance in CAPTURES.items():
        folder = root / capture
        if not (folder / "dataset.json").exists():
            options = room.RoomOptions(plan.views, ROOM_OBJECTS, "near" if capture == "near"
                                       else "far", keyframes=max(3, plan.views // 10),
                                       seed=ROOM_SEED, distance_m=distance, tour=True)
            generate(world, room.views(world, options),
                     RenderOptions(640, 480, 580.0, seed=ROOM_SEED), folder, progress=False)
        out[capture] = folder / "dataset.json"
    return out


def build_room_map(root: Path, near: Path, plan: RoomPlan) -> Path:
    """The room's map from 4 jittered boxes per object of the near capture (as a user would)."""
    from tooling.mapping.build import BuildOptions, build_scene_map, load_box_annotations
    from tooling.synth.boxes import BoxOptions, pick_boxes

    path = root / "map.json"
    if not path.exists():
        boxes = root / "boxes.json"
        boxes.write_text(json.dumps(pick_boxes(near, BoxOptions(jitter_px=1.0,
                                                               seed=ROOM_SEED)), indent=1))
        scene, _, _ = build_scene_map(load_dataset(near), load_box_annotations(boxes), "room",
                                      BuildOptions(skip_bad=plan.skip_bad))
        save_scene_map(scene, path)
    return path


def annotated_sets(root: Path, scene: SceneMap, captures: dict[str, Path]) -> dict[str, Path]:
    """``near.json``, ``far.json`` and ``near_far.json`` (both), annotated by reprojection.

    All three sit in ``root``, so every image is named ``near/...`` or ``far/...`` and the
    held-out split (every 5th by name) of ``near.json`` is the near part of ``near_far.json``'s.
    """
    from tooling.mapping.annotate import annotate_dataset

    out = {name: root / f"{name}.json" for name in ("near", "far", "near_far")}
    if not out["near_far"].exists():
        sets = {c: annotate_dataset(scene, load_dataset(p)) for c, p in captures.items()}
        save_dataset(sets["near"], out["near"])
        save_dataset(sets["far"], out["far"])
        save_dataset(sets["near"] + sets["far"], out["near_far"])
    return out


def train_models(run: Path, dataset: Path, map_path: Path, plan: RoomPlan, seed: int = 0,
                 balance: bool = False, mosaic: float = 0.0) -> dict[str, Path]:
    """Train (or resume) a predictor and a detector on ``dataset``; their ONNX files.

    ``seed``: both trainings' (initial weights, batches, augmentation); ``balance``: the
    detector draws rare labels' frames more often (``DetectorTrainConfig.balance``);
    ``mosaic``: its share of four-frame mosaics (``DetectorTrainConfig.mosaic``).
    """
    from training.train_detector import DetectorTrainConfig, train_detector
    from training.train_predictor import PredictorConfig, train_predictor

    predictor = run / "predictor" / "ellipse_net" / "model.onnx"
    detector = run / "detector" / "detector" / "model.onnx"
    if not predictor.exists():
        pconf = PredictorConfig(str(dataset), str(map_path), plan.predictor_epochs,
                                plan.predictor_size, val_every=VAL_EVERY, seed=seed)
        train_predictor(pconf if plan.min_epoch_items else replace(pconf, min_epoch_items=0),
                        run / "predictor", show_progress=False)
    if not detector.exists():
        dconf = DetectorTrainConfig(str(dataset), str(map_path), plan.detector_epochs,
                                    val_every=VAL_EVERY, seed=seed, balance=balance,
                                    mosaic=mosaic)
        train_detector(dconf if plan.min_epoch_items else replace(dconf, min_epoch_items=0),
                       run / "detector", show_progress=False)
    return {"predictor": predictor, "detector": detector}


#: What each test frame is posed with on the detector's boxes: the paper's protocol (the
#: orientation known, held exact; no significance test, as the paper's method has none),
#: the same as served (the test on), and the full pose without any prior, as served.
SETTINGS = ("", "_as_served", "_no_prior")


def _pipeline_errors(scene: SceneMap, models: SceneModels, frames: list[PosedImage]
                     ) -> dict[str, list[tuple[float, float]]]:
    """Per frame (position cm, orientation deg): both methods under every :data:`SETTINGS`.

    The scene's detector boxes each frame once; every setting and method uses those boxes.
    """
    from service.inference.preprocess import to_rgb
    from service.pose.types import PoseOptions

    assert models.detector is not None
    maps, given = {scene.name: scene}, {scene.name: models}
    paper = Localizer(maps, PoseOptions(max_log10_nfa=float("inf"), verify=False), models=given)
    served = Localizer(maps, models=given)
    out: dict[str, list[tuple[float, float]]] = {
        f"{m}{k}": [] for m in ("predicted", "inscribed") for k in (*SETTINGS, "_true_boxes")}
    for im in frames:
        image = read_image(im.path, cv2.IMREAD_UNCHANGED)
        boxes = box_detections(models.detector.detect(to_rgb(image)))
        prior = im.cam_from_world.R.T  # world_from_cam
        for mode in (EllipseMode.PREDICTED, EllipseMode.INSCRIBED):
            m = mode.value
            out[m].append(frame_errors(paper, scene, im, image, boxes, mode, prior))
            out[f"{m}_as_served"].append(frame_errors(served, scene, im, image, boxes, mode,
                                                      prior))
            out[f"{m}_no_prior"].append(frame_errors(served, scene, im, image, boxes, mode))
            out[f"{m}_true_boxes"].append(frame_errors(paper, scene, im, image,
                                                       _true_boxes(scene, im), mode, prior))
    return out


def _true_boxes(scene: SceneMap, im: PosedImage) -> tuple[Detection, ...]:
    """The boxes of the projected ellipsoids of the objects a frame shows whole.

    (The paper's §6.2–6.4 boxes: they take the detector out, leaving the ellipses.)
    """
    return tuple(Detection(scene.label(a.category_id), a.bbox) for a in im.annotations
                 if seen_whole(a))


def _scenario(name: str, scene: SceneMap, models: SceneModels,
              tests: dict[str, list[PosedImage]]) -> dict[str, Any]:
    """One scenario's result: every row on all its test frames, and per capture.

    Also the per-frame errors, and predicted minus inscribed under each setting with
    bootstrap intervals (``differences``).
    """
    parts = {capture: _pipeline_errors(scene, models, frames)
             for capture, frames in tests.items()}
    rows = next(iter(parts.values())).keys()
    every = {row: [e for part in parts.values() for e in part[row]] for row in rows}
    out: dict[str, Any] = {row: summary(errors) for row, errors in every.items()}
    out["per_frame"] = {row: per_frame(errors) for row, errors in every.items()}
    out["differences"] = {
        setting.strip("_") or "paper_protocol": paired_differences(every[f"predicted{setting}"],
                                                        every[f"inscribed{setting}"])
        for setting in (*SETTINGS, "_true_boxes")}
    if len(parts) > 1:
        out["by_capture"] = {capture: {row: summary(part[row]) for row in part}
                             for capture, part in parts.items()}
    frames = [im for part in tests.values() for im in part]
    quality = evaluate_models(scene, frames, models.detector, models.predictor, EvalOptions(),
                              pose=False)
    out["detector"], out["ellipses"] = quality.get("detector"), quality["ellipses"]
    out["test_frames"] = {capture: len(f) for capture, f in tests.items()}
    out["paper"] = {**PAPER[name], "why_different": WHY}
    return out


def _shows_an_object(im: PosedImage) -> bool:
    """Whether a frame shows at least one object whole (:func:`seen_whole`).

    WatchPose's images each show their object; the trajectories here also pass between
    objects, and those frames are left out of the tests (not of training).
    """
    return any(seen_whole(a) for a in im.annotations)


def near_far(output: Path, quick: bool, name: str, seed: int = 0, balance: bool = False,
             mosaic: float = 0.0, detector_epochs: int | None = None) -> dict[str, Any]:
    """One WatchPose scenario (``near_far_easy`` or ``near_far_hard``), trained as needed.

    ``seed`` > 0 trains another pair of models (``DIR/room/NAME_seedN/``) on the same
    frames, tested on the same frames: the spread that training alone gives. ``balance``:
    the detector draws rare labels' frames more often (``DIR/room/NAME_balanced...``);
    ``mosaic`` > 0: that share of its examples are four-frame mosaics (``..._mosaic...``);
    ``detector_epochs``: the detector's, instead of the plan's (``..._eN``; not in quick runs).
    """
    from service.inference.detector import Detector
    from service.inference.predictor import EllipsePredictor

    plan = RoomPlan.quick() if quick else RoomPlan()
    epochs = None if quick else detector_epochs
    if epochs is not None:
        plan = replace(plan, detector_epochs=epochs)
    root = output / "room"
    captures = render_captures(root, plan)
    map_path = build_room_map(root, captures["near"], plan)
    scene = load_scene_map(map_path)
    sets = annotated_sets(root, scene, captures)
    near, far = load_dataset(sets["near"]), load_dataset(sets["far"])
    _, held_near = held_out_split(near, lambda im: im.path, VAL_EVERY)
    _, held_both = held_out_split(near + far, lambda im: im.path, VAL_EVERY)
    held_far = [im for im in held_both if im.path.parent.parent.name == "far"]
    if {im.path for im in held_near} != {im.path for im in held_both} - \
            {im.path for im in held_far}:
        raise RuntimeError("the near capture's held-out frames differ between the scenarios")
    dataset, tests = ((sets["near_far"], {"near": held_near, "far": held_far})
                      if name == "near_far_easy" else (sets["near"], {"far": far}))
    tests = {capture: [im for im in frames if _shows_an_object(im)]
             for capture, frames in tests.items()}
    stem = name + ("_balanced" if balance else "") + (
        "" if not mosaic else "_mosaic" if mosaic == MOSAIC else f"_mosaic{mosaic:g}") + (
        "" if epochs is None else f"_e{epochs}")
    run = root / (stem if not seed else f"{stem}_seed{seed}")
    paths = train_models(run, dataset, map_path, plan, seed, balance, mosaic)
    models = SceneModels(Detector(paths["detector"]), EllipsePredictor(paths["predictor"]))
    trained = {kind: round(sum(m.get("seconds", 0.0) for m in read_metrics(run / kind)))
               for kind in ("predictor", "detector")}
    train, _ = held_out_split(load_dataset(dataset), lambda im: im.path, VAL_EVERY)
    splits = {"train": sorted(str(im.path.relative_to(root)) for im in train),
              "test": sorted(str(im.path.relative_to(root)) for part in tests.values()
                             for im in part)}
    test_frames = [im for part in tests.values() for im in part]
    native = _native_detector(run, scene, test_frames, models)
    return {**_scenario(name, scene, models, tests), "splits": splits,
            "detector_native": native, "detector_balanced": balance,
            "detector_mosaic": mosaic,
            "elevation_deg": {"train": elevations_deg(scene, train),
                              "test": elevations_deg(scene, test_frames)},
            "objects": len(scene.objects),
            "labels": len(set(scene.category_id_to_label.values())),
            "trained_on": dataset.name, "training_seconds": trained, "seed": seed,
            "epochs": {"predictor": plan.predictor_epochs, "detector": plan.detector_epochs}}


#: The captures' own resolution: the detector exported again at it (same weights).
NATIVE_SIZE = (640, 480)


def _native_detector(run: Path, scene: SceneMap, frames: list[PosedImage], models: SceneModels
                     ) -> dict[str, Any]:
    """The trained detector exported for the frames' full resolution, on the test frames.

    The network is fully convolutional: at 640×480 instead of 320×240 a far object of
    16-32 px keeps its pixels (4× the FLOPs). Its recall and precision, and the ellipse IoUs
    on its boxes, beside the served size's.
    """
    from service.inference.detector import Detector
    from training.export.from_run import export_run

    path = run / "detector_native" / "model.onnx"
    if not path.exists():
        export_run(run / "detector", path.parent, NATIVE_SIZE)
    quality = evaluate_models(scene, frames, Detector(path), models.predictor, EvalOptions(),
                              pose=False)
    return {"input_size": list(NATIVE_SIZE), "detector": quality.get("detector"),
            "ellipses": quality["ellipses"]["detector"]}


def near_far_easy(ctx: Context) -> dict[str, Any]:
    """§6.5, easy: trained on near + far, tested on the held-out frames of both."""
    return near_far(ctx.output, ctx.quick, "near_far_easy")


def near_far_hard(ctx: Context) -> dict[str, Any]:
    """§6.5, hard: trained on near only, tested on every far frame."""
    return near_far(ctx.output, ctx.quick, "near_far_hard")


#: Training seeds of the hard scenario beyond the first (the spread training gives); each
#: costs ~25 min of 2 cores here.
HARD_SEEDS = (1, 2)


#: Training seeds of the easy scenario beyond the first: each costs 40-60 min of 2 cores here
#: (its predictor trains on near + far, 30 epochs).
EASY_SEEDS = (1, 2)


#: What each seed's row of the near/far seed experiments keeps (``by_capture``: the easy
#: scenario's near and far test frames apart).
SEED_KEEP = ("predicted", "inscribed", "predicted_true_boxes", "inscribed_true_boxes",
             "detector", "detector_native", "detector_balanced", "detector_mosaic", "ellipses",
             "differences", "by_capture",
             "training_seconds", "seed", "epochs", "splits")


def near_far_hard_seeds(ctx: Context) -> dict[str, Any]:
    """The hard scenario retrained with :data:`HARD_SEEDS`: each seed's headline rows."""
    runs = [near_far(ctx.output, ctx.quick, "near_far_hard", seed) for seed in HARD_SEEDS]
    return _seed_rows(runs)


def near_far_easy_seeds(ctx: Context) -> dict[str, Any]:
    """The easy scenario retrained with :data:`EASY_SEEDS`: each seed's headline rows."""
    runs = [near_far(ctx.output, ctx.quick, "near_far_easy", seed) for seed in EASY_SEEDS]
    return _seed_rows(runs)


def near_far_hard_balanced(ctx: Context) -> dict[str, Any]:
    """The hard scenario, rare labels' frames drawn more often, seed 0 and :data:`HARD_SEEDS`.

    Does the detector then find the objects the near capture seldom shows?
    """
    runs = [near_far(ctx.output, ctx.quick, "near_far_hard", seed, balance=True)
            for seed in (0, *HARD_SEEDS)]
    return _seed_rows(runs)


#: The share of mosaics of ``near_far_hard_mosaic``'s detectors.
MOSAIC = 0.5


def near_far_hard_mosaic(ctx: Context) -> dict[str, Any]:
    """The balanced hard scenario, half the detector's examples four-frame mosaics.

    Seed 0 and :data:`HARD_SEEDS`. Do far objects, smaller than any near view shows them,
    come out of training on near frames shrunk among their neighbours?
    """
    runs = [near_far(ctx.output, ctx.quick, "near_far_hard", seed, balance=True,
                     mosaic=MOSAIC) for seed in (0, *HARD_SEEDS)]
    return _seed_rows(runs)


#: The larger share of ``near_far_hard_mosaic75``.
MORE_MOSAIC = 0.75

#: Its detectors' epochs: with three quarters mosaics, near and far recall and precision all
#: still rose from 40 to 60 epochs (session 14's exploration, three seeds).
MORE_MOSAIC_EPOCHS = 60


def near_far_hard_mosaic75(ctx: Context) -> dict[str, Any]:
    """``near_far_hard_mosaic`` with three quarters of the detector's examples mosaics.

    Seed 0 and :data:`HARD_SEEDS`, the same predictors again, the detectors trained for
    :data:`MORE_MOSAIC_EPOCHS`. More of the small, crowded far-like examples: how much far
    recall they buy, and what the near views cost.
    """
    runs = [near_far(ctx.output, ctx.quick, "near_far_hard", seed, balance=True,
                     mosaic=MORE_MOSAIC, detector_epochs=MORE_MOSAIC_EPOCHS)
            for seed in (0, *HARD_SEEDS)]
    return _seed_rows(runs)


def _seed_rows(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """``seeds``: each run's :data:`SEED_KEEP` rows; the splits and the summed training."""
    return {"seeds": [{k: r[k] for k in SEED_KEEP if k in r} for r in runs],
            "splits": runs[0]["splits"],
            "training_seconds": {kind: sum(r["training_seconds"][kind] for r in runs)
                                 for kind in ("predictor", "detector")}}

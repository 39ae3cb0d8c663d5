"""The recipe of the bundled demo scene and its default models (``reloc train demo``).

From nothing, as a user would bring a scene of their own, with the project's commands:

1. render a synthetic tabletop (``reloc synth tabletop``: posed images, masks);
2. box each object in 4 well-seen views (``reloc synth boxes``, 1 px annotator jitter);
3. build the ellipsoid cloud from those boxes (``reloc map build``);
4. annotate every image by reprojection (``reloc map annotate``);
5. train the ellipse predictor and 6. the detector on the annotations (held-out views:
   every 5th);
7. evaluate the exported models on the held-out views (``reloc eval``);
8. install: ``models/demo/{detector,predictor}/`` (ONNX + ``model.json``), a model card
   ``models/demo/README.md``, ``scene_maps/demo.json`` naming the models, and a held-out
   frame with its request as the README's sample (``examples/demo_frame.jpg``,
   ``examples/localize_demo.json``).

Every step writes into the working folder and is skipped when its output exists, so an
interrupted recipe resumes (the training runs resume from their checkpoints).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from service.scene.dataset import load_dataset, save_dataset
from service.scene.scene_map import load_scene_map, save_scene_map
from tooling.mapping.annotate import annotate_dataset
from tooling.mapping.build import BuildOptions, build_scene_map, load_box_annotations
from training.evaluate import EvalOptions, held_out, run_evaluation
from training.runs import read_metrics

SCENE = "demo"


@dataclass(frozen=True)
class DemoOptions:
    """The recipe's parameters (the defaults made the committed models)."""

    views: int = 400
    seed: int = 7
    width: int = 640
    height: int = 480
    focal: float = 580.0
    box_jitter_px: float = 1.0
    predictor_epochs: int = 60
    predictor_size: int = 128
    detector_epochs: int = 60
    sample_view: int = 5  # a held-out view (every 5th is held out)
    min_epoch_items: bool = True  # the trainers' default minimum draws per epoch

    @classmethod
    def quick(cls) -> DemoOptions:
        """A few views and one epoch each: checks the recipe end to end in a minute."""
        return cls(views=24, predictor_epochs=1, predictor_size=64, detector_epochs=1,
                   min_epoch_items=False)

    def predictor_config(self, dataset: Path, scene_map: Path) -> Any:
        """The recipe's :class:`training.train_predictor.PredictorConfig`."""
        from training.train_predictor import PredictorConfig

        config = PredictorConfig(str(dataset), str(scene_map), self.predictor_epochs,
                                 self.predictor_size)
        return config if self.min_epoch_items else replace(config, min_epoch_items=0)

    def detector_config(self, dataset: Path, scene_map: Path) -> Any:
        """The recipe's :class:`training.train_detector.DetectorTrainConfig`."""
        from training.train_detector import DetectorTrainConfig

        config = DetectorTrainConfig(str(dataset), str(scene_map), self.detector_epochs)
        return config if self.min_epoch_items else replace(config, min_epoch_items=0)


def _step(work: Path, name: str, output: Path, timings: dict[str, float], run: Any) -> None:
    """Run a step unless its output exists; record its duration."""
    if output.exists():
        sys.stderr.write(f"[demo] {name}: {output} exists, skipped\n")
        return
    sys.stderr.write(f"[demo] {name} ...\n")
    start = time.perf_counter()
    run()
    timings[name] = round(time.perf_counter() - start, 1)
    (work / "timings.json").write_text(json.dumps(timings, indent=2) + "\n")


def build_demo(options: DemoOptions, work: Path, install: Path) -> dict[str, Any]:
    """Run the recipe; returns the evaluation report (also ``work/eval.json``)."""
    from tooling.synth import tabletop
    from tooling.synth.boxes import BoxOptions, pick_boxes
    from tooling.synth.world import RenderOptions, generate
    from training.train_detector import train_detector
    from training.train_predictor import train_predictor

    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    timings_path = work / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.exists() else {}
    dataset, boxes = work / "dataset.json", work / "boxes.json"
    raw_map, annotated = work / "map.json", work / "annotated.json"
    o = options

    def render() -> None:
        t = tabletop.TabletopOptions(o.views, seed=o.seed)
        generate(tabletop.build_world(t), tabletop.views(t),
                 RenderOptions(o.width, o.height, o.focal, seed=o.seed), work)

    def box() -> None:
        picked = pick_boxes(dataset, BoxOptions(jitter_px=o.box_jitter_px, seed=o.seed))
        boxes.write_text(json.dumps(picked, indent=1) + "\n")

    def build() -> None:
        scene, _, _ = build_scene_map(load_dataset(dataset), load_box_annotations(boxes), SCENE,
                                   BuildOptions())
        save_scene_map(scene, raw_map)

    def annotate() -> None:
        save_dataset(annotate_dataset(load_scene_map(raw_map), load_dataset(dataset)),
                     annotated)

    _step(work, "render", dataset, timings, render)
    _step(work, "boxes", boxes, timings, box)
    _step(work, "map build", raw_map, timings, build)
    _step(work, "annotate", annotated, timings, annotate)
    runs = work / "runs"
    pconf = o.predictor_config(annotated, raw_map)
    dconf = o.detector_config(annotated, raw_map)
    _step(work, "train predictor", runs / "predictor" / "ellipse_net" / "model.onnx", timings,
          lambda: train_predictor(pconf, runs / "predictor"))
    _step(work, "train detector", runs / "detector" / "detector" / "model.onnx", timings,
          lambda: train_detector(dconf, runs / "detector"))
    report_path = work / "eval.json"

    def evaluate() -> None:
        report = run_evaluation(raw_map, annotated, runs / "detector" / "detector" / "model.onnx",
                                runs / "predictor" / "ellipse_net" / "model.onnx",
                                EvalOptions())
        report_path.write_text(json.dumps(report, indent=2) + "\n")

    _step(work, "evaluate", report_path, timings, evaluate)
    report: dict[str, Any] = json.loads(report_path.read_text())
    install_demo(options, work, install, report, timings)
    return report


def install_demo(options: DemoOptions, work: Path, install: Path, report: dict[str, Any],
                 timings: dict[str, float]) -> None:
    """Copy the models, the map naming them, the sample frame and the model card."""
    models = install / "models" / SCENE
    for kind, src in (("detector", work / "runs" / "detector" / "detector"),
                      ("predictor", work / "runs" / "predictor" / "ellipse_net")):
        (models / kind).mkdir(parents=True, exist_ok=True)
        for name in ("model.onnx", "model.json", "../curves.png"):
            shutil.copyfile(src / name, models / kind / Path(name).name)
    scene = load_scene_map(work / "map.json")
    scene = replace(scene, models={"detector": (models / "detector" / "model.onnx").resolve(),
                                   "predictor": (models / "predictor" / "model.onnx").resolve()})
    save_scene_map(scene, install / "scene_maps" / f"{SCENE}.json")
    images = held_out(load_dataset(work / "annotated.json"), 5)
    sample = images[min(options.sample_view, len(images) - 1)]
    examples = install / "examples"
    examples.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sample.path, examples / "demo_frame.jpg")
    c = sample.camera
    pose = sample.cam_from_world
    (examples / "localize_demo.json").write_text(json.dumps({
        "scene": SCENE,
        "camera": {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx,
                   "cy": c.cy},
        "request_id": "demo-frame"}, indent=2) + "\n")
    (examples / "demo_frame_truth.json").write_text(json.dumps({
        "source": sample.file_name, "cam_from_world": {"R": pose.R.tolist(),
                                                       "t": pose.t.tolist()},
        "position": pose.inverse().t.tolist()}, indent=2) + "\n")
    shutil.copyfile(work / "eval.json", models / "eval.json")
    epochs = {kind: read_metrics(work / "runs" / kind) for kind in ("predictor", "detector")}
    previous_path = models / PREVIOUS
    previous = json.loads(previous_path.read_text()) if previous_path.exists() else None
    (models / "README.md").write_text(model_card(options, report, timings, epochs, previous))


#: The bundled models' evaluation before they were retrained (kept beside the card, compared).
PREVIOUS = "eval_previous.json"


def model_card(options: DemoOptions, report: dict[str, Any], timings: dict[str, float],
               epochs: dict[str, list[dict[str, Any]]],
               previous: dict[str, Any] | None = None) -> str:
    """The model card of the demo models (markdown), from the evaluation report.

    ``previous``: the evaluation of the models these replace, on the same held-out views
    (``models/demo/eval_previous.json``), shown side by side. Training times are the sums
    of the epoch times the runs logged (``metrics.jsonl``), whichever process ran them.
    """
    lines = [
        "# Default models of the bundled demo scene",
        "",
        "Written by `reloc train demo` (`training/demo.py`); every figure below comes from",
        "its evaluation of the exported ONNX models on the held-out views (`reloc eval`).",
        "",
        "## Data",
        f"- A synthetic tabletop (`reloc synth tabletop --views {options.views} --seed "
        f"{options.seed}`), {options.width}x{options.height} px, f = {options.focal} px.",
        "- Map: boxes in 4 views per object with 1 px annotator jitter → `reloc map build`;",
        "  ground truth by reprojection (`reloc map annotate`). Every 5th view is held out",
        f"  ({report.get('views')} views).",
        "",
        "## Models",
        f"- `detector/`: the lite anchor-free detector (inverted-residual backbone, a "
        f"separable pyramid to stride 4, one shared head; ~0.50 GFLOP at 320x240), "
        f"{options.detector_epochs} epochs.",
        f"- `predictor/`: the lite 3D-aware ellipse predictor (separable stages + per-object "
        f"MultiBin heads; ~33 MFLOP a {options.predictor_size} px crop), "
        f"{options.predictor_epochs} epochs.",
        "- Trained with zoom 0.4-2.5x about an object over random backgrounds, crops pushed "
        "across the border, colour, blur, sensor noise, JPEG and lower resolution "
        "(`training/data/augment.py`).",
        "",
        "## Held-out results",
        "",
    ]
    lines += _results_table(report, previous)
    lines += ["", "## Time it took here (2 cores, no GPU)"]
    lines += [f"- {k}: {v:.0f} s" for k, v in timings.items() if not k.startswith("train")]
    for kind, rows in epochs.items():
        if rows:
            total = sum(float(r.get("seconds", 0.0)) for r in rows)
            lines.append(f"- {kind} training: {len(rows)} epochs, {total / 60:.1f} min "
                         f"(the training loops' logged epoch times; each epoch's held-out "
                         f"evaluation comes on top; curves in `{kind}/curves.png`)")
    lines += ["", "## Recipe parameters", "```json", json.dumps(asdict(options), indent=2),
              "```", ""]
    return "\n".join(lines)


def _results_table(report: dict[str, Any], previous: dict[str, Any] | None) -> list[str]:
    """Rows of what the models achieve, the previous models' beside them when known."""
    columns = [("these models", report)] + ([("previous models", previous)] if previous
                                            else [])

    def cell(doc: dict[str, Any], *path: str, fmt: str = "{:.3f}") -> str:
        value: Any = doc
        for key in path:
            value = value.get(key, {}) if isinstance(value, dict) else {}
        return "-" if value in ({}, None) else fmt.format(value)

    rows = [("detector recall (IoU 0.5)", ("detector", "recall"), "{:.3f}"),
            ("detector precision", ("detector", "precision"), "{:.3f}"),
            ("ellipse IoU, exact boxes: predicted", ("ellipses", "exact", "predicted_iou"),
             "{:.3f}"),
            ("ellipse IoU, exact boxes: inscribed", ("ellipses", "exact", "inscribed_iou"),
             "{:.3f}"),
            ("ellipse IoU, detector boxes: predicted",
             ("ellipses", "detector", "predicted_iou"), "{:.3f}"),
            ("ellipse IoU, detector boxes: inscribed",
             ("ellipses", "detector", "inscribed_iou"), "{:.3f}")]
    for key in ("predicted", "predicted_prior", "inscribed", "inscribed_prior"):
        mode = key.replace("_prior", "") + (" ellipses, exact orientation" if "prior" in key
                                            else " ellipses, no prior")
        rows += [(f"pose, {mode}: median position (cm)",
                  ("pose", key, "median_position_cm"), "{:.2f}"),
                 (f"pose, {mode}: median orientation (°)",
                  ("pose", key, "median_orientation_deg"), "{:.2f}"),
                 (f"pose, {mode}: within 10 cm and 5°", ("pose", key, "within_10cm_5deg"),
                  "{:.0%}")]
    out = ["| on the held-out views | " + " | ".join(name for name, _ in columns) + " |",
           "|---|" + "---:|" * len(columns)]
    for label, path, fmt in rows:
        out.append(f"| {label} | " + " | ".join(cell(doc, *path, fmt=fmt)
                                                for _, doc in columns) + " |")
    if previous:
        out += ["", "The previous models (plain-convolution detector, 2.53 GFLOP; 5-conv "
                "predictor, 0.90 GFLOP for 8 crops) on the same views, with the map they were "
                "trained on (`eval_previous.json`)."]
    return out

"""``reloc train ...``, ``reloc export``, ``reloc eval``: the learning toolchain's commands.

They are added to ``reloc`` through the ``reloc.commands`` entry point (``pyproject.toml``),
so the server's own code never imports this package. torch is imported only when a command
that needs it runs (``pip install -e '.[train]'``); ``reloc eval`` runs the ONNX models
without it.

* ``reloc train predictor`` / ``reloc train detector`` — a resumable run folder
  (:mod:`training.runs`), ONNX export at the end;
* ``reloc train demo`` — the whole recipe of the bundled demo scene's default models, from
  nothing: render, box, map, annotate, train both, evaluate, install under ``models/demo/``
  and ``scene_maps/demo.json`` (each step skipped when its output exists);
* ``reloc export RUN --output DIR`` — export a run folder's checkpoint again; with
  ``--int8 --calibration DATASET``, the INT8 model (:mod:`training.export.quantize`);
* ``reloc eval`` — detector recall/precision, ellipse IoU vs the inscribed baseline and the
  pipeline's pose errors on held-out views (:mod:`training.evaluate`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from service.help_format import HelpWithDefaults as HELP
from service.help_format import deprecated

#: Exit status of a training that finished but whose model is not fit to serve (the
#: warnings of :func:`training.runs.quality_warnings` were printed and are in model.json).
UNFIT = 3



def register(sub: Any) -> None:
    """Add this package's commands to the ``reloc`` subparsers."""
    from training.train_detector import DetectorTrainConfig
    from training.train_predictor import PredictorConfig

    train = sub.add_parser("train", help="train the ellipse predictor or the detector",
                           description="Train the scene's networks on an annotated dataset "
                           "(reloc map annotate): a resumable run folder, the ONNX export in "
                           "it at the end. Exit status 3: trained, but the model is not fit "
                           "to serve (the reason is printed and kept in model.json).")
    kinds = train.add_subparsers(dest="train_command", required=True)
    pc = PredictorConfig("", "")
    pred = kinds.add_parser("predictor", help="the 3D-aware ellipse predictor (paper §4)",
                            formatter_class=HELP)
    _common(pred)
    pred.add_argument("--epochs", type=int, default=pc.epochs, help="training epochs")
    pred.add_argument("--size", type=int, default=pc.size, help="crop side px")
    pred.add_argument("--backbone", choices=("lite", "small", "vgg19"), default=pc.backbone,
                      help="lite: depthwise-separable (~35 MFLOP a 128 px crop); small: the "
                      "first plain-conv one (~110); vgg19: the paper's")
    pred.add_argument("--batch", type=int, default=pc.batch, help="crops per step")
    pred.add_argument("--lr", type=float, default=pc.lr, help="peak learning rate")
    pred.add_argument("--min-epoch-items", type=int, default=pc.min_epoch_items,
                      help="an epoch draws at least this many crops (small scenes)")
    pred.set_defaults(func=_train_predictor)
    dc = DetectorTrainConfig("", "")
    det = kinds.add_parser("detector", help="the anchor-free object detector",
                           formatter_class=HELP)
    _common(det)
    det.add_argument("--epochs", type=int, default=dc.epochs, help="training epochs")
    det.add_argument("--input-size", default=f"{dc.input_width}x{dc.input_height}",
                     help="network input WxH (multiples of 4)")
    det.add_argument("--arch", choices=("lite", "centernet-small"), default=dc.arch,
                     help="lite: inverted residuals, one shared head (~0.5 GFLOP at "
                     "320x240); centernet-small: the first plain-conv one (~2.5)")
    det.add_argument("--batch", type=int, default=dc.batch, help="frames per step")
    det.add_argument("--lr", type=float, default=dc.lr, help="peak learning rate")
    det.add_argument("--min-epoch-items", type=int, default=dc.min_epoch_items,
                     help="an epoch draws at least this many frames (small scenes)")
    det.add_argument("--zoom-min", type=float, default=dc.zoom_min,
                     help="smallest random zoom about an object (objects seen up to 1/ZOOM "
                     "times farther away than in the photos are trained on)")
    det.add_argument("--balance", action="store_true",
                     help="draw a frame more often when it shows a label that few frames show "
                     "(repeat factors: rarely seen objects are learned, at some precision)")
    det.add_argument("--mosaic", type=float, default=dc.mosaic,
                     help="share of training examples made of four frames in a 2x2 mosaic "
                     "(objects smaller, as seen from farther away, among real neighbours)")
    det.set_defaults(func=_train_detector)
    demo = kinds.add_parser("demo", help="the bundled demo scene's models, from nothing",
                            formatter_class=HELP)
    demo.add_argument("--work", type=Path, default=Path("data/demo"),
                      help="working folder (renders, runs); resumable")
    demo.add_argument("--install", type=Path, default=Path("."),
                      help="checkout whose models/ and scene_maps/ receive the result")
    demo.add_argument("--quick", action="store_true",
                      help="a few views and epochs: checks the recipe, not the models")
    demo.add_argument("--threads", type=int, default=0, help="torch threads (0: all)")
    demo.set_defaults(func=_train_demo)

    export = sub.add_parser("export", help="export a training run's checkpoint to ONNX, or "
                            "an exported model to INT8")
    export.add_argument("run", type=Path, help="run folder of reloc train (with --int8: an "
                        "exported model folder, model.onnx + model.json, or a run folder)")
    export.add_argument("--output", type=Path, required=True, help="folder for model.onnx")
    export.add_argument("--int8", action="store_true",
                        help="static INT8 quantization (onnxruntime), calibrated on "
                             "--calibration")
    export.add_argument("--calibration", type=Path,
                        help="posed-image dataset whose frames (and boxes) calibrate --int8")
    export.add_argument("--calibration-frames", type=int, default=32)
    export.add_argument("--val-every", type=int, default=5,
                        help="calibration skips every n-th view (the ones reloc eval holds out)")
    export.add_argument("--input-size", help="detector runs: export for another input WxH "
                        "(multiples of 4), e.g. 640x480 to see small, far objects at the "
                        "frame's own resolution (4x the FLOPs of 320x240)")
    export.set_defaults(func=_export)

    ev = sub.add_parser("eval", help="evaluate ONNX models on an annotated dataset; "
                        "reloc eval paper: the paper's experiments")
    ev.add_argument("what", nargs="?", choices=["paper"],
                    help="paper: the paper's experiments on the project's worlds (with "
                         "--output DIR [--quick]; resumes)")
    ev.add_argument("--quick", action="store_true", help="paper: a few frames (checks the code)")
    ev.add_argument("--map", type=Path, help="scene map JSON")
    ev.add_argument("--dataset", type=Path, help="annotated dataset JSON")
    ev.add_argument("--detector", type=Path, help="detector model.onnx (default: the map's)")
    ev.add_argument("--predictor", type=Path, help="predictor model.onnx (default: the map's)")
    ev.add_argument("--val-every", type=int, default=5,
                    help="evaluate every n-th view (training held these out; default 5)")
    ev.add_argument("--report", type=Path, help="also write the report (JSON) here")
    ev.add_argument("--output", type=Path, help="paper: the folder of paper.md, paper.json, "
                    "the plots and each experiment (for a plain eval, the old spelling of "
                    "--report)")
    ev.set_defaults(func=_eval)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True, help="annotated dataset (reloc map annotate)")
    p.add_argument("--map", required=True, help="the scene map the annotations come from")
    p.add_argument("--output", type=Path, required=True, help="run folder (resumed if present)")
    p.add_argument("--val-every", type=int, default=5, help="hold out every n-th view")
    p.add_argument("--seed", type=int, default=0, help="seeds the weights and the draws")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or epoch lines")
    p.add_argument("--allow-unfit", action="store_true",
                   help="exit 0 even when the model is not fit to serve (it is still "
                        "announced and recorded in model.json)")
    p.add_argument("--no-progress", action=deprecated("--quiet", "store_true"), dest="quiet",
                   help=argparse.SUPPRESS)  # the old spelling of --quiet


def _threads(n: int) -> None:
    import torch

    if n > 0:
        torch.set_num_threads(n)


def _train_predictor(args: argparse.Namespace) -> int:
    from training.train_predictor import PredictorConfig, train_predictor

    _threads(args.threads)
    config = PredictorConfig(args.dataset, args.map, args.epochs, args.size, args.backbone,
                             args.batch, args.lr, val_every=args.val_every, seed=args.seed,
                             min_epoch_items=args.min_epoch_items)
    return _finish(train_predictor(config, args.output, not args.quiet),
                   args.output / "ellipse_net" / "model.onnx", args.allow_unfit)


def _finish(last: dict[str, Any], model: Path, allow_unfit: bool = False) -> int:
    """Print the last metrics and where the model went; :data:`UNFIT` if it is unfit."""
    from training.runs import quality_warnings

    json.dump(last, sys.stdout, indent=2)
    sys.stdout.write("\n")
    sys.stderr.write(f"model: {model}\n")
    return UNFIT if quality_warnings(last) and not allow_unfit else 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise ValueError(f"--input-size must be WxH, got {text!r}") from exc
    if w <= 0 or h <= 0 or w % 4 or h % 4:
        raise ValueError(f"--input-size {text}: width and height must be positive multiples "
                         "of 4 (the heads' stride), e.g. 320x240")
    return w, h


def _train_detector(args: argparse.Namespace) -> int:
    from training.train_detector import DetectorTrainConfig, train_detector

    _threads(args.threads)
    w, h = _size(args.input_size)
    config = DetectorTrainConfig(args.dataset, args.map, args.epochs, w, h, batch=args.batch,
                                 lr=args.lr, val_every=args.val_every, seed=args.seed,
                                 arch=args.arch, min_epoch_items=args.min_epoch_items,
                                 zoom_min=args.zoom_min, balance=args.balance,
                                 mosaic=args.mosaic)
    return _finish(train_detector(config, args.output, not args.quiet),
                   args.output / "detector" / "model.onnx", args.allow_unfit)


def _train_demo(args: argparse.Namespace) -> int:
    from training.demo import DemoOptions, build_demo

    _threads(args.threads)
    report = build_demo(DemoOptions.quick() if args.quick else DemoOptions(), args.work,
                        args.install)
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


def _export(args: argparse.Namespace) -> int:
    from training.export.from_run import export_run

    if not args.int8:
        size = None if args.input_size is None else _size(args.input_size)
        path = export_run(args.run, args.output, size)
        sys.stderr.write(f"wrote {path}\n")
        return 0
    from training.export.quantize import quantize

    if args.calibration is None:
        raise ValueError("--int8 needs --calibration DATASET (frames to calibrate on)")
    source = args.run
    if not (source / "model.onnx").exists():  # a run folder: export the float model first
        source = args.output / "float"
        export_run(args.run, source)
    path = quantize(source, args.calibration, args.output, args.calibration_frames,
                    args.val_every)
    sys.stderr.write(f"wrote {path}\n")
    return 0


def _eval(args: argparse.Namespace) -> int:
    if args.what == "paper":
        from training.paper import run_paper

        if args.output is None:
            raise ValueError("reloc eval paper needs --output DIR")
        doc = run_paper(args.output, args.quick)
        sys.stderr.write(f"wrote {args.output / 'paper.md'} ({len(doc['experiments'])} "
                         f"experiments, {doc['seconds_this_run']:.0f} s)\n")
        return 0
    from training.evaluate import EvalOptions, run_evaluation

    if args.map is None or args.dataset is None:
        raise ValueError("reloc eval needs --map and --dataset (or: reloc eval paper)")
    report = run_evaluation(args.map, args.dataset, args.detector, args.predictor,
                            EvalOptions(val_every=args.val_every))
    text = json.dumps(report, indent=2) + "\n"
    target = args.report
    if target is None and args.output is not None:
        sys.stderr.write("note: reloc eval --output FILE is deprecated and will go in a later "
                         "release; use --report FILE\n")
        target = args.output
    if target:
        target.write_text(text)
    sys.stdout.write(text)
    return 0

"""The image pipeline's time per stage and memory, on the bundled demo scene and sample frame.

Run: ``make bench-pipeline``. Writes ``bench/results/pipeline.{json,md}``.

* per-stage medians (detect, ellipses = crops + one predictor call, pose) of
  ``Localizer.localize`` on ``examples/demo_frame.jpg``, with ONNX Runtime on 1 and on 2
  intra-op threads, in the same run;
* the predictor's time per call for 1–16 crops (why a frame's crops go in one call);
* the resident memory the demo models add once loaded (``/proc/self/statm``);
* each model's FLOPs per call (counted from its ONNX graph: 2 per multiply-add of every
  ``Conv``, ``ConvTranspose``, ``MatMul`` and ``Gemm``, shapes by ONNX Runtime's symbolic
  inference), its time per call and the GFLOP/s it achieves, next to this CPU's measured
  peak (:func:`flop_table`), same threads, same run — the distance to the hardware as a
  ratio.
  ``--model NAME=PATH:SHAPE`` adds a model (e.g. an INT8 one; SHAPE like ``1x3x240x320``);
  ``--previous REV`` adds the demo models committed at a git revision (``5b411eb`` holds
  the 3.4 GFLOP-a-frame networks the lite ones replaced);
* each step of a frame on its own (:func:`breakdown_table`): decode, colour, letterbox,
  networks, post-processing, crops, ellipse decoding, pose.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.common import as_served, median_seconds, write_results
from service.geometry.camera import CameraIntrinsics
from service.inference.preprocess import read_image
from service.pipeline.localizer import LocalizeQuery, Localizer
from service.pipeline.models import load_scene_models, warm_up
from service.scene.scene_map import load_scene_map

COMMAND = "make bench-pipeline"
MAKE_PREVIOUS = "5b411eb"  # the revision `make bench-pipeline` compares against
ROOT = Path(__file__).resolve().parents[1]


def rss_mib() -> float:
    """Resident memory of this process (MiB)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def stage_table(frames: int) -> tuple[list[dict[str, Any]], float]:
    """Per-stage medians for 1 and 2 threads, and the memory the models add."""
    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    request = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
    c = request["camera"]
    camera = CameraIntrinsics(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"])
    image = read_image(ROOT / "examples" / "demo_frame.jpg", cv2.IMREAD_UNCHANGED)
    rows, added = [], 0.0
    for threads in (1, 2):
        before = rss_mib()
        models = load_scene_models(scene, threads)
        warm_up(models)
        if threads == 1:
            added = rss_mib() - before
        localizer = Localizer({scene.name: scene}, models={scene.name: models})
        query = LocalizeQuery(camera, None, scene.name, image=image)
        stages: dict[str, list[float]] = {}
        for _ in range(frames):
            start = time.perf_counter()
            result = localizer.localize(query)
            stages.setdefault("total", []).append(1e3 * (time.perf_counter() - start))
            for name, ms in result.timings_ms.items():
                stages.setdefault(name, []).append(ms)
        rows.append({"threads": threads, "detections": len(result.ellipses),
                     **{f"{k}_ms": statistics.median(v) for k, v in stages.items()}})
    return rows, added


def breakdown_table(frames: int) -> list[dict[str, Any]]:
    """Each step of an image frame on its own, one ONNX thread: median ms over ``frames``.

    Decode (JPEG → BGR), colour conversion, the detector's input (letterbox, format), its
    network, its post-processing (peaks to frame boxes), the predictor's crops, its network,
    the ellipses' decoding, and the pose stage — what a frame costs a core, step by step.
    """
    from service.inference.detector import decode_boxes_scores_labels
    from service.inference.preprocess import to_rgb

    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    models = load_scene_models(scene, 1)
    warm_up(models)
    detector, predictor = models.detector, models.predictor
    assert detector is not None and predictor is not None
    data = np.frombuffer((ROOT / "examples" / "demo_frame.jpg").read_bytes(), np.uint8)
    bgr = read_image(ROOT / "examples" / "demo_frame.jpg")
    rgb = to_rgb(bgr)
    x, _ = detector.input_tensor(rgb)
    feeds = {detector.model.input_names[0]: x}
    raw = detector.model.run(feeds, detector.output_order)
    boxes = detector.detect(rgb).boxes
    crops = predictor.crops(rgb, boxes)[0]
    request = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
    c = request["camera"]
    camera = CameraIntrinsics(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"])
    localizer = Localizer({scene.name: scene}, models={scene.name: models})
    query = LocalizeQuery(camera, None, scene.name, image=bgr)

    def ms(fn: Any) -> float:
        fn()
        times = []
        for _ in range(frames):
            start = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - start))
        return statistics.median(times)

    def post() -> None:
        decode_boxes_scores_labels(raw)

    def decode_heads() -> None:
        predictor.predict_heads(rgb, boxes)

    steps = [("decode the JPEG", ms(lambda: cv2.imdecode(data, cv2.IMREAD_UNCHANGED))),
             ("to RGB", ms(lambda: to_rgb(bgr))),
             ("detector input: letterbox, uint8 NHWC", ms(lambda: detector.input_tensor(rgb))),
             ("detector network", ms(lambda: detector.model.run(feeds, detector.output_order))),
             ("detector outputs to frame boxes", ms(post)),
             (f"predictor crops ({len(boxes)})", ms(lambda: predictor.crops(rgb, boxes))),
             ("predictor network", ms(lambda: predictor.model.run({"crops": crops})))]
    whole_heads = ms(decode_heads)
    steps.append(("ellipses decoded (heads to image ellipses)",
                  max(0.0, whole_heads - steps[-1][1] - steps[-2][1])))
    pose = statistics.median([localizer.localize(query).timings_ms["pose"]
                              for _ in range(frames)])
    steps.append(("pose (search, refinement, checks)", pose))
    total = ms(lambda: localizer.localize(query))
    rows = [{"step": name, "ms": value} for name, value in steps]
    rows.append({"step": "whole frame (Localizer.localize, the image decoded by the caller)",
                 "ms": total})
    return rows


def batch_table() -> list[dict[str, Any]]:
    """Predictor time per call and per crop for 1, 4, 8 and 16 crops (2 threads)."""
    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    predictor = load_scene_models(scene, 2).predictor
    assert predictor is not None
    image = cv2.cvtColor(read_image(ROOT / "examples" / "demo_frame.jpg", cv2.IMREAD_COLOR),
                         cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    rows = []
    for n in (1, 4, 8, 16):
        xy = rng.uniform([50, 50], [550, 400], (n, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(40, 90, (n, 2))], 1)
        seconds = median_seconds(partial(predictor.predict_heads, image, boxes), repeats=5)
        rows.append({"crops": n, "ms_per_call": 1e3 * seconds,
                     "ms_per_crop": 1e3 * seconds / n})
    return rows


def graph_flops(path: Path, shape: tuple[int, ...]) -> float:
    """FLOPs of one call of an ONNX model whose (single image-like) input has ``shape``."""
    import onnx
    from onnxruntime.tools.symbolic_shape_infer import SymbolicShapeInference

    model = onnx.load(str(path))
    graph_input = model.graph.input[0]
    for dim, value in zip(graph_input.type.tensor_type.shape.dim, shape, strict=True):
        dim.ClearField("dim_param")
        dim.dim_value = value
    # ONNX Runtime's symbolic inference also resolves shapes computed in the graph (the
    # detector's Resize targets), which onnx's own inference leaves unknown.
    model = SymbolicShapeInference.infer_shapes(model, auto_merge=True)
    shapes: dict[str, list[int]] = {}
    for info in [*model.graph.input, *model.graph.value_info, *model.graph.output]:
        dims = [d.dim_value for d in info.type.tensor_type.shape.dim]
        shapes[info.name] = dims
    for init in model.graph.initializer:
        shapes[init.name] = list(init.dims)
    flops = 0.0
    for node in model.graph.node:
        if node.op_type in ("Conv", "ConvTranspose"):
            out, w = shapes.get(node.output[0]), shapes.get(node.input[1])
            if out and w and all(out):
                # weight (Cout, Cin/groups, kh, kw) [Conv] or (Cin, Cout/groups, kh, kw)
                per_output = float(np.prod(w[1:])) if node.op_type == "Conv" else float(
                    w[0] * np.prod(w[2:]) / max(out[1], 1))
                flops += 2.0 * float(np.prod(out)) * per_output
        elif node.op_type in ("MatMul", "Gemm"):
            a, out = shapes.get(node.input[0]), shapes.get(node.output[0])
            if a and out and all(out):
                flops += 2.0 * float(np.prod(out)) * a[-1]
    return flops


def _conv_model() -> bytes:
    """An ONNX graph of one 3×3, 256 → 256 channel convolution on 56 × 56 (3.7 GFLOP)."""
    from onnx import TensorProto, helper, numpy_helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 256, 56, 56])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 256, 56, 56])
    w = numpy_helper.from_array(np.random.default_rng(0).standard_normal(
        (256, 256, 3, 3)).astype(np.float32) * 0.01, "w")
    node = helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])
    graph = helper.make_graph([node], "conv", [x], [y], initializer=[w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return bytes(model.SerializeToString())


def _cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def _session(model: bytes | str, threads: int) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def _input_shape(path: Path, batch: int = 8) -> tuple[int, ...]:
    """The model's declared input shape, a symbolic (batch) dimension set to ``batch``."""
    import onnxruntime as ort

    shape = ort.InferenceSession(str(path)).get_inputs()[0].shape
    return tuple(d if isinstance(d, int) else batch for d in shape)


def previous_models(rev: str, into: Path) -> list[tuple[str, Path, tuple[int, ...]]]:
    """The demo's two models as committed at git revision ``rev``, extracted into ``into``."""
    import subprocess

    out = []
    for name, label in (("detector", "detector"), ("predictor", "predictor, 8 crops")):
        blob = subprocess.run(["git", "show", f"{rev}:models/demo/{name}/model.onnx"],
                              cwd=ROOT, check=True, capture_output=True).stdout
        path = into / f"{name}-{rev}.onnx"
        path.write_bytes(blob)
        out.append((f"{label} at {rev}", path, _input_shape(path)))
    return out


def _feed(path: Path, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """A random input of ``shape`` in the model's declared type.

    uint8 pixels for the exported NHWC models, float32 values in [0, 1] for older exports.
    """
    import onnxruntime as ort

    kind = ort.InferenceSession(str(path)).get_inputs()[0].type
    if kind == "tensor(uint8)":
        return rng.integers(0, 256, shape, dtype=np.uint8)
    return rng.uniform(0, 1, shape).astype(np.float32)


def flop_table(extra: list[tuple[str, Path, tuple[int, ...]]], rounds: int = 7
               ) -> dict[str, Any]:
    """Peak and each model's FLOPs, time and GFLOP/s, for 1 and 2 threads.

    The peak is one large 3×3 convolution (256 → 256 channels on 56 × 56) in ONNX Runtime —
    its best-performing kernel here, ahead of its MatMul (512³–2048³ were tried). This
    machine's speed drifts by up to 1.6× within a minute, so the peak and the models take
    turns: each of ``rounds`` rounds times the peak and every model once (median of 3
    calls each), and a model's share of the peak is the median of its per-round shares.
    """
    rng = np.random.default_rng(0)
    demo = ROOT / "models" / "demo"
    models = [("detector", demo / "detector" / "model.onnx", _input_shape(demo / "detector" /
                                                                          "model.onnx")),
              ("predictor, 8 crops", demo / "predictor" / "model.onnx",
               _input_shape(demo / "predictor" / "model.onnx")), *extra]
    conv_flops = 2.0 * 256 * 256 * 9 * 56 * 56
    x_conv = rng.standard_normal((1, 256, 56, 56)).astype(np.float32)
    out: dict[str, Any] = {"peak": {}, "models": []}
    rows: list[dict[str, Any]] = []
    for name, path, shape in models:
        rows.append({"model": name, "path": str(path.relative_to(ROOT)) if
                     path.is_relative_to(ROOT) else path.name,
                     "input": "x".join(map(str, shape)), "gflop": graph_flops(path, shape) / 1e9,
                     "feed": _feed(path, shape, rng), "path_obj": path})
    for threads in (1, 2):
        conv = _session(_conv_model(), threads)
        sessions = [_session(str(r["path_obj"]), threads) for r in rows]
        peaks: list[float] = []
        times: list[list[float]] = [[] for _ in rows]
        shares: list[list[float]] = [[] for _ in rows]
        for _ in range(rounds):
            peak = conv_flops / median_seconds(partial(conv.run, None, {"x": x_conv}),
                                               repeats=3) / 1e9
            peaks.append(peak)
            for i, (row, session) in enumerate(zip(rows, sessions, strict=True)):
                feed = {session.get_inputs()[0].name: row["feed"]}
                seconds = median_seconds(partial(session.run, None, feed), repeats=3)
                times[i].append(seconds)
                shares[i].append(row["gflop"] / seconds / peak)
        out["peak"][threads] = statistics.median(peaks)
        for i, row in enumerate(rows):
            seconds = statistics.median(times[i])
            row[f"ms_{threads}"] = 1e3 * seconds
            row[f"gflops_{threads}"] = row["gflop"] / seconds
            row[f"of_peak_{threads}"] = statistics.median(shares[i])
    for row in rows:
        row.pop("feed")
        row.pop("path_obj")
    out["models"] = rows
    out["rounds"] = rounds
    return out


def markdown(stages: list[dict[str, Any]], added: float, batches: list[dict[str, Any]],
             frames: int, flops: dict[str, Any], breakdown: list[dict[str, Any]]) -> str:
    networks = sum(r["ms"] for r in breakdown if "network" in r["step"])
    whole = breakdown[-1]["ms"] + breakdown[0]["ms"]
    lines = [f"## Each step of a frame, one ONNX thread (median of {frames} calls)", "",
             "| step | ms |", "|---|---:|"]
    lines += [f"| {r['step']} | {r['ms']:.2f} |" for r in breakdown]
    lines += ["", f"The two networks are {networks:.1f} ms of the {whole:.1f} ms a frame costs "
              f"one core with its JPEG decode ({100 * networks / whole:.0f} %).", "",
              f"## Per stage on the sample frame (median of {frames} calls)", "",
             "| ONNX threads | detections | detect ms | ellipses ms | pose ms | total ms |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in stages:
        lines.append(f"| {r['threads']} | {r['detections']} | {r['detect_ms']:.1f} | "
                     f"{r['ellipses_ms']:.1f} | {r['pose_ms']:.1f} | {r['total_ms']:.1f} |")
    one, two = stages
    lines += ["", f"Two threads vs one, same run: detect ×{one['detect_ms'] / two['detect_ms']:.2f}"
              f", ellipses ×{one['ellipses_ms'] / two['ellipses_ms']:.2f} faster.", "",
              f"The demo's two models add {added:.0f} MiB of resident memory once loaded and "
              "warmed up (one thread).", "",
              "## Predictor: one call for all the crops of a frame (2 threads)", "",
              "| crops | ms per call | ms per crop |", "|---:|---:|---:|"]
    lines += [f"| {r['crops']} | {r['ms_per_call']:.2f} | {r['ms_per_crop']:.2f} |"
              for r in batches]
    peak = flops["peak"]
    lines += ["", "## FLOPs and the distance to the hardware", "",
              f"Peak measured in the same run, taking turns with the models "
              f"({flops['rounds']} rounds; the share is the median of the per-round shares): "
              f"a float32 3×3 256→256 convolution on 56×56 in ONNX Runtime (its best kernel "
              f"here, ahead of its MatMul), median {peak[1]:.1f} GFLOP/s on 1 thread, "
              f"{peak[2]:.1f} on 2 (the CPU: {_cpu_name()}). INT8 models count the same "
              "FLOPs (as multiply-adds) and may pass the float peak.", "",
              "| model | input | GFLOP per call | ms (1 thread) | GFLOP/s | of peak | "
              "ms (2 threads) | GFLOP/s | of peak |", "|---|---|---:|---:|---:|---:|---:|---:|"
              "---:|"]
    for r in flops["models"]:
        lines.append(f"| {r['model']} | {r['input']} | {r['gflop']:.3f} | {r['ms_1']:.2f} | "
                     f"{r['gflops_1']:.1f} | {100 * r['of_peak_1']:.0f} % | {r['ms_2']:.2f} | "
                     f"{r['gflops_2']:.1f} | {100 * r['of_peak_2']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="calls per configuration")
    parser.add_argument("--model", action="append", default=[], metavar="NAME=PATH:SHAPE",
                        help="another ONNX model for the FLOP table (repeatable)")
    parser.add_argument("--previous", metavar="REV",
                        help="also time the demo models committed at this git revision")
    args = parser.parse_args(argv)
    as_served()
    scratch = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    extra = previous_models(args.previous, scratch) if args.previous else []
    for spec in args.model:
        name, rest = spec.split("=", 1)
        path, shape = rest.rsplit(":", 1)
        extra.append((name, Path(path).resolve(), tuple(int(v) for v in shape.split("x"))))
    stages, added = stage_table(args.frames)
    breakdown = breakdown_table(args.frames)
    batches = batch_table()
    flops = flop_table(extra)
    text = markdown(stages, added, batches, args.frames, flops, breakdown)
    shutil.rmtree(scratch, ignore_errors=True)
    command = COMMAND if args.previous == MAKE_PREVIOUS and not args.model else " ".join(
        [".venv/bin/python -m bench.pipeline",
         *([f"--previous {args.previous}"] if args.previous else []),
         *(f"--model {m}" for m in args.model)])
    path = write_results("pipeline", command, {"stages": stages, "models_rss_mib": added,
                                               "breakdown": breakdown,
                                               "predictor_batches": batches, "flops": flops},
                         text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

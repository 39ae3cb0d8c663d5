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
  ``--model NAME=PATH:SHAPE`` adds a model (e.g. an INT8 one; SHAPE like ``1x3x240x320``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.common import median_seconds, write_results
from service.geometry.camera import CameraIntrinsics
from service.pipeline.localizer import LocalizeQuery, Localizer
from service.pipeline.models import load_scene_models, warm_up
from service.scene.scene_map import load_scene_map

COMMAND = "make bench-pipeline"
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
    image = cv2.imread(str(ROOT / "examples" / "demo_frame.jpg"), cv2.IMREAD_UNCHANGED)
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


def batch_table() -> list[dict[str, Any]]:
    """Predictor time per call and per crop for 1, 4, 8 and 16 crops (2 threads)."""
    scene = load_scene_map(ROOT / "scene_maps" / "demo.json")
    predictor = load_scene_models(scene, 2).predictor
    assert predictor is not None
    image = cv2.cvtColor(cv2.imread(str(ROOT / "examples" / "demo_frame.jpg")),
                         cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    rows = []
    for n in (1, 4, 8, 16):
        xy = rng.uniform([50, 50], [550, 400], (n, 2))
        boxes = np.concatenate([xy, xy + rng.uniform(40, 90, (n, 2))], 1)
        seconds = median_seconds(lambda b=boxes: predictor.predict_heads(image, b), repeats=5)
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
    models = [("detector", ROOT / "models" / "demo" / "detector" / "model.onnx", (1, 3, 240, 320)),
              ("predictor, 8 crops", ROOT / "models" / "demo" / "predictor" / "model.onnx",
               (8, 3, 128, 128)), *extra]
    conv_flops = 2.0 * 256 * 256 * 9 * 56 * 56
    x_conv = rng.standard_normal((1, 256, 56, 56)).astype(np.float32)
    out: dict[str, Any] = {"peak": {}, "models": []}
    rows = []
    for name, path, shape in models:
        rows.append({"model": name, "path": str(path.relative_to(ROOT)) if
                     path.is_relative_to(ROOT) else path.name,
                     "input": "x".join(map(str, shape)), "gflop": graph_flops(path, shape) / 1e9,
                     "feed": rng.uniform(0, 1, shape).astype(np.float32), "path_obj": path})
    for threads in (1, 2):
        conv = _session(_conv_model(), threads)
        sessions = [_session(str(r["path_obj"]), threads) for r in rows]
        peaks: list[float] = []
        times: list[list[float]] = [[] for _ in rows]
        shares: list[list[float]] = [[] for _ in rows]
        for _ in range(rounds):
            peak = conv_flops / median_seconds(lambda s=conv: s.run(None, {"x": x_conv}),
                                               repeats=3) / 1e9
            peaks.append(peak)
            for i, (row, session) in enumerate(zip(rows, sessions, strict=True)):
                feed = {session.get_inputs()[0].name: row["feed"]}
                seconds = median_seconds(lambda s=session, f=feed: s.run(None, f), repeats=3)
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
             frames: int, flops: dict[str, Any]) -> str:
    lines = [f"## Per stage on the sample frame (median of {frames} calls)", "",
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
    args = parser.parse_args(argv)
    extra = []
    for spec in args.model:
        name, rest = spec.split("=", 1)
        path, shape = rest.rsplit(":", 1)
        extra.append((name, Path(path).resolve(), tuple(int(v) for v in shape.split("x"))))
    stages, added = stage_table(args.frames)
    batches = batch_table()
    flops = flop_table(extra)
    text = markdown(stages, added, batches, args.frames, flops)
    command = " ".join([COMMAND, *(f"--model {m}" for m in args.model)])
    path = write_results("pipeline", command, {"stages": stages, "models_rss_mib": added,
                                               "predictor_batches": batches, "flops": flops},
                         text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

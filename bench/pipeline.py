"""The image pipeline's time per stage and memory, on the bundled demo scene and sample frame.

Run: ``make bench-pipeline``. Writes ``bench/results/pipeline.{json,md}``.

* per-stage medians (detect, ellipses = crops + one predictor call, pose) of
  ``Localizer.localize`` on ``examples/demo_frame.jpg``, with ONNX Runtime on 1 and on 2
  intra-op threads, in the same run;
* the predictor's time per call for 1–16 crops (why a frame's crops go in one call);
* the resident memory the demo models add once loaded (``/proc/self/statm``).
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


def markdown(stages: list[dict[str, Any]], added: float, batches: list[dict[str, Any]],
             frames: int) -> str:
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
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="calls per configuration")
    args = parser.parse_args(argv)
    stages, added = stage_table(args.frames)
    batches = batch_table()
    text = markdown(stages, added, batches, args.frames)
    path = write_results("pipeline", COMMAND, {"stages": stages, "models_rss_mib": added,
                                               "predictor_batches": batches}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

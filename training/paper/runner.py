"""``reloc eval paper``: every experiment, resumable, then ``paper.json`` and ``paper.md``.

Each experiment is a function of a :class:`~training.paper.context.Context` returning a
JSON-able result; the runner stores each in ``DIR/experiments/NAME.json`` as it finishes (a
second run skips those) and writes ``DIR/paper.json`` (``{"experiments": {NAME: {...}}}``),
``DIR/paper.md`` and PNG plots (``DIR/paper/*.png``, linked from ``paper.md`` as
``paper/...``, so that the three can be copied into ``bench/results/`` as they are).
``--quick`` uses a few frames: it checks the code, not the method. Every result holds its
``splits`` (the train and test frame ids, disjoint) and the ``machine`` it ran on (results
run before that field have none; ``paper.json``'s own ``machine`` is the last run's).
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from training.paper import demo, room
from training.paper.context import Context
from training.paper.measures import whole_mask_boxes
from training.paper.report import markdown

EXPERIMENTS: dict[str, Callable[[Context], dict[str, Any]]] = {
    "position_prior_2deg": demo.position_prior_2deg, "full_6dof": demo.full_6dof,
    "box_noise": demo.box_noise, "mask_fit": demo.mask_fit,
    "new_configuration": demo.new_configuration,
    "near_far_easy": room.near_far_easy, "near_far_easy_seeds": room.near_far_easy_seeds,
    "near_far_hard": room.near_far_hard,
    "near_far_hard_seeds": room.near_far_hard_seeds,
    "near_far_hard_balanced": room.near_far_hard_balanced,
    "near_far_hard_mosaic": room.near_far_hard_mosaic,
    "near_far_hard_mosaic75": room.near_far_hard_mosaic75,
    "ellipsoid_choice": demo.ellipsoid_choice,
    "ellipsoid_choice_seeds": demo.ellipsoid_choice_seeds,
    "demo_seeds": demo.demo_seeds,
}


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
    ctx = demo.prepare(output, quick)
    results: dict[str, dict[str, Any]] = {}
    for name, experiment in EXPERIMENTS.items():
        path = output / "experiments" / f"{name}.json"
        if path.exists():
            results[name] = json.loads(path.read_text())
            continue
        t0 = time.perf_counter()
        result = experiment(ctx)
        result.setdefault("splits", demo.demo_split(len(ctx.frames)))
        result["seconds"] = round(time.perf_counter() - t0, 1)
        result["machine"] = _machine()  # the CPU changes between sessions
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
           "median_objects_per_frame": statistics.median([len(whole_mask_boxes(im))
                                                          for im in ctx.frames])}
    (output / "paper.json").write_text(json.dumps(doc, indent=2) + "\n")
    (output / "paper.md").write_text(markdown(results, quick))
    return doc

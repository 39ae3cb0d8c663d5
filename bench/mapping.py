"""Map building on mesh-shaped objects: which ellipsoid fit is closest in 3D, and what tells.

Run: ``make bench-mapping`` (``--quick``: 2 worlds). Writes ``bench/results/mapping.{json,md}``.

The review found that refining the ellipsoid on its boxes fits the boxes better but moves it
away from the true one on real objects (objects are not ellipsoids; four boxes leave depth
and the split between axes loose). This measures it on the project's own synthetic worlds,
where the truth is known:

* worlds: rendered tabletops (5–8 mesh objects each — pybullet's and primitive meshes, none
  an ellipsoid), 60 hemisphere views;
* boxes: each object's *mask* boxes in 4 well-seen views spread around it (what
  ``reloc synth boxes`` picks), clean or with detector-style noise (each corner moved by
  N(0, 3 % of the box size));
* reference: the mesh's ellipsoid — centre, axes directions and axis ratios from the
  second moments of its convex hull's solid (the silhouettes, hence the boxes, depend only on
  the hull), one overall scale chosen so that its projected boxes best match the mask boxes
  over *all* the object's well-seen views (~10–40);
* methods: Rubino's closed form alone; refined on the boxes (the former default); refined
  with a prior toward the closed form (spreads on the axes' log, the rotation and the
  centre); either of those or the closed form, whichever predicts the mapping views better
  when each is left out in turn (leave-one-out box IoU, what ``reloc map build`` can
  compute on a user's own boxes); each scored by 3D IoU with the reference, by the box IoU
  of the 4 boxes it was fitted to, and by the box IoU in the held-out well-seen views (the
  views not used) — the figure that should track 3D accuracy, unlike the fit.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import write_results
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.iou import box_iou
from service.scene.dataset import PosedImage, load_dataset
from tooling.mapping.build import (
    BoxAnnotation,
    BuildOptions,
    MapBuildError,
    ShapePrior,
    build_scene_map,
    projected_boxes,
)

COMMAND = "make bench-mapping"

#: The fits compared: name -> build options.
PRIOR = ShapePrior(0.1, np.radians(10), 0.05)
METHODS: dict[str, BuildOptions] = {
    "closed form": BuildOptions(refine=False),
    "refined": BuildOptions(shape_prior=None),
    "refined, prior 10 %/10°/5 %": BuildOptions(shape_prior=PRIOR),
    "refined, prior 20 %/20°/10 % (the default)": BuildOptions(),
    "refined or closed, by held-out IoU": BuildOptions(shape_prior=None, select=True),
    "prior 10 %/10°/5 % or closed, by held-out IoU": BuildOptions(shape_prior=PRIOR,
                                                                   select=True),
}


@dataclass
class ObjectCase:
    """One object of one world: its reference, mapping boxes and held-out boxes."""

    world: int
    object_id: int
    label: str
    reference: Ellipsoid
    mapping: list[BoxAnnotation]
    held_out: list[tuple[str, np.ndarray]]


def _scaled_to_boxes(e: Ellipsoid, images: list[PosedImage], boxes: np.ndarray) -> Ellipsoid:
    """The same ellipsoid scaled (one factor, 0.5–1.2 by 0.5 %) to best fit the boxes."""
    best, best_iou = e, -1.0
    for s in np.arange(0.5, 1.2, 0.005):
        trial = Ellipsoid(e.center, e.axes * s, e.R)
        iou = float(np.nanmean(box_iou(projected_boxes(trial, images), boxes)))
        if iou > best_iou:
            best, best_iou = trial, iou
    return best


def world_cases(seed: int, root: Path, views: int, noise: float) -> list[ObjectCase]:
    """Render world ``seed`` and prepare its objects (mapping boxes with ``noise``)."""
    from tooling.synth import tabletop
    from tooling.synth.boxes import BoxOptions, spread_directions, well_seen_views
    from tooling.synth.world import RenderOptions, generate, hull_ellipsoid, world_vertices

    out = root / f"world{seed}"
    if not (out / "dataset.json").exists():
        options = tabletop.TabletopOptions(num_views=views, seed=seed)
        generate(tabletop.build_world(options), tabletop.views(options),
                 RenderOptions(640, 480, 580.0, seed=seed), out, progress=False)
    world = json.loads((out / "world.json").read_text())
    images = {im.file_name: im for im in load_dataset(out / "dataset.json")}
    seen = well_seen_views(out / "dataset.json", world, BoxOptions())
    vertices = world_vertices(out, world)
    rng = np.random.default_rng(seed + 1000)
    cases = []
    for obj in world["objects"]:
        oid = obj["object_id"]
        views_all = seen.get(oid, [])
        best = max((v[3] for v in views_all), default=0.0)
        whole = [v for v in views_all if v[3] >= 0.9 * best]
        if len(whole) < 8:
            continue
        mesh_e = hull_ellipsoid(vertices[oid])
        all_images = [images[v[0]] for v in whole]
        all_boxes = np.array([v[1] for v in whole], dtype=float)
        reference = _scaled_to_boxes(mesh_e, all_images, all_boxes)
        directions = np.array([v[2] for v in whole])
        chosen = spread_directions(directions, 4)  # as reloc synth boxes picks them
        mapping = []
        for i in chosen:
            box = np.asarray(whole[i][1], dtype=float)
            size = np.r_[box[2:] - box[:2], box[2:] - box[:2]]
            box = box + rng.normal(scale=noise, size=4) * size
            mapping.append(BoxAnnotation(whole[i][0], obj["label"], oid,
                                         (box[0], box[1], box[2], box[3])))
        held = [(whole[i][0], np.asarray(whole[i][1], dtype=float))
                for i in range(len(whole)) if i not in chosen]
        cases.append(ObjectCase(seed, oid, obj["label"], reference, mapping, held))
    return cases


def evaluate(cases: list[ObjectCase], images: dict[int, dict[str, PosedImage]],
             options: BuildOptions, seed: int) -> list[dict[str, Any]]:
    """Per object: 3D IoU with the reference, fit box IoU, held-out box IoU."""
    rng = np.random.default_rng(seed)
    rows: list[dict[str, Any]] = []
    for case in cases:
        ims = images[case.world]
        try:
            scene, reports, _ = build_scene_map(list(ims.values()), case.mapping, "b", options)
        except MapBuildError:
            rows.append({"world": case.world, "object_id": case.object_id, "failed": True})
            continue
        e = scene.ellipsoids[0]
        held_images = [ims[name] for name, _ in case.held_out]
        held_boxes = np.stack([b for _, b in case.held_out])
        held = np.nan_to_num(box_iou(projected_boxes(e, held_images), held_boxes))
        rows.append({"world": case.world, "object_id": case.object_id, "label": case.label,
                     "iou_3d": e.volume_iou(case.reference, rng),
                     "fit_box_iou": float(np.mean(reports[0].box_iou)),
                     "held_out_box_iou": float(np.mean(held)), "held_out_views": len(held),
                     "axes_ratio": (np.sort(e.axes) / np.sort(case.reference.axes)).tolist(),
                     "failed": False})
    return rows


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if not r["failed"]]

    def med(key: str) -> float:
        return float(statistics.median(r[key] for r in ok)) if ok else float("nan")

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in ok])) if ok else float("nan")

    return {"objects": len(rows), "failed": len(rows) - len(ok),
            "median_iou_3d": med("iou_3d"), "mean_iou_3d": mean("iou_3d"),
            "mean_fit_box_iou": mean("fit_box_iou"),
            "mean_held_out_box_iou": mean("held_out_box_iou")}


def _tracking(per_method: dict[str, list[dict[str, Any]]]) -> dict[str, float]:
    """How often each figure ranks two methods' fits of one object as 3D IoU does."""
    names = list(per_method)
    agree = {"fit_box_iou": [0, 0], "held_out_box_iou": [0, 0]}
    count = len(per_method[names[0]])
    for k in range(count):
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                a, b = per_method[names[i]][k], per_method[names[j]][k]
                if a["failed"] or b["failed"] or abs(a["iou_3d"] - b["iou_3d"]) < 0.01:
                    continue
                truth = a["iou_3d"] > b["iou_3d"]
                for key in agree:
                    agree[key][0] += (a[key] > b[key]) == truth
                    agree[key][1] += 1
    return {k: v[0] / v[1] if v[1] else float("nan") for k, v in agree.items()}


def markdown(tables: dict[str, dict[str, Any]], worlds: int) -> str:
    lines = [f"## Ellipsoid fits on mesh objects ({worlds} rendered tabletops, 4 mask boxes "
             "per object)", "",
             "3D IoU with the mesh's ellipsoid (see the module docstring); box IoU of the 4 "
             "fitted boxes and of the held-out well-seen views.", "",
             "| boxes | method | objects | failed | median 3D IoU | mean 3D IoU | "
             "mean fit box IoU | mean held-out box IoU |", "|---|---|---:|---:|---:|---:|---:|"
             "---:|"]
    for noise, table in tables.items():
        for name, s in table["summary"].items():
            lines.append(f"| {noise} | {name} | {s['objects']} | {s['failed']} | "
                         f"{s['median_iou_3d']:.3f} | {s['mean_iou_3d']:.3f} | "
                         f"{s['mean_fit_box_iou']:.3f} | {s['mean_held_out_box_iou']:.3f} |")
    lines += ["", "Which figure tracks 3D accuracy: over every object and every two methods "
              "whose 3D IoU differ by >= 0.01, how often the figure ranks them the same way.",
              "", "| boxes | fit box IoU | held-out box IoU |", "|---|---:|---:|"]
    for noise, table in tables.items():
        t = table["tracking"]
        lines.append(f"| {noise} | {100 * t['fit_box_iou']:.0f} % | "
                     f"{100 * t['held_out_box_iou']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 worlds, not 6")
    parser.add_argument("--work", type=Path, help="keep the rendered worlds here (reused)")
    args = parser.parse_args(argv)
    worlds = 2 if args.quick else 6
    root = args.work or Path(tempfile.mkdtemp(prefix="reloc-bench-mapping-"))
    tables: dict[str, dict[str, Any]] = {}
    for label, noise in (("mask boxes", 0.0), ("mask boxes + 3 % noise", 0.03)):
        cases: list[ObjectCase] = []
        for seed in range(worlds):
            cases += world_cases(seed, root, 60, noise)
        images = {s: {im.file_name: im for im in load_dataset(root / f"world{s}" /
                                                              "dataset.json")}
                  for s in range(worlds)}
        per_method = {name: evaluate(cases, images, options, 0)
                      for name, options in METHODS.items()}
        tables[label] = {"summary": {n: _summary(r) for n, r in per_method.items()},
                         "tracking": _tracking(per_method), "objects": per_method}
    text = markdown(tables, worlds)
    path = write_results("mapping", COMMAND + (" --quick" if args.quick else ""),
                         {"worlds": worlds, "tables": tables}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

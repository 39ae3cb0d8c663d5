"""Geometry throughput: ellipse IoU pairs per second and ellipsoid projections per second.

Run: ``make bench-geometry`` (or ``.venv/bin/python -m bench.geometry``). Writes
``bench/results/geometry.{json,md}``.

Reference point measured in the same run: IoU by rasterizing both ellipses on a 64×64 grid
over the union of their boxes (what one writes in numpy without the exact method), with its
error against the exact value.
"""

from __future__ import annotations

import argparse
from functools import partial
from typing import Any

import numpy as np

from bench.common import median_seconds, write_results
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import project_ellipsoids
from service.geometry.iou import ellipse_iou, ellipse_iou_matrix
from tooling.cameras import VGA, look_at, random_ellipses, random_ellipsoids

COMMAND = "make bench-geometry"


def overlapping_pairs(rng: np.random.Generator, n: int) -> tuple[Ellipse, Ellipse]:
    """Pairs whose centres are within a few px: the expensive, crossing case."""
    a = random_ellipses(rng, n, spread=200, max_axis=60)
    b = Ellipse(a.center + rng.normal(scale=10, size=(n, 2)), rng.uniform(5, 60, (n, 2)),
                rng.uniform(-np.pi, np.pi, n))
    return a, b


def raster_iou(e1: Ellipse, e2: Ellipse, grid: int = 64) -> np.ndarray:
    """Batched raster IoU on a grid×grid lattice over each pair's union box."""
    b1, b2 = e1.box(), e2.box()
    lo, hi = np.minimum(b1[:, :2], b2[:, :2]), np.maximum(b1[:, 2:], b2[:, 2:])
    u = (np.arange(grid) + 0.5) / grid
    gx = lo[:, None, 0] + u * (hi[:, 0] - lo[:, 0])[:, None]
    gy = lo[:, None, 1] + u * (hi[:, 1] - lo[:, 1])[:, None]
    pts = np.stack(np.broadcast_arrays(gx[:, :, None], gy[:, None, :]), -1).reshape(len(gx), -1, 2)
    in1 = e1.normalized_radius(pts) < 1
    in2 = e2.normalized_radius(pts) < 1
    return np.asarray(np.sum(in1 & in2, 1) / np.maximum(np.sum(in1 | in2, 1), 1))


def bench_iou(rng: np.random.Generator, quick: bool) -> dict[str, object]:
    sizes = [1, 16, 256, 4096] if quick else [1, 16, 256, 4096, 16384]
    rows = []
    for n in sizes:
        a, b = overlapping_pairs(rng, n)
        t = median_seconds(partial(ellipse_iou, a, b))
        rows.append({"pairs": n, "seconds_per_call": t, "pairs_per_second": n / t})
    a, b = overlapping_pairs(rng, 4096)
    t_exact = median_seconds(lambda: ellipse_iou(a, b))
    t_raster = median_seconds(lambda: raster_iou(a, b), repeats=3)
    err = np.abs(raster_iou(a, b) - ellipse_iou(a, b))
    # A RANSAC-like scoring call: 8 detections against 12 projected ellipsoids in one image.
    dets, objs = random_ellipses(rng, 8, spread=600), random_ellipses(rng, 12, spread=600)
    t_matrix = median_seconds(lambda: ellipse_iou_matrix(dets, objs))
    return {"batched": rows,
            "vs_raster64": {"pairs": 4096, "exact_seconds": t_exact, "raster_seconds": t_raster,
                            "speedup": t_raster / t_exact,
                            "raster_abs_error_median": float(np.median(err)),
                            "raster_abs_error_max": float(err.max())},
            "matrix_8x12": {"seconds": t_matrix}}


def bench_projection(rng: np.random.Generator, quick: bool) -> list[dict[str, float]]:
    cam_from_world = look_at(np.array([3.0, 0.5, 1.0]), np.zeros(3))
    rows = []
    for n in [1, 12, 1000] if quick else [1, 12, 1000, 100000]:
        ellipsoids = random_ellipsoids(rng, n, extent=0.5)
        t = median_seconds(partial(project_ellipsoids, ellipsoids, VGA.K, cam_from_world))
        rows.append({"ellipsoids": n, "seconds_per_call": t, "ellipsoids_per_second": n / t})
    return rows


def markdown(iou: dict[str, Any], proj: list[dict[str, float]]) -> str:
    lines = ["## Ellipse IoU (exact, batched)", "",
             "| pairs per call | µs per call | pairs / s |", "|---:|---:|---:|"]
    for r in iou["batched"]:
        lines.append(f"| {r['pairs']} | {r['seconds_per_call'] * 1e6:.1f} | "
                     f"{r['pairs_per_second']:,.0f} |")
    v = iou["vs_raster64"]
    lines += ["", f"Same run, 4096 overlapping pairs: exact {v['exact_seconds'] * 1e3:.1f} ms, "
              f"64×64 raster {v['raster_seconds'] * 1e3:.1f} ms (exact is {v['speedup']:.1f}× "
              f"faster); raster error median {v['raster_abs_error_median']:.1e}, "
              f"max {v['raster_abs_error_max']:.1e}.",
              f"8 detections × 12 projected ellipsoids (one scoring call): "
              f"{iou['matrix_8x12']['seconds'] * 1e6:.0f} µs.", "",
              "## Ellipsoid projection (batched)", "",
              "| ellipsoids per call | µs per call | ellipsoids / s |", "|---:|---:|---:|"]
    for r in proj:
        lines.append(f"| {r['ellipsoids']} | {r['seconds_per_call'] * 1e6:.1f} | "
                     f"{r['ellipsoids_per_second']:,.0f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller batches, fewer sizes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    iou, proj = bench_iou(rng, args.quick), bench_projection(rng, args.quick)
    text = markdown(iou, proj)
    path = write_results("geometry", COMMAND + (" --quick" if args.quick else ""),
                         {"iou": iou, "projection": proj}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

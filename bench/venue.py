"""A thousand-object venue: the pose with and without a ``location_prior``.

Run: ``make bench-venue`` (~2 min). Writes ``bench/results/venue.{json,md}``.

The venue of ``tooling/venue.py``: 1000 objects, 25 labels (~40 of each) on shelf rows
over 30 × 30 m; frames from the aisles see 5–12 of them, ready ellipses with 1 px noise. Each
frame is posed without a prior and with a 5 m prior whose centre is the true camera centre
moved by up to 5 m (uniform in the ball), each with the guided minimal samples (the default)
and without them. Right = within 10 cm and 5°; answered wrong = a pose answered that is not
right. The pose stage's time is ``estimate_pose`` alone.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from bench.common import as_served, write_results
from service.geometry.rigid import rotation_angle_deg
from service.pose.estimate import estimate_pose, pairs_in_reach
from service.pose.scoring import candidate_pairs
from service.pose.types import LocationPrior, PoseOptions
from tooling.venue import VenueFrame, make_venue, venue_frame

COMMAND = "make bench-venue"


def _in_ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    d = rng.normal(size=3)
    return np.asarray(radius * rng.uniform() ** (1 / 3) * d / np.linalg.norm(d))


def run(frames: list[VenueFrame], radius: float | None, seed: int, guided: bool = True
        ) -> dict[str, Any]:
    """Right and wrong shares, median error, median / max time and median candidate pairs."""
    rng = np.random.default_rng(seed)
    options = PoseOptions(guided=guided)
    right, wrong, errors, times, pairs = 0, 0, [], [], []
    for f in frames:
        truth = f.cam_from_world
        location = None if radius is None else LocationPrior(
            truth.origin_of_b_in_a + _in_ball(rng, radius), radius)
        candidates = candidate_pairs(f.problem)
        pairs.append(len(candidates) if location is None
                     else len(pairs_in_reach(f.problem, candidates, location)))
        start = time.perf_counter()
        report = estimate_pose(f.problem, options, location=location)
        times.append(time.perf_counter() - start)
        if report.success:
            e = float(np.linalg.norm(report.cam_from_world.origin_of_b_in_a
                                     - truth.origin_of_b_in_a))
            if e < 0.10 and rotation_angle_deg(report.cam_from_world.R, truth.R) < 5.0:
                right += 1
                errors.append(e)
            else:
                wrong += 1
    return {"prior_radius_m": radius, "guided": guided, "frames": len(frames),
            "right": right / len(frames), "answered_wrong": wrong / len(frames),
            "median_position_m_right": statistics.median(errors) if errors else None,
            "median_ms": 1e3 * statistics.median(times), "max_ms": 1e3 * max(times),
            "median_pairs": statistics.median(pairs)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    as_served()
    rng = np.random.default_rng(args.seed)
    venue = make_venue(rng)
    frames = [venue_frame(rng, venue) for _ in range(args.frames)]
    # Unguided, then guided, on each prior: the same frames, one after the other.
    rows = [run(frames, radius, args.seed, guided) for radius in (None, 5.0)
            for guided in (False, True)]
    lines = [f"## Venue: 1000 objects, 25 labels, 30 × 30 m ({args.frames} frames, 5–12 "
             "objects seen, 1 px)", "",
             "Guided: minimal samples only among pairs that can be true together (depth "
             "from size, `service/pose/consistency.py`); unguided: drawn among all "
             "(`PoseOptions(guided=False)`).", "",
             "| prior | samples | right % | answered wrong % | median position error (right "
             "ones) | median pose ms | max ms | median candidate pairs |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        err = r["median_position_m_right"]
        lines.append(f"| {'none' if r['prior_radius_m'] is None else '5 m'} | "
                     f"{'guided' if r['guided'] else 'unguided'} | {100 * r['right']:.0f} | "
                     f"{100 * r['answered_wrong']:.0f} | "
                     f"{'—' if err is None else f'{100 * err:.2f} cm'}"
                     f" | {r['median_ms']:.0f} | {r['max_ms']:.0f} | {r['median_pairs']:.0f} |")
    text = "\n".join(lines) + "\n"
    path = write_results("venue", COMMAND, {"rows": rows}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

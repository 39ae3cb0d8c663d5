"""AR sessions: right and wrong shares under each pair of spread limits, over many seeds.

The evidence behind the default limits (``MAX_POSITION_STD_M``, ``MAX_ORIENTATION_STD_DEG``
of :mod:`service.pose.session.align`): every genuine session of ``make bench-session``'s
generator aligned once with no limits, then refused by each pair of limits in turn. A limit
only refuses an answer (``align_session`` checks it on the answer alone), so the limited
verdicts follow from the unlimited answers.

Run: ``make bench-session-limits`` (the bundled maps' 200 sessions each of seeds 0-1 and the
venue's 100 walks each of seeds 0-9, with and without ``session_up``; ``--quick`` for seed
0 and 20 sessions). Writes ``bench/results/session_limits.{json,md}``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from bench.common import as_served, write_results
from bench.session import DRIFT_DEG, DRIFT_M, ROOT, TIGHT_LIMITS, Session, limited_shares
from service.pose.session import MAX_ORIENTATION_STD_DEG, MAX_POSITION_STD_M, align_session
from service.pose.session.frames import SessionReport
from service.scene.scene_map import load_scene_map
from tooling.venue import VenueWalk, make_venue

COMMAND = "make bench-session-limits"
#: The pairs of limits (m, deg) compared: wider ones, the defaults, and the 95 % client's.
LIMITS = [(0.05, 2.0), (0.04, 2.0), (0.035, 2.0), (0.04, 1.6), (0.03, 1.2),
          (MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG), TIGHT_LIMITS]


def _answers(bundled_seeds: list[int], venue_seeds: list[int], n: int, up: bool
             ) -> dict[str, list[tuple[SessionReport, Session | VenueWalk]]]:
    """Every genuine session's answer with no limits, per case (``bundled``, ``venue``)."""
    out: dict[str, list[tuple[SessionReport, Session | VenueWalk]]] = {"bundled": [],
                                                                       "venue": []}
    for seed in bundled_seeds:
        for name in ("tabletop", "demo"):
            scene = load_scene_map(ROOT / "scene_maps" / f"{name}.json")
            rng = np.random.default_rng(seed)
            for s in [Session(scene, rng) for _ in range(n)]:
                out["bundled"].append((align_session(s.frames, s.session_up if up else None,
                                                     None, None, math.inf, math.inf), s))
    for seed in venue_seeds:
        venue = make_venue(np.random.default_rng(seed))
        rng = np.random.default_rng(seed + 1)
        for w in [VenueWalk(venue, rng, DRIFT_M, DRIFT_DEG) for _ in range(n // 2)]:
            out["venue"].append((align_session(w.frames, w.session_up if up else None, None,
                                               w.location, math.inf, math.inf), w))
    return out


def run(bundled_seeds: list[int], venue_seeds: list[int], n: int) -> list[dict[str, Any]]:
    """One row per pair of limits (and one with none): right and wrong per case."""
    answers = {up: _answers(bundled_seeds, venue_seeds, n, up) for up in (True, False)}
    rows = []
    for limits in [*LIMITS, (math.inf, math.inf)]:
        row: dict[str, Any] = {"max_position_std_m": limits[0],
                               "max_orientation_std_deg": limits[1]}
        for up in (True, False):
            for case, runs in answers[up].items():
                key = f"{case}_{'up' if up else 'none'}"
                row[key] = dict(zip(("right", "wrong"), limited_shares(runs, limits), strict=True),
                                sessions=len(runs))
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]], bundled_seeds: list[int], venue_seeds: list[int]
             ) -> str:
    """The table of :func:`run`."""
    first = rows[0]
    lines = ["## AR sessions: right / wrong (%) under each pair of spread limits", "",
             f"Every genuine session answered with no limits, then refused by each pair: "
             f"{first['bundled_up']['sessions']} sessions of the bundled maps (seeds "
             f"{', '.join(map(str, bundled_seeds))}), {first['venue_up']['sessions']} venue "
             f"walks (seeds {', '.join(map(str, venue_seeds))}), with and without "
             "`session_up`. Right = the last camera within 5 cm and 2°; wrong = answered, "
             "farther. The defaults are marked.", "",
             "| limits | venue, up | venue, none | bundled, up | bundled, none |",
             "|---|---|---|---|---|"]
    for r in rows:
        pos, rot = r["max_position_std_m"], r["max_orientation_std_deg"]
        name = "none" if math.isinf(pos) else f"{100 * pos:g} cm, {rot:g}°"
        if (pos, rot) == (MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG):
            name += " (default)"
        cells = [f"{100 * r[k]['right']:.1f} / {100 * r[k]['wrong']:.1f}"
                 for k in ("venue_up", "venue_none", "bundled_up", "bundled_none")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """``make bench-session-limits``."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="seed 0 and 20 sessions a map, 10 walks")
    args = parser.parse_args(argv)
    as_served()
    bundled, venue, n = ([0], [0], 20) if args.quick else ([0, 1], list(range(10)), 200)
    rows = run(bundled, venue, n)
    print(write_results("session_limits", COMMAND + (" --quick" if args.quick else ""),
                        {"limits": rows}, markdown(rows, bundled, venue)))


if __name__ == "__main__":
    main()

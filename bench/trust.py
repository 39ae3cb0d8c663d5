"""Trust: how often the pose is wrong when the evidence cannot decide, and right when it can.

Run: ``make bench-trust`` (seconds; ``--quick`` for fewer frames). Writes
``bench/results/trust.{json,md}``.

Frames are views of the bundled maps (``scene_maps/tabletop.json``, ``scene_maps/demo.json``)
as their mapping cameras saw them: from above the table, 0.35–0.9 m away, 25–70° of
elevation, roll within ±20°; the ellipses are the exact projections of the map's ellipsoids
with 1 px of noise on centres and axes, for every object seen whole. On the same frames:

* genuine inputs: nothing, an exact orientation, gravity (all objects), gravity with only two;
* inputs that cannot be trusted, each of them once a hostile review's finding:
  the detections mirrored left-right (a selfie camera; the layout seen from below the table is
  exactly that) or top-bottom, gravity with its sign flipped, an exact orientation 180° or 20°
  off in yaw, two detections with their labels swapped (with the true gravity).

Each cell counts the frames answered ``right`` (within 10 cm and 5° of the truth), answered
``wrong`` (localized, but farther) and refused, with the refusal reasons. A wrong answer to a
hostile input is the defect; the genuine rows show what the checks cost. The last two
columns are the same frames with the checks off (``PoseOptions(verify=False)``: no rival,
label-blind or prior-free search; the significance test and the plausibility checks, the
map's floor included, stay): the rates before the checks, on the same frames.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import as_served, write_results
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.pose.estimate import estimate_pose
from service.pose.types import PoseOptions, PoseProblem, PoseReport
from service.scene.scene_map import load_scene_map
from tooling.views import Frame, frames_of, mirrored

COMMAND = "make bench-trust"
ROOT = Path(__file__).resolve().parents[1]
def _yawed(f: Frame, degrees: float) -> np.ndarray:
    """The true ``world_from_cam`` turned by ``degrees`` about the map's up."""
    turn = Rotation.from_rotvec(np.radians(degrees) * f.scene.up).as_matrix()
    return np.asarray(turn @ f.cam_from_world.R.T)


def _swapped(f: Frame) -> tuple[PoseProblem, np.ndarray] | None:
    """Two detections of different labels with their labels swapped, and the gravity."""
    labels = f.labels
    for i in range(len(labels)):
        for j in range(i + 1, len(labels)):
            if labels[i] != labels[j]:
                keep = np.array([i, j])
                return (f.problem(f.ellipses[keep], labels[keep][::-1].copy()), f.gravity)
    return None


#: name -> (hostile?, what to run on a frame: problem, orientation prior, gravity; None: skip)
Case = Callable[[Frame], tuple[PoseProblem, Any, Any] | None]
CASES: dict[str, tuple[bool, Case]] = {
    "genuine, nothing": (False, lambda f: (f.problem(), None, None)),
    "genuine, exact orientation": (False, lambda f: (f.problem(), f.cam_from_world.R.T, None)),
    "genuine, gravity": (False, lambda f: (f.problem(), None, f.gravity)),
    "genuine, gravity, two objects": (False, lambda f: (
        f.problem(f.ellipses[:2], f.labels[:2]), None, f.gravity)),
    "mirrored left-right": (True, lambda f: (f.problem(mirrored(f.ellipses, True)), None,
                                             None)),
    "mirrored top-bottom": (True, lambda f: (f.problem(mirrored(f.ellipses, False)), None,
                                             None)),
    "gravity sign flipped": (True, lambda f: (f.problem(), None, -f.gravity)),
    "orientation 180° off in yaw": (True, lambda f: (f.problem(), _yawed(f, 180.0), None)),
    "orientation 20° off in yaw": (True, lambda f: (f.problem(), _yawed(f, 20.0), None)),
    "two labels swapped, gravity": (True, lambda f: None if (s := _swapped(f)) is None
                                    else (s[0], None, s[1])),
}


def _verdict(report: PoseReport, truth: Rigid3) -> str:
    """``right``, ``wrong`` or the refusal reason."""
    if not report.success:
        return str(report.failure_reason)
    pose = report.cam_from_world
    error = float(np.linalg.norm(pose.inverse().t - truth.inverse().t))
    return "right" if error < 0.10 and rotation_angle_deg(pose.R, truth.R) < 5.0 else "wrong"


def trust_table(n: int, seed: int) -> list[dict[str, Any]]:
    """Every case on the same ``n`` frames of each bundled map."""
    rows = []
    for name in ("tabletop", "demo"):
        scene = load_scene_map(ROOT / "scene_maps" / f"{name}.json")
        frames = frames_of(scene, n, np.random.default_rng(seed))
        for case, (hostile, make) in CASES.items():
            verdicts: Counter[str] = Counter()
            unchecked: Counter[str] = Counter()
            for f in frames:
                made = make(f)
                if made is None:
                    continue
                problem, prior, gravity = made
                verdicts[_verdict(estimate_pose(problem, None, prior, gravity),
                                  f.cam_from_world)] += 1
                unchecked[_verdict(estimate_pose(problem, PoseOptions(verify=False), prior,
                                                 gravity), f.cam_from_world)] += 1
            total = sum(verdicts.values())
            refused = {k: v for k, v in sorted(verdicts.items()) if k not in ("right", "wrong")}
            rows.append({"scene": name, "case": case, "hostile": hostile, "frames": total,
                         "right": verdicts["right"] / max(total, 1),
                         "wrong": verdicts["wrong"] / max(total, 1), "refused": refused,
                         "unchecked_right": unchecked["right"] / max(total, 1),
                         "unchecked_wrong": unchecked["wrong"] / max(total, 1),
                         "floor": scene.floor})
    return rows


def markdown(rows: list[dict[str, Any]], n: int) -> str:
    """The table of :func:`trust_table`."""
    lines = [f"## Trust: {n} views of each bundled map from above (1 px)", "",
             "Right = localized within 10 cm and 5°; wrong = localized farther. A wrong "
             "answer to a hostile input is the defect.", "",
             "| map | input | frames | right | wrong | refused (reasons) | right, checks off "
             "| wrong, checks off |", "|---|---|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        reasons = ", ".join(f"{k} {v}" for k, v in r["refused"].items()) or "-"
        lines.append(f"| {r['scene']} | {r['case']} | {r['frames']} | "
                     f"{100 * r['right']:.0f} % | {100 * r['wrong']:.0f} % | {reasons} | "
                     f"{100 * r['unchecked_right']:.0f} % | {100 * r['unchecked_wrong']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="20 frames a map instead of 60")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    as_served()
    n = 20 if args.quick else 60
    rows = trust_table(n, args.seed)
    print(write_results("trust", COMMAND + (" --quick" if args.quick else ""),
                        {"frames_per_map": n, "rows": rows}, markdown(rows, n)))


if __name__ == "__main__":
    main()

"""Pose accuracy and speed on generated frames, for every solver path and OpenCV's PnP-RANSAC.

Run: ``make bench-pose`` (``--quick`` for fewer frames). Writes ``bench/results/pose.{json,md}``.

Frames come from ``tooling/problems.py``: 10 ellipsoids (semi-axes 4–15 cm, 6 labels, so
labels are shared), cameras at a chosen distance looking at them, exact projections plus
Gaussian noise (px, on centres and axes) and spurious detections with scene labels.

The methods compared:

* ``p1e``: orientation prior = the true ``world_from_cam`` rotation (an ideal IMU);
* ``p1e-2deg``: prior off by a random 2° rotation, refined with a 5° spread;
* ``p3p``: no prior, all detections;
* ``p2e``: no prior, the first two true detections only (zero camera roll, as it assumes);
* ``opencv``: ``cv2.solvePnPRansac`` (SOLVEPNP_AP3P + LM refinement) on the ellipse centres,
  given the *true* association for real detections and a random same-label object for
  spurious ones — more than our methods get, which must find the association themselves.

Each with and without refinement. "Localized" means within 10 cm and 5° of the truth.

The significance table (:mod:`service.pose.significance`) puts, side by side with the test
on (``max_log10_nfa`` -2, the default) and off, how often frames with only 3–5 true
detections among as many spurious ones are answered and right, and how often frames of
random ellipses with the scene's labels (20–256 of them, no prior; with a random prior for
P1E) are answered at all — every such answer is false.

The AR-priors table compares, on the same frames (camera roll up to ±30°, 1 px), what an AR
client can send: nothing, an exact orientation, a compass-noisy one (±2° per Euler angle)
held exact or with its spread (``orientation_sigma_deg`` 3), and gravity alone (exact, or
with 0.5° of noise per axis, the default ``gravity_sigma_deg``). Frames with two objects
compare P2E (zero roll assumed) with gravity; frames with one object show what the
one-object gravity scan answers.

The uncertainty table checks the reported spread (``quality.position_std_m``,
``orientation_std_deg``) against the observed errors over many frames: the ratio of the RMS
error to the RMS reported spread (1 = calibrated; the target is within 1/1.5–1.5).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import as_served, write_results
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.geometry.types import FloatArray
from service.pose.estimate import estimate_pose
from service.pose.types import PoseOptions, PoseProblem
from tooling.problems import Scene, SceneOptions, make_ellipsoid_scene, subset

COMMAND = "make bench-pose"

Method = Callable[[Scene, bool, np.random.Generator], Rigid3 | None]


def _ours(scene: Scene, refine: bool, problem: PoseProblem | None = None,
          prior: Any = None, sigma_deg: float = 0.0) -> Rigid3 | None:
    options = PoseOptions(refine=refine, orientation_prior_sigma_deg=sigma_deg)
    report = estimate_pose(problem or scene.problem, options, prior)
    return report.cam_from_world if report.success else None


def p1e(scene: Scene, refine: bool, rng: np.random.Generator) -> Rigid3 | None:
    return _ours(scene, refine, prior=scene.cam_from_world.R.T)


def p1e_noisy(scene: Scene, refine: bool, rng: np.random.Generator) -> Rigid3 | None:
    axis = rng.normal(size=3)
    tilt = Rotation.from_rotvec(np.radians(2.0) * axis / np.linalg.norm(axis)).as_matrix()
    return _ours(scene, refine, prior=scene.cam_from_world.R.T @ tilt, sigma_deg=5.0)


def p3p(scene: Scene, refine: bool, rng: np.random.Generator) -> Rigid3 | None:
    return _ours(scene, refine)


def p2e(scene: Scene, refine: bool, rng: np.random.Generator) -> Rigid3 | None:
    keep = np.flatnonzero(scene.true_match >= 0)[:2]
    return _ours(scene, refine, problem=subset(scene, keep).problem)


def opencv(scene: Scene, refine: bool, rng: np.random.Generator) -> Rigid3 | None:
    p = scene.problem
    match = scene.true_match.copy()
    for i in np.flatnonzero(match < 0):
        same = np.flatnonzero(p.object_labels == p.detection_labels[i])
        match[i] = rng.choice(same)
    world = p.ellipsoids.center[match].astype(np.float64)
    image = p.ellipses.center.astype(np.float64)
    if len(world) < 4:
        return None
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        world, image, p.K, None, reprojectionError=8.0, iterationsCount=100,
        flags=cv2.SOLVEPNP_AP3P)
    if not ok or inliers is None:
        return None
    if refine:
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(world[idx], image[idx], p.K, None, rvec, tvec)
    R = np.asarray(cv2.Rodrigues(rvec)[0], np.float64)
    return Rigid3(R, np.asarray(tvec[:, 0], np.float64))


METHODS: dict[str, Method] = {"p1e": p1e, "p1e-2deg": p1e_noisy, "p3p": p3p, "p2e": p2e,
                              "opencv": opencv}


def run_cell(method: Method, refine: bool, scenes: list[Scene], seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    pos, rot, times = [], [], []
    for scene in scenes:
        start = time.perf_counter()
        pose = method(scene, refine, rng)
        times.append(time.perf_counter() - start)
        if pose is None:
            pos.append(np.inf)
            rot.append(np.inf)
            continue
        pos.append(float(np.linalg.norm(pose.origin_of_b_in_a
                                        - scene.cam_from_world.origin_of_b_in_a)))
        rot.append(rotation_angle_deg(pose.R, scene.cam_from_world.R))
    pos_a, rot_a = np.array(pos), np.array(rot)
    return {"median_position_m": float(np.median(pos_a)),
            "median_rotation_deg": float(np.median(rot_a)),
            "localized": float(np.mean((pos_a < 0.10) & (rot_a < 5.0))),
            "median_ms": 1e3 * statistics.median(times)}


def scenes_for(n: int, noise: float, outliers: int, distance: tuple[float, float],
               seed: int) -> list[Scene]:
    rng = np.random.default_rng(seed)
    base = SceneOptions(distance=distance, noise_px=noise, num_outliers=outliers, roll_deg=0.0)
    return [make_ellipsoid_scene(rng, replace(base)) for _ in range(n)]


def accuracy_table(n: int, seed: int) -> list[dict[str, Any]]:
    rows = []
    for noise in (0.0, 1.0, 2.0, 4.0):
        for outliers in (0, 1, 2):
            scenes = scenes_for(n, noise, outliers, (1.0, 2.0), seed)
            for name, method in METHODS.items():
                for refine in (False, True):
                    cell = run_cell(method, refine, scenes, seed)
                    rows.append({"method": name, "refine": refine, "noise_px": noise,
                                 "outliers": outliers, **cell})
    return rows


def timing_table(n: int, seed: int, repeats: int = 3) -> list[dict[str, Any]]:
    """8 detections, 2 of them spurious, 2 px noise, cameras at 0.5–3 m.

    The methods take turns on each frame (``repeats`` rounds over all frames), so that the
    machine's drift affects them alike; per method, the median time and the median of the
    per-call ratios to OpenCV on the same frame and round.
    """
    rng = np.random.default_rng(seed + 1)
    scenes: list[Scene] = []
    while len(scenes) < n:
        opts = SceneOptions(distance=(0.5, 3.0), noise_px=2.0, num_outliers=2, min_visible=6)
        scene = make_ellipsoid_scene(rng, opts)
        real = np.flatnonzero(scene.true_match >= 0)
        if len(real) >= 6:
            keep = np.sort(np.r_[real[:6], np.flatnonzero(scene.true_match < 0)])
            scenes.append(subset(scene, keep))
    times: dict[str, list[float]] = {name: [] for name in METHODS}
    for _ in range(repeats):
        for scene in scenes:
            for name, method in METHODS.items():
                start = time.perf_counter()
                method(scene, True, np.random.default_rng(seed))
                times[name].append(time.perf_counter() - start)
    rows = []
    for name, method in METHODS.items():
        cell = run_cell(method, True, scenes, seed)  # accuracy (and a time we do not report)
        ratio = np.array(times[name]) / np.array(times["opencv"])
        rows.append({"method": name, "refine": True, **cell,
                     "median_ms": 1e3 * statistics.median(times[name]),
                     "median_ratio_to_opencv": float(np.median(ratio))})
    return rows


def _answered(problem: PoseProblem, scene: Scene | None, nfa: float, prior: Any = None
              ) -> tuple[bool, bool]:
    """(answered, right) for one frame with the significance threshold ``nfa``.

    With the test off (``nfa`` infinite) the rival checks are off too: what the search alone
    answers.
    """
    report = estimate_pose(problem, PoseOptions(max_log10_nfa=nfa, verify=np.isfinite(nfa)),
                           prior)
    if not report.success or scene is None:
        return report.success, False
    pose, truth = report.cam_from_world, scene.cam_from_world
    right = (np.linalg.norm(pose.origin_of_b_in_a - truth.origin_of_b_in_a) < 0.10
             and rotation_angle_deg(pose.R, truth.R) < 5.0)
    return True, bool(right)


def significance_table(n: int, seed: int) -> list[dict[str, Any]]:
    """Answered / right rates with the a-contrario test on (-2) and off (inf)."""
    thresholds = {"test on": PoseOptions().max_log10_nfa, "test off": float("inf")}
    rows: list[dict[str, Any]] = []
    for k in (3, 4, 5):
        rng = np.random.default_rng(seed + 10 + k)
        frames = []
        for _ in range(n):
            scene = make_ellipsoid_scene(rng, SceneOptions(noise_px=2.0, num_outliers=k,
                                                           min_visible=k))
            real = np.flatnonzero(scene.true_match >= 0)[:k]
            frames.append(subset(scene, np.r_[real, np.flatnonzero(scene.true_match < 0)]))
        for label, nfa in thresholds.items():
            out = [_answered(f.problem, f, nfa) for f in frames]
            rows.append({"frames": f"{k} true + {k} spurious, 2 px", "solver": "no prior",
                         "test": label, "answered": float(np.mean([a for a, _ in out])),
                         "right": float(np.mean([r for _, r in out]))})
    for count, prior in ((20, False), (64, False), (256, False), (20, True)):
        rng = np.random.default_rng(seed + count + prior)
        problems, priors = [], []
        for _ in range(n if count < 256 else max(n // 4, 5)):
            scene = make_ellipsoid_scene(rng, SceneOptions())
            p = scene.problem
            ellipses = Ellipse(rng.uniform([0, 0], [640, 480], (count, 2)),
                               rng.uniform(8, 60, (count, 2)),
                               rng.uniform(-np.pi / 2, np.pi / 2, count))
            problems.append(PoseProblem(ellipses, rng.integers(0, 6, count), p.ellipsoids,
                                        p.object_labels, p.K))
            priors.append(Rotation.random(random_state=rng).as_matrix() if prior else None)
        for label, nfa in thresholds.items():
            answered = [_answered(q, None, nfa, r)[0] for q, r in zip(problems, priors,
                                                                         strict=True)]
            rows.append({"frames": f"{count} random ellipses", "solver":
                         "random prior (P1E)" if prior else "no prior", "test": label,
                         "answered": float(np.mean(answered)), "right": 0.0,
                         "num_frames": len(problems)})
    return rows


def _tilt(rng: np.random.Generator, sigma_deg: float) -> FloatArray:
    """A random rotation (3, 3) with N(0, sigma) degrees about each axis."""
    return Rotation.from_rotvec(np.radians(sigma_deg) * rng.normal(size=3)).as_matrix()


def _compass(rng: np.random.Generator) -> FloatArray:
    """A compass-like error (3, 3): uniform ±2° on each Euler angle."""
    return Rotation.from_euler("xyz", rng.uniform(-2, 2, 3), degrees=True).as_matrix()


def _ar_frames(n: int, count: int | None, seed: int) -> list[Scene]:
    """Frames (n), roll ±30°, 1 px; keep the first ``count`` true detections (None: all)."""
    rng = np.random.default_rng(seed)
    frames: list[Scene] = []
    while len(frames) < n:
        scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=30.0, noise_px=1.0,
                                                       min_visible=count or 4))
        if count is not None:
            real = np.flatnonzero(scene.true_match >= 0)[:count]
            scene = subset(scene, real)
            if len(set(scene.problem.detection_labels.tolist())) < count:
                continue  # distinct labels: the table is about the solvers
        frames.append(scene)
    return frames


#: AR clients' inputs: name -> (orientation prior, its spread, gravity) of a frame.
ArInput = Callable[[Scene, np.random.Generator], tuple[Any, float, Any]]
DOWN = np.array([0.0, 0.0, -1.0])
AR_INPUTS: dict[str, ArInput] = {
    "nothing": lambda s, rng: (None, 0.0, None),
    "exact orientation": lambda s, rng: (s.cam_from_world.R.T, 0.0, None),
    "compass ±2°, held": lambda s, rng: (s.cam_from_world.R.T @ _compass(rng), 0.0, None),
    "compass ±2°, sigma 3°": lambda s, rng: (s.cam_from_world.R.T @ _compass(rng), 3.0, None),
    "gravity": lambda s, rng: (None, 0.0, s.cam_from_world.R @ DOWN),
    "gravity, 0.5° noise": lambda s, rng: (None, 0.0, _tilt(rng, 0.5)
                                        @ s.cam_from_world.R @ DOWN),
}


def _run_ar(frames: list[Scene], make: ArInput, seed: int) -> dict[str, Any]:
    """Median errors, localized rate, median time and the solvers used over the frames."""
    rng = np.random.default_rng(seed)
    pos, rot, times, solvers = [], [], [], set()
    for scene in frames:
        prior, sigma, gravity = make(scene, rng)
        start = time.perf_counter()
        report = estimate_pose(scene.problem, PoseOptions(orientation_prior_sigma_deg=sigma),
                               prior, gravity)
        times.append(time.perf_counter() - start)
        if not report.success:
            pos.append(np.inf)
            rot.append(np.inf)
            continue
        solvers.add(str(report.solver))
        pose, truth = report.cam_from_world, scene.cam_from_world
        pos.append(float(np.linalg.norm(pose.origin_of_b_in_a - truth.origin_of_b_in_a)))
        rot.append(rotation_angle_deg(pose.R, truth.R))
    pos_a, rot_a = np.array(pos), np.array(rot)
    return {"median_position_m": float(np.median(pos_a)),
            "median_rotation_deg": float(np.median(rot_a)),
            "answered": float(np.mean(np.isfinite(pos_a))),
            "localized": float(np.mean((pos_a < 0.10) & (rot_a < 5.0))),
            "median_ms": 1e3 * statistics.median(times), "solvers": sorted(solvers)}


def ar_priors_table(n: int, seed: int) -> list[dict[str, Any]]:
    """Each AR input on the same frames: >= 4 objects, exactly 2, exactly 1."""
    rows = []
    groups = {">= 4 objects": (None, list(AR_INPUTS)),
              "2 objects": (2, ["nothing", "gravity", "gravity, 0.5° noise"]),
              "1 object": (1, ["exact orientation", "gravity", "gravity, 0.5° noise"])}
    for g, (frames_name, (count, inputs)) in enumerate(groups.items()):
        frames = _ar_frames(n, count, seed + 100 + g)
        for name in inputs:
            rows.append({"frames": frames_name, "input": name,
                         **_run_ar(frames, AR_INPUTS[name], seed)})
    return rows


def uncertainty_table(n: int, seed: int) -> list[dict[str, Any]]:
    """RMS error over RMS reported spread, per input and noise (localized frames only)."""
    rows = []
    cases = {"nothing (p3p)": (None, "nothing"), "exact orientation (p1e)":
             (None, "exact orientation"), "compass ±2°, sigma 3°": (None, "compass ±2°, sigma 3°"),
             "gravity, 0.5° noise": (None, "gravity, 0.5° noise"),
             "gravity, 0.5° noise, 2 objects": (2, "gravity, 0.5° noise")}
    for noise in (0.5, 2.0):
        for name, (count, key) in cases.items():
            rng = np.random.default_rng(seed + 200)
            err_p, err_r, std_p, std_r = [], [], [], []
            for _ in range(n):
                scene = make_ellipsoid_scene(rng, SceneOptions(roll_deg=30.0, noise_px=noise,
                                                               min_visible=count or 4))
                if count is not None:
                    scene = subset(scene, np.flatnonzero(scene.true_match >= 0)[:count])
                prior, sigma, gravity = AR_INPUTS[key](scene, rng)
                report = estimate_pose(scene.problem,
                                       PoseOptions(orientation_prior_sigma_deg=sigma), prior,
                                       gravity)
                if not report.success or report.covariance is None:
                    continue
                pose, truth = report.cam_from_world, scene.cam_from_world
                e = float(np.linalg.norm(pose.origin_of_b_in_a - truth.origin_of_b_in_a))
                if e > 0.10:
                    continue  # a wrong association, not noise
                err_p.append(e)
                err_r.append(rotation_angle_deg(pose.R, truth.R))
                std_p.append(report.covariance.position_std_m)
                std_r.append(report.covariance.orientation_std_deg)
            rms = [float(np.sqrt(np.mean(np.square(v)))) for v in (err_p, std_p, err_r, std_r)]
            rows.append({"input": name, "noise_px": noise, "frames": len(err_p),
                         "rms_position_error_m": rms[0], "rms_position_std_m": rms[1],
                         "position_ratio": rms[0] / rms[1],
                         "rms_rotation_error_deg": rms[2], "rms_orientation_std_deg": rms[3],
                         "rotation_ratio": rms[2] / rms[3] if rms[3] > 0 else None})
    return rows


def markdown(acc: list[dict[str, Any]], timing: list[dict[str, Any]], n: int,
             significance: list[dict[str, Any]], ar: list[dict[str, Any]],
             uncertainty: list[dict[str, Any]]) -> str:
    lines = [f"## Accuracy ({n} frames per cell, objects 1–2 m away)", "",
             "median position error (mm) / median rotation error (deg) / localized (%)", "",
             "| noise px | outliers | " + " | ".join(
                 f"{m}{'+ref' if r else ''}" for m in METHODS for r in (False, True)) + " |",
             "|---:|---:|" + "---:|" * (2 * len(METHODS))]
    for noise in (0.0, 1.0, 2.0, 4.0):
        for outliers in (0, 1, 2):
            cells = []
            for m in METHODS:
                for r in (False, True):
                    row = next(x for x in acc if x["method"] == m and x["refine"] == r
                               and x["noise_px"] == noise and x["outliers"] == outliers)
                    cells.append(f"{1e3 * row['median_position_m']:.3g} / "
                                 f"{row['median_rotation_deg']:.2g} / "
                                 f"{100 * row['localized']:.0f}")
            lines.append(f"| {noise:g} | {outliers} | " + " | ".join(cells) + " |")
    lines += ["", "## Time per frame (8 detections, 2 spurious, 2 px noise, 0.5–3 m, refined)",
              "", "Methods take turns on each frame, 3 rounds; the ratio is the median of the "
              "per-call ratios to OpenCV on the same frame and round.", "",
              "| method | median ms | × OpenCV | localized % | median position mm |",
              "|---|---:|---:|---:|---:|"]
    for row in timing:
        lines.append(f"| {row['method']} | {row['median_ms']:.2f} | "
                     f"{row['median_ratio_to_opencv']:.2f} | {100 * row['localized']:.0f} | "
                     f"{1e3 * row['median_position_m']:.3g} |")
    lines += ["", "## Significance: answers on weak and on random evidence", "",
              "Answered = the pose was returned as localized; right = within 10 cm and 5° "
              "(random frames have no right answer). Test on = `max_log10_nfa` -2 (default).",
              "", "| frames | prior | test | answered % | right % |", "|---|---|---|---:|---:|"]
    for row in significance:
        lines.append(f"| {row['frames']} | {row['solver']} | {row['test']} | "
                     f"{100 * row['answered']:.0f} | {100 * row['right']:.0f} |")
    lines += ["", f"## AR priors ({n} frames per group, roll ±30°, 1 px)", "",
              "Every input on the same frames. Localized = within 10 cm and 5°.", "",
              "| frames | input | median position mm | median rotation deg | answered % | "
              "localized % | median ms | solvers |", "|---|---|---:|---:|---:|---:|---:|---|"]
    for row in ar:
        lines.append(f"| {row['frames']} | {row['input']} | "
                     f"{1e3 * row['median_position_m']:.3g} | {row['median_rotation_deg']:.2g} "
                     f"| {100 * row['answered']:.0f} | {100 * row['localized']:.0f} | "
                     f"{row['median_ms']:.2f} | {', '.join(row['solvers'])} |")
    lines += ["", f"## Uncertainty calibration ({n} frames per row, roll ±30°)", "",
              "RMS of the observed error over RMS of the reported 1-sigma spread "
              "(`quality.position_std_m`, `orientation_std_deg`); 1 = calibrated. An exact "
              "orientation prior reports 0° (the rotation is the prior's).", "",
              "| input | noise px | frames | RMS position error mm | RMS position std mm | "
              "ratio | RMS rotation error deg | RMS orientation std deg | ratio |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in uncertainty:
        ratio = row["rotation_ratio"]
        lines.append(f"| {row['input']} | {row['noise_px']:g} | {row['frames']} | "
                     f"{1e3 * row['rms_position_error_m']:.3g} | "
                     f"{1e3 * row['rms_position_std_m']:.3g} | {row['position_ratio']:.2f} | "
                     f"{row['rms_rotation_error_deg']:.2g} | "
                     f"{row['rms_orientation_std_deg']:.2g} | "
                     f"{'—' if ratio is None else f'{ratio:.2f}'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 frames per cell, not 40")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    as_served()
    n = 10 if args.quick else 40
    acc = accuracy_table(n, args.seed)
    timing = timing_table(2 * n, args.seed)
    significance = significance_table(n, args.seed)
    ar = ar_priors_table(n, args.seed)
    uncertainty = uncertainty_table(4 * n, args.seed)
    text = markdown(acc, timing, n, significance, ar, uncertainty)
    path = write_results("pose", COMMAND + (" --quick" if args.quick else ""),
                         {"accuracy": acc, "timing": timing, "significance": significance,
                          "ar_priors": ar, "uncertainty": uncertainty,
                          "frames_per_cell": n}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()

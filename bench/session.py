"""AR sessions: several frames of 1-2 objects aligned together, beside single frames.

Also walks in the thousand-object venue (:class:`tooling.venue.VenueWalk`, with a 5 m
location prior on the last camera).

Run: ``make bench-session`` (``--quick`` for fewer sessions). Writes
``bench/results/session.{json,md}``.

Sessions of the bundled maps (``scene_maps/tabletop.json``, ``scene_maps/demo.json``):
3-8 views from above (those of :func:`tooling.views.frames_of`), each keeping 1-2 of the
objects it sees whole, with 0.5-2 px of ellipse noise (the views' 1 px plus up to 1.5 px more
on centres and axes); a random session frame; the tracker's poses drift as odometry does,
consecutive frames' relative pose off by up to 1 cm and 0.5° (:mod:`tooling.odometry`).
Each session is aligned with ``session_up`` (4 degrees of freedom) and without it (6), and
each of its frames is posed alone without a prior and with gravity, on the same ellipses.
Right: the last frame's camera within 5 cm and 2°; wrong: answered, and farther. Hostile
sessions (every frame mirrored left-right, two labels swapped in every frame, random
ellipses of the map's labels, and ``session_up`` turned 10° from the truth) must not be
answered wrong. Time: the pose stage of one request (``align_session``, the BLAS at the
server's threads), median over the sessions, and over those of 8 frames (each its least of
3 timings, :data:`EIGHT_REPEATS`); and for 8 frames with the other CPUs busy, at one BLAS
thread and at the library's default (:func:`contended`). Last, the bound of a rich request:
venue sessions of 16 frames that each keep every one of the 8-12 objects they see, with no
location prior (:func:`rich`).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from bench.common import as_served, write_results
from service.geometry.ellipse import Ellipse
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.pose.estimate import estimate_pose, mirrored_problem
from service.pose.session import (
    MAX_ORIENTATION_STD_DEG,
    MAX_POSITION_STD_M,
    SessionFrame,
    SessionReport,
    align_session,
)
from service.pose.session.align import _precise
from service.pose.session.fit import _refine_with_drift
from service.pose.session.frames import _Frames
from service.pose.types import LocationPrior, PoseReport
from service.scene.scene_map import SceneMap, load_scene_map
from tooling.odometry import Odometry, drift_step
from tooling.venue import VenueWalk, crowded_session, make_venue
from tooling.views import Frame, frames_of, mirrored

COMMAND = "make bench-session"
#: The tracker's drift per frame, at most (a random walk over the session).
DRIFT_M, DRIFT_DEG = 0.01, 0.5
ROOT = Path(__file__).resolve().parents[1]


#: Each 8-frame session is aligned this many times more, its time the least of them: the
#: computation's, not the shared machine's interference (single timings of the same code put
#: the venue's 8-frame median at 23 and 41 ms in two runs 20 minutes apart).
EIGHT_REPEATS = 2


def _least_time(call: Callable[[], object], first: float) -> float:
    """The least of ``first`` (s) and :data:`EIGHT_REPEATS` more timings of ``call``."""
    best = first
    for _ in range(EIGHT_REPEATS):
        start = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - start)
    return best


#: How far the ``session_up turned`` case turns the session's up (degrees).
TURNED_DEG = 10.0
#: The spread limits of a client that wants its answer within 5 cm and 2° 95 % of the time:
#: those over 1.6, the 95th percentile of a 3-D normal's radius over its 1-sigma radius.
TIGHT_LIMITS = (0.031, 1.23)


class Session:
    """One generated session: its frames, the truth and the session's up."""

    def __init__(self, scene: SceneMap, rng: np.random.Generator) -> None:
        views = frames_of(scene, int(rng.integers(3, 9)), rng)
        session_from_map = Rigid3(Rotation.random(random_state=rng).as_matrix(),
                                  rng.normal(size=3))
        self.scene, self.views, self.frames, self.keep = scene, views, [], []
        self.objects: list[np.ndarray] = []  # the true object of each detection kept
        odometry = Odometry(session_from_map)
        for v in views:
            step = drift_step(rng, DRIFT_M, DRIFT_DEG)
            keep = rng.choice(len(v.objects), size=int(rng.integers(1, 3)), replace=False)
            extra = rng.uniform(0.0, 1.5)
            e = v.ellipses[keep]
            noisy = Ellipse(e.center + rng.normal(0, extra, e.center.shape),
                            np.maximum(e.axes + rng.normal(0, extra, e.axes.shape), 1.0),
                            e.angle)
            self.keep.append((noisy, v.labels[keep]))
            self.objects.append(v.objects[keep])
            self.frames.append(SessionFrame(v.problem(noisy, v.labels[keep]),
                                            odometry.next(v.cam_from_world, step)))
        self.map_from_session = session_from_map.inverse()
        self.session_up = session_from_map.R @ scene.up
        # The same up turned 10° about a horizontal axis of the session: a client's wrong
        # gravity, which the evidence must refuse (no random draw: the sessions stay those
        # of earlier runs).
        side = np.cross(self.session_up, session_from_map.R[:, 0] + session_from_map.R[:, 1])
        self.turned_up = Rotation.from_rotvec(np.radians(TURNED_DEG) * side
                                              / np.linalg.norm(side)).apply(self.session_up)
        self.last_truth = views[-1].cam_from_world.inverse()  # map_from_cam of the last frame

    def genuine(self) -> list[SessionFrame]:
        """The session as generated."""
        return self.frames

    def with_problems(self, make: Callable[[Frame, Ellipse, np.ndarray], Any]
                      ) -> list[SessionFrame]:
        """The same session with each frame's problem replaced by ``make(view, e, labels)``."""
        return [SessionFrame(make(v, e, lab), f.session_from_cam) for v, (e, lab), f in
                zip(self.views, self.keep, self.frames, strict=True)]


def _verdict(report: SessionReport, session: Session | VenueWalk
             ) -> tuple[str, float, float]:
    """The verdict, and the last camera's position (m) and rotation (deg) errors.

    The verdict: ``right`` / ``wrong`` / ``gross`` / the refusal; the errors NaN when not
    answered.

    ``right``: within 5 cm and 2°; ``wrong``: farther but within 10 cm and 5° (``make
    bench-venue``'s right); ``gross``: farther still.
    """
    if not report.success or report.map_from_session is None:
        return str(report.failure_reason), float("nan"), float("nan")
    assert report.last_cam_from_map is not None
    est = report.last_cam_from_map.inverse()
    error = float(np.linalg.norm(est.t - session.last_truth.t))
    angle = float(rotation_angle_deg(est.R, session.last_truth.R))
    if error <= 0.05 and angle <= 2.0:
        return "right", error, angle
    return ("wrong" if error <= 0.10 and angle <= 5.0 else "gross"), error, angle


def _single(view: Frame, e: Ellipse, labels: np.ndarray, gravity: bool) -> tuple[str, float]:
    """One frame alone: ``right`` (5 cm, 2°), ``wrong`` or ``refused``, and its time (s)."""
    return _timed(partial(estimate_pose, view.problem(e, labels), None, None,
                          view.gravity if gravity else None), view.cam_from_world)


def _timed(pose: Callable[[], PoseReport], truth: Rigid3) -> tuple[str, float]:
    """A single frame posed by ``pose()``: its :func:`_outcome` and the call's time (s)."""
    start = time.perf_counter()
    report = pose()
    return _outcome(report, truth), time.perf_counter() - start


def _single_shares(key: str, timed: list[tuple[str, float]]) -> dict[str, float]:
    """``{key}_right``, ``{key}_wrong`` and ``{key}_ms`` (the median) of single frames."""
    outcomes = [o for o, _ in timed]
    return {f"{key}_right": outcomes.count("right") / len(outcomes),
            f"{key}_wrong": outcomes.count("wrong") / len(outcomes),
            f"{key}_ms": 1e3 * statistics.median(t for _, t in timed)}


def _outcome(r: PoseReport, truth: Rigid3) -> str:
    """A single frame's ``right`` (5 cm, 2°), ``wrong`` or ``refused`` against the truth."""
    if not r.success:
        return "refused"
    error = np.linalg.norm(r.cam_from_world.inverse().t - truth.inverse().t)
    return "right" if error <= 0.05 and rotation_angle_deg(r.cam_from_world.R,
                                                          truth.R) <= 2 else "wrong"


def _mirrored(view: Frame, e: Ellipse, labels: np.ndarray) -> Any:
    """The frame's detections flipped left-right (a selfie camera)."""
    return view.problem(mirrored(e, True), labels)


def _swapped(view: Frame, e: Ellipse, labels: np.ndarray) -> Any:
    """The frame with its labels turned by one place (a swap when it keeps two)."""
    return view.problem(e, np.roll(labels, 1) if len(set(labels.tolist())) > 1 else labels)


def _random(rng: np.random.Generator) -> Callable[[Frame, Ellipse, np.ndarray], Any]:
    def make(view: Frame, e: Ellipse, labels: np.ndarray) -> Any:
        n = len(labels)
        fake = Ellipse(rng.uniform([40, 40], [600, 440], (n, 2)), rng.uniform(8, 80, (n, 2)),
                       rng.uniform(-np.pi / 2, np.pi / 2, n))
        return view.problem(fake, rng.choice(view.scene.category_ids, n))
    return make


def run(n: int, seed: int) -> list[dict[str, Any]]:
    """Every case on ``n`` sessions of each bundled map."""
    rows = []
    for name in ("tabletop", "demo"):
        scene = load_scene_map(ROOT / "scene_maps" / f"{name}.json")
        rng = np.random.default_rng(seed)
        sessions = [Session(scene, rng) for _ in range(n)]
        fake = _random(rng)
        cases: dict[str, tuple[bool, Callable[[Session], list[SessionFrame]]]] = {
            "genuine": (False, Session.genuine),
            "mirrored left-right": (True, lambda s: s.with_problems(_mirrored)),
            "labels swapped": (True, lambda s: s.with_problems(_swapped)),
            "random ellipses": (True, partial(Session.with_problems, make=fake)),
        }
        cases["session_up turned 10°"] = (True, Session.genuine)
        for case, (hostile, frames_of_case) in cases.items():
            for up in (True, False) if case != "session_up turned 10°" else (True,):
                verdicts, errors, angles, times, eight, ratios = [], [], [], [], [], []
                for s in sessions:
                    frames = frames_of_case(s)
                    given = s.turned_up if case == "session_up turned 10°" else s.session_up
                    start = time.perf_counter()
                    report = align_session(frames, given if up else None)
                    times.append(time.perf_counter() - start)
                    if len(frames) == 8:
                        eight.append(_least_time(partial(align_session, frames,
                                                         given if up else None), times[-1]))
                    verdict, error, angle = _verdict(report, s)
                    verdicts.append(verdict)
                    if verdict in ("right", "wrong", "gross"):
                        errors.append(error)
                        angles.append(angle)
                        if report.position_std_m:
                            ratios.append(error / report.position_std_m)
                row = {"scene": name, "case": case, "hostile": hostile,
                       "session_up": up, "sessions": n,
                       "frames": float(np.mean([len(s.frames) for s in sessions])),
                       **_shares(verdicts),
                       "median_error_cm": 100 * statistics.median(errors) if errors else None,
                       "median_error_deg": statistics.median(angles) if angles else None,
                       "median_ms": 1e3 * statistics.median(times),
                       "median_ms_8_frames": 1e3 * statistics.median(eight) if eight else None,
                       "median_error_over_std": statistics.median(ratios) if ratios else None}
                if case == "genuine":
                    row.update(_by_limits([(align_session(frames_of_case(s), s.session_up
                                                          if up else None, None, None,
                                                          math.inf, math.inf), s)
                                           for s in sessions]))
                    row.update(_evidence_limit(sessions, up))
                    for gravity in (False, True):
                        row.update(_single_shares(
                            "single_gravity" if gravity else "single",
                            [_single(v, e, lab, gravity) for s in sessions
                             for v, (e, lab) in zip(s.views, s.keep, strict=True)]))
                rows.append(row)
    return rows


def limited_shares(runs: list[tuple[SessionReport, Session | VenueWalk]],
                   limits: tuple[float, float]) -> tuple[float, float]:
    """The shares right and wrong (gross included) of ``runs`` under ``limits`` (m, deg).

    ``runs``: each session's report aligned without limits. A limit only refuses answers
    (:func:`~service.pose.session.align_session` checks it on the answer alone, by
    ``_precise``), so the limited verdicts follow from these.
    """
    verdicts = [_verdict(r, s)[0] if r.success and _precise(r, *limits) else "refused"
                for r, s in runs]
    return (verdicts.count("right") / len(runs),
            (verdicts.count("wrong") + verdicts.count("gross")) / len(runs))


def _by_limits(runs: list[tuple[SessionReport, Session | VenueWalk]]) -> dict[str, Any]:
    """Shares right and wrong with no spread limits and with :data:`TIGHT_LIMITS`."""
    out: dict[str, Any] = {}
    for key, limits in (("unlimited", (math.inf, math.inf)), ("tight", TIGHT_LIMITS)):
        out[f"{key}_right"], out[f"{key}_wrong"] = limited_shares(runs, limits)
    return out


def true_matches(data: _Frames, session: Session | VenueWalk) -> list[np.ndarray]:
    """Per frame, each detection's true object as ``data`` indexes its ellipsoids (-1: none).

    ``data``: the session's frames stacked (:meth:`_Frames.of`); an object outside the
    location prior's reach is not among a frame's candidates, so its detection gets -1.
    """
    return [np.array([int(np.flatnonzero(index == o)[0]) if (index == o).any() else -1
                      for o in objects]) for index, objects in
            zip(data.objects, session.objects, strict=True)]


def _evidence_limit(sessions: list[Session] | list[VenueWalk], up: bool) -> dict[str, Any]:
    """Shares right and wrong of the fit from the truth on the true matches.

    The answer's own fit (the tracker's drift refined, :func:`_refine_with_drift`) started
    at the true alignment with every detection matched to its true object: what a search
    that found them would answer. Its wrong answers are the evidence's, not the search's.
    """
    verdicts = []
    for s in sessions:
        data = _Frames.of(s.frames, s.location if isinstance(s, VenueWalk) else None)
        matches = true_matches(data, s)
        axis = data.frames[0].problem.up if up else None
        truth = s.map_from_session
        fit = _refine_with_drift(data, truth.R, truth.t, matches, axis)
        R_cm, t_cm = (v[0] for v in data.drifted(fit.corrections).cameras(
            fit.R[None], fit.t[None], len(data.frames) - 1))
        verdicts.append(_verdict(SessionReport(True, Rigid3.trusted(fit.R, fit.t), None,
                                               last_cam_from_map=Rigid3.trusted(R_cm, t_cm)),
                                 s)[0])
    n = len(verdicts)
    return {"evidence_right": verdicts.count("right") / n,
            "evidence_wrong": (n - verdicts.count("right")) / n}


def _shares(verdicts: list[str]) -> dict[str, Any]:
    """The shares of ``right``, ``wrong`` (answered, not right) and ``gross``, and refusals.

    ``gross``: answered beyond 10 cm or 5° (counted in ``wrong`` too).
    """
    n = len(verdicts)
    return {"right": verdicts.count("right") / n,
            "wrong": (verdicts.count("wrong") + verdicts.count("gross")) / n,
            "gross": verdicts.count("gross") / n,
            "refused": {v: verdicts.count(v) for v in sorted(set(verdicts))
                        if v not in ("right", "wrong", "gross")}}


def run_venue(n: int, seed: int) -> list[dict[str, Any]]:
    """Walks in the thousand-object venue, with the 5 m location prior, with and without up.

    Mirrored walks too (every frame flipped left-right): they must not align. Frames alone:
    each posed with the same prior and gravity.
    """
    venue = make_venue(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    walks = [VenueWalk(venue, rng, DRIFT_M, DRIFT_DEG) for _ in range(n)]
    rows = []
    for case in ("genuine", "mirrored left-right"):
        for up in (True, False):
            verdicts, errors, angles, times, eight, ratios = [], [], [], [], [], []
            for w in walks:
                frames = w.frames if case == "genuine" else [
                    SessionFrame(mirrored_problem(f.problem), f.session_from_cam)
                    for f in w.frames]
                start = time.perf_counter()
                report = align_session(frames, w.session_up if up else None,
                                       location=w.location)
                times.append(time.perf_counter() - start)
                if len(frames) == 8:
                    eight.append(_least_time(partial(
                        align_session, frames, w.session_up if up else None,
                        location=w.location), times[-1]))
                verdict, error, angle = _verdict(report, w)
                verdicts.append(verdict)
                if verdict in ("right", "wrong", "gross"):
                    errors.append(error)
                    angles.append(angle)
                    if report.position_std_m:
                        ratios.append(error / report.position_std_m)
            row = {"scene": "venue (1000 objects, 5 m prior)", "case": case,
                   "hostile": case != "genuine", "session_up": up, "sessions": n,
                   "frames": float(np.mean([len(w.frames) for w in walks])),
                   **_shares(verdicts),
                   "median_error_cm": 100 * statistics.median(errors) if errors else None,
                   "median_error_deg": statistics.median(angles) if angles else None,
                   "median_ms": 1e3 * statistics.median(times),
                   "median_ms_8_frames": 1e3 * statistics.median(eight) if eight else None,
                   "median_error_over_std": statistics.median(ratios) if ratios else None}
            if case == "genuine":
                row.update(_by_limits([(align_session(w.frames, w.session_up if up else None,
                                                      None, w.location, math.inf, math.inf),
                                        w) for w in walks]))
                row.update(_evidence_limit(walks, up))
                for gravity in (False, True):
                    row.update(_single_shares(
                        "single_gravity" if gravity else "single",
                        [_timed(partial(estimate_pose, f.problem, None, None,
                                        truth.R @ np.array([0.0, 0.0, -1.0]) if gravity
                                        else None, LocationPrior(truth.inverse().t, 5.0)),
                                truth)
                         for w in walks for f, truth in zip(w.frames, w.truths, strict=True)]))
            rows.append(row)
    return rows


def contended(n: int, seed: int) -> list[dict[str, Any]]:
    """8-frame sessions of the tabletop timed with the other CPUs busy, as under load.

    A process spins on every CPU but one meanwhile (a server under load computes other
    requests there); each session is aligned with the BLAS at the server's one thread
    (``Settings.blas_threads``) and at the library's default (one per CPU), in turn.
    Returns, with and without ``session_up``, the median time of each and of their
    per-session ratio.
    """
    scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
    rng = np.random.default_rng(seed + 7)
    sessions = [s for s in (Session(scene, rng) for _ in range(8 * n)) if len(s.frames) == 8]
    cpus = len(os.sched_getaffinity(0))
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(cpus - 1)]
    rows = []
    try:
        for up in (True, False):
            times: dict[int, list[float]] = {1: [], cpus: []}
            for s in sessions[:n]:
                for threads in times:
                    with threadpool_limits(limits=threads, user_api="blas"):
                        start = time.perf_counter()
                        align_session(s.frames, s.session_up if up else None)
                        times[threads].append(time.perf_counter() - start)
            rows.append({"session_up": up, "sessions": len(times[1]), "cpus": cpus,
                         "median_ms_one_thread": 1e3 * statistics.median(times[1]),
                         "median_ms_default": 1e3 * statistics.median(times[cpus]),
                         "median_ratio": statistics.median(
                             a / b for a, b in zip(times[1], times[cpus], strict=True))})
    finally:
        for p in spinners:
            p.kill()
            p.wait()
    return rows


def rich(n: int, seed: int) -> list[dict[str, Any]]:
    """Venue sessions as rich as a request may be: 16 frames of 8-12 detections, no prior.

    Each detection has ~40 namesakes in the venue, so the searches see thousands of pairs
    (:data:`service.pose.session.hypotheses.MAX_PLACED` bounds them). Returns, with and without
    ``session_up``, genuine and mirrored left-right (refused, so with ``session_up`` searched
    again at the session's yaws: the costliest request), the sessions' detections and their
    median and largest time.
    """
    venue = make_venue(np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 11)
    sessions = [crowded_session(rng, venue) for _ in range(n)]
    rows = []
    for case in ("genuine", "mirrored left-right"):
        group = sessions if case == "genuine" else [
            [SessionFrame(mirrored_problem(f.problem), f.session_from_cam) for f in frames]
            for frames in sessions]
        for up in (True, False):
            times = []
            for frames in group:
                start_s = time.perf_counter()
                align_session(frames, np.array([0.0, 0.0, 1.0]) if up else None)
                times.append(time.perf_counter() - start_s)
            rows.append({"case": case, "session_up": up, "sessions": n,
                         "detections": statistics.median(
                             sum(f.problem.num_detections for f in frames) for frames in group),
                         "median_ms": 1e3 * statistics.median(times),
                         "max_ms": 1e3 * max(times)})
    return rows


def rich_markdown(rows: list[dict[str, Any]]) -> str:
    """The table of :func:`rich`."""
    lines = ["## A rich request: 16 venue frames of 8-12 detections, no location prior", "",
             "Every detection has ~40 namesakes in the venue; the searches place 512 pairs at "
             "most (`MAX_PLACED`) and keep 2048 agreeing couples at most (`MAX_COUPLES`). "
             "Mirrored sessions are refused, with `session_up` only after a second search "
             "at the session's yaws (`PLACED_SEARCH`).", "",
             "| input | session_up | sessions | detections (median) | ms (median) | "
             "ms (largest) |",
             "|---|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['case']} | {'yes' if r['session_up'] else 'no'} | "
                     f"{r['sessions']} | {r['detections']:.0f} | {r['median_ms']:.0f} | "
                     f"{r['max_ms']:.0f} |")
    return "\n".join(lines) + "\n"


def contended_markdown(rows: list[dict[str, Any]]) -> str:
    """The table of :func:`contended`."""
    lines = ["## Time with the other CPUs busy (tabletop, 8 frames)", "",
             "A spinning process on every CPU but one, as a server under load computes other "
             "requests there; each session aligned with the BLAS at one thread (the server's "
             "`blas_threads`) and at the library's default (one per CPU), in turn.", "",
             "| session_up | sessions | ms, 1 BLAS thread | ms, default | ratio (median) |",
             "|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {'yes' if r['session_up'] else 'no'} | {r['sessions']} | "
                     f"{r['median_ms_one_thread']:.0f} | {r['median_ms_default']:.0f} "
                     f"({r['cpus']} threads) | {r['median_ratio']:.2f} |")
    return "\n".join(lines) + "\n"


def markdown(rows: list[dict[str, Any]], n: int) -> str:
    """The table of :func:`run`."""
    lines = [f"## AR sessions: {n} sessions of each bundled map (3-8 frames, 1-2 objects each), "
             f"{n // 2} walks in the thousand-object venue", "",
             "Right = the last frame's camera within 5 cm and 2°; wrong = answered, farther; "
             "gross = answered beyond 10 cm or 5° (`make bench-venue`'s wrong). Single "
             "frames: the same frames posed alone (no prior / gravity; in the venue each with "
             "a 5 m prior centred on its own camera), right and the median time of one frame's "
             "pose stage (ms). The venue's walks have a 5 m prior on "
             "the last camera, centred up to 5 m off. Error / std: the last camera's position "
             "error over the answer's `position_std_m`, median (about 0.9 if it were a "
             "calibrated 3-D spread). Ms: the pose stage's median; for 8 frames, of each "
             f"session's least of {1 + EIGHT_REPEATS} timings. Answers whose spread "
             "(`position_std_m`, `orientation_std_deg`) exceeds the request's limits, "
             f"{100 * MAX_POSITION_STD_M:g} cm and {MAX_ORIENTATION_STD_DEG:g}° by default "
             "(`make bench-session-limits` compares others), "
             "are refused (`insufficient_evidence`); the genuine rows also give the right and "
             "wrong shares with no limits, and with the limits of a client that wants 95 % "
             f"within 5 cm and 2° ({100 * TIGHT_LIMITS[0]:.1f} cm, {TIGHT_LIMITS[1]}°). From "
             "the truth: the answer's fit started at the true alignment, every detection "
             "matched to its true object (its wrong answers are the evidence's, not the "
             "search's).", "",
             "| map | input | session_up | frames | right | wrong | gross | refused | "
             "median cm / ° | error / std | ms | ms, 8 frames | "
             "single: right (no prior / gravity); ms a frame | right / wrong: no limits; "
             "95 % limits | "
             "from the truth: right / wrong |",
             "|---|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|---|"]
    for r in rows:
        refused = ", ".join(f"{k} {v}" for k, v in r["refused"].items()) or "-"
        med = "-" if r["median_error_cm"] is None else \
            f"{r['median_error_cm']:.2f} / {r['median_error_deg']:.2f}"
        single = (f"{100 * r['single_right']:.0f} % / {100 * r['single_gravity_right']:.0f} %; "
                  f"{r['single_ms']:.1f} / {r['single_gravity_ms']:.1f}"
                  if "single_right" in r else "")
        eight, ratio = r.get("median_ms_8_frames"), r.get("median_error_over_std")
        limits = (f"{100 * r['unlimited_right']:.0f} / {100 * r['unlimited_wrong']:.0f} %; "
                  f"{100 * r['tight_right']:.0f} / {100 * r['tight_wrong']:.0f} %"
                  if "tight_right" in r else "")
        truth = (f"{100 * r['evidence_right']:.1f} / {100 * r['evidence_wrong']:.1f} %"
                 if "evidence_right" in r else "")
        lines.append(f"| {r['scene']} | {r['case']} | {'yes' if r['session_up'] else 'no'} | "
                     f"{r['frames']:.1f} | {100 * r['right']:.1f} % | {100 * r['wrong']:.1f} % | "
                     f"{100 * r['gross']:.1f} % | {refused} | {med} | "
                     f"{'-' if ratio is None else f'{ratio:.1f}'} | {r['median_ms']:.0f} | "
                     f"{'-' if eight is None else f'{eight:.0f}'} | {single} | {limits} | "
                     f"{truth} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """``make bench-session``."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="10 sessions a map instead of 200")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    as_served()
    n = 10 if args.quick else 200
    rows = run(n, args.seed) + run_venue(n // 2, args.seed)
    busy = contended(5 if args.quick else 40, args.seed)
    heavy = rich(1 if args.quick else 4, args.seed)
    print(write_results("session", COMMAND + (" --quick" if args.quick else ""),
                        {"sessions": rows, "contended": busy, "rich": heavy},
                        markdown(rows, n) + "\n" + contended_markdown(busy) + "\n" +
                        rich_markdown(heavy)))


if __name__ == "__main__":
    main()

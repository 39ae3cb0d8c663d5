"""AR sessions: right and wrong shares under each pair of spread limits, over many seeds.

The evidence behind the default limits (``MAX_POSITION_STD_M``, ``MAX_ORIENTATION_STD_DEG``
of :mod:`service.pose.session.align`): every genuine session of ``make bench-session``'s
generator aligned once with no limits, then refused by each pair of limits in turn. A limit
only refuses an answer (``align_session`` checks it on the answer alone), so the limited
verdicts follow from the unlimited answers. The same for a perfect search, the answer's own
fit and test started at the truth (:func:`perfect_answer`): the ceiling of the search under
each pair of limits. Also how well the answers' position covariance describes their errors
(:func:`calibration`), and the evidence's own ceiling: the right share at 1 % wrong of an
estimator that knew each session's posterior (:func:`ideal_shares`).

Run: ``make bench-session-limits`` (the bundled maps' 200 sessions each of seeds 0-1 and the
venue's 100 walks each of seeds 0-9, with and without ``session_up``; ``--quick`` for seed
0 and 20 sessions). Writes ``bench/results/session_limits.{json,md}``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
from scipy.stats import chi2

from bench.common import as_served, write_results
from bench.session import (
    DRIFT_DEG,
    DRIFT_M,
    ROOT,
    TIGHT_LIMITS,
    Session,
    limited_shares,
    true_matches,
)
from service.geometry.rigid import Rigid3
from service.geometry.types import FloatArray
from service.pose.session import MAX_ORIENTATION_STD_DEG, MAX_POSITION_STD_M, align_session
from service.pose.session.fit import _spread
from service.pose.session.frames import SessionReport, _Frames
from service.pose.session.hypotheses import MAIN_SEARCH, _hypotheses
from service.pose.session.search import _drift_fit, _tested
from service.pose.types import FailureReason, PoseOptions
from service.scene.scene_map import load_scene_map
from tooling.venue import VenueWalk, make_venue

COMMAND = "make bench-session-limits"
#: The pairs of limits (m, deg) compared: wider ones, the defaults, and the 95 % client's.
LIMITS = list(dict.fromkeys([(0.05, 2.0), (0.04, 2.0), (0.035, 2.0), (0.04, 1.6), (0.035, 1.4),
                             (0.03, 1.2), (MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG),
                             TIGHT_LIMITS]))


Runs = list[tuple[SessionReport, Session | VenueWalk]]


def perfect_answer(s: Session | VenueWalk, up: bool) -> SessionReport:
    """What the search would answer had it found the truth: its ceiling.

    The answer's own fit and test (:func:`_tested`: refined, re-matched, significant,
    plausible) started at the true alignment with every detection matched to its true
    object, then fitted with the tracker's drift (:func:`_drift_fit`) and its spread
    (:func:`_spread`); refused as the test refuses it. No rival, no check: a session the
    search answers so is at best this.
    """
    options = PoseOptions()
    data = _Frames.of(s.frames, s.location if isinstance(s, VenueWalk) else None)
    up_s = s.session_up / np.linalg.norm(s.session_up) if up else None
    axis = data.frames[0].problem.up if up else None
    _, _, tests = _hypotheses(data, up_s, options, MAIN_SEARCH)
    truth = s.map_from_session
    tested = _tested(data, truth.R, truth.t, true_matches(data, s), axis, options,
                     1 if up else 3, tests)
    if tested.failure is not None or tested.fit is None:
        return SessionReport.failure(tested.failure or FailureReason.NO_CONSISTENT_POSE)
    R1, t1, m1, _, _ = tested.fit
    fit, answer, _, _ = _drift_fit(data, R1, t1, m1, axis, options)
    pos, rot, cov = _spread(answer, fit, axis)
    R_cm, t_cm = (v[0] for v in answer.cameras(fit.R[None], fit.t[None], len(s.frames) - 1))
    return SessionReport(True, Rigid3.trusted(fit.R, fit.t), None,
                         last_cam_from_map=Rigid3.trusted(R_cm, t_cm), position_std_m=pos,
                         orientation_std_deg=rot, position_covariance=cov)


def posterior_at_truth(s: Session | VenueWalk, up: bool
                       ) -> tuple[FloatArray | None, float | None]:
    """The evidence's posterior of the last camera, linearized at the truth.

    The drift fit (:func:`_drift_fit`) started at the true alignment with every detection
    matched to its true object, no test: the last camera's position covariance (3, 3, m²)
    and its rotation's 1-sigma radius (deg) (:func:`_spread`); Nones where singular.
    """
    data = _Frames.of(s.frames, s.location if isinstance(s, VenueWalk) else None)
    axis = data.frames[0].problem.up if up else None
    truth = s.map_from_session
    fit, answer, _, _ = _drift_fit(data, truth.R, truth.t, true_matches(data, s), axis,
                                   PoseOptions())
    _, rot, cov = _spread(answer, fit, axis)
    return cov, rot


#: Fixed normal draws (3,) for :func:`chance_within`.
_DRAWS = np.random.default_rng(0).standard_normal((20000, 3))


def chance_within(cov: FloatArray, radius: float) -> float:
    """P(|e| <= radius) for e ~ N(0, cov), cov (3, 3), over :data:`_DRAWS`."""
    w, v = np.linalg.eigh(cov)
    e = _DRAWS @ (v * np.sqrt(np.maximum(w, 0.0))).T
    return float(np.mean(np.einsum("ij,ij->i", e, e) <= radius**2))


def chance_right(cov: FloatArray | None, rot_deg: float | None, rotation: bool) -> float:
    """The chance that an answer with this posterior is right (5 cm; with ``rotation`` 2°).

    The position's from its covariance (:func:`chance_within`); the rotation's (``rot_deg``,
    a 1-sigma radius) as if isotropic about 3 axes and independent of the position, an
    approximation. 0 where the posterior is singular (None).
    """
    if cov is None or rot_deg is None:
        return 0.0
    p = chance_within(cov, 0.05)
    if rotation:
        p *= float(chi2.cdf(3 * (2.0 / max(rot_deg, 1e-9)) ** 2, 3))
    return p


def ideal_shares(chances: list[float], wrong: float = 0.01) -> tuple[float, float]:
    """The right shares of an estimator that knew each session's chance of being right.

    It answers in order of that chance, as long as its expected wrong share stays within
    ``wrong``: returned, its expected right share then, and with every session answered.
    Given posteriors, no estimator is right more often at that wrong share: an answer is
    right with at most its posterior's mass within the tolerance of its centre.
    """
    p = np.sort(np.asarray(chances, dtype=float))[::-1]
    n = len(p)
    right, worse = np.cumsum(p) / n, np.cumsum(1 - p) / n
    k = int(np.searchsorted(worse, wrong + 1e-12, side="right"))
    return (float(right[k - 1]) if k else 0.0), float(right[-1])


def _sessions(bundled_seeds: list[int], venue_seeds: list[int], n: int
              ) -> dict[str, list[Session | VenueWalk]]:
    """The genuine sessions per case (``bundled``, ``venue``)."""
    out: dict[str, list[Session | VenueWalk]] = {"bundled": [], "venue": []}
    for seed in bundled_seeds:
        for name in ("tabletop", "demo"):
            scene = load_scene_map(ROOT / "scene_maps" / f"{name}.json")
            rng = np.random.default_rng(seed)
            out["bundled"] += [Session(scene, rng) for _ in range(n)]
    for seed in venue_seeds:
        venue = make_venue(np.random.default_rng(seed))
        rng = np.random.default_rng(seed + 1)
        out["venue"] += [VenueWalk(venue, rng, DRIFT_M, DRIFT_DEG) for _ in range(n // 2)]
    return out


def _answers(sessions: dict[str, list[Session | VenueWalk]], up: bool, perfect: bool = False
             ) -> dict[str, Runs]:
    """Every session's answer with no limits, per case; ``perfect``: :func:`perfect_answer`."""
    def answer(s: Session | VenueWalk) -> SessionReport:
        if perfect:
            return perfect_answer(s, up)
        return align_session(s.frames, s.session_up if up else None, None,
                             s.location if isinstance(s, VenueWalk) else None, math.inf,
                             math.inf)

    return {case: [(answer(s), s) for s in group] for case, group in sessions.items()}


#: Answers farther than this (m) from the truth are left out of the calibration: they lie in
#: another basin, which no local spread describes.
CALIBRATION_RADIUS_M = 0.2


def calibration(runs: list[tuple[SessionReport, Session | VenueWalk]]) -> dict[str, Any]:
    """How well the answers' position covariance describes their errors.

    Each answered session's last-camera error ``e`` (m, within
    :data:`CALIBRATION_RADIUS_M`) in its ``position_covariance`` ``Σ``: ``d² = eᵀ Σ⁻¹ e``
    is χ² of 3 degrees of freedom where ``Σ`` is right. Returned: the median of ``d²``
    over χ²₃'s (1 when calibrated, above when the spread is too narrow), and the shares
    beyond χ²₃'s 95 % and 99 % quantiles (0.05 and 0.01 when calibrated).
    """
    d2 = []
    for r, s in runs:
        if not r.success or r.position_covariance is None or r.last_cam_from_map is None:
            continue
        e = r.last_cam_from_map.inverse().t - s.last_truth.t
        if np.linalg.norm(e) <= CALIBRATION_RADIUS_M:
            d2.append(float(e @ np.linalg.solve(r.position_covariance, e)))
    if not d2:
        return {"answers": 0}
    v = np.asarray(d2)
    return {"answers": len(v), "median_ratio": float(np.median(v) / chi2.ppf(0.5, 3)),
            "beyond_95": float(np.mean(v > chi2.ppf(0.95, 3))),
            "beyond_99": float(np.mean(v > chi2.ppf(0.99, 3)))}


def run(bundled_seeds: list[int], venue_seeds: list[int], n: int
        ) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """One row per pair of limits (and one with none): right and wrong per case.

    Each case (``venue_up`` ...) holds the answers' shares, and ``perfect_right`` /
    ``perfect_wrong`` those of :func:`perfect_answer`. Also each case's :func:`calibration`
    and of its ideal estimator (:func:`ideal_shares`), per ``position`` and ``pose``.
    """
    sessions = _sessions(bundled_seeds, venue_seeds, n)
    answers = {(up, perfect): _answers(sessions, up, perfect)
               for up in (True, False) for perfect in (False, True)}
    calibrated = {f"{case}_{'up' if up else 'none'}": calibration(runs)
                  for up in (True, False) for case, runs in answers[up, False].items()}
    ideal = {}
    for up in (True, False):
        for case, group in sessions.items():
            posteriors = [posterior_at_truth(s, up) for s in group]
            ideal[f"{case}_{'up' if up else 'none'}"] = {
                key: dict(zip(("right_at_1pct_wrong", "right_answering_all"), ideal_shares(
                    [chance_right(cov, rot, key == "pose") for cov, rot in posteriors]),
                    strict=True))
                for key in ("position", "pose")}
    rows = []
    for limits in [*LIMITS, (math.inf, math.inf)]:
        row: dict[str, Any] = {"max_position_std_m": limits[0],
                               "max_orientation_std_deg": limits[1]}
        for up in (True, False):
            for case in sessions:
                right, wrong = limited_shares(answers[up, False][case], limits)
                best, worst = limited_shares(answers[up, True][case], limits)
                row[f"{case}_{'up' if up else 'none'}"] = {
                    "right": right, "wrong": wrong, "perfect_right": best,
                    "perfect_wrong": worst, "sessions": len(sessions[case])}
        rows.append(row)
    return rows, calibrated, ideal


def _limits_table(rows: list[dict[str, Any]], prefix: str) -> list[str]:
    """The table: per pair of limits, ``{prefix}right`` / ``{prefix}wrong`` per case."""
    lines = ["| limits | venue, up | venue, none | bundled, up | bundled, none |",
             "|---|---|---|---|---|"]
    for r in rows:
        pos, rot = r["max_position_std_m"], r["max_orientation_std_deg"]
        name = "none" if math.isinf(pos) else f"{100 * pos:g} cm, {rot:g}°"
        if (pos, rot) == (MAX_POSITION_STD_M, MAX_ORIENTATION_STD_DEG):
            name += " (default)"
        cells = [f"{100 * r[k][prefix + 'right']:.1f} / {100 * r[k][prefix + 'wrong']:.1f}"
                 for k in ("venue_up", "venue_none", "bundled_up", "bundled_none")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def markdown(rows: list[dict[str, Any]], calibrated: dict[str, Any], ideal: dict[str, Any],
             bundled_seeds: list[int], venue_seeds: list[int]) -> str:
    """The tables of :func:`run`."""
    first = rows[0]
    lines = ["## AR sessions: right / wrong (%) under each pair of spread limits", "",
             f"Every genuine session answered with no limits, then refused by each pair: "
             f"{first['bundled_up']['sessions']} sessions of the bundled maps (seeds "
             f"{', '.join(map(str, bundled_seeds))}), {first['venue_up']['sessions']} venue "
             f"walks (seeds {', '.join(map(str, venue_seeds))}), with and without "
             "`session_up`. Right = the last camera within 5 cm and 2°; wrong = answered, "
             "farther. The defaults are marked.", ""]
    lines += _limits_table(rows, "")
    lines += ["", "## A perfect search: the answer's fit and test started at the truth", "",
              "Each session's own fit and significance test started at the true alignment with "
              "every detection matched to its true object, fitted with the drift, with its "
              "spread (`bench.session_limits.perfect_answer`): what the search would answer "
              "had it found the truth, the ceiling of the table above.", ""]
    lines += _limits_table(rows, "perfect_")
    lines += ["", "## The spread's calibration", "",
              "Each answer's last-camera error `e` in its position covariance `Σ` "
              "(`position_covariance`), `d² = eᵀ Σ⁻¹ e`, over the answers within "
              f"{100 * CALIBRATION_RADIUS_M:g} cm of the truth (farther ones lie in another "
              "basin): χ² of 3 degrees of freedom where `Σ` is right, so the median's ratio "
              "is 1 and 5 % and 1 % lie beyond its 95 % and 99 % quantiles.", "",
              "| case | answers | median d² / χ²₃'s | beyond 95 % | beyond 99 % |",
              "|---|---:|---:|---:|---:|"]
    for key in ("venue_up", "venue_none", "bundled_up", "bundled_none"):
        c = calibrated[key]
        if not c["answers"]:
            lines.append(f"| {key} | 0 | - | - | - |")
            continue
        lines.append(f"| {key} | {c['answers']} | {c['median_ratio']:.2f} | "
                     f"{100 * c['beyond_95']:.1f} % | {100 * c['beyond_99']:.1f} % |")
    return "\n".join(lines + _ideal_table(ideal)) + "\n"


def _ideal_table(ideal: dict[str, Any]) -> list[str]:
    """The table of the ideal estimators' right shares (:func:`ideal_shares`)."""
    lines = ["", "## The evidence's ceiling: an estimator that knew each session's posterior", "",
             "Each session's drift fit started at the truth on the true matches, no test "
             "(`posterior_at_truth`): the last camera's Gaussian posterior. An estimator "
             "that knew each session's chance of being right under it (5 cm: the position "
             "covariance's mass within 5 cm of its centre, an upper bound; 5 cm and 2°: times "
             "the rotation's, as if isotropic and independent, an approximation) and answered "
             "in order of that chance: its expected right share (%) while it answers at most "
             "1 % wrong, and answering every session. No estimator of these posteriors is right "
             "more often at 1 % wrong.", "",
             "| case | 5 cm: right at 1 % wrong | 5 cm: answering all | 5 cm and 2°: right at "
             "1 % wrong | 5 cm and 2°: answering all |", "|---|---:|---:|---:|---:|"]
    for key in ("venue_up", "venue_none", "bundled_up", "bundled_none"):
        i = ideal[key]
        lines.append(f"| {key} | {100 * i['position']['right_at_1pct_wrong']:.1f} | "
                     f"{100 * i['position']['right_answering_all']:.1f} | "
                     f"{100 * i['pose']['right_at_1pct_wrong']:.1f} | "
                     f"{100 * i['pose']['right_answering_all']:.1f} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    """``make bench-session-limits``."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="seed 0 and 20 sessions a map, 10 walks")
    args = parser.parse_args(argv)
    as_served()
    bundled, venue, n = ([0], [0], 20) if args.quick else ([0, 1], list(range(10)), 200)
    rows, calibrated, ideal = run(bundled, venue, n)
    print(write_results("session_limits", COMMAND + (" --quick" if args.quick else ""),
                        {"limits": rows, "calibration": calibrated, "ideal": ideal},
                        markdown(rows, calibrated, ideal, bundled, venue)))


if __name__ == "__main__":
    main()

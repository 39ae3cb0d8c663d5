"""The search: hypotheses fitted and tested in turn until one is answered.

:func:`_align` scores a session's hypotheses, fits the best plausible ones and tests their
significance over all frames (:func:`_tested`, :func:`session_log10_nfa`); an answer is
refitted with the drift and grown (:func:`_drift_fit`), and weighed against its rivals
(:func:`_settled`, :func:`_rival`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from service.geometry.rigid import (
    Rigid3,
    rotation_angle_deg,
)
from service.geometry.types import FloatArray
from service.pose.session.fit import _Drift, _refine, _refine_with_drift, _spread
from service.pose.session.frames import SessionReport, _Frames
from service.pose.session.hypotheses import MAIN_SEARCH, _exact, _hypotheses, _prescore, _Search
from service.pose.significance import (
    chance_probabilities,
    implausible,
    log10_tail,
)
from service.pose.types import (
    FailureReason,
    IntArray,
    PoseOptions,
)

#: Hypotheses scored exactly on every frame, after the centre pre-score.
EXACT = 48


#: The answer's fit tries the detections it leaves unmatched whose ellipse overlaps an
#: object's by this IoU (:func:`_grown`). On 200 venue walks with ``session_up`` (10 seeds)
#: right 176 -> 184, wrong 9 -> 6 (0.2: 179 / 10; 0.1: 182 / 7; 0.02 as 0.05); on the
#: 1600 sessions of the bundled maps with and without ``session_up``, the same verdicts.
GROW_IOU = 0.05


#: Alignments closer than this (the last camera's centre, m; its rotation, deg) are the same.
DISTINCT_M, DISTINCT_DEG = 0.05, 3.0


#: With ``session_up``, hypotheses closer than this to the refined answer, before their own
#: refinement, lie in its basin and are not tried as rivals: the two-pair search scatters its
#: own alignment by a few cm and degrees (the jitter, the depths of the pairs). On 80 genuine
#: sessions of the bundled maps, every one of the 197 rivals tried beyond 5 cm or 3 degrees
#: refined back onto the answer (within 5 cm and 3°), 194 of them from within 10 cm and 6°.
#: (Without ``session_up``, where frames posed alone give the hypotheses, a rival from within
#: 10 cm and 6° did find a second alignment: the plain :data:`DISTINCT_M` radius stays.)
NEIGHBOUR_M, NEIGHBOUR_DEG = 2 * DISTINCT_M, 2 * DISTINCT_DEG


def session_log10_nfa(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray],
                      ious: list[FloatArray], sample_size: int, tests: float) -> float:
    """log10 NFA of an alignment: the single-frame test over every frame's detections."""
    inl = np.concatenate([m >= 0 for m in matches])
    k = int(inl.sum())
    u = float(np.concatenate(ious)[inl].min()) if k else 1.0
    p_all, q_all = [], []
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        D = f.problem.num_detections
        if not len(pairs):
            p_all.append(np.zeros(D))
            q_all.append(np.zeros(D))
            continue
        R_cm, t_cm = data.cameras(R[None], t[None], i)
        projected = data.scorers[i].project(R_cm, t_cm)[0]
        size = f.problem.image_size or (2 * f.problem.K[0, 2], 2 * f.problem.K[1, 2])
        p, q = chance_probabilities(pairs, projected, D, size, u, scale_fitted=True)
        p_all.append(p)
        q_all.append(q)
    p, q = np.concatenate(p_all), np.concatenate(q_all)
    s = min(sample_size, k)
    order = np.argsort(-np.where(inl, q, -1.0))[:s]
    sample = np.zeros(len(q), bool)
    sample[order] = True
    log_sample = float(np.sum(np.log10(np.maximum(q[sample], 1e-300))))
    return tests + log_sample + log10_tail(p[~sample], k - s)


def _plausible(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray]) -> bool:
    """Every frame's camera is plausible for its inliers (:func:`implausible`)."""
    for i, f in enumerate(data.frames):
        R_cm, t_cm = data.cameras(R[None], t[None], i)
        objects = np.unique(matches[i][matches[i] >= 0])
        p = f.problem
        if implausible(R_cm[0], t_cm[0], p.ellipsoids.center, data.scorers[i].frames,
                       objects, p.up, p.floor, p.ceiling) is not None:
            return False
    return True


def _align(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
           search: _Search = MAIN_SEARCH) -> SessionReport:
    """The checks' searches: :func:`_aligned` with a rigid fit, its answer."""
    return _aligned(data, up_s, options, search, drift=False)[0]


def _aligned(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
             search: _Search = MAIN_SEARCH, drift: bool = True
             ) -> tuple[SessionReport, SessionReport]:
    """The answer, and the same answer with the rigid fit's evidence.

    Hypotheses (``search``: :func:`_hypotheses`), scoring, then the best plausible ones
    refined and tested in turn (:func:`_tested`), skipping those within
    :data:`DISTINCT_M` and :data:`DISTINCT_DEG` of where an earlier one started or
    landed, until one passes or ``search.tries`` have failed (then the first one's
    failure is the answer's). The tests count every hypothesis the search could try
    (:func:`session_log10_nfa`'s ``tests``), so trying several does not make a session
    easier to fool.
    ``drift``: the answer, once significant and plausible, refined again with the
    tracker's drift (:func:`_drift_fit`), and its rivals too (:func:`_rival`); its matches,
    IoUs and inliers are then that fit's. A distinct rival that explains more than it
    (:func:`_explains_more`) is tested in turn and, if it passes and has no rival of its
    own, is the answer; else the session is ambiguous (:func:`_answered`, which also tests
    again an answer whose drift fit left its rigid fit's basin). (The first hypothesis to
    pass is the most plausible, not always the best fit: on 500 venue walks, seeds 0-4,
    415 -> 418 right without ``session_up`` and 455 -> 460 with it, no more wrong; no
    hostile session of seeds 0-1 answered.) The second report keeps the rigid fit's (the
    tracker's poses as given), which the checks compare with their own rigid fits; both
    have the rigid fit's significance.
    """
    failed = _align_failure
    R, t, tests = _hypotheses(data, up_s, options, search)
    if not len(R):
        return failed(FailureReason.NO_CONSISTENT_POSE)
    H = len(R)
    top = np.argsort(-_prescore(data, R, t), kind="stable")[:EXACT]
    score, matches, _ = _exact(data, R[top], t[top], options.min_inlier_iou)
    axis = data.frames[0].problem.up if up_s is not None else None
    sample = 1 if up_s is not None else 3
    outcomes: list[_Tested] = []
    for h in _by_plausibility(data, R[top], t[top], score, matches):
        if any(_near(data, R[top][h], t[top][h], o.start, DISTINCT_M, DISTINCT_DEG) or
               (o.fit is not None and _near(data, R[top][h], t[top][h], o.fit[:2],
                                            DISTINCT_M, DISTINCT_DEG)) for o in outcomes):
            continue  # where a fit already started or landed
        outcomes.append(_tested(data, R[top][h], t[top][h], [m[h] for m in matches], axis,
                                options, sample, tests))
        if outcomes[-1].failure is None or len(outcomes) >= search.tries:
            break
    out = outcomes[-1]
    if out.failure is not None or out.fit is None:
        return failed(outcomes[0].failure or FailureReason.NO_CONSISTENT_POSE, H,
                      outcomes[0].log10_nfa)
    answered = _answered(data, R[top], t[top], score, matches, out, axis, options, sample,
                         tests, drift)
    if answered is None:
        return failed(FailureReason.AMBIGUOUS, H, out.log10_nfa)
    out, settled = answered
    assert out.fit is not None
    m1, i1 = out.fit[2:4]
    k, nfa = out.inliers, out.log10_nfa
    fit, answer, ma, ia = settled.fit, settled.frames, settled.matches, settled.ious
    pos_std, rot_std, pos_cov = _spread(answer, fit, axis)
    R_cm, t_cm = (v[0] for v in answer.cameras(fit.R[None], fit.t[None],
                                               len(data.frames) - 1))
    report = SessionReport(True, Rigid3.trusted(fit.R, fit.t), None,
                           "session_up" if up_s is not None else "frame_lifted",
                           data.in_map(ma), ia, *_evidence(ma, ia), nfa, H,
                           Rigid3.trusted(R_cm, t_cm), pos_std, rot_std, pos_cov)
    return report, replace(report, matches=data.in_map(m1), ious=i1,
                           num_inliers=k, mean_iou=_evidence(m1, i1)[1])


def _answered(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
              matches: list[IntArray], out: _Tested, axis: FloatArray | None,
              options: PoseOptions, sample: int, tests: float, drift: bool
              ) -> tuple[_Tested, _Settled] | None:
    """The passing hypothesis ``out`` settled (:func:`_settled`), or what replaces it.

    ``R, t, score, matches``: the scored hypotheses and their matches. A distinct rival
    that explains more than the answer (:attr:`_Settled.stronger`) is tested in turn and is
    the answer if it passes; else the session is ambiguous (None). An answer whose drift
    fit left its rigid fit's basin (beyond :data:`DISTINCT_M`, :data:`DISTINCT_DEG`) is
    tested again from where it landed, and that is the answer if it passes and has no
    rival: its significance and its spread are then those of its own matches (a venue
    walk's rigid fit 41 cm off on 3 inliers drift-fitted to 1 cm on 6 with a spread of
    8.8 cm, and 1.7 cm so tested again; on the five seeds of venue walks 418 -> 420
    right and 15 -> 13 wrong without ``session_up``, 460 -> 462 and 8 -> 8 with it).
    """
    def settle(R0: FloatArray, t0: FloatArray, m0: list[IntArray]
               ) -> tuple[_Tested, _Settled | None] | None:
        """Tested from that start and, if it passes, settled; None: it fails the test."""
        again = _tested(data, R0, t0, m0, axis, options, sample, tests)
        if again.failure is not None or again.fit is None:
            return None
        return again, _settled(data, R, t, score, again, axis, options, drift)

    settled = _settled(data, R, t, score, out, axis, options, drift)
    if settled is not None and settled.stronger is not None:
        h = settled.stronger
        swapped = settle(R[h], t[h], [m[h] for m in matches])
        if swapped is not None:
            out, settled = swapped
    if settled is None or settled.stronger is not None:
        return None
    assert out.fit is not None
    if drift and not _near(data, settled.fit.R, settled.fit.t, out.fit[:2], DISTINCT_M,
                           DISTINCT_DEG):
        moved = settle(settled.fit.R, settled.fit.t, settled.matches)
        if moved is not None and moved[1] is not None and moved[1].stronger is None:
            return moved[0], moved[1]
    return out, settled


@dataclass(frozen=True, eq=False)
class _Settled:
    """A tested hypothesis's answer (:func:`_settled`).

    Attributes:
        fit: its fit (with the tracker's drift, where asked).
        frames: the frames that fit holds (drift-corrected).
        matches, ious: per frame, its matches and IoUs.
        stronger: a distinct hypothesis (a row of the scored ones) whose fit explains
            more than this one (:func:`_explains_more`); None if none.
    """

    fit: _Drift
    frames: _Frames
    matches: list[IntArray]
    ious: list[FloatArray]
    stronger: int | None = None


def _settled(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray, out: _Tested,
             axis: FloatArray | None, options: PoseOptions, drift: bool) -> _Settled | None:
    """A passing hypothesis's answer: refined with the drift, then checked for rivals.

    ``R, t, score``: the scored hypotheses (H, 3, 3), (H, 3), (H,). None: ambiguous (a
    distinct rival misfits about as little, :func:`_rival`).
    """
    assert out.fit is not None
    R1, t1, m1, i1, cov = out.fit
    fit, answer, ma, ia = _Drift(R1, t1, cov, np.zeros((len(data.frames), 6))), data, m1, i1
    if drift:
        fit, answer, ma, ia = _drift_fit(data, R1, t1, m1, axis, options)
    if not options.verify:
        return _Settled(fit, answer, ma, ia)
    rigid = (R1, t1)
    rivals = _rival(data, R, t, score, [(fit.R, fit.t), rigid], ma, ia, axis, options, drift)
    if rivals.better is not None:  # the same alignment, explaining more: the answer
        fit, answer, ma, ia = rivals.better
        rivals = _rival(data, R, t, score, [(fit.R, fit.t), rigid], ma, ia, axis, options,
                        drift)
    if rivals.stronger is not None:
        return _Settled(fit, answer, ma, ia, rivals.stronger)
    return None if rivals.ambiguous else _Settled(fit, answer, ma, ia)


def _by_plausibility(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
                     matches: list[IntArray]) -> Iterator[int]:
    """The hypotheses whose cameras are plausible (:func:`_plausible`) by score, then the rest.

    ``R`` (H, 3, 3), ``t`` (H, 3), ``score`` (H,), ``matches`` per frame (H, D_i). A frame's
    poses that it cannot tell apart (the lifted ones) include poses behind or inside its
    objects, which can score more than the right one on the other frames' few ellipses.
    Lazily: each is tested for plausibility only when the caller asks past the one before.
    """
    implausible = []
    for h in np.argsort(-score, kind="stable"):
        if _plausible(data, R[h], t[h], [m[h] for m in matches]):
            yield int(h)
        else:
            implausible.append(int(h))
    yield from implausible


def _near(data: _Frames, R: FloatArray, t: FloatArray, other: tuple[FloatArray, FloatArray],
          metres: float, degrees: float) -> bool:
    """Whether two alignments put the last camera within ``metres`` and ``degrees``."""
    last = data.frames[-1].session_from_cam
    R2, t2 = other
    return bool(np.linalg.norm(R @ last.t + t - (R2 @ last.t + t2)) < metres and
                rotation_angle_deg(R, R2) < degrees)


_Fitted = tuple[FloatArray, FloatArray, list[IntArray], list[FloatArray], FloatArray | None]


@dataclass(frozen=True)
class _Tested:
    """A hypothesis fitted and tested (:func:`_tested`).

    Attributes:
        start: the hypothesis (R (3, 3), t (3,)).
        fit: :func:`_fit`'s (R, t, matches, IoUs, covariance); None: no inliers.
        inliers: the fit's inliers over all frames.
        log10_nfa: its significance (NaN when untested).
        failure: why it is refused; None: it passed.
    """

    start: tuple[FloatArray, FloatArray]
    fit: _Fitted | None
    inliers: int
    log10_nfa: float
    failure: FailureReason | None


def _tested(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
            axis: FloatArray | None, options: PoseOptions, sample: int, tests: float
            ) -> _Tested:
    """A hypothesis refined (:func:`_fit`) and tested: enough inliers, significant, plausible.

    A fit that keeps too few inliers for the test (``sample`` + 1) is fitted again from
    every detection the hypothesis overlaps by :data:`GROW_IOU`; one that still keeps too
    few, or that fails the test, from every detection the fit overlaps so; either is kept
    when it has more inliers. A hypothesis of three pairs at their sizes' depths can be a
    decimetre off, its small ellipses short of ``min_inlier_iou`` until refined (on 300
    venue walks without ``session_up``, 198 -> 205 right, no more wrong), and a fit on the
    few it matched leaves the frames far from them unmatched; a fit of the three a
    hypothesis matched can be centimetres from the truth where the hypothesis was 13 cm
    off (growing it too: 411 -> 415 right of 500 walks, 15 -> 15 wrong). Untested (an
    infinite ``max_log10_nfa``, the checks' quick searches): NaN.
    """
    testing = math.isfinite(options.max_log10_nfa)

    def significance(f: _Fitted) -> tuple[int, float]:
        k = _inliers(f[2])
        if not testing:
            return k, math.nan
        return k, session_log10_nfa(data, f[0], f[1], f[2], f[3], sample, tests) \
            if k > sample else math.inf

    fitted = _fit(data, R0, t0, matches, axis, options)
    if fitted is None:
        return _Tested((R0, t0), None, 0, math.nan, FailureReason.NO_CONSISTENT_POSE)
    k, nfa = significance(fitted)

    def grown(R: FloatArray, t: FloatArray) -> None:
        """Fitted again from every detection ``(R, t)`` overlaps loosely, if that has more."""
        nonlocal fitted, k, nfa
        _, loose, _ = _exact(data, R[None], t[None], GROW_IOU)
        again = _fit(data, R, t, [m[0] for m in loose], axis, options)
        if again is not None and _inliers(again[2]) > k:
            fitted, (k, nfa) = again, significance(again)

    if k <= sample:  # from what the hypothesis overlaps, then (below) what its fit does
        grown(R0, t0)
    if k <= sample or nfa > options.max_log10_nfa:
        grown(*fitted[:2])
    failure = None
    if k <= sample:
        failure, nfa = FailureReason.INSUFFICIENT_EVIDENCE, math.nan
    elif nfa > options.max_log10_nfa:
        failure = FailureReason.INSUFFICIENT_EVIDENCE
    elif not _plausible(data, fitted[0], fitted[1], fitted[2]):
        failure = FailureReason.IMPLAUSIBLE_POSE
    return _Tested((R0, t0), fitted, k, nfa, failure)


def _align_failure(reason: FailureReason, tried: int = 0, log10_nfa: float = math.nan
                   ) -> tuple[SessionReport, SessionReport]:
    """A failure of :func:`_aligned`, twice."""
    report = SessionReport.failure(reason, tried, log10_nfa)
    return report, report


def _evidence(matches: list[IntArray], ious: list[FloatArray]) -> tuple[int, float]:
    """Inliers over all frames, and their mean IoU."""
    inlier_ious = np.concatenate([v[m >= 0] for v, m in zip(ious, matches, strict=True)])
    return len(inlier_ious), float(inlier_ious.mean()) if len(inlier_ious) else 0.0


def _inliers(matches: list[IntArray]) -> int:
    """Detections matched over all frames."""
    return sum(int((m >= 0).sum()) for m in matches)


def _fit(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
         axis: FloatArray | None, options: PoseOptions
         ) -> tuple[FloatArray, FloatArray, list[IntArray], list[FloatArray],
                    FloatArray | None] | None:
    """Refine, re-match, and refine again when the inliers changed; None: no inliers."""
    if not any((m >= 0).any() for m in matches):
        return None
    R, t, cov = R0, t0, None
    for _ in range(2):
        R, t, cov = _refine(data, R, t, matches, axis)
        _, again, ious = _exact(data, R[None], t[None], options.min_inlier_iou)
        new = [m[0] for m in again]
        same = all(np.array_equal(a, b) for a, b in zip(new, matches, strict=True))
        matches = new
        if same:
            break
    if not any((m >= 0).any() for m in matches):
        return None
    return R, t, matches, [v[0] for v in ious], cov


def _drift_fit(data: _Frames, R: FloatArray, t: FloatArray, matches: list[IntArray],
               axis: FloatArray | None, options: PoseOptions
               ) -> tuple[_Drift, _Frames, list[IntArray], list[FloatArray]]:
    """A rigid fit (:func:`_fit`) refined with the tracker's drift, and re-matched.

    Each frame is re-matched at its corrected camera (:func:`_refine_with_drift`,
    :meth:`_Frames.drifted`): a rigid alignment can leave the inliers of the frames far
    from the recent ones unmatched, by up to the drift of the window. When the inliers
    change, the rigid fit and the drift's again, once; then the detections it leaves out
    are tried (:func:`_grown`). Returns the fit, the corrected frames, and the matches and
    IoUs there.
    """
    for round_ in range(2):
        fit = _refine_with_drift(data, R, t, matches, axis)
        drifted = data.drifted(fit.corrections)
        _, again, ious = _exact(drifted, fit.R[None], fit.t[None], options.min_inlier_iou)
        new = [m[0] for m in again]
        if round_ or all(np.array_equal(a, b) for a, b in zip(new, matches, strict=True)) \
                or not any((m >= 0).any() for m in new):
            break
        matches = new
        R, t, _ = _refine(data, fit.R, fit.t, matches, axis)
    ious = [v[0] for v in ious]
    if any((m < 0).any() for m in new):
        grown = _grown(data, fit, drifted, new, ious, axis, options)
        if grown is not None:
            return grown
    return fit, drifted, new, ious


def _grown(data: _Frames, fit: _Drift, drifted: _Frames, matches: list[IntArray],
           ious: list[FloatArray], axis: FloatArray | None, options: PoseOptions
           ) -> tuple[_Drift, _Frames, list[IntArray], list[FloatArray]] | None:
    """The fit again with the detections it leaves unmatched but overlaps, if it is better.

    A detection of no inlier whose ellipse overlaps an object's by :data:`GROW_IOU` at the
    fit's (corrected) camera joins the inliers; the rigid and drift fits run again on them,
    and the result is kept when, re-matched at ``min_inlier_iou``, it has more inliers and
    misfits less (:func:`_misfit`). The ellipses of distant objects constrain their depth
    weakly: a fit on some frames can explain them well a decimetre off, leaving out the
    frames that would have placed it. None: not better.
    """
    _, loose, _ = _exact(drifted, fit.R[None], fit.t[None], GROW_IOU)
    start = [np.where(m >= 0, m, g[0]) for m, g in zip(matches, loose, strict=True)]
    if _inliers(start) == _inliers(matches):
        return None
    R, t, _ = _refine(data, fit.R, fit.t, start, axis)
    other = _refine_with_drift(data, R, t, start, axis)
    frames = data.drifted(other.corrections)
    _, again, scores = _exact(frames, other.R[None], other.t[None], options.min_inlier_iou)
    new, new_ious = [m[0] for m in again], [v[0] for v in scores]
    if _explains_more(new, new_ious, matches, ious):
        return other, frames, new, new_ious
    return None


def _explains_more(matches: list[IntArray], ious: list[FloatArray], other: list[IntArray],
                   other_ious: list[FloatArray]) -> bool:
    """Whether a fit has more inliers than another and misfits less (:func:`_misfit`)."""
    return _inliers(matches) > _inliers(other) and \
        _misfit(ious, other_ious) < _misfit(other_ious, ious)


def _misfit(ious: list[FloatArray], other: list[FloatArray]) -> float:
    """``Σ (1 - IoU)`` over the detections either alignment explains."""
    total = 0.0
    for a, b in zip(ious, other, strict=True):
        either = (a > 0) | (b > 0)
        total += float(np.sum(1 - a[either]))
    return total


@dataclass(frozen=True, eq=False)
class _Rivals:
    """What :func:`_rival` found.

    Attributes:
        ambiguous: a distinct alignment misfits about as little as the winner.
        better: a rival fitted with the drift onto the winner's neighbourhood that explains
            more than the winner (:func:`_explains_more`), as :func:`_drift_fit` returns it;
            None if none.
        stronger: the hypothesis (a row of ``R``, ``t``) of a rival fitted with the drift
            elsewhere that explains more than the winner (then ``ambiguous``); None if none.
    """

    ambiguous: bool
    better: tuple[_Drift, _Frames, list[IntArray], list[FloatArray]] | None = None
    stronger: int | None = None


def _rival(data: _Frames, R: FloatArray, t: FloatArray, score: FloatArray,
           winner: list[tuple[FloatArray, FloatArray]], m1: list[IntArray],
           i1: list[FloatArray], axis: FloatArray | None, options: PoseOptions,
           drift: bool = False) -> _Rivals:
    """Whether a distinct alignment, refined, misfits about as little as the winner.

    ``winner``: the answer's alignment (R (3, 3), t (3,)), then its other fits (the rigid
    one, before the drift): hypotheses near any of them are the winner's basin, not
    rivals, and so is a rival whose rigid fit lands on one.

    ``drift``: the winner's fit (``m1``, ``i1``) is :func:`_drift_fit`'s, and so is each
    rival's: rigid fits of a session whose tracker drifted leave a few detections of the
    early frames to whichever alignment leans toward them, and two such alignments a
    decimetre apart then misfit alike. A rival whose rigid fit lands on the winner is not
    fitted with the drift (on 300 sessions without up, all 588 such rivals' drift fits
    landed there too). A rival whose drift fit lands within :data:`DISTINCT_M` and
    :data:`DISTINCT_DEG` of the answer is the same alignment; when it explains more, it is
    returned as ``better`` (a venue walk's winner left a detection of its oldest frame
    unmatched 6.5 cm off; a rival 4 cm from it matched all five). A rival whose rigid fit
    lands within those radii of an earlier rival's is that rival, not tried again (on 100
    venue walks with ``session_up``, 43 of the 120 rivals' drift fits were such repeats,
    often three hypotheses of a walk refined onto one rigid fit).
    """
    def near(R2: FloatArray, t2: FloatArray, metres: float, degrees: float,
             of: list[tuple[FloatArray, FloatArray]]) -> bool:
        """Whether the alignment's last camera is within the radii of one of ``of``."""
        return any(_near(data, R2, t2, w, metres, degrees) for w in of)

    near_m, near_deg = (NEIGHBOUR_M, NEIGHBOUR_DEG) if axis is not None else (DISTINCT_M,
                                                                              DISTINCT_DEG)
    better = None
    tried = 0
    landed: list[tuple[FloatArray, FloatArray]] = []  # the rivals' rigid fits so far
    for h in np.argsort(-score):
        if score[h] <= 0 or tried >= 3:
            break
        if near(R[h], t[h], near_m, near_deg, winner):
            continue
        tried += 1
        _, matches, _ = _exact(data, R[h][None], t[h][None], options.min_inlier_iou)
        fitted = _fit(data, R[h], t[h], [m[0] for m in matches], axis, options)
        if fitted is None:
            continue
        R2, t2, m2, i2, _ = fitted
        if near(R2, t2, DISTINCT_M, DISTINCT_DEG, winner + landed):
            continue  # the winner's basin (its drift fit would land there too), or a rival's
        landed.append((R2, t2))
        if drift:
            drifted = _drift_fit(data, R2, t2, m2, axis, options)
            fit, _, m2, i2 = drifted
            if near(fit.R, fit.t, DISTINCT_M, DISTINCT_DEG, winner[:1]):
                if better is None and _explains_more(m2, i2, m1, i1):
                    better = drifted
                continue
            if _explains_more(m2, i2, m1, i1):
                return _Rivals(True, better, int(h))
        n = sum(int(((a > 0) | (b > 0)).sum()) for a, b in zip(i1, i2, strict=True))
        if _misfit(i2, i1) <= options.ambiguity_ratio * _misfit(i1, i2) + 0.01 * n:
            return _Rivals(True, better)
    return _Rivals(False, better)

"""Scoring pose hypotheses by ellipse IoU with a one-to-one assignment (batched).

For H candidate poses, every ellipsoid is projected under every pose at once. A detection can
only match an ellipsoid of its label (the candidate pairs). Each hypothesis then gets the
greedy one-to-one assignment: pairs in decreasing IoU, each detection and each ellipsoid used
once, a pair kept when its IoU reaches the inlier threshold; the score is the sum of the kept
IoUs (equivalently, ``Σ_detections (1 - IoU)`` with unmatched detections costing 1, as in the
authors' code).

Scoring is a cascade, each stage cheaper per hypothesis than the next (``algorithms.md`` §5.2):

1. when there are many hypotheses, the ellipsoid centres alone are projected and each
   detection counts as explained when a projected centre of its label falls inside its
   ellipse; the ``8 × top_k`` best hypotheses go on;
2. every ellipsoid is projected (dual quadrics) and the pairs are scored by the IoU of the
   boxes, with the one-to-one assignment;
3. the ``top_k`` best are re-scored with the exact ellipse IoU (~7 µs a pair here); only
   those can win.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry.ellipse import Ellipse, params_box
from service.geometry.iou import box_iou, params_iou
from service.geometry.types import FloatArray
from service.pose.types import IntArray, PoseProblem


def candidate_pairs(problem: PoseProblem) -> IntArray:
    """Pairs (P, 2) ``[detection, ellipsoid]`` with the same label, detections valid.

    Sorted by detection (the scoring relies on it).
    """
    same = problem.detection_labels[:, None] == problem.object_labels[None, :]
    same &= problem.pair_valid()
    return np.argwhere(same).astype(np.int64)


def project_all(problem: PoseProblem, R: FloatArray, t: FloatArray) -> FloatArray:
    """Params (H, M, 5) of every ellipsoid under H poses ``cam_from_world = (R, t)``.

    Entries are NaN where the outline is not a real ellipse (ellipsoid not entirely in front
    or camera inside it).
    """
    P = problem.K @ np.concatenate([R, t[:, :, None]], -1)  # (H, 3, 4)
    Q = problem.ellipsoids.as_dual_quadric()  # (M, 4, 4)
    dual = (P[:, None] @ Q[None]) @ np.swapaxes(P, -1, -2)[:, None]  # (H, M, 3, 3)
    centers = problem.ellipsoids.center
    centers_cam = centers @ np.swapaxes(R, -1, -2) + t[:, None, :]  # (H, M, 3)
    camera = -(np.swapaxes(R, -1, -2) @ t[:, :, None])[..., 0]  # camera centres (H, 3)
    d = camera[:, None, :] - centers[None]
    Re = problem.ellipsoids.R
    local = (d[:, :, None, :] @ Re[None])[:, :, 0, :] / problem.ellipsoids.axes[None]
    ok = (dual[..., 2, 2] < 0) & (centers_cam[..., 2] > 0) & (np.sum(local**2, -1) > 1.0)
    params = Ellipse.from_dual(dual, strict=False).as_params()
    return np.where(ok[..., None], params, np.nan)


def greedy_assignment(ious: FloatArray, pairs: IntArray, num_detections: int,
                      num_objects: int, threshold: float) -> tuple[IntArray, FloatArray]:
    """One-to-one matches per hypothesis from pair IoUs (H, P).

    Returns:
        matches (H, D): ellipsoid index per detection or -1; match_iou (H, D).
    """
    H = ious.shape[0]
    order = np.argsort(-ious, axis=1, kind="stable")
    rows = np.arange(H)
    det_used = np.zeros((H, num_detections), bool)
    obj_used = np.zeros((H, num_objects), bool)
    matches = -np.ones((H, num_detections), np.int64)
    match_iou = np.zeros((H, num_detections))
    for k in range(ious.shape[1]):
        p = order[:, k]
        iou = ious[rows, p]
        if not np.any(iou >= threshold):
            break  # each row is sorted: nothing further can pass
        d, m = pairs[p, 0], pairs[p, 1]
        ok = (iou >= threshold) & ~det_used[rows, d] & ~obj_used[rows, m]
        matches[rows[ok], d[ok]] = m[ok]
        match_iou[rows[ok], d[ok]] = iou[ok]
        det_used[rows[ok], d[ok]] = True
        obj_used[rows[ok], m[ok]] = True
    return matches, match_iou


@dataclass(frozen=True)
class Scores:
    """Scores of H hypotheses (exact for the re-scored ones, box-based for the others).

    Attributes:
        score: (H,) sum of inlier IoUs.
        num_inliers: (H,).
        matches: (H, D) matched ellipsoid per detection or -1.
        ious: (H, D) IoU of each detection with its match.
        exact: (H,) whether the row was scored with the exact ellipse IoU.
    """

    score: FloatArray
    num_inliers: IntArray
    matches: IntArray
    ious: FloatArray
    exact: np.ndarray


def centre_prescore(problem: PoseProblem, pairs: IntArray, R: FloatArray,
                    t: FloatArray) -> FloatArray:
    """Stage 1: per hypothesis, how many detections contain a projected centre of their label.

    Ties are broken by closeness (normalized radius). Returns (H,) scores.
    """
    x_cam = problem.ellipsoids.center @ np.swapaxes(R, -1, -2) + t[:, None, :]  # (H, M, 3)
    uv = x_cam[..., :2] / np.where(x_cam[..., 2:] > 0, x_cam[..., 2:], np.nan)
    px = uv * problem.K[[0, 1], [0, 1]] + problem.K[:2, 2]
    det = problem.pair_ellipse(pairs)
    d = px[:, pairs[:, 1]] - det.center  # (H, P, 2)
    Di = det.inverse_shape_matrix()  # (P, 2, 2)
    radius2 = (Di[:, 0, 0] * d[..., 0] ** 2 + 2 * Di[:, 0, 1] * d[..., 0] * d[..., 1]
               + Di[:, 1, 1] * d[..., 1] ** 2)
    closeness = np.nan_to_num(np.maximum(0.0, 1.0 - radius2), nan=0.0)  # > 0 iff inside
    # Best pair of each detection: pairs come grouped by detection (candidate_pairs).
    starts = np.flatnonzero(np.r_[True, pairs[1:, 0] != pairs[:-1, 0]])
    per_det = np.maximum.reduceat(closeness, starts, axis=1)
    return np.asarray(np.count_nonzero(per_det > 0, 1) + per_det.mean(1))


def score_poses(problem: PoseProblem, pairs: IntArray, R: FloatArray, t: FloatArray,
                threshold: float, top_k: int) -> Scores:
    """Score H poses (R (H, 3, 3), t (H, 3)) against the frame's detections."""
    D, H = problem.num_detections, len(R)
    keep = np.arange(H)
    if H > 8 * top_k:
        pre = centre_prescore(problem, pairs, R, t)
        keep = np.sort(np.argsort(-pre, kind="stable")[: 8 * top_k])
    out = _score_subset(problem, pairs, R[keep], t[keep], threshold, top_k)
    if len(keep) == H:
        return out
    full = Scores(np.full(H, -np.inf), np.zeros(H, np.int64), -np.ones((H, D), np.int64),
                  np.zeros((H, D)), np.zeros(H, bool))
    for name in ("score", "num_inliers", "matches", "ious", "exact"):
        getattr(full, name)[keep] = getattr(out, name)
    return full


def _score_subset(problem: PoseProblem, pairs: IntArray, R: FloatArray, t: FloatArray,
                  threshold: float, top_k: int) -> Scores:
    """Stages 2 and 3 of the cascade on H poses."""
    D, M = problem.num_detections, len(problem.ellipsoids)
    H = len(R)
    params = project_all(problem, R, t)  # (H, M, 5)
    pair_params_det = problem.pair_ellipse(pairs).as_params()  # (P, 5)
    if H <= top_k:  # every hypothesis gets the exact score: no ranking needed
        matches, ious = -np.ones((H, D), np.int64), np.zeros((H, D))
        score, top = np.zeros(H), np.arange(H)
    else:
        proj_boxes = params_box(params[:, pairs[:, 1]])  # (H, P, 4)
        box_scores = np.nan_to_num(box_iou(params_box(pair_params_det)[None], proj_boxes))
        matches, ious = greedy_assignment(box_scores, pairs, D, M, threshold)
        score = ious.sum(1)
        top = np.argsort(-score, kind="stable")[:top_k]
        top = top[score[top] > 0]
    exact = np.zeros(H, bool)
    if len(top):
        pair_params = params[top][:, pairs[:, 1]]  # (k, P, 5)
        exact_ious = params_iou(pair_params_det, pair_params)
        m_top, i_top = greedy_assignment(exact_ious, pairs, D, M, threshold)
        matches[top], ious[top] = m_top, i_top
        score[top] = i_top.sum(1)
        exact[top] = True
    # Box scores are only a ranking: a hypothesis never scored exactly cannot win.
    score = np.where(exact, score, -np.inf)
    return Scores(score, np.count_nonzero(matches >= 0, 1), matches, ious, exact)

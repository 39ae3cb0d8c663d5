"""Scoring pose hypotheses by ellipse IoU with a one-to-one assignment (compiled).

For H candidate poses, the ellipsoids are projected under every pose. A detection can only
match an ellipsoid of its label (the candidate pairs). Each hypothesis then gets the greedy
one-to-one assignment: pairs in decreasing IoU, each detection and each ellipsoid used once, a
pair kept when its IoU reaches the inlier threshold; the score is the sum of the kept IoUs
(equivalently, ``Σ_detections (1 - IoU)`` with unmatched detections costing 1, as in the
authors' code).

Scoring is a cascade, each stage cheaper per hypothesis than the next (``docs/algorithms.md`` §5.2):

1. when there are more than ``8 × top_k`` hypotheses, the ellipsoid centres alone are
   projected and each detection counts as explained when a projected centre of its label
   falls inside its ellipse (ties broken by closeness); the ``8 × top_k`` best go on;
2. the ellipsoids are projected (dual quadrics) and the pairs scored by the IoU of the boxes,
   with the one-to-one assignment;
3. the ``top_k`` best are re-scored with the exact ellipse IoU
   (:func:`service.geometry.iou.iou_one`); only those can win.

:class:`FrameScorer` holds what one frame needs (pair ellipses, dual quadrics, ...) so that
the RANSAC batches and the final re-score share it; the cascade runs in one kernel call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry.iou import half_extents, iou_one, shape_params
from service.geometry.jit import inline_kernel, kernel
from service.geometry.small import argsort_descending, project_dual_quadric
from service.geometry.types import BoolArray, FloatArray
from service.pose.types import IntArray, PoseProblem


def candidate_pairs(problem: PoseProblem) -> IntArray:
    """Pairs (P, 2) ``[detection, ellipsoid]`` with the same label, detections valid.

    Sorted by detection (the scoring relies on it).
    """
    return _label_pairs(problem.detection_labels, problem.object_labels,
                        np.ascontiguousarray(problem.pair_valid()))


@kernel
def _label_pairs(det_labels: IntArray, obj_labels: IntArray, valid: BoolArray) -> IntArray:
    out = np.empty((det_labels.shape[0] * obj_labels.shape[0], 2), np.int64)
    n = 0
    for d in range(det_labels.shape[0]):
        for m in range(obj_labels.shape[0]):
            if det_labels[d] == obj_labels[m] and valid[d, m]:
                out[n, 0], out[n, 1] = d, m
                n += 1
    return out[:n].copy()


@dataclass(frozen=True)
class Scores:
    """Scores of H hypotheses (exact for the re-scored ones, box-based for the others).

    Attributes:
        score: (H,) sum of inlier IoUs; ``-inf`` for rows never scored exactly.
        num_inliers: (H,).
        matches: (H, D) matched ellipsoid per detection or -1.
        ious: (H, D) IoU of each detection with its match.
        exact: (H,) whether the row was scored with the exact ellipse IoU.
    """

    score: FloatArray
    num_inliers: IntArray
    matches: IntArray
    ious: FloatArray
    exact: BoolArray

    def take(self, rows: IntArray | slice) -> Scores:
        """The scores of some rows."""
        return Scores(self.score[rows], self.num_inliers[rows], self.matches[rows],
                      self.ious[rows], self.exact[rows])


@dataclass(frozen=True, eq=False)
class FrameScorer:
    """One frame's scoring data, prepared once (see :meth:`for_problem`).

    Attributes:
        pairs: (P, 2) candidate pairs ``[detection, ellipsoid]``, grouped by detection.
        num_detections, num_objects: D and M.
        K: (3, 3) intrinsics.
        det_params: (P, 5) the observed ellipse of each pair ``[cx, cy, a, b, angle]``.
        det_inv_shape: (P, 3) its inverse shape matrix ``[d11, d12, d22]``.
        det_box: (P, 4) its box.
        centers: (M, 3) ellipsoid centres (world).
        duals: (M, 4, 4) dual quadrics (world).
        frames: (M, 3, 3) ellipsoid axes as rows, each divided by its semi-axis (so that
            ``|frames @ (x - centre)| < 1`` inside).
        pair_rays: (P, 3) ``K⁻¹ [u, v, 1]`` of each pair's ellipse centre (P3P's bearings).
        pair_row: (D, M) the row in ``pairs`` of each (detection, ellipsoid), -1 if none.
    """

    pairs: IntArray
    num_detections: int
    num_objects: int
    K: FloatArray
    det_params: FloatArray
    det_inv_shape: FloatArray
    det_box: FloatArray
    centers: FloatArray
    duals: FloatArray
    frames: FloatArray
    pair_rays: FloatArray
    pair_row: IntArray

    @classmethod
    def for_problem(cls, problem: PoseProblem, pairs: IntArray) -> FrameScorer:
        """Prepare the scoring of hypotheses for ``problem``'s candidate ``pairs``."""
        ell = problem.ellipsoids
        params = np.ascontiguousarray(problem.pair_params(pairs).reshape(-1, 5))
        inv_shape, box, rays = _pair_arrays(params, np.ascontiguousarray(problem.K))
        duals, frames = object_arrays(np.ascontiguousarray(ell.center),
                                       np.ascontiguousarray(ell.axes), np.ascontiguousarray(ell.R))
        pair_row = -np.ones((problem.num_detections, len(ell)), np.int64)
        pair_row[pairs[:, 0], pairs[:, 1]] = np.arange(len(pairs))
        return cls(np.ascontiguousarray(pairs, np.int64).reshape(-1, 2), problem.num_detections,
                   len(ell), problem.K, params, inv_shape, box, ell.center, duals, frames, rays,
                   pair_row)

    def score(self, R: FloatArray, t: FloatArray, threshold: float, top_k: int) -> Scores:
        """Score H poses ``cam_from_world`` (R (H, 3, 3), t (H, 3)) through the cascade."""
        out = _score_cascade(np.ascontiguousarray(R, dtype=float),
                             np.ascontiguousarray(t, dtype=float), self.K, self.pairs,
                             self.num_detections, self.num_objects, self.det_params,
                             self.det_inv_shape, self.det_box, self.centers, self.duals,
                             self.frames, float(threshold), int(top_k))
        return Scores(*out)

    def project(self, R: FloatArray, t: FloatArray) -> FloatArray:
        """Params (H, M, 5) of every ellipsoid under H poses; NaN rows where not an ellipse."""
        out = _project_rows(np.ascontiguousarray(R, dtype=float),
                            np.ascontiguousarray(t, dtype=float), np.arange(len(R)), self.K,
                            self.centers, self.duals, self.frames)
        return np.ascontiguousarray(out[..., :5])


@kernel
def _pair_arrays(params: FloatArray, K: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-pair arrays of ellipse params (P, 5).

    Returns the inverse shape ``[d11, d12, d22]`` (P, 3), the box (P, 4) and the centre's ray
    ``K⁻¹ [u, v, 1]`` (P, 3).
    """
    P = params.shape[0]
    inv_shape, box, rays = np.empty((P, 3)), np.empty((P, 4)), np.empty((P, 3))
    K_inv = np.linalg.inv(K)
    for p in range(P):
        cx, cy, a, b, angle = params[p, 0], params[p, 1], params[p, 2], params[p, 3], params[p, 4]
        c, s = np.cos(angle), np.sin(angle)
        ia, ib = 1 / a**2, 1 / b**2
        inv_shape[p, 0], inv_shape[p, 1], inv_shape[p, 2] = (c * c * ia + s * s * ib,
                                                             c * s * (ia - ib),
                                                             s * s * ia + c * c * ib)
        hw, hh = half_extents(a, b, angle)
        box[p, 0], box[p, 1], box[p, 2], box[p, 3] = cx - hw, cy - hh, cx + hw, cy + hh
        for i in range(3):
            rays[p, i] = K_inv[i, 0] * cx + K_inv[i, 1] * cy + K_inv[i, 2]
    return inv_shape, box, rays


@kernel
def object_arrays(centers: FloatArray, axes: FloatArray, R: FloatArray
                   ) -> tuple[FloatArray, FloatArray]:
    """Dual quadrics (M, 4, 4) and normalized frames (M, 3, 3) of M ellipsoids.

    ``Q* = [[S - c cᵀ, -c], [-cᵀ, -1]]`` with ``S = R diag(axes²) Rᵀ``;
    ``frame[i] = R[:, i] / axes[i]``.
    """
    M = centers.shape[0]
    duals, frames = np.empty((M, 4, 4)), np.empty((M, 3, 3))
    for m in range(M):
        c = centers[m]
        for i in range(3):
            for j in range(3):
                S = (R[m, i, 0] * axes[m, 0] ** 2 * R[m, j, 0] + R[m, i, 1] * axes[m, 1] ** 2
                     * R[m, j, 1] + R[m, i, 2] * axes[m, 2] ** 2 * R[m, j, 2])
                duals[m, i, j] = S - c[i] * c[j]
                frames[m, i, j] = R[m, j, i] / axes[m, i]
            duals[m, i, 3] = duals[m, 3, i] = -c[i]
        duals[m, 3, 3] = -1.0
    return duals, frames


@inline_kernel
def project_params(P: FloatArray, R: FloatArray, t: FloatArray, center: FloatArray,
                   dual: FloatArray, frame: FloatArray, out: FloatArray) -> None:
    """Params ``[cx, cy, a, b, angle]`` and box half-extents of one outline into out (7,).

    Args:
        P: (3, 4) camera matrix ``K [R | t]``.
        R: (3, 3) rotation of the pose ``cam_from_world``.
        t: (3,) its translation.
        center: (3,) the ellipsoid's centre (world).
        dual: (4, 4) its dual quadric.
        frame: (3, 3) its normalized axes (see :class:`FrameScorer`).
        out: (7,) written: the params, then the box half width and height.

    NaN when the outline is not a real ellipse: the ellipsoid not entirely in front, or the
    camera inside it.
    """
    out[:] = np.nan
    z = R[2, 0] * center[0] + R[2, 1] * center[1] + R[2, 2] * center[2] + t[2]
    # Camera centre E = -Rᵀ t, tested against the ellipsoid in its own normalized frame.
    inside = 0.0
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += frame[i, j] * (-(R[0, j] * t[0] + R[1, j] * t[1] + R[2, j] * t[2])
                                  - center[j])
        inside += acc * acc
    if not (z > 0 and inside > 1.0):
        return
    c00, c01, c02, c11, c12, c22 = project_dual_quadric(P, dual)
    scale = -c22
    biggest = max(abs(c00), abs(c01), abs(c02), abs(c11), abs(c12), abs(c22))
    if not (scale > 1e-12 * biggest):
        return
    cx, cy = -c02 / scale, -c12 / scale
    s11, s12, s22 = c00 / scale + cx * cx, c01 / scale + cx * cy, c11 / scale + cy * cy
    a, b, angle = shape_params(s11, s12, s22)
    if np.isfinite(a):
        out[0], out[1], out[2], out[3], out[4] = cx, cy, a, b, angle
        out[5], out[6] = np.sqrt(s11), np.sqrt(s22)  # half width and height of the box


@inline_kernel
def camera_matrix(K: FloatArray, R: FloatArray, t: FloatArray) -> FloatArray:
    """``P = K [R | t]`` (3, 4) of a pose ``cam_from_world`` (R (3, 3), t (3,))."""
    P = np.empty((3, 4))
    for i in range(3):
        for j in range(3):
            P[i, j] = K[i, 0] * R[0, j] + K[i, 1] * R[1, j] + K[i, 2] * R[2, j]
        P[i, 3] = K[i, 0] * t[0] + K[i, 1] * t[1] + K[i, 2] * t[2]
    return P


@kernel
def _project_rows(R: FloatArray, t: FloatArray, rows: IntArray, K: FloatArray,
                  centers: FloatArray, duals: FloatArray, frames: FloatArray) -> FloatArray:
    """:func:`project_params` (len(rows), M, 7) of every ellipsoid under the poses ``rows``."""
    out = np.empty((rows.shape[0], centers.shape[0], 7))
    for i in range(rows.shape[0]):
        h = rows[i]
        P = camera_matrix(K, R[h], t[h])
        for m in range(centers.shape[0]):
            project_params(P, R[h], t[h], centers[m], duals[m], frames[m], out[i, m])
    return out


@kernel
def greedy_assignment_one(ious: FloatArray, pairs: IntArray, threshold: float,
                          det_used: BoolArray, obj_used: BoolArray, order: IntArray,
                          matches: IntArray, match_iou: FloatArray) -> float:
    """One-to-one matches of one hypothesis from its pair IoUs (P,); returns the score.

    Pairs are taken in decreasing IoU (ties in pair order); ``matches`` (D,) and
    ``match_iou`` (D,) are written; ``det_used`` (D,), ``obj_used`` (M,) and ``order`` (P,)
    are scratch space.
    """
    det_used[:] = False
    obj_used[:] = False
    matches[:] = -1
    match_iou[:] = 0.0
    total = 0.0
    argsort_descending(ious, order)
    for p in order:
        iou = ious[p]
        if not iou >= threshold:
            break
        d, m = pairs[p, 0], pairs[p, 1]
        if det_used[d] or obj_used[m]:
            continue
        det_used[d] = obj_used[m] = True
        matches[d], match_iou[d] = m, iou
        total += iou
    return total


def greedy_assignment(ious: FloatArray, pairs: IntArray, num_detections: int,
                      num_objects: int, threshold: float) -> tuple[IntArray, FloatArray]:
    """One-to-one matches per hypothesis from pair IoUs (H, P).

    Returns:
        matches (H, D): ellipsoid index per detection or -1; match_iou (H, D).
    """
    ious = np.ascontiguousarray(ious, dtype=float)
    H = ious.shape[0]
    matches = -np.ones((H, num_detections), np.int64)
    match_iou = np.zeros((H, num_detections))
    det_used, obj_used = np.zeros(num_detections, bool), np.zeros(num_objects, bool)
    order = np.zeros(ious.shape[1], np.int64)
    pairs = np.ascontiguousarray(pairs, dtype=np.int64)
    for h in range(H):
        greedy_assignment_one(ious[h], pairs, threshold, det_used, obj_used, order, matches[h],
                              match_iou[h])
    return matches, match_iou


@kernel
def _centre_prescore(R: FloatArray, t: FloatArray, K: FloatArray, pairs: IntArray,
                     num_detections: int, det_params: FloatArray, det_inv_shape: FloatArray,
                     centers: FloatArray) -> FloatArray:
    """Stage 1: per hypothesis, how many detections contain a projected centre of their label.

    Ties are broken by closeness (``1 -`` the normalized radius², averaged over detections).
    """
    H, M, P = R.shape[0], centers.shape[0], pairs.shape[0]
    pre = np.zeros(H)
    px = np.empty((M, 2))
    best = np.empty(num_detections)
    for h in range(H):
        Rh, th = R[h], t[h]
        for m in range(M):
            c = centers[m]
            x = Rh[0, 0] * c[0] + Rh[0, 1] * c[1] + Rh[0, 2] * c[2] + th[0]
            y = Rh[1, 0] * c[0] + Rh[1, 1] * c[1] + Rh[1, 2] * c[2] + th[1]
            z = Rh[2, 0] * c[0] + Rh[2, 1] * c[1] + Rh[2, 2] * c[2] + th[2]
            if z > 0:
                px[m, 0] = K[0, 0] * x / z + K[0, 1] * y / z + K[0, 2]
                px[m, 1] = K[1, 1] * y / z + K[1, 2]
            else:
                px[m, 0] = px[m, 1] = np.nan
        best[:] = 0.0
        for p in range(P):
            d, m = pairs[p, 0], pairs[p, 1]
            dx, dy = px[m, 0] - det_params[p, 0], px[m, 1] - det_params[p, 1]
            r2 = (det_inv_shape[p, 0] * dx * dx + 2 * det_inv_shape[p, 1] * dx * dy
                  + det_inv_shape[p, 2] * dy * dy)
            closeness = 1.0 - r2
            if closeness > best[d]:  # NaN (centre behind the camera) never counts
                best[d] = closeness
        count = 0
        for d in range(num_detections):
            count += best[d] > 0
        pre[h] = count + best.mean()
    return pre


@inline_kernel
def _box_iou_one(a: FloatArray, b: FloatArray) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if not (w > 0 and h > 0):
        return 0.0
    inter = w * h
    return float(inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter))


@inline_kernel
def _exact_pair_ious(projected: FloatArray, pairs: IntArray, det_params: FloatArray,
                     det_box: FloatArray, threshold: float, pair_iou: FloatArray) -> None:
    """The exact ellipse IoU of each pair (P,), written to ``pair_iou``, under one pose.

    ``projected`` (M, 7): every ellipsoid's :func:`project_params` there. Only IoUs reaching
    the threshold count, and the IoU of two ellipses is at most (their boxes' intersection)
    / (the larger ellipse's area): pairs below that bound are 0 without the exact
    computation (same result, fewer crossings).
    """
    for p in range(pairs.shape[0]):
        q = projected[pairs[p, 1]]
        b = det_box[p]
        bw = min(b[2], q[0] + q[5]) - max(b[0], q[0] - q[5])
        bh = min(b[3], q[1] + q[6]) - max(b[1], q[1] - q[6])
        larger = np.pi * max(det_params[p, 2] * det_params[p, 3], q[2] * q[3])
        if bw > 0 and bh > 0 and bw * bh >= threshold * larger:
            pair_iou[p] = iou_one(det_params[p], q)
        else:
            pair_iou[p] = 0.0


@kernel
def _score_cascade(R: FloatArray, t: FloatArray, K: FloatArray, pairs: IntArray,
                   num_detections: int, num_objects: int, det_params: FloatArray,
                   det_inv_shape: FloatArray, det_box: FloatArray, centers: FloatArray,
                   duals: FloatArray, frames: FloatArray, threshold: float, top_k: int
                   ) -> tuple[FloatArray, IntArray, IntArray, FloatArray, BoolArray]:
    """The three stages (module docstring) on H poses; outputs as :class:`Scores`."""
    H, P, D = R.shape[0], pairs.shape[0], num_detections
    score = np.full(H, -np.inf)
    num_inliers = np.zeros(H, np.int64)
    matches = -np.ones((H, D), np.int64)
    ious = np.zeros((H, D))
    exact = np.zeros(H, np.bool_)
    if H == 0:
        return score, num_inliers, matches, ious, exact
    if H > 8 * top_k:
        pre = _centre_prescore(R, t, K, pairs, D, det_params, det_inv_shape, centers)
        keep = np.sort(np.argsort(-pre, kind="mergesort")[: 8 * top_k])
    else:
        keep = np.arange(H)
    params = _project_rows(R, t, keep, K, centers, duals, frames)
    det_used, obj_used = np.zeros(D, np.bool_), np.zeros(num_objects, np.bool_)
    order = np.zeros(P, np.int64)
    pair_iou = np.empty(P)
    box = np.empty(4)
    # Stage 2: box IoU ranking (skipped when every kept hypothesis gets the exact score).
    if len(keep) > top_k:
        box_score = np.empty(len(keep))
        for i in range(len(keep)):
            for p in range(P):
                q = params[i, pairs[p, 1]]
                box[0], box[1], box[2], box[3] = q[0] - q[5], q[1] - q[6], q[0] + q[5], q[1] + q[6]
                pair_iou[p] = _box_iou_one(det_box[p], box)
            h = keep[i]
            box_score[i] = greedy_assignment_one(pair_iou, pairs, threshold, det_used,
                                                 obj_used, order, matches[h], ious[h])
        top = np.argsort(-box_score, kind="mergesort")[:top_k]
        top = top[box_score[top] > 0]
    else:
        top = np.arange(len(keep))
    # Stage 3: the exact ellipse IoU.
    for i in top:
        _exact_pair_ious(params[i], pairs, det_params, det_box, threshold, pair_iou)
        h = keep[i]
        score[h] = greedy_assignment_one(pair_iou, pairs, threshold, det_used, obj_used,
                                         order, matches[h], ious[h])
        exact[h] = True
    for h in range(H):
        num_inliers[h] = np.sum(matches[h] >= 0)
    return score, num_inliers, matches, ious, exact


@inline_kernel
def _session_camera(R: FloatArray, t: FloatArray, S_R: FloatArray, S_t: FloatArray,
                    R_cm: FloatArray, t_cm: FloatArray) -> None:
    """``cam_from_map = inverse(map_from_session ∘ session_from_cam)``, written to R_cm, t_cm.

    ``map_from_session`` R (3, 3), t (3,); ``session_from_cam`` S_R (3, 3), S_t (3,).
    """
    m0 = R[0, 0] * S_t[0] + R[0, 1] * S_t[1] + R[0, 2] * S_t[2] + t[0]
    m1 = R[1, 0] * S_t[0] + R[1, 1] * S_t[1] + R[1, 2] * S_t[2] + t[1]
    m2 = R[2, 0] * S_t[0] + R[2, 1] * S_t[1] + R[2, 2] * S_t[2] + t[2]
    for i in range(3):
        for j in range(3):
            R_cm[j, i] = R[i, 0] * S_R[0, j] + R[i, 1] * S_R[1, j] + R[i, 2] * S_R[2, j]
    for j in range(3):
        t_cm[j] = -(R_cm[j, 0] * m0 + R_cm[j, 1] * m1 + R_cm[j, 2] * m2)


@kernel
def centre_prescore(R: FloatArray, t: FloatArray, S_R: FloatArray, S_t: FloatArray,
                    K: FloatArray, centers: FloatArray, pair_object: IntArray,
                    pair_detection: IntArray, pair_params: FloatArray, num_detections: int
                    ) -> FloatArray:
    """(H,): how many of a frame's detections have a candidate projecting near their centre.

    Per session alignment ``map_from_session`` (R (H, 3, 3), t (H, 3)), the frame's camera
    is ``cam_from_map = inverse(map_from_session ∘ session_from_cam)`` (``S_R`` (3, 3),
    ``S_t`` (3,)); per detection, the best over its candidate pairs of
    ``exp(-(d / (b / 2))²)``, summed over the detections: ``d`` the distance (px) from the
    projected centre of the pair's object (``centers`` (O, 3), ``pair_object`` (P,) indices
    into it) to the detection's ellipse centre, ``b`` its minor semi-axis (``pair_params``
    (P, 5)); ``pair_detection`` (P,) in ``[0, num_detections)``. A centre behind the camera
    scores nothing. The cheap pre-score of a session's hypotheses before the exact IoU.
    """
    H, n_objects, P = R.shape[0], centers.shape[0], pair_object.shape[0]
    out = np.zeros(H)
    uv = np.empty((n_objects, 2))
    front = np.empty(n_objects, np.bool_)
    best = np.empty(num_detections)
    limit = np.empty(num_detections)  # -log(best): a pair farther than this cannot beat it
    Rc, tc = np.empty((3, 3)), np.empty(3)
    for h in range(H):
        _session_camera(R[h], t[h], S_R, S_t, Rc, tc)
        for o in range(n_objects):
            c0, c1, c2 = centers[o, 0], centers[o, 1], centers[o, 2]
            x = Rc[0, 0] * c0 + Rc[0, 1] * c1 + Rc[0, 2] * c2 + tc[0]
            y = Rc[1, 0] * c0 + Rc[1, 1] * c1 + Rc[1, 2] * c2 + tc[1]
            z = Rc[2, 0] * c0 + Rc[2, 1] * c1 + Rc[2, 2] * c2 + tc[2]
            front[o] = z > 1e-6
            if front[o]:
                uv[o, 0] = (K[0, 0] * x + K[0, 1] * y) / z + K[0, 2]
                uv[o, 1] = K[1, 1] * y / z + K[1, 2]
        best[:] = 0.0
        limit[:] = np.inf
        for p in range(P):
            o = pair_object[p]
            if not front[o]:
                continue
            du, dv = uv[o, 0] - pair_params[p, 0], uv[o, 1] - pair_params[p, 1]
            half = 0.5 * pair_params[p, 3]
            x2 = (du * du + dv * dv) / (half * half)
            d = pair_detection[p]
            if x2 < limit[d]:
                best[d], limit[d] = np.exp(-x2), x2
        out[h] = best.sum()
    return out


@kernel
def session_exact(R: FloatArray, t: FloatArray, S_R: FloatArray, S_t: FloatArray,
                  K: FloatArray, det_base: IntArray, obj_base: IntArray, pair_base: IntArray,
                  pairs: IntArray, det_params: FloatArray, det_box: FloatArray,
                  centers: FloatArray, duals: FloatArray, frames: FloatArray, threshold: float
                  ) -> tuple[FloatArray, IntArray, FloatArray]:
    """Exact scores of H session alignments over F frames, every frame in one call.

    Per alignment ``map_from_session`` (R (H, 3, 3), t (H, 3)) and frame f (its
    ``session_from_cam`` ``S_R[f]``, ``S_t[f]``, intrinsics ``K[f]``): the frame's camera
    is posed, its ellipsoids (rows ``obj_base[f]:obj_base[f+1]`` of ``centers``,
    ``duals``, ``frames``) projected, and its candidate pairs (rows
    ``pair_base[f]:pair_base[f+1]`` of ``pairs``, indices within the frame, with their
    observed ellipse ``det_params`` and box ``det_box``) scored by exact IoU with the
    one-to-one assignment (:func:`greedy_assignment_one`), as
    :meth:`FrameScorer.score` scores them exactly. The frames' detections are the columns
    ``det_base[f]:det_base[f+1]``. Returns the summed scores (H,), the matched ellipsoid of
    each detection (H, N) (within its frame, -1 for none) and its IoU (H, N) (0 for none).
    """
    H, F, N = R.shape[0], S_R.shape[0], det_base[-1]
    total = np.zeros(H)
    matches = -np.ones((H, N), np.int64)
    ious = np.zeros((H, N))
    R_cm, t_cm, first = np.empty((1, 3, 3)), np.empty((1, 3)), np.zeros(1, np.int64)
    for f in range(F):
        p0, p1, d0, d1 = pair_base[f], pair_base[f + 1], det_base[f], det_base[f + 1]
        o0, o1 = obj_base[f], obj_base[f + 1]
        if p1 == p0:
            continue
        det_used, obj_used = np.zeros(d1 - d0, np.bool_), np.zeros(o1 - o0, np.bool_)
        order, pair_iou = np.zeros(p1 - p0, np.int64), np.empty(p1 - p0)
        for h in range(H):
            _session_camera(R[h], t[h], S_R[f], S_t[f], R_cm[0], t_cm[0])
            projected = _project_rows(R_cm, t_cm, first, K[f], centers[o0:o1], duals[o0:o1],
                                      frames[o0:o1])
            _exact_pair_ious(projected[0], pairs[p0:p1], det_params[p0:p1], det_box[p0:p1],
                             threshold, pair_iou)
            total[h] += greedy_assignment_one(pair_iou, pairs[p0:p1], threshold, det_used,
                                              obj_used, order, matches[h, d0:d1],
                                              ious[h, d0:d1])
    return total, matches, ious


#: The residual (px) of each boundary point of an ellipsoid whose outline is not an ellipse
#: under a trial alignment (:func:`session_residuals`): far beyond any fit's.
INVALID_RESIDUAL_PX = 1000.0


@kernel
def session_residuals(R: FloatArray, t: FloatArray, row_frame: IntArray, S_R: FloatArray,
                      S_t: FloatArray, K: FloatArray, centers: FloatArray, duals: FloatArray,
                      frames: FloatArray, points: FloatArray, weight: FloatArray) -> FloatArray:
    """Level-set residuals (H, n·T) of n matched ellipsoids under H session alignments.

    Per alignment ``map_from_session`` (R (H, 3, 3), t (H, 3)) and row k (one inlier of
    frame ``row_frame[k]``, whose ``session_from_cam`` is ``S_R``/``S_t`` (F, 3, 3)/(F, 3)
    and intrinsics ``K`` (F, 3, 3)): the ellipsoid (``centers`` (n, 3), ``duals``
    (n, 4, 4), ``frames`` (n, 3, 3), :func:`object_arrays`) is projected into that frame's
    camera, and each of the detection's T boundary points (``points`` (n, T, 2)) gives
    ``weight[k] · (ρ - 1) / |∇ρ|`` with ``ρ = |M (x - c)|``, M mapping the projected
    ellipse to the unit circle: the point's distance to the projected outline in pixels, to
    first order (Sampson's). ``weight[k] ·`` :data:`INVALID_RESIDUAL_PX` where the outline is
    not an ellipse. The session refinement's residual function, compiled.

    In pixels, not in shares of the outline's size (``ρ - 1`` alone, until 2026-12-24): the
    detections' noise is in pixels (0.5-2 px, the contract's design point), which ``ρ - 1``
    weighs by the inverse of each ellipse's size, small far objects most. On 800 sessions
    of the bundled maps without ``session_up`` (``bench/session.py``'s generator, seeds
    0-1) the last camera's median error fell from 0.82 cm and 0.77° to 0.78 cm and 0.72°;
    with the spread limits 3 cm and 1.2°, 88.4 % were answered right and 1.0 % wrong
    instead of 80.2 and 1.1 % (docs/benchmarks.md, AR sessions).
    """
    H, n, T = R.shape[0], centers.shape[0], points.shape[1]
    out = np.empty((H, n * T))
    q = np.empty(7)
    R_cm, t_cm = np.empty((3, 3)), np.empty(3)
    for h in range(H):
        for k in range(n):
            f = row_frame[k]
            _session_camera(R[h], t[h], S_R[f], S_t[f], R_cm, t_cm)
            P = camera_matrix(K[f], R_cm, t_cm)
            project_params(P, R_cm, t_cm, centers[k], duals[k], frames[k], q)
            ok = np.isfinite(q[0]) and q[2] > 0 and q[3] > 0 and np.isfinite(q[4])
            c, s = np.cos(q[4]), np.sin(q[4])
            ia, ib = (1.0 / q[2], 1.0 / q[3]) if ok else (0.0, 0.0)
            for p in range(T):
                r = INVALID_RESIDUAL_PX
                if ok:
                    dx, dy = points[k, p, 0] - q[0], points[k, p, 1] - q[1]
                    u = (dx * c + dy * s) * ia
                    v = (dy * c - dx * s) * ib
                    rho2 = u * u + v * v
                    slope = np.sqrt(u * u * ia * ia + v * v * ib * ib)  # |grad rho| * rho
                    r = (rho2 - np.sqrt(rho2)) / slope if slope > 0 else -min(q[2], q[3])
                out[h, k * T + p] = weight[k] * r
    return out

"""Is a pose's evidence more than chance? An a-contrario test, and plausibility checks.

A pose found by a search over many hypotheses always explains *some* detections: with enough
detections of the scene's labels, random ellipses line up with a few projected ellipsoids
for some pose. The test asks how often that many inliers, that good, would arise by chance
(Desolneux, Moisan and Morel's a-contrario framework; Moisan and Stival's AC-RANSAC applies it
to minimal-sample searches, whose sample is an inlier by construction).

**Null hypothesis.** The detections are unrelated to the scene seen from the pose: each
ellipse has its centre uniform over the image and its shape drawn from a broad reference law
``S`` (semi-major axis log-uniform from 1/60 to 1/2 of the image's smaller side — 8 to 240
px at 640×480 —, axis ratio uniform in [0.2, 1], angle uniform), keeping only its label.
Let ``u`` be the worst IoU among the pose's ``k`` inliers (>= the inlier threshold). For the
projection ``E_j`` of an object ``j`` under the pose:

* ``shape_j = P_S(IoU_0 >= u)``, the share of reference shapes whose IoU with ``E_j`` moved
  to a common centre (:func:`~service.geometry.iou.concentric_iou`, the best a translation
  can do) reaches ``u`` — counted on 512 seeded shapes as ``(hits + 1) / 513`` (it never
  claims more than the sample can show), tabulated once per process over size, axis ratio
  and IoU level (:func:`shape_table`) and read conservatively;
* ``pos_j = rho(u) |E_j| v_j / |image|`` (``u`` rounded down to 0.01), the chance that the
  centre lands where the IoU can still reach ``u``: ``rho(u)`` is that region's share of the
  area for two identical ellipses (0.28 for u = 0.5; any difference of shape only shrinks
  it) and ``v_j`` the share of ``E_j``'s box inside the image.

A detection of a given label is then an inlier with probability at most
``p_d = min(1, sum_j pos_j shape_j)`` over the objects of its label, and — when it belongs to
the minimal sample, whose centres the solver fitted — ``q_d = min(1, sum_j shape_j)``. P1E
and P2E fit the sample ellipses' sizes as well: their ``shape_j`` then compares the reference
shapes scaled to ``E_j``'s area.

**Number of false alarms.** The search may have drawn any minimal sample of ``s`` of the
``P`` candidate pairs, so ``N = C(P, s)`` bounds the hypotheses it could have kept. With the
``s`` inliers of largest ``q_d`` taken as the sample (the choice least favourable to the
pose)::

    NFA = N * prod_{sample} q_d * P(K >= k - s),   K ~ sum of Bernoulli(p_d) over the others

(the tail computed exactly by a Poisson-binomial recursion). The pose is significant when
``NFA <= 10 ** max_log10_nfa`` (1 by default: less than one pose this well supported is
expected from chance per frame).

**Plausibility.** Every inlier object must be in front of the camera, the camera outside
every ellipsoid of the map, and above its floor (below its ceiling) where the map has one.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from service.geometry.iou import concentric_iou
from service.geometry.jit import kernel
from service.geometry.types import BoolArray, FloatArray
from service.pose.types import IntArray

#: Reference shapes of the null hypothesis (a fixed, seeded sample of ``S``).
NUM_REFERENCE_SHAPES = 512
#: The shape law's semi-major axes, as shares of the image's smaller side (8 to 240 px at 480).
SIZE_RANGE = (1 / 60, 1 / 2)
#: Grid of the shape table: log(a / smaller side), axis ratio b / a, IoU level.
GRID_X = np.linspace(np.log(1 / 1000), np.log(2.0), 64)
GRID_R = np.linspace(0.02, 1.0, 32)
GRID_U = np.linspace(0.0, 1.0, 101)


@cache
def offset_share(tau: float) -> float:
    """``rho(tau)``: where an identical circle's centre may lie and keep IoU >= tau.

    The share of a unit circle's area, found by bisection on the lens-area formula.
    """
    def iou(d: float) -> float:
        lens = 2 * math.acos(d / 2) - d / 2 * math.sqrt(4 - d * d)
        return lens / (2 * math.pi - lens)

    lo, hi = 0.0, 2.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if iou(mid) >= tau else (lo, mid)
    return lo * lo


@cache
def reference_shapes() -> FloatArray:
    """(S, 5) ellipses of the null's shape law, sizes in units of the image's smaller side."""
    rng = np.random.default_rng(20201125)
    a = np.exp(rng.uniform(np.log(SIZE_RANGE[0]), np.log(SIZE_RANGE[1]), NUM_REFERENCE_SHAPES))
    b = a * rng.uniform(0.2, 1.0, NUM_REFERENCE_SHAPES)
    angle = rng.uniform(-np.pi / 2, np.pi / 2, NUM_REFERENCE_SHAPES)
    zeros = np.zeros(NUM_REFERENCE_SHAPES)
    out = np.column_stack([zeros, zeros, a, b, angle])
    out.setflags(write=False)
    return out


@cache
def shape_table(scale_fitted: bool) -> FloatArray:
    """``P_S(IoU_0 >= u)`` on the grid (X, R, U), computed once per process (~0.3 s).

    The target's angle does not matter (the law's angles are uniform); with
    ``scale_fitted`` the reference shapes are scaled to the target's area first. Counted as
    ``(hits + 1) / (S + 1)``, so that it never claims more than the sample can show.
    """
    ref = reference_shapes()[None, None]
    a = np.exp(GRID_X)[:, None] * np.ones(len(GRID_R))[None]
    target = np.stack([0 * a, 0 * a, a, a * GRID_R[None], 0 * a], -1)[:, :, None]
    if scale_fitted:
        gain = np.sqrt(target[..., 2] * target[..., 3] / (ref[..., 2] * ref[..., 3]))
        ref = ref * np.ones_like(gain)[..., None]
        ref[..., 2:4] *= gain[..., None]
    ious = np.sort(concentric_iou(ref, target), axis=-1)  # (X, R, S)
    below = np.stack([np.searchsorted(row, GRID_U, side="left")
                      for row in ious.reshape(-1, ious.shape[-1])]).reshape(
        len(GRID_X), len(GRID_R), len(GRID_U))
    # writable on purpose: numba's dispatch of read-only arrays costs tens of microseconds
    return np.asarray((ious.shape[-1] - below + 1) / (ious.shape[-1] + 1))


def _floor_level(u: float) -> float:
    """``u`` rounded down to the table's IoU grid (a lower level only widens the chance)."""
    n = len(GRID_U) - 1
    return float(GRID_U[min(max(math.floor(u * n + 1e-9), 0), n)])


def shape_probability(params: FloatArray, smaller_side: float, u: float,
                      scale_fitted: bool) -> FloatArray:
    """``P_S(IoU_0 >= u)`` (N,) for ellipses (N, 5), read from :func:`shape_table`.

    Conservatively: the IoU level just below ``u`` and the largest of the four grid nodes
    around each ellipse's size and axis ratio.
    """
    table = shape_table(scale_fitted)
    big = np.maximum(params[:, 2], params[:, 3])
    x = np.log(big / smaller_side)
    r = np.minimum(params[:, 2], params[:, 3]) / big
    iu = int(np.clip(np.floor(u * (len(GRID_U) - 1) + 1e-9), 0, len(GRID_U) - 1))
    ix = np.clip(np.searchsorted(GRID_X, x) - 1, 0, len(GRID_X) - 2)
    ir = np.clip(np.searchsorted(GRID_R, r) - 1, 0, len(GRID_R) - 2)
    level = table[:, :, iu]
    return np.asarray(np.maximum.reduce([level[ix, ir], level[ix + 1, ir], level[ix, ir + 1],
                                         level[ix + 1, ir + 1]]))


def chance_probabilities(pairs: IntArray, projected: FloatArray, num_detections: int,
                         image_size: tuple[float, float], u: float, scale_fitted: bool = False
                         ) -> tuple[FloatArray, FloatArray]:
    """``(p_d, q_d)`` (D,) each: chance inlier probabilities at IoU ``u`` (see the module).

    Args:
        pairs: (P, 2) ``[detection, object]`` candidate pairs.
        projected: (M, 5) every object's projection under the pose (NaN rows: none).
        num_detections: D.
        image_size: (width, height) px.
        u: the IoU the chance inliers must reach.
        scale_fitted: the solver fitted each sample ellipse's size as well as its centre
            (P1E, P2E): ``q_d`` then compares shapes at equal area.
    """
    width, height = image_size
    side = float(min(width, height))
    ok = np.isfinite(projected).all(axis=1)
    shape, pos = np.zeros(len(projected)), np.zeros(len(projected))
    sample_shape = np.zeros(len(projected))
    if ok.any():
        proj = projected[ok]
        shape[ok] = shape_probability(proj, side, u, False)
        sample_shape[ok] = shape_probability(proj, side, u, True) if scale_fitted else shape[ok]
        area = np.pi * proj[:, 2] * proj[:, 3]
        pos[ok] = (offset_share(_floor_level(u)) * area * _box_inside(proj, width, height)
                   / (width * height))
    p, q = np.zeros(num_detections), np.zeros(num_detections)
    np.add.at(p, pairs[:, 0], (pos * shape)[pairs[:, 1]])
    np.add.at(q, pairs[:, 0], sample_shape[pairs[:, 1]])
    return np.minimum(p, 1.0), np.minimum(q, 1.0)


def _box_inside(params: FloatArray, width: float, height: float) -> FloatArray:
    """Share (N,) of each ellipse's axis-aligned box inside the image ``[0, W] x [0, H]``."""
    cx, cy, a, b, angle = params.T
    c, s = np.cos(angle), np.sin(angle)
    hx = np.sqrt((a * c) ** 2 + (b * s) ** 2)
    hy = np.sqrt((a * s) ** 2 + (b * c) ** 2)
    ix = np.clip(np.minimum(cx + hx, width) - np.maximum(cx - hx, 0.0), 0.0, None)
    iy = np.clip(np.minimum(cy + hy, height) - np.maximum(cy - hy, 0.0), 0.0, None)
    return np.asarray(ix * iy / np.maximum(4 * hx * hy, 1e-300))


def log10_tail(p: FloatArray, k: int) -> float:
    """``log10 P(K >= k)`` for ``K`` a sum of independent Bernoulli(``p``) (exact)."""
    if k <= 0:
        return 0.0
    dist = np.zeros(len(p) + 1)
    dist[0] = 1.0
    for q in p:  # dist[j] = P(j successes so far)
        dist[1:] = dist[1:] * (1 - q) + dist[:-1] * q
        dist[0] *= 1 - q
    tail = float(dist[k:].sum())
    return math.log10(tail) if tail > 0 else -300.0


def log10_tests(num_pairs: int, sample_size: int) -> float:
    """``log10 C(P, s)``: the minimal samples a search over ``P`` pairs could draw."""
    if num_pairs < sample_size:
        return 0.0
    return (math.lgamma(num_pairs + 1) - math.lgamma(sample_size + 1)
            - math.lgamma(num_pairs - sample_size + 1)) / math.log(10)


def log10_nfa(pairs: IntArray, projected: FloatArray, inliers: BoolArray, ious: FloatArray,
              image_size: tuple[float, float], sample_size: int,
              scale_fitted: bool = False) -> float:
    """``log10`` of the number of false alarms of a pose (see the module).

    One compiled call (:func:`_nfa_kernel`); :func:`chance_probabilities`, :func:`log10_tail`
    and :func:`log10_tests` are the same steps in numpy, which the tests compare it with.

    Args:
        pairs: (P, 2) candidate pairs of the frame.
        projected: (M, 5) the objects' projections under the pose.
        inliers: (D,) the pose's inliers.
        ious: (D,) each detection's IoU with its matched projection.
        image_size: (width, height) px.
        sample_size: ``s``, pairs per minimal sample of the solver that found the pose.
        scale_fitted: that solver fits the sample ellipses' sizes too (P1E, P2E).
    """
    k = int(np.count_nonzero(inliers))
    u = float(ious[inliers].min()) if k else 1.0
    return log10_tests(len(pairs), sample_size) + _nfa_kernel(
        np.ascontiguousarray(pairs, np.int64), np.ascontiguousarray(projected, float),
        np.ascontiguousarray(inliers, np.bool_), float(image_size[0]), float(image_size[1]),
        u, offset_share(_floor_level(u)), int(sample_size), shape_table(False),
        shape_table(True) if scale_fitted else shape_table(False), GRID_X, GRID_R)


@kernel
def _nfa_kernel(pairs: IntArray, projected: FloatArray, inliers: BoolArray, width: float,
                height: float, u: float, rho: float, sample_size: int, table: FloatArray,
                sample_table: FloatArray, grid_x: FloatArray, grid_r: FloatArray) -> float:
    """``log10 (prod_sample q_d * P(K >= k - s))`` of :func:`log10_nfa` (without ``N``)."""
    m, n_det = projected.shape[0], inliers.shape[0]
    n_u = table.shape[2]
    iu = min(max(int(np.floor(u * (n_u - 1) + 1e-9)), 0), n_u - 1)
    side = min(width, height)
    shape, sample_shape, pos = np.zeros(m), np.zeros(m), np.zeros(m)
    for j in range(m):
        cx, cy, a, b, angle = projected[j]
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(a) and np.isfinite(b)
                and np.isfinite(angle)):
            continue
        big, small = max(a, b), min(a, b)
        ix = min(max(np.searchsorted(grid_x, np.log(big / side)) - 1, 0), grid_x.shape[0] - 2)
        ir = min(max(np.searchsorted(grid_r, small / big) - 1, 0), grid_r.shape[0] - 2)
        shape[j] = max(table[ix, ir, iu], table[ix + 1, ir, iu], table[ix, ir + 1, iu],
                       table[ix + 1, ir + 1, iu])
        sample_shape[j] = max(sample_table[ix, ir, iu], sample_table[ix + 1, ir, iu],
                              sample_table[ix, ir + 1, iu], sample_table[ix + 1, ir + 1, iu])
        c, s = np.cos(angle), np.sin(angle)
        hx = np.sqrt((a * c) ** 2 + (b * s) ** 2)
        hy = np.sqrt((a * s) ** 2 + (b * c) ** 2)
        ox = max(min(cx + hx, width) - max(cx - hx, 0.0), 0.0)
        oy = max(min(cy + hy, height) - max(cy - hy, 0.0), 0.0)
        visible = ox * oy / max(4 * hx * hy, 1e-300)
        pos[j] = rho * np.pi * a * b * visible / (width * height)
    p, q = np.zeros(n_det), np.zeros(n_det)
    for row in range(pairs.shape[0]):
        d, j = pairs[row, 0], pairs[row, 1]
        p[d] += pos[j] * shape[j]
        q[d] += sample_shape[j]
    k = 0
    for d in range(n_det):
        p[d], q[d] = min(p[d], 1.0), min(q[d], 1.0)
        k += inliers[d]
    taken = np.zeros(n_det, np.bool_)  # the sample: the s inliers of largest q
    log_sample = 0.0
    for _ in range(min(sample_size, k)):
        best = -1
        for d in range(n_det):
            if inliers[d] and not taken[d] and (best < 0 or q[d] > q[best]):
                best = d
        taken[best] = True
        log_sample += np.log10(q[best]) if q[best] > 0 else -300.0
    need = k - min(sample_size, k)
    dist = np.zeros(n_det + 1)
    dist[0] = 1.0
    count = 0
    for d in range(n_det):
        if taken[d]:
            continue
        count += 1
        for j in range(count, 0, -1):
            dist[j] = dist[j] * (1 - p[d]) + dist[j - 1] * p[d]
        dist[0] *= 1 - p[d]
    tail = 0.0
    for j in range(need, count + 1):
        tail += dist[j]
    return max(log_sample, -300.0) + (np.log10(tail) if tail > 0 else -300.0)


def implausible(R: FloatArray, t: FloatArray, centers: FloatArray, frames: FloatArray,
                inlier_objects: IntArray, up: FloatArray | None = None,
                floor: float | None = None, ceiling: float | None = None) -> str | None:
    """Why a pose ``cam_from_world = (R, t)`` cannot be, or None.

    Args:
        R: (3, 3) rotation of ``cam_from_world``.
        t: (3,) its translation.
        centers: (M, 3) ellipsoid centres (world).
        frames: (M, 3, 3) their axes as rows divided by the semi-axes (``|frames @ (x - c)|
            < 1`` inside).
        inlier_objects: indices of the objects the inliers matched.
        up: (3,) the world's unit vertical.
        floor: the floor's height along ``up`` (m), if the map has one.
        ceiling: the ceiling's height along ``up`` (m), if the map has one.
    """
    code = _implausible_kernel(np.ascontiguousarray(R, float), np.ascontiguousarray(t, float),
                               centers, frames, np.ascontiguousarray(inlier_objects, np.int64))
    height = None if up is None else float(-(R.T @ t) @ up)
    if code == 0 and floor is not None and height is not None and height < floor:
        return "the camera is below the floor"
    if code == 0 and ceiling is not None and height is not None and height > ceiling:
        return "the camera is above the ceiling"
    return (None, "an inlier object is behind the camera", "the camera is inside an object")[code]


@kernel
def _implausible_kernel(R: FloatArray, t: FloatArray, centers: FloatArray, frames: FloatArray,
                        inlier_objects: IntArray) -> int:
    """0: plausible; 1: an inlier object behind the camera; 2: the camera inside an object."""
    for j in inlier_objects:
        c = centers[j]
        if R[2, 0] * c[0] + R[2, 1] * c[1] + R[2, 2] * c[2] + t[2] <= 0:
            return 1
    eye = np.zeros(3)
    for i in range(3):  # -R^T t
        eye[i] = -(R[0, i] * t[0] + R[1, i] * t[1] + R[2, i] * t[2])
    for m in range(centers.shape[0]):
        norm = 0.0
        for i in range(3):
            v = (frames[m, i, 0] * (eye[0] - centers[m, 0]) + frames[m, i, 1]
                 * (eye[1] - centers[m, 1]) + frames[m, i, 2] * (eye[2] - centers[m, 2]))
            norm += v * v
        if norm < 1.0:
            return 2
    return 0

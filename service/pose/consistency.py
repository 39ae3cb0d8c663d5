"""Which candidate pairs can be true together: depth from size, guided minimal samples.

A detection's ellipse tells roughly how far its object is: an object of largest semi-axis
``a_max`` and smallest ``a_min`` seen with semi-axes ``A ≥ B`` px is at a depth between
``f · a_min / (s · B)`` and ``s · f · a_max / A`` (``s`` = :data:`REACH_SLACK`, for the
perspective's stretch off-axis and the ellipse's noise). Two pairs ``(d₁, m₁)``, ``(d₂, m₂)``
put their objects on the two bearings ``u₁``, ``u₂`` of the ellipse centres at such depths,
so the objects' true distance ``|c₁ − c₂|`` must lie between the least and the largest
distance of two points on those two ray segments (give or take the objects' radii: the
centre of an ellipse is not exactly the projection of the object's centre). With dozens of
instances per label (a venue) most pairs of pairs fail this, the true ones never do.

:func:`guided_samples` lists the minimal samples (2 or 3 pairs) whose pairs are all
compatible, in a seeded random order; RANSAC visits that list in order
(:func:`service.pose.ransac.ransac`), which is what keeps P3P tractable when a random
draw of three pairs among hundreds would almost never be all right. (Ranking the samples by
how many pairs are compatible with all of theirs was tried: in a venue the false ones in
dense shelves have more such neighbours than the true ones.)
"""

from __future__ import annotations

import numpy as np

from service.geometry.jit import kernel
from service.geometry.types import BoolArray, FloatArray
from service.pose.types import IntArray, PoseProblem

#: How much farther than ``f · a_max / A`` (and nearer than ``f · a_min / B``) an object
#: may be and still project to a detection of semi-axes ``A ≥ B`` px (off-axis perspective
#: stretches outlines by up to 1/cos²θ).
REACH_SLACK = 1.5
#: An ellipse whose bounding box comes this close (px) to the image border may be cut by
#: it: its size says nothing of how near the object is (only of how far it can be).
BORDER_PX = 2.0


def depth_bounds(problem: PoseProblem, pairs: IntArray) -> tuple[FloatArray, FloatArray]:
    """Least and largest depth (m) of each pair's object, (P,) each; see the module text.

    The least is 0 for ellipses that touch the image border (``problem.image_size``, or
    twice the principal point).
    """
    f = float(max(problem.K[0, 0], problem.K[1, 1]))
    width, height = problem.image_size or (2 * problem.K[0, 2] + 1, 2 * problem.K[1, 2] + 1)
    return _depth_bounds(np.ascontiguousarray(problem.pair_params(pairs), dtype=np.float64),
                         np.ascontiguousarray(problem.ellipsoids.axes[pairs[:, 1]]), f,
                         float(width), float(height))


@kernel
def _depth_bounds(params: FloatArray, axes: FloatArray, f: float, width: float,
                  height: float) -> tuple[FloatArray, FloatArray]:
    """:func:`depth_bounds` from the pairs' ellipse params (P, 5) and semi-axes (P, 3)."""
    n = params.shape[0]
    near, far = np.empty(n), np.empty(n)
    for i in range(n):
        cx, cy, a, b, angle = params[i, 0], params[i, 1], params[i, 2], params[i, 3], params[i, 4]
        big, small = max(a, b), min(a, b)
        far[i] = REACH_SLACK * f * axes[i].max() / max(big, 1e-9)
        c, s = np.cos(angle), np.sin(angle)
        half_w = np.sqrt((a * c) ** 2 + (b * s) ** 2)
        half_h = np.sqrt((a * s) ** 2 + (b * c) ** 2)
        cut = (cx - half_w < BORDER_PX or cy - half_h < BORDER_PX
               or cx + half_w > width - 1 - BORDER_PX or cy + half_h > height - 1 - BORDER_PX)
        near[i] = 0.0 if cut else f * axes[i].min() / (REACH_SLACK * max(small, 1e-9))
    return near, far


def compatible_pairs(problem: PoseProblem, pairs: IntArray, rays: FloatArray) -> BoolArray:
    """(P, P) whether each two candidate pairs (P, 2) can both be true.

    They can when their detections and objects differ and the objects' distance is
    consistent with their depth bounds and bearings ``rays`` (P, 3), any norm.
    """
    near, far = depth_bounds(problem, pairs)
    ell = problem.ellipsoids
    return np.asarray(_compatible(
        np.ascontiguousarray(pairs), np.ascontiguousarray(rays, dtype=np.float64),
        np.ascontiguousarray(ell.center[pairs[:, 1]]),
        np.ascontiguousarray(ell.axes[pairs[:, 1]].max(axis=1)), near, far))


@kernel
def _segment_distances(cos: float, n1: float, f1: float, n2: float, f2: float
                       ) -> tuple[float, float]:
    """Least and largest ``|z₁ u₁ − z₂ u₂|`` for ``z₁ ∈ [n1, f1]``, ``z₂ ∈ [n2, f2]``.

    The squared distance is convex in (z₁, z₂) with its minimum at 0 (outside the box), so
    the largest is at a corner and the least on an edge, where it is a 1-D quadratic.
    """
    largest = 0.0
    for z1 in (n1, f1):
        for z2 in (n2, f2):
            largest = max(largest, z1 * z1 + z2 * z2 - 2.0 * z1 * z2 * cos)
    least = np.inf
    for z1 in (n1, f1):
        z2 = min(max(z1 * cos, n2), f2)
        least = min(least, z1 * z1 + z2 * z2 - 2.0 * z1 * z2 * cos)
    for z2 in (n2, f2):
        z1 = min(max(z2 * cos, n1), f1)
        least = min(least, z1 * z1 + z2 * z2 - 2.0 * z1 * z2 * cos)
    return np.sqrt(max(least, 0.0)), np.sqrt(max(largest, 0.0))


@kernel
def _compatible(pairs: IntArray, rays: FloatArray, centers: FloatArray, radii: FloatArray,
                near: FloatArray, far: FloatArray) -> BoolArray:
    n = pairs.shape[0]
    unit = np.empty((n, 3))
    for i in range(n):
        norm = np.sqrt(rays[i, 0] ** 2 + rays[i, 1] ** 2 + rays[i, 2] ** 2)
        for k in range(3):
            unit[i, k] = rays[i, k] / norm
    ok = np.zeros((n, n), np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            if pairs[i, 0] == pairs[j, 0] or pairs[i, 1] == pairs[j, 1]:
                continue
            cos = unit[i, 0] * unit[j, 0] + unit[i, 1] * unit[j, 1] + unit[i, 2] * unit[j, 2]
            least, largest = _segment_distances(min(max(cos, -1.0), 1.0), near[i], far[i],
                                                near[j], far[j])
            d = np.sqrt((centers[i, 0] - centers[j, 0]) ** 2
                        + (centers[i, 1] - centers[j, 1]) ** 2
                        + (centers[i, 2] - centers[j, 2]) ** 2)
            tol = radii[i] + radii[j]
            if least - tol <= d <= largest + tol:
                ok[i, j] = ok[j, i] = True
    return ok


def guided_samples(compatible: BoolArray, size: int, seed: int) -> IntArray:
    """Every sample (T, size) of mutually compatible pairs, in a random order fixed by seed.

    ``size`` is 2 or 3. Visiting them in that order is sampling without replacement from
    the samples that can be right, so RANSAC's stopping rule holds with ``T`` in place of
    ``C(P, size)`` (:func:`service.pose.ransac.ransac`).
    """
    if size not in (2, 3):
        raise ValueError("guided samples are pairs or triples")
    return np.asarray(_cliques(np.ascontiguousarray(compatible), size, seed))


@kernel
def _cliques(ok: BoolArray, size: int, seed: int) -> IntArray:
    """Every compatible pair (size 2) or triangle (size 3), (T, size), i < j < k, shuffled."""
    out = np.empty((_clique_rows(ok, size, None), size), np.int64)
    _clique_rows(ok, size, out)
    _shuffle_rows(out, seed)
    return out


@kernel
def _clique_rows(ok: BoolArray, size: int, out: IntArray | None) -> int:
    """How many pairs / triangles ``ok`` holds; writes them into ``out`` when given."""
    n, row = ok.shape[0], 0
    for i in range(n):
        for j in range(i + 1, n):
            if not ok[i, j]:
                continue
            if size == 2:
                if out is not None:
                    out[row, 0], out[row, 1] = i, j
                row += 1
                continue
            for k in range(j + 1, n):
                if ok[i, k] and ok[j, k]:
                    if out is not None:
                        out[row, 0], out[row, 1], out[row, 2] = i, j, k
                    row += 1
    return row


@kernel
def _shuffle_rows(rows: IntArray, seed: int) -> None:
    """Shuffle the rows in place (Fisher–Yates), on numba's generator seeded here.

    The order depends on the seed only; cheaper than creating a NumPy generator.
    """
    np.random.seed(seed)  # noqa: NPY002 - numba's nopython random API is the legacy one
    for i in range(rows.shape[0] - 1, 0, -1):
        j = np.random.randint(0, i + 1)  # noqa: NPY002 - as above
        for c in range(rows.shape[1]):
            rows[i, c], rows[j, c] = rows[j, c], rows[i, c]

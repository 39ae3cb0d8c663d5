"""The alignments a session's search tries, and their scores on every frame.

With ``session_up``, two ellipse-ellipsoid pairs of distinct objects from any frames
(:func:`_two_pair_alignments`); without it, frames posed alone and lifted to the session,
and three pairs placed at their sizes' depths (:func:`_three_pair_alignments`). Then a
centre pre-score (:func:`_prescore`) and the exact ellipse IoU (:func:`_exact`) on every
frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.rigid import (
    Rigid3,
    basis_with_last,
    depths_on_rays,
    rigid_from_points,
)
from service.geometry.types import BoolArray, FloatArray
from service.pose.estimate import (
    pose_candidates,
)
from service.pose.scoring import (
    centre_prescore,
    session_exact,
)
from service.pose.session.frames import _Frames
from service.pose.significance import (
    log10_tests,
)
from service.pose.solvers.gravity import YAW_GRID, gravity_alignment, gravity_one_ellipse
from service.pose.solvers.p1e import p1e_arrays
from service.pose.types import (
    IntArray,
    PoseOptions,
)

#: Without ``session_up``, three pairs of distinct objects from any frames give an alignment
#: (:func:`_three_pair_alignments`) when the offsets their
#: sizes' depths place them at agree with the map's within this share of their depths (plus
#: :data:`OFFSET_SLACK_M`) ...
DEPTH_SLACK_SHARE = 0.3


#: ... and this many such triples at most are tried, those that agree best of this many
#: at most found (:data:`TRIPLE_CHUNK` couples of pairs at a time).
MAX_TRIPLES, MAX_ENUMERATED_TRIPLES, TRIPLE_CHUNK = 1000, 50_000, 1024


#: The two- and three-pair searches place this many pairs at most (:meth:`_Placed.limited`),
#: and the two-pair search keeps this many agreeing couples at most. Their matrices are
#: pairs × pairs, their hypotheses couples × yaws: a venue session of 16 frames and 155
#: detections without a location prior (~40 namesakes each) took 56 s with
#: ``session_up`` and 17 s without. Generated sessions place at most 218 pairs and keep at
#: most ~840 couples (venue walks with a 5 m prior, bundled maps): these leave them as
#: they were.
MAX_PLACED, MAX_COUPLES = 512, 2048


#: Two pairs whose objects' offsets, in the map and as their frames place them in the
#: session, differ by more than this (m, plus a share of the depths) vertically or in
#: horizontal length give no alignment.
OFFSET_SLACK_M, OFFSET_SLACK_SHARE = 0.05, 0.05


@dataclass(frozen=True)
class _Search:
    """How widely an alignment is searched for (:func:`_hypotheses`).

    Attributes:
        jitter: yaws (radians) tried about each two-pair alignment's own (with
            ``session_up``): its yaw rests on two single-pair depths, a few degrees off for
            small ellipses.
        lifted: without ``session_up``, at most this many frames are posed alone and
            lifted (those with the most detections, the latest first); None: every frame.
        poses: ... each giving this many of its poses at most
            (:func:`~service.pose.estimate.pose_candidates`): its refined best, and
            distinct ones it cannot tell from it, which the other frames may.
        triples: without ``session_up``, whether three pairs across frames give
            alignments too (:func:`_three_pair_alignments`) where frames posed alone do;
            they always do where none does.
        tries: at most this many of the best hypotheses are fitted and tested, distinct
            ones in turn, until one passes (:func:`_aligned`).
        yaws: with ``session_up``, the two-pair alignments place every pair at this many
            yaws of the session about the up, evenly spread, each yaw's couples apart
            (:func:`_session_centres`); 0: each frame at the yaw 0 of its own gravity
            alignment, once.
    """

    jitter: FloatArray
    lifted: int | None
    poses: int
    triples: bool = False
    tries: int = 1
    yaws: int = 0


#: The answer's own search. Without ``session_up`` it poses alone the 8 frames of most
#: detections at most (a generated session's 3-8 frames, all of them): a frame of 8-12
#: venue detections takes ~80 ms alone: a 16-frame window of them took 2.2 s, now 1.5 s.
#: It tries 4 hypotheses: on 200 venue walks without ``session_up`` (seeds 2-3) 138 right
#: with one, 145 with two, 149 with four, 151 with six, 5 wrong each (131 before fits
#: that fail the test grew, :func:`_tested`). Only sessions refused pay for the tries.
#: The checks' searches try one, as they were measured.
MAIN_SEARCH = _Search(np.radians([-3.0, 0.0, 3.0]), 8, 8, True, 4)

#: With ``session_up``, where the main search finds nothing that passes the test, this one
#: runs (:func:`~service.pose.session.align.align_session`): the pairs placed at 8 yaws of
#: the session, every 45°, instead of each frame's own yaw 0. An elongated object's
#: outline, and so the depth P1E places it at, changes with the yaw it is seen at: at a
#: frame's yaw 0 the venue's true pairs were placed 0.1-1.2 m off, their couples failed
#: the offsets' test, and no hypothesis came within 15 cm of the truth. On 500 venue walks
#: with ``session_up`` (seeds 0-4) it ran for 31 refused walks and answered 4 of them, all
#: right: 462 -> 466 right, 3 -> 3 wrong. Its yaws share :data:`MAX_COUPLES` (each keeps
#: an eighth), so it costs about one more search: 3 mirrored venue sessions of 16 rich
#: frames took 1.25-1.54 s instead of 0.56-0.64 (4.6-5.2 s with every yaw keeping all).
PLACED_SEARCH = replace(MAIN_SEARCH, yaws=8)


def _up_rotation(a: FloatArray, b: FloatArray) -> FloatArray:
    """A rotation (3, 3) taking the unit vector ``a`` to ``b`` (the shortest one)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        return np.asarray(Rotation.from_rotvec(np.pi * basis_with_last(a)[0]).as_matrix())
    return np.asarray(Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix())


def _hypotheses(data: _Frames, up_s: FloatArray | None, options: PoseOptions,
                search: _Search = MAIN_SEARCH) -> tuple[FloatArray, FloatArray, float]:
    """Alignments (H, 3, 3), (H, 3) and the number of tests they stand for (log10).

    With ``session_up``: the two-pair alignments (:func:`_two_pair_alignments`, each at
    the yaws ``search.jitter`` about its own), or where no two pairs of distinct objects
    give one, every pair over the yaw grid. Without: frames of two or more detections
    (``search.lifted`` of them at most) posed alone, ``search.poses`` of each frame's poses
    lifted to the session; and three pairs of any frames (:func:`_three_pair_alignments`)
    with ``search.triples`` or where no frame gives a pose. With ``search.triples``, a frame
    of two detections (P2E's) is posed only when its search tries every couple of their
    candidates (:func:`_couples`, at most ``max_p2e_samples``): in a venue, ~40 namesakes
    each give ~1600 couples, of which the frame's 12 tries rarely hold the right one (on
    300 venue walks, 198 right with them, 201 without, in half the time).
    """
    Rs: list[FloatArray] = []
    ts: list[FloatArray] = []
    if up_s is not None:
        yaws = [None] if not search.yaws else list(np.arange(search.yaws) * 2 * np.pi /
                                                   search.yaws)
        two = [_two_pair_alignments(data, up_s, search.jitter, yaw, MAX_COUPLES // len(yaws))
               for yaw in yaws]  # as many couples at most as one placement keeps
        R2, t2 = np.concatenate([R for R, _ in two]), np.concatenate([t for _, t in two])
        if len(R2):
            Rs, ts = [R2], [t2]
        else:
            for f, pairs in zip(data.frames, data.pairs, strict=True):
                if not len(pairs):
                    continue
                p = f.problem
                ell = p.ellipsoids[pairs[:, 1]]
                down_cam = -(f.session_from_cam.R.T @ up_s)
                R_cw, t_cw = gravity_one_ellipse(ell.center, ell.R, ell.axes,
                                                 p.pair_params(pairs).reshape(-1, 5), p.K,
                                                 down_cam, p.up)
                _lift(Rs, ts, R_cw, t_cw, f.session_from_cam)
        # Counted as the yaw grid's tests, which bound the two-pair ones (pairs² ≤ pairs ×
        # yaws for the few dozen pairs of a session), times the searches run: the main
        # one's, and the placed yaws' after it.
        tests = log10_tests(sum(len(p) for p in data.pairs), 1) + math.log10(len(YAW_GRID)) \
            + math.log10(1 + search.yaws)
    else:
        free = replace(options, verify=False, max_log10_nfa=math.inf)
        posed = [i for i, f in enumerate(data.frames) if f.problem.num_detections > 2 or (
            f.problem.num_detections == 2 and (
                not search.triples or _couples(data.pairs[i]) <= options.max_p2e_samples))]
        posed.sort(key=lambda i: (-data.frames[i].problem.num_detections, -i))
        for i in sorted(posed[:search.lifted]):
            f, reach = data.frames[i], data.reach[i]
            R_cw, t_cw = pose_candidates(f.problem, free, reach, search.poses)
            if len(R_cw):
                _lift(Rs, ts, R_cw, t_cw, f.session_from_cam)
        if search.triples or not Rs:
            R3, t3 = _three_pair_alignments(data)
            if len(R3):
                Rs, ts = [*Rs, R3], [*ts, t3]
        tests = log10_tests(sum(len(p) for p in data.pairs), 3)
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), 0.0
    return np.concatenate(Rs), np.concatenate(ts), tests


def _couples(pairs: IntArray) -> int:
    """Couples of candidate pairs (P, 2) of two distinct detections and distinct objects."""
    n = 0
    for d in np.unique(pairs[:, 0]):
        mine, others = pairs[pairs[:, 0] == d], pairs[pairs[:, 0] > d]
        n += int(np.sum(mine[:, 1][:, None] != others[:, 1][None, :]))
    return n


@dataclass(frozen=True)
class _Placed:
    """Every usable pair of a session's frames, its object's centre placed in the session.

    Each field is (Q,) or (Q, 3): the frame, the row into that frame's pairs, the
    detection, the map object, its centre in the map, its centre in the session frame as
    the pair places it, and its depth in the camera (m).
    """

    frame: IntArray
    row: IntArray
    detection: IntArray
    obj: IntArray
    centre_map: FloatArray
    centre_session: FloatArray
    depth: FloatArray

    @classmethod
    def of(cls, parts: list[tuple[np.ndarray, ...]]) -> _Placed:
        """The frames' parts, each a tuple of the seven fields for that frame, joined."""
        if not parts:
            no = np.zeros(0, np.int64)
            return cls(no, no, no, no, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        fr, r, d, o, cm, cs, z = (np.concatenate(c) for c in zip(*parts, strict=True))
        return cls(fr.astype(np.int64), r.astype(np.int64), d.astype(np.int64),
                   o.astype(np.int64), cm, cs, z)

    def limited(self, most: int) -> _Placed:
        """At most ``most`` of the pairs: those of the detections with fewest candidates.

        A detection whose label has few objects in reach tells more; the order is stable
        (frames, then rows), so that the same session keeps the same pairs.
        """
        if len(self.frame) <= most:
            return self
        key = self.frame * (int(self.detection.max()) + 1) + self.detection
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        keep = np.sort(np.argsort(counts[inverse], kind="stable")[:most])
        return _Placed(self.frame[keep], self.row[keep], self.detection[keep],
                       self.obj[keep], self.centre_map[keep], self.centre_session[keep],
                       self.depth[keep])

    def distinct(self) -> BoolArray:
        """(Q, Q) whether two pairs are of distinct objects and distinct detections."""
        same_detection = (self.frame[:, None] == self.frame[None, :]) & \
            (self.detection[:, None] == self.detection[None, :])
        return np.asarray((self.obj[:, None] != self.obj[None, :]) & ~same_detection)


def _session_centres(data: _Frames, up_s: FloatArray, yaw: float | None = None) -> _Placed:
    """Every pair's object centre in the session frame (:class:`_Placed`).

    Per pair: P1E at one yaw (the frame's gravity from ``up_s``) puts the ellipsoid's centre
    in the camera frame; a yaw about the map's up turns the camera about the vertical, so
    the centre's place in the camera frame, and in the session frame, depends on it only
    through the ellipsoid's outline, which the yaw turns (for an elongated object, much).
    ``yaw`` None: each frame at the yaw 0 of its own gravity alignment; else every frame
    at that yaw (radians) of the session's alignment about the map's up, one orientation
    for the whole session, as the truth is.
    """
    parts: list[tuple[np.ndarray, ...]] = []
    if yaw is not None:  # the map_from_session rotation at that yaw
        up_m = data.frames[0].problem.up / np.linalg.norm(data.frames[0].problem.up)
        R_ms = np.asarray(Rotation.from_rotvec(yaw * up_m).as_matrix()) @ \
            _up_rotation(up_s, up_m)
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        if not len(pairs):
            continue
        p, S = f.problem, f.session_from_cam
        ell = p.ellipsoids[pairs[:, 1]]
        if yaw is None:
            A, U = gravity_alignment(-(S.R.T @ up_s), p.up)
            R_cw = A @ U  # the yaw 0 of R_cw(ψ) = A Rz(ψ) U
        else:
            R_cw = (R_ms @ S.R).T
        E, ok = p1e_arrays(R_cw.T, ell.center, ell.R, ell.axes,
                           p.pair_params(pairs).reshape(-1, 5), p.K)
        in_cam = (ell.center - E) @ R_cw.T  # (N, 3) the centres in the camera frame
        keep = np.flatnonzero(ok & (in_cam[:, 2] > 0))
        parts.append((np.full(len(keep), i), keep, pairs[keep, 0],
                      data.objects[i][pairs[keep, 1]], ell.center[keep],
                      in_cam[keep] @ S.R.T + S.t, np.linalg.norm(in_cam[keep], axis=1)))
    return _Placed.of(parts)


def _sized_centres(data: _Frames) -> _Placed:
    """Every pair's object centre in the session frame at the distance its size gives.

    Without an orientation: on the ray through the pair's ellipse centre, at the distance
    ``f r / (sqrt(a b) cos^1.5 θ)`` (``r`` the ellipsoid's geometric-mean semi-axis, ``a, b``
    the ellipse's, ``θ`` the ray's angle off the optical axis). A sphere of angular radius
    ``α`` there images as an ellipse of semi-axes ``f α / cos θ`` across the ray and
    ``f α / cos² θ`` along it: without the ``cos^1.5 θ`` the objects off the image centre
    were placed 10-35 % too near (venue walks; the triples of their true pairs failed
    :data:`DEPTH_SLACK_SHARE`).
    """
    parts: list[tuple[np.ndarray, ...]] = []
    for i, (f, pairs) in enumerate(zip(data.frames, data.pairs, strict=True)):
        if not len(pairs):
            continue
        p, S, scorer = f.problem, f.session_from_cam, data.scorers[i]
        params = scorer.det_params
        ray = scorer.pair_rays / np.linalg.norm(scorer.pair_rays, axis=1, keepdims=True)
        focal = math.sqrt(float(p.K[0, 0] * p.K[1, 1]))
        depth = focal * np.cbrt(np.prod(p.ellipsoids.axes[pairs[:, 1]], axis=1)) / \
            (np.sqrt(params[:, 2] * params[:, 3]) * ray[:, 2] ** 1.5)  # ray[:, 2]: cos θ
        parts.append((np.full(len(pairs), i), np.arange(len(pairs)), pairs[:, 0],
                      data.objects[i][pairs[:, 1]], p.ellipsoids.center[pairs[:, 1]],
                      S.t + (depth[:, None] * ray) @ S.R.T, depth))
    return _Placed.of(parts)


def _two_pair_alignments(data: _Frames, up_s: FloatArray, jitter: FloatArray,
                         yaw: float | None = None, most_couples: int | None = None
                         ) -> tuple[FloatArray, FloatArray]:
    """4-DoF alignments (H, 3, 3), (H, 3) from two pairs of distinct objects, any frames.

    Two ellipse–ellipsoid pairs, seen from two cameras whose relative pose the tracker
    gives (a generalized camera), fix the yaw in closed form: their objects' offset in the
    session frame (:func:`_session_centres`), turned so that ``up_s`` is the map's up, must
    turn about the map's up onto their offset in the map. Two pairs whose offsets disagree
    in height or horizontal length by more than :data:`OFFSET_SLACK_M` plus
    :data:`OFFSET_SLACK_SHARE` of their depths give none. Each of the two pairs then gives
    one alignment per yaw of ``jitter`` (radians) about the found one: P1E at that
    orientation places its frame's camera. ``yaw``: where the pairs are placed
    (:func:`_session_centres`); ``most_couples``: the couples kept at most (None:
    :data:`MAX_COUPLES`).
    """
    most_couples = MAX_COUPLES if most_couples is None else most_couples
    q = _session_centres(data, up_s, yaw).limited(MAX_PLACED)
    up_m = data.frames[0].problem.up / np.linalg.norm(data.frames[0].problem.up)
    turn = _up_rotation(up_s, up_m)  # the session's axes turned so that its up is the map's
    c_m, c_s = q.centre_map, q.centre_session @ turn.T  # (Q, 3) each, up along up_m
    z_m, z_s = c_m @ up_m, c_s @ up_m
    depth = q.depth
    # Heights first, as (Q, Q) scalars: most pairs of a venue's objects fail there.
    rise = z_m - z_s
    height_ok = np.abs(rise[:, None] - rise[None, :]) <= \
        OFFSET_SLACK_M + OFFSET_SLACK_SHARE * (depth[:, None] + depth[None, :])
    a, b = np.nonzero(height_ok & q.distinct())
    h_m = (c_m[a] - c_m[b]) - (z_m[a] - z_m[b])[:, None] * up_m  # horizontal offsets
    h_s = (c_s[a] - c_s[b]) - (z_s[a] - z_s[b])[:, None] * up_m
    n_m, n_s = np.linalg.norm(h_m, axis=1), np.linalg.norm(h_s, axis=1)
    slack = OFFSET_SLACK_M + OFFSET_SLACK_SHARE * (depth[a] + depth[b])
    share = np.abs(n_m - n_s) / slack
    ok = np.flatnonzero((share <= 1) & (n_m > 1e-3) & (n_s > 1e-3))
    if len(ok) > most_couples:  # those whose horizontal offsets agree best
        ok = np.sort(ok[np.argsort(share[ok], kind="stable")[:most_couples]])
    a, h_m, h_s = a[ok], h_m[ok], h_s[ok]
    found = np.arctan2(np.cross(h_s, h_m) @ up_m, np.sum(h_s * h_m, axis=1))
    found = (found[:, None] + jitter).ravel()
    a = np.repeat(a, len(jitter))
    R_ms = np.asarray(Rotation.from_rotvec(found[:, None] * up_m).as_matrix()
                      ).reshape(-1, 3, 3) @ turn
    Rs, ts = [np.zeros((0, 3, 3))], [np.zeros((0, 3))]
    for i in np.unique(q.frame[a]):
        mine = np.flatnonzero(q.frame[a] == i)
        f = data.frames[i]
        S, pairs = f.session_from_cam, data.pairs[i][q.row[a[mine]]]
        ell = f.problem.ellipsoids[pairs[:, 1]]
        E, good = p1e_arrays(R_ms[mine] @ S.R, ell.center, ell.R, ell.axes,
                             f.problem.pair_params(pairs).reshape(-1, 5), f.problem.K)
        Rs.append(R_ms[mine][good])
        ts.append(E[good] - R_ms[mine][good] @ S.t)
    return np.concatenate(Rs), np.concatenate(ts)


def _three_pair_alignments(data: _Frames) -> tuple[FloatArray, FloatArray]:
    """6-DoF alignments (H, 3, 3), (H, 3) from three pairs of distinct objects, any frames.

    For sessions without ``session_up`` (where no frame poses alone, one detection each,
    the only hypotheses): each pair places its object in the session frame at the depth its
    size gives
    (:func:`_sized_centres`). Three pairs of distinct objects and detections whose placed
    offsets agree in length with their map offsets, within :data:`DEPTH_SLACK_SHARE` of
    their mean depth plus :data:`OFFSET_SLACK_M`, give an alignment
    (:func:`rigid_from_points`, the :data:`MAX_TRIPLES` that agree best:
    :func:`_agreeing_triples`). At that orientation each ellipsoid is seen along its ray:
    its outline's radius there (``sqrt(area / π)`` of its orthographic projection,
    ``(Σ (r_j r_k v_i)²)^¼`` for the ray ``v`` in its axes) replaces the geometric-mean
    semi-axis in its distance. (P1E's exact placement at that orientation answered 399 of
    500 venue walks right and 14 wrong, this 397 and 15, and it took 6 of the search's
    14 ms.) Sizes give depths to a few per cent, which leaves the three placed centres
    0.1–0.3 m and ~5° off on the venue, too far for the exact IoU to rank them: the depths
    are then made exact for the map's distances between the three centres
    (:func:`depths_on_rays`, the generalized P3P's root nearest the sizes' depths; one that
    does not converge keeps them), and the objects so placed are aligned again. That took
    venue walks without ``session_up`` from 80.9 to 84.0 % right (wrong 1.4 → 1.2 %) and
    left the bundled scene's unchanged (``bench/session_limits.py``, 2026-12-25).
    """
    q = _sized_centres(data).limited(MAX_PLACED)
    c_m, c_s = q.centre_map, q.centre_session
    tri = _agreeing_triples(q)
    if not len(tri):  # (T, 3) rows into the placed pairs
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    R = rigid_from_points(c_s[tri], c_m[tri])[0]
    origin = data.session_arrays[1][q.frame]  # (Q, 3) each pair's camera centre
    ray = (c_s - origin) / q.depth[:, None]  # (Q, 3) unit rays, session frame
    ells = [data.frames[i].problem.ellipsoids[data.pairs[i][q.row[q.frame == i], 1]]
            for i in np.unique(q.frame)]  # in q's order: q is sorted by frame
    axes = np.concatenate([e.axes for e in ells])  # (Q, 3)
    turn = np.concatenate([e.R for e in ells])  # (Q, 3, 3)
    seen = np.einsum("tkji,tkj->tki", turn[tri],
                     np.einsum("tij,tkj->tki", R, ray[tri]))  # rays in the ellipsoids' axes
    a = axes[tri]  # (T, 3, 3)
    outline = np.sqrt(np.sqrt((a[..., 1] * a[..., 2] * seen[..., 0]) ** 2 +
                              (a[..., 0] * a[..., 2] * seen[..., 1]) ** 2 +
                              (a[..., 0] * a[..., 1] * seen[..., 2]) ** 2))
    distance = q.depth[tri] * outline / np.cbrt(np.prod(a, axis=-1))
    exact, _ = depths_on_rays(origin[tri], ray[tri], c_m[tri], distance)
    return rigid_from_points(origin[tri] + exact[..., None] * ray[tri], c_m[tri])


def _agreeing_triples(q: _Placed) -> IntArray:
    """(T, 3) rows into ``q``: triples of pairs whose offsets agree (the best, when many).

    Each of a triple's three offsets agrees in length, in the session and in the map, within
    :data:`DEPTH_SLACK_SHARE` of its pairs' mean depth plus :data:`OFFSET_SLACK_M`; its
    share of that slack, squared and summed over the three, ranks it, and the
    :data:`MAX_TRIPLES` lowest are kept (of :data:`MAX_ENUMERATED_TRIPLES` enumerated at
    most, :data:`TRIPLE_CHUNK` couples at a time). The enumeration runs in the pairs' order
    (frames first): stopped at its first :data:`MAX_TRIPLES`, it held no true triple in 15
    of the 86 venue walks that have more (seeds 2-3, up to 23,000), and ranked, every one
    of them held some. On 500 venue walks without ``session_up`` (seeds 0-4) 411 were
    answered right, against 397 with the first 2000 in the pairs' order.
    """
    c_m, c_s = q.centre_map, q.centre_session
    gap_m = np.linalg.norm(c_m[:, None] - c_m[None], axis=2)
    gap_s = np.linalg.norm(c_s[:, None] - c_s[None], axis=2)
    slack = OFFSET_SLACK_M + DEPTH_SLACK_SHARE * (q.depth[:, None] + q.depth[None]) / 2
    share = (gap_m - gap_s) ** 2 / slack ** 2
    ok = (share <= 1) & q.distinct() & (gap_m > 1e-3)  # symmetric
    a, b = np.nonzero(np.triu(ok, 1))  # agreeing couples, then each's agreeing thirds c > b
    parts, count = [np.zeros((0, 3), np.int64)], 0
    for start in range(0, len(a), TRIPLE_CHUNK):
        ab = slice(start, start + TRIPLE_CHUNK)
        row, c = np.nonzero(ok[a[ab]] & ok[b[ab]] & (np.arange(len(ok)) > b[ab, None]))
        parts.append(np.stack([a[ab][row], b[ab][row], c], 1))
        count += len(c)
        if count >= MAX_ENUMERATED_TRIPLES:
            break
    tri = np.concatenate(parts)[:MAX_ENUMERATED_TRIPLES]
    if len(tri) <= MAX_TRIPLES:
        return tri
    score = share[tri[:, 0], tri[:, 1]] + share[tri[:, 0], tri[:, 2]] + \
        share[tri[:, 1], tri[:, 2]]
    return tri[np.argsort(score, kind="stable")[:MAX_TRIPLES]]


def _lift(Rs: list[FloatArray], ts: list[FloatArray], R_cw: FloatArray, t_cw: FloatArray,
          S: Rigid3) -> None:
    """Append ``map_from_session = inverse(cam_from_map) ∘ inverse(session_from_cam)``."""
    R_wc = np.swapaxes(R_cw, -1, -2)
    c = -np.einsum("hij,hj->hi", R_wc, t_cw)  # camera centres in the map
    R = R_wc @ S.R.T
    Rs.append(R)
    ts.append(c - np.einsum("hij,j->hi", R, S.t))


def _prescore(data: _Frames, R: FloatArray, t: FloatArray) -> FloatArray:
    """(H,): detections whose centre lies within half its minor axis of a candidate's."""
    total = np.zeros(len(R))
    R, t = np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(t, dtype=float)
    for f, pairs in zip(data.frames, data.pairs, strict=True):
        if not len(pairs):
            continue
        S = f.session_from_cam
        objects, column = np.unique(pairs[:, 1], return_inverse=True)
        total += centre_prescore(R, t, np.ascontiguousarray(S.R, dtype=float),
                                 np.ascontiguousarray(S.t, dtype=float), f.problem.K,
                                 np.ascontiguousarray(f.problem.ellipsoids.center[objects]),
                                 column.astype(np.int64), np.ascontiguousarray(pairs[:, 0]),
                                 np.ascontiguousarray(f.problem.pair_params(pairs)
                                                      .reshape(-1, 5)),
                                 f.problem.num_detections)
    return total


def _exact(data: _Frames, R: FloatArray, t: FloatArray, threshold: float
           ) -> tuple[FloatArray, list[IntArray], list[FloatArray]]:
    """Summed exact scores (H,) and per frame the matches and IoUs (H, D_i).

    Every frame in one compiled call (:func:`~service.pose.scoring.session_exact`).
    """
    st = data.stacked
    S_R, S_t, K = data.session_arrays
    total, matches, ious = session_exact(
        np.ascontiguousarray(R, dtype=float).reshape(-1, 3, 3),
        np.ascontiguousarray(t, dtype=float).reshape(-1, 3), S_R, S_t, K, st.det_base,
        st.obj_base, st.pair_base, st.pairs, st.pair_params, st.pair_box, st.centers,
        st.duals, st.frames, float(threshold))
    cuts = list(zip(st.det_base[:-1], st.det_base[1:], strict=True))
    return total, [matches[:, a:b] for a, b in cuts], [ious[:, a:b] for a, b in cuts]

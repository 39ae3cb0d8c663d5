"""The joint refinements of an alignment over every frame's inliers, and their spread.

The rigid fit (:func:`_refine`, the tracker's poses as given), the fit with the tracker's
drift under a random-walk prior (:func:`_refine_with_drift`), their parameters' covariance,
and the answer's spread at its last camera (:func:`_spread`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.geometry.rigid import (
    basis_with_last,
)
from service.geometry.types import FloatArray
from service.pose.refine import (
    point_sigma,
    session_drift_fit,
    session_levenberg_marquardt,
    singular,
)
from service.pose.scoring import (
    session_residuals,
)
from service.pose.session.frames import BOUNDARY_POINTS, _Frames, _rotations
from service.pose.types import (
    IntArray,
)

#: Frames weigh ``exp(-age / RECENCY)`` in the joint refinement (age 0: the last frame):
#: the tracker drifts, so the answer (the last frame's pose) leans on the recent frames.
RECENCY = 4.0


#: The tracker's drift per frame, 1 sigma per axis, of :func:`_refine_with_drift`'s
#: random-walk prior: a third of the contract's design point (drift up to 1 cm and 0.5° per
#: frame, docs/conventions.md "AR sessions"), the spread per axis of a step of uniform length
#: up to those in a random direction.
DRIFT_STEP_M, DRIFT_STEP_DEG = 0.01 / 3, 0.5 / 3


#: Damped Gauss-Newton steps of :func:`_refine_with_drift` at most in each round, on that
#: round's Jacobian.
DRIFT_ITERATIONS = 4


#: ... and stops once a step lowers the cost by less than this share.
DRIFT_TOLERANCE = 1e-3


#: :func:`_refine_with_drift` solves this many times at most, each linearized where the
#: previous one ended and with the ellipses' spread there (the first: the rigid fit's, which
#: the frames' drift inflates, so that the ellipses would pull the corrections too weakly)
#: ...
SIGMA_ROUNDS = 6
#: ... until the spread moves by less than this share in a round and the linearization
#: offers no step (:data:`DRIFT_TOLERANCE`). Three rounds, as before the residuals were in
#: pixels, left a venue walk's fit from the rigid optimum 2.7 cm from its fit from the
#: truth (the spread 4.7 px, still falling to 3.2 over four more rounds; after six, 0.1 mm
#: apart). On ``make bench-session-limits``' 3600 sessions, 1 % and 10 rounds at most gave
#: the same verdicts but one; most fits of venue walks settle within 3-4 rounds.
SIGMA_TOLERANCE = 0.03


#: The 16 boundary points of an ellipse carry about 4 components' worth of independent
#: noise, its centre's and its axes' (its angle moves the outline only as far as the
#: ellipse is elongated): the refinement's covariance (from its residuals, as if
#: independent) is scaled by this. With 5 components (the ellipse's parameters), the last
#: camera's error ``e`` came out too far for the answer's covariance ``Σ``: on ``make
#: bench-session-limits``' sessions, the median of ``eᵀ Σ⁻¹ e`` was 1.20-1.34 times that of
#: χ²₃ (bundled maps and venue, with ``session_up`` and without); with 4, 1.01-1.02 on the
#: bundled maps and 1.09-1.12 in the venue (its far objects, in few directions).
RESIDUAL_CORRELATION = BOUNDARY_POINTS / 4


#: The refinement's covariance is cluster-robust (per inlier ellipse) from this many ellipses
#: per parameter on (:func:`_covariance`). On 160 generated sessions with ``session_up`` (both
#: maps, 2 seeds) the last camera's error over ``position_std_m`` fell from a median 2.54 to
#: 1.82 (its rotation's over ``orientation_std_deg`` from 2.0 to 1.46) against the
#: residuals-times-16/5 estimate; from 2 ellipses per parameter on, 2.06 and 1.61.
CLUSTER_MIN = 1


def _params_to_alignment(x: FloatArray, R0: FloatArray, t0: FloatArray,
                         axis: FloatArray | None) -> tuple[FloatArray, FloatArray]:
    """Alignments (P, 3, 3), (P, 3) from parameters (P, n), applied to (R0, t0).

    The parameters are a yaw about ``axis`` (n = 4) or a rotation vector (n = 6), then a
    shift (m).
    """
    x = np.atleast_2d(x)
    if axis is not None:
        return _rotations(x[:, :1] * axis) @ R0, t0 + x[:, 1:4]
    return _rotations(x[:, :3]) @ R0, t0 + x[:, 3:6]


#: Forward-difference step of the joint refinement's Jacobian (rad, m).
JACOBIAN_STEP = 1e-6


@dataclass(frozen=True)
class _Rows:
    """The inlier ellipses of a refinement, as the compiled residual kernel takes them.

    Row ``k`` is one inlier of frame ``frame[k]``: its matched ellipsoid (``centers`` (n, 3),
    ``duals`` (n, 4, 4), ``frames`` (n, 3, 3)) and the detection's boundary points
    (``points`` (n, T, 2)); ``S_R``/``S_t`` (F, 3, 3)/(F, 3) are the frames'
    ``session_from_cam`` and ``K`` (F, 3, 3) their intrinsics.
    """

    frame: IntArray
    centers: FloatArray
    duals: FloatArray
    frames: FloatArray
    points: FloatArray
    S_R: FloatArray
    S_t: FloatArray
    K: FloatArray

    @classmethod
    def of(cls, data: _Frames, matches: list[IntArray]) -> _Rows | None:
        """The rows of every frame's inliers (``matches`` >= 0); None when there are none."""
        st = data.stacked
        m = np.concatenate(matches)
        inl = np.flatnonzero(m >= 0)
        if not len(inl):
            return None
        frame, obj = st.det_frame[inl], m[inl]
        rows = st.pair_of[st.lookup_base[frame] + st.det_index[inl] * st.num_objects(frame) +
                          obj]
        if (rows < 0).any():
            raise ValueError("matches: a pair that is not a candidate")
        at = st.obj_base[frame] + obj
        return cls(frame, st.centers[at], st.duals[at], st.frames[at], st.points[rows],
                   *data.session_arrays)

    def residuals(self, R: FloatArray, t: FloatArray, weight: FloatArray,
                  S_R: FloatArray | None = None, S_t: FloatArray | None = None) -> FloatArray:
        """Residuals (H, n·T) under alignments (H, 3, 3), (H, 3) (:func:`session_residuals`).

        ``S_R``/``S_t``: the frames' session poses, when not the given ones.
        """
        return np.asarray(session_residuals(
            np.ascontiguousarray(R), np.ascontiguousarray(t), self.frame,
            self.S_R if S_R is None else S_R, self.S_t if S_t is None else S_t, self.K,
            self.centers, self.duals, self.frames, self.points, weight))


def _refine(data: _Frames, R0: FloatArray, t0: FloatArray, matches: list[IntArray],
            axis: FloatArray | None) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Joint refinement on the inliers of every frame; also the parameters' covariance.

    Levenberg–Marquardt on the residuals of :func:`~service.pose.scoring.session_residuals`,
    the whole loop compiled (:func:`~service.pose.refine.session_levenberg_marquardt`;
    :data:`LM_ITERATIONS`, :data:`LM_FTOL`, :data:`LM_XTOL`, :data:`JACOBIAN_STEP`), each
    iteration's forward differences in one residual call.
    """
    rows = _Rows.of(data, matches)
    if rows is None:
        return R0, t0, None
    weight = np.sqrt(np.exp(-(len(data.frames) - 1 - rows.frame) / RECENCY))
    n = 4 if axis is not None else 6
    x, r, jac = session_levenberg_marquardt(
        n, np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(t0, dtype=float),
        np.zeros(3) if axis is None else np.ascontiguousarray(axis, dtype=float), rows.frame,
        rows.S_R, rows.S_t, rows.K, rows.centers, rows.duals, rows.frames, rows.points,
        weight, LM_ITERATIONS, LM_FTOL, LM_XTOL, JACOBIAN_STEP)
    R, t = (v[0] for v in _params_to_alignment(x, R0, t0, axis))
    return R, t, _covariance(jac, r, len(rows.frame))


#: The joint refinement stops after this many Levenberg-Marquardt iterations, or once a step
#: lowers the cost by less than :data:`LM_FTOL` (relative) or moves no parameter by more
#: than :data:`LM_XTOL` (rad, m).
LM_ITERATIONS, LM_FTOL, LM_XTOL = 100, 1e-8, 1e-8


@dataclass(frozen=True, eq=False)
class _Drift:
    """An alignment refined with the tracker's drift (:func:`_refine_with_drift`).

    Attributes:
        R: (3, 3) and ``t`` (3,): the alignment.
        cov: (n, n) its parameters' covariance (:func:`_params_to_alignment`); None when
            singular.
        corrections: (F, 6) every frame's (:meth:`_Frames.drifted`).
        turn_var: the variance of the last frame's fitted tilt (rad², summed over its axes;
            0 without ``session_up``, where the last frame is the reference).
    """

    R: FloatArray
    t: FloatArray
    cov: FloatArray | None
    corrections: FloatArray
    turn_var: float = 0.0


def _refine_with_drift(data: _Frames, R0: FloatArray, t0: FloatArray,
                       matches: list[IntArray], axis: FloatArray | None) -> _Drift:
    """The alignment refined with the tracker's drift, its covariance, the corrections.

    Each earlier frame's session pose is corrected too, under a random-walk prior. The last
    frame's session pose is the reference (its camera is the answer's): frame ``i`` < F-1
    gets a rotation ``ρ_i`` (about the session's axes, about its camera's centre) and a
    shift ``c_i`` (m) of its ``session_from_cam``, and with ``session_up`` the last frame a
    tilt (:func:`_drift_parameters`, which also states the prior). The corrections returned
    are every frame's ``(ρ_i, c_i)`` (:meth:`_Frames.drifted` applies them); the last
    frame's is its tilt alone (zero without ``session_up``), which the answer's last camera
    takes.
    Each step between consecutive frames costs as an odometry error of
    :data:`DRIFT_STEP_DEG` / :data:`DRIFT_STEP_M` per axis, against the ellipses' residuals
    at the spread of the rigid fit's (correlated in blocks, :data:`RESIDUAL_CORRELATION`),
    then at the spread of the fit with drift until it settles (:data:`SIGMA_ROUNDS`,
    :data:`SIGMA_TOLERANCE`; the rigid fit's is inflated by the drift, which would weigh the
    ellipses too little). Without drift the
    frames disagree by up to the drift of the window, which tilts a rigid alignment's yaw by
    degrees where the objects lie in few directions.

    The rounds, steps and linearizations are one compiled call
    (:func:`~service.pose.refine.session_drift_fit`). The Jacobian by forward differences,
    at the start of each round (where the last one ended): a correction changes only its
    frame's residuals, so one residual call perturbs the same component of every frame's
    correction at once (6 calls for all of them, the last frame's included). (Linearized
    once, at the rigid optimum, the fit stopped short of the optimum: on a venue walk,
    started there it answered 5.7 cm off, started at the truth 1.2 cm, with the same
    matches; relinearized, both 1.8 cm.) The covariance: the inverse of JᵀJ, prior rows
    included, times the residuals' variance, the alignment's block (a Gaussian
    posterior's), at the last round's linearization.
    """
    rows = _Rows.of(data, matches)
    F = len(data.frames)
    if rows is None or F < 2:
        return _Drift(*_refine(data, R0, t0, matches, axis), np.zeros((F, 6)))
    na = 4 if axis is not None else 6
    basis, unit_prior = _drift_parameters(rows.S_t, None if axis is None else R0.T @ axis)
    x, JtJ, sigma = session_drift_fit(
        na, np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(t0, dtype=float),
        np.zeros(3) if axis is None else np.ascontiguousarray(axis, dtype=float), rows.frame,
        rows.S_R, rows.S_t, rows.K, rows.centers, rows.duals, rows.frames, rows.points,
        basis, unit_prior, SIGMA_ROUNDS, DRIFT_ITERATIONS, DRIFT_TOLERANCE, JACOBIAN_STEP,
        RESIDUAL_CORRELATION, SINGULAR_CONDITION, SIGMA_TOLERANCE)
    R, t = (v[0] for v in _params_to_alignment(x[:na], R0, t0, axis))
    corrections = (basis @ x[na:]).reshape(F, 6)
    if _singular(JtJ):
        return _Drift(R, t, None, corrections)
    cov = np.linalg.inv(JtJ) * sigma**2
    last = basis[6 * (F - 1):6 * (F - 1) + 3]  # (3, nc): the last frame's turn
    return _Drift(R, t, np.asarray(cov[:na, :na]), corrections,
                  float(np.trace(last @ cov[na:, na:] @ last.T)))


def _point_sigma(cost: float, m: int, used: float) -> float:
    """The boundary points' residual spread (px) behind a fit's covariance.

    ``cost`` is the sum of m squared point residuals, spread over the independent components
    that ``used`` parameters leave, :data:`RESIDUAL_CORRELATION` points each
    (:func:`~service.pose.refine.point_sigma`).
    """
    return float(point_sigma(float(cost), int(m), float(used), RESIDUAL_CORRELATION))


#: The random walk's step per axis (rad, m) of :func:`_drift_parameters`.
_DRIFT_STEPS = np.r_[[math.radians(DRIFT_STEP_DEG)] * 3, [DRIFT_STEP_M] * 3]


def _drift_parameters(centres: FloatArray, up_s: FloatArray | None
                      ) -> tuple[FloatArray, FloatArray]:
    """The drift corrections' free parameters and their random-walk prior, per unit spread.

    Frame ``i``'s correction ``(ρ_i, c_i)`` (6,: a rotation about the session's axes, rad,
    then a shift, m) is ``basis @ p`` (``basis`` (6F, n)). Every earlier frame's six
    components are free; the last frame's yaw and shift are the alignment's own (its
    session pose is the reference), and so is its tilt without ``session_up``. With
    ``session_up`` (the session's up, (3,)) the last frame's tilt, about the session's two
    horizontal axes, is free too: the alignment keeps the session's up, which the tracker's
    drift tilts each camera away from.

    The prior's rows (per unit of the ellipses' spread), ``(k, n)``: each step between
    consecutive frames, ``(x_i - x_{i+1}) / step`` for :data:`DRIFT_STEP_DEG` and
    :data:`DRIFT_STEP_M`, and with ``session_up`` the first frame's tilt over one step (the
    session frame's up is the tracker's gravity, which the walk starts from).
    """
    F = len(centres)
    steps = _DRIFT_STEPS
    basis = np.eye(6 * F, 6 * (F - 1))
    rows = np.zeros((6 * (F - 1), 6 * F))  # frame-major: x_i - x_{i+1}, component-wise
    k = np.arange(6 * (F - 1))
    rows[k, k], rows[k, k + 6] = 1.0, -1.0
    # odometry: a turn of frame i+1 moves frame i by ρ × (p_i - p_{i+1})
    d = centres[:-1] - centres[1:]  # (F-1, 3)
    skews = np.zeros((F - 1, 3, 3))
    skews[:, 0, 1], skews[:, 0, 2], skews[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    skews[:, 1, 0], skews[:, 2, 0], skews[:, 2, 1] = d[:, 2], -d[:, 1], d[:, 0]
    i = np.arange(F - 1)[:, None, None]
    rows[6 * i + 3 + np.arange(3)[:, None], 6 * (i + 1) + np.arange(3)] = skews
    rows = rows / np.tile(steps, F - 1)[:, None]
    if up_s is not None:
        tilt = basis_with_last(up_s)[:2].T  # (3, 2): the session's horizontal axes
        last = np.zeros((6 * F, 2))
        last[6 * (F - 1):6 * (F - 1) + 3] = tilt
        basis = np.hstack([basis, last])
        first = np.zeros((2, 6 * F))
        first[:, :3] = tilt.T / steps[0]
        rows = np.vstack([rows, first])
    return basis, rows @ basis


#: A normal matrix whose condition number reaches this is singular: it has parameters that
#: the evidence does not fix.
SINGULAR_CONDITION = 1e12


def _singular(JtJ: FloatArray) -> bool:
    """Whether a normal matrix (n, n) has parameters the evidence does not fix.

    Its condition number reaches :data:`SINGULAR_CONDITION`
    (:func:`~service.pose.refine.singular`).
    """
    return bool(singular(np.ascontiguousarray(JtJ, dtype=float), SINGULAR_CONDITION))


def _covariance(jac: FloatArray, r: FloatArray, ellipses: int) -> FloatArray | None:
    """(n, n) covariance of the refined parameters from the Jacobian (m, n) and residuals (m,).

    The residuals come in blocks of :data:`BOUNDARY_POINTS` per inlier ellipse, correlated
    within a block (one ellipse's error moves all its points). With at least
    :data:`CLUSTER_MIN` × n ellipses: the cluster-robust (sandwich) estimate over those
    blocks, ``B (Σ_k J_kᵀ r_k r_kᵀ J_k) B`` with ``B = (JᵀJ)⁻¹`` and the small-sample factor
    ``G/(G-1) · (m-1)/(m-n)``; with fewer (the estimate then lacks ranks): the residuals'
    spread over the ellipses' independent components (:func:`_point_sigma`). None when
    singular. (The tracker's drift is in neither: the answer's spread is
    :func:`_refine_with_drift`'s.)
    """
    m, n = jac.shape
    if m <= n:
        return None
    JtJ = jac.T @ jac
    if _singular(JtJ):
        return None
    bread = np.linalg.inv(JtJ)
    if ellipses < CLUSTER_MIN * n:
        return np.asarray(bread * _point_sigma(float(r @ r), m, n) ** 2)
    blocks = (jac * r[:, None]).reshape(ellipses, BOUNDARY_POINTS, n).sum(axis=1)  # (G, n)
    factor = ellipses / (ellipses - 1) * (m - 1) / (m - n)
    return np.asarray(bread @ (blocks.T @ blocks) @ bread * factor)


def _spread(data: _Frames, fit: _Drift, axis: FloatArray | None
            ) -> tuple[float | None, float | None, FloatArray | None]:
    """1-sigma radius of the last camera's centre (m) and of its rotation (deg).

    The rotation's: the alignment's, and with ``session_up`` the last frame's fitted tilt
    (about horizontal axes, the alignment's yaw about the vertical: the variances add).
    Also the centre's covariance (3, 3) in the map (m², its trace the radius squared).
    Nones when the fit's covariance is singular.
    """
    R, t, cov = fit.R, fit.t, fit.cov
    if cov is None:
        return None, None, None
    last = data.frames[-1].session_from_cam
    n = cov.shape[0]
    eps = 1e-6
    Rj, tj = _params_to_alignment(eps * np.eye(n), R, t, axis)
    J = ((Rj @ last.t + tj) - (R @ last.t + t)).T / eps  # (3, n)
    centre = J @ cov @ J.T
    pos = float(np.sqrt(max(np.trace(centre), 0.0)))
    rot_block = cov[:1, :1] if axis is not None else cov[:3, :3]
    rot = float(np.degrees(np.sqrt(max(np.trace(rot_block) + fit.turn_var, 0.0))))
    return pos, rot, centre

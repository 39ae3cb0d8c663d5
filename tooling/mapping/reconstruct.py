"""Ellipsoids from their outlines in >= 3 calibrated views (Rubino et al., TPAMI 2018).

Closed form (``docs/algorithms.md`` §2.1). With ``q = vech(Q*)`` (10 unknowns) and each view's
detected dual conic ``C*_i`` known up to a scale ``s_i``, the projection ``P_i Q* P_iᵀ = s_i C*_i``
is linear in ``(q, s_1 … s_n)``: ``vech(P_i Q* P_iᵀ) = G_i q`` with column k of ``G_i`` equal to
``vech(P_i E_k P_iᵀ)`` for the symmetric basis matrices ``E_k``. Stacking
``[G_i | -vech(C*_i) e_iᵀ]`` gives ``M w = 0``; ``w`` is the right singular vector of the
smallest singular value. Three views leave a one-dimensional null space (two leave two).

Conditioning, as in the published ports: each view's pixels are normalized by the ellipse
(``T_i = [[h, 0, cx], [0, h, cy], [0, 0, 1]]``, ``h = sqrt(a² + b²)``), and the system is solved
twice, the second time with the world origin moved to the first estimate's centre
(``X = T X'``, ``T = [[I, ĉ], [0, 1]]``, so ``P' = P T`` and ``Q* = T Q*' Tᵀ``; the references
use ``-ĉ`` by mistake, which only costs precision).

The result is made a real ellipsoid (``Ellipsoid.from_dual_quadric`` rejects the rest).
"""

from __future__ import annotations

import numpy as np

from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid
from service.geometry.types import FloatArray

_IU3 = np.triu_indices(3)
_IU4 = np.triu_indices(4)


def _vech3(S: FloatArray) -> FloatArray:
    return np.asarray(S[..., _IU3[0], _IU3[1]])


def _basis4() -> FloatArray:
    """The 10 symmetric 4×4 basis matrices E_k (10, 4, 4), in vech order."""
    E = np.zeros((10, 4, 4))
    for k, (i, j) in enumerate(zip(*_IU4, strict=True)):
        E[k, i, j] = E[k, j, i] = 1.0
    return E


_E = _basis4()


def _solve(duals: FloatArray, P: FloatArray) -> FloatArray:
    """Dual quadric (4, 4) from normalized duals (n, 3, 3) and cameras (n, 3, 4)."""
    n = len(P)
    G = _vech3(P[:, None] @ _E[None] @ np.swapaxes(P, -1, -2)[:, None])  # (n, 10, 6)
    M = np.zeros((6 * n, 10 + n))
    for i in range(n):
        M[6 * i : 6 * i + 6, :10] = G[i].T
        M[6 * i : 6 * i + 6, 10 + i] = -_vech3(duals[i])
    w = np.linalg.svd(M)[2][-1]
    Q = np.zeros((4, 4))
    Q[_IU4] = w[:10]
    Q = Q + np.triu(Q, 1).T
    return Q


def ellipsoid_from_ellipses(ellipses: Ellipse, P: FloatArray) -> Ellipsoid:
    """Closed-form ellipsoid from its outlines ``ellipses`` (n,) in cameras ``P`` (n, 3, 4).

    Raises ``ValueError`` for fewer than three views or when the solution is not a real
    ellipsoid (inconsistent or degenerate views).
    """
    n = len(P)
    if n < 3 or ellipses.shape != (n,):
        raise ValueError("need at least three views (one ellipse per camera)")
    h = np.hypot(ellipses.axes[:, 0], ellipses.axes[:, 1])
    T_inv = np.zeros((n, 3, 3))
    T_inv[:, 0, 0] = T_inv[:, 1, 1] = 1.0 / h
    T_inv[:, :2, 2] = -ellipses.center / h[:, None]
    T_inv[:, 2, 2] = 1.0
    duals = T_inv @ ellipses.as_dual() @ np.swapaxes(T_inv, -1, -2)
    duals = duals / -duals[:, 2:3, 2:3]
    P_n = T_inv @ P
    first = Ellipsoid.from_dual_quadric(_solve(duals, P_n))
    shift = np.eye(4)
    shift[:3, 3] = first.center
    Q_local = _solve(duals, P_n @ shift)
    return Ellipsoid.from_dual_quadric(shift @ Q_local @ shift.T)

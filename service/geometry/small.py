"""Fixed-size linear algebra for compiled kernels, on tuples (no heap allocation, no BLAS).

Inside numba every new array is a heap allocation (~0.1 µs here) and ``A @ B`` calls BLAS
(~1 µs whatever the size), which is more than the arithmetic of a 3×3 product. 3-vectors are
therefore passed as tuples (values on the stack); functions accept arrays or tuples alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.geometry.jit import inline_kernel

Vec3 = tuple[float, float, float]


@inline_kernel
def sub3(a: Any, b: Any) -> Vec3:
    """``a - b`` for 3-vectors."""
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


@inline_kernel
def dot3(a: Any, b: Any) -> float:
    """``a · b`` for 3-vectors."""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


@inline_kernel
def cross3(a: Any, b: Any) -> Vec3:
    """``a × b`` for 3-vectors."""
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


@inline_kernel
def normalized(a: Any) -> Vec3:
    """``a / |a|`` for a 3-vector (NaN for the zero vector)."""
    n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return a[0] / n, a[1] / n, a[2] / n


@inline_kernel
def _row_times(P: Any, Q: Any, i: int) -> tuple[float, float, float, float]:
    """Row i of ``P Q`` for P (3, 4), Q (4, 4)."""
    return (P[i, 0] * Q[0, 0] + P[i, 1] * Q[1, 0] + P[i, 2] * Q[2, 0] + P[i, 3] * Q[3, 0],
            P[i, 0] * Q[0, 1] + P[i, 1] * Q[1, 1] + P[i, 2] * Q[2, 1] + P[i, 3] * Q[3, 1],
            P[i, 0] * Q[0, 2] + P[i, 1] * Q[1, 2] + P[i, 2] * Q[2, 2] + P[i, 3] * Q[3, 2],
            P[i, 0] * Q[0, 3] + P[i, 1] * Q[1, 3] + P[i, 2] * Q[2, 3] + P[i, 3] * Q[3, 3])


@inline_kernel
def _dot4(a: Any, P: Any, j: int) -> float:
    return float(a[0] * P[j, 0] + a[1] * P[j, 1] + a[2] * P[j, 2] + a[3] * P[j, 3])


@inline_kernel
def project_dual_quadric(P: Any, Q: Any) -> tuple[float, float, float, float, float, float]:
    """The dual conic ``P Q Pᵀ`` of a dual quadric Q (4, 4) under a camera P (3, 4).

    Returned as its six distinct entries ``(C00, C01, C02, C11, C12, C22)`` (it is symmetric).
    """
    r0, r1, r2 = _row_times(P, Q, 0), _row_times(P, Q, 1), _row_times(P, Q, 2)
    return (_dot4(r0, P, 0), _dot4(r0, P, 1), _dot4(r0, P, 2), _dot4(r1, P, 1),
            _dot4(r1, P, 2), _dot4(r2, P, 2))


@inline_kernel
def sort_prefix(a: Any, n: int) -> None:
    """Sort ``a[:n]`` in place, ascending (insertion sort: numba's ``sort`` costs ~0.4 µs)."""
    for i in range(1, n):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@inline_kernel
def argsort_descending(values: Any, order: Any) -> None:
    """Indices of ``values`` (n,) by decreasing value, into ``order`` (n,).

    Stable (ties keep index order), NaN last; an insertion sort, for one frame's short arrays.
    """
    n = values.shape[0]
    for i in range(n):
        order[i] = i
    for i in range(1, n):
        k = order[i]
        v = values[k]
        j = i - 1
        # Move right while the element before ranks below v (smaller, or NaN when v is not).
        while j >= 0 and (values[order[j]] < v or (np.isnan(values[order[j]])
                                                    and not np.isnan(v))):
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = k


@inline_kernel
def matmul3(A: Any, B: Any) -> Any:
    """``A @ B`` for 3×3 matrices (a new array; no BLAS call)."""
    out = np.empty((3, 3))
    matmul3_into(A, B, out)
    return out


@inline_kernel
def matmul3_into(A: Any, B: Any, out: Any) -> None:
    """``A @ B`` for 3×3 matrices, written to ``out`` (3, 3), which is neither A nor B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@inline_kernel
def inverse3(A: Any) -> Any:
    """Inverse of a 3×3 matrix by the adjugate (NaN/inf when singular)."""
    out = np.empty((3, 3))
    out[0, 0] = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    out[0, 1] = A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]
    out[0, 2] = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    out[1, 0] = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    out[1, 1] = A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]
    out[1, 2] = A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]
    out[2, 0] = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    out[2, 1] = A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]
    out[2, 2] = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    det = A[0, 0] * out[0, 0] + A[0, 1] * out[1, 0] + A[0, 2] * out[2, 0]
    return out / det


@inline_kernel
def jacobi_rotate(A: Any, V: Any, p: int, q: int) -> None:
    """One Jacobi rotation of a symmetric ``A`` (n, n), in place, that zeroes ``A[p, q]``.

    ``A ← Jᵀ A J`` and ``V ← V J`` for the plane rotation J of (p, q) (Golub & Van Loan,
    Alg. 8.4.2); ``A[p, q]`` must not be zero.
    """
    tau = (A[q, q] - A[p, p]) / (2 * A[p, q])
    t = np.copysign(1.0, tau) / (abs(tau) + np.sqrt(1 + tau * tau))
    c = 1 / np.sqrt(1 + t * t)
    s = t * c
    for k in range(A.shape[0]):  # A <- Jᵀ A J
        akp, akq = A[k, p], A[k, q]
        A[k, p], A[k, q] = c * akp - s * akq, s * akp + c * akq
    for k in range(A.shape[0]):
        apk, aqk = A[p, k], A[q, k]
        A[p, k], A[q, k] = c * apk - s * aqk, s * apk + c * aqk
    for k in range(A.shape[0]):  # V <- V J
        vkp, vkq = V[k, p], V[k, q]
        V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq


@inline_kernel
def eigh3(S: Any) -> tuple[Any, Any]:
    """Eigenvalues (3,) ascending and eigenvectors (3, 3) (columns) of a symmetric 3×3 matrix.

    Cyclic Jacobi rotations until the off-diagonal part is below rounding (a few sweeps);
    accurate to working precision, ~20× cheaper than LAPACK's call here.
    """
    A = S.copy()
    V = np.eye(3)
    for _ in range(12):
        off = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
        if off <= 1e-36 * (A[0, 0] ** 2 + A[1, 1] ** 2 + A[2, 2] ** 2) or off == 0.0:
            break
        for pair in range(3):
            p, q = (0, 0, 1)[pair], (1, 2, 2)[pair]
            if A[p, q] != 0.0:
                jacobi_rotate(A, V, p, q)
    # Ascending order of the three diagonal entries, written out (no argsort).
    i0, i1, i2 = 0, 1, 2
    if A[i0, i0] > A[i1, i1]:
        i0, i1 = i1, i0
    if A[i1, i1] > A[i2, i2]:
        i1, i2 = i2, i1
    if A[i0, i0] > A[i1, i1]:
        i0, i1 = i1, i0
    values = np.array([A[i0, i0], A[i1, i1], A[i2, i2]])
    vectors = np.empty((3, 3))
    for k in range(3):
        vectors[k, 0], vectors[k, 1], vectors[k, 2] = V[k, i0], V[k, i1], V[k, i2]
    return values, vectors


@inline_kernel
def matvec3(A: Any, x: Any) -> Vec3:
    """``A @ x`` for a 3×3 matrix and a 3-vector (a tuple; no BLAS call)."""
    return (A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
            A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
            A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2])

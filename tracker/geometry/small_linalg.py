"""Small dense linear algebra for compiled code (numba): a one-sided Jacobi SVD, kabsch for
the four corners of a tag, a Gauss-Jordan inverse, a symmetric 3x3's largest eigenvalue and
the rotation -> quaternion of tracker.geometry.transforms. In numba these cost tens of
nanoseconds where LAPACK called from numba costs ~7 us a call (its wrappers copy, allocate
and query workspace). Used by tracker/fuse/nview_kernel.py; each mirrors a numpy reference
named in its docstring, which tests/test_nview_kernel.py compares it with.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def jacobi_svd(A, m, n, Q):
    """One-sided Jacobi: A (m, n) is rotated in place into A Q with orthogonal columns (their
    norms the singular values), Q (n, n) the right singular vectors."""
    Q[:n, :n] = 0.0
    for i in range(n):
        Q[i, i] = 1.0
    for _ in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                a = b = g = 0.0
                for i in range(m):
                    a += A[i, p] * A[i, p]
                    b += A[i, q] * A[i, q]
                    g += A[i, p] * A[i, q]
                # orthogonal to rounding, or one column rounding noise (kabsch's planar tag
                # has a zero singular value, whose column stays noise that no rotation makes orthogonal)
                if g == 0.0 or abs(g) <= 1e-15 * np.sqrt(a * b) or min(a, b) <= 1e-30 * max(a, b):
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * g)
                t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = c * t
                for i in range(m):
                    x, y = A[i, p], A[i, q]
                    A[i, p], A[i, q] = c * x - s * y, s * x + c * y
                for i in range(n):
                    x, y = Q[i, p], Q[i, q]
                    Q[i, p], Q[i, q] = c * x - s * y, s * x + c * y
        if not rotated:
            break


@njit(cache=True)
def kabsch4(local, world, R, t):
    """R (3, 3), t (3,) minimising |R local + t - world| over a tag's 4 corners, local and
    world (4, 3) (square_fit.kabsch). Scalar loops throughout: numba compiles array
    expressions slowly (this function took 7 s with them)."""
    cl, cw = np.zeros(3), np.zeros(3)
    for i in range(3):
        for p in range(4):
            cl[i] += local[p, i]
            cw[i] += world[p, i]
        cl[i] /= 4.0
        cw[i] /= 4.0
    H = np.zeros((3, 3))
    for p in range(4):
        for i in range(3):
            for j in range(3):
                H[i, j] += (local[p, i] - cl[i]) * (world[p, j] - cw[j])
    Q = np.empty((3, 3))
    jacobi_svd(H, 3, 3, Q)  # H Q = U S: H = U S Q^T
    s = np.empty(3)
    for c in range(3):
        s[c] = np.sqrt(H[0, c] * H[0, c] + H[1, c] * H[1, c] + H[2, c] * H[2, c])
    lo = 0
    for c in range(1, 3):
        if s[c] < s[lo]:
            lo = c
    a, b = (lo + 1) % 3, (lo + 2) % 3
    U = np.empty((3, 3))
    for i in range(3):
        U[i, a] = H[i, a] / s[a]
        U[i, b] = H[i, b] / s[b]
    # the planar tag's null direction: any unit completion will do, d fixes its sign
    U[0, lo] = U[1, a] * U[2, b] - U[2, a] * U[1, b]
    U[1, lo] = U[2, a] * U[0, b] - U[0, a] * U[2, b]
    U[2, lo] = U[0, a] * U[1, b] - U[1, a] * U[0, b]
    dq = det3(Q) * det3(U)
    d = 1.0 if dq > 0 else (-1.0 if dq < 0 else 0.0)
    for i in range(3):
        for j in range(3):
            R[i, j] = 0.0
            for c in range(3):
                R[i, j] += (d if c == lo else 1.0) * Q[i, c] * U[j, c]
    for i in range(3):
        t[i] = cw[i] - (R[i, 0] * cl[0] + R[i, 1] * cl[1] + R[i, 2] * cl[2])


@njit(cache=True)
def eliminate(Ab) -> bool:
    """Forward Gaussian elimination with partial pivoting, in place, of an augmented (n, m)
    matrix whose first n columns are the system; False (Ab part-reduced) if it is singular.
    inverse() and square_gn's 6x6 solve share it."""
    n, m = Ab.shape
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(Ab[i, c]) > abs(Ab[p, c]):
                p = i
        if Ab[p, c] == 0.0 or not np.isfinite(Ab[p, c]):
            return False
        if p != c:
            for j in range(m):
                Ab[c, j], Ab[p, j] = Ab[p, j], Ab[c, j]
        for i in range(c + 1, n):
            f = Ab[i, c] / Ab[c, c]
            for j in range(c, m):
                Ab[i, j] -= f * Ab[c, j]
    return True


@njit(cache=True)
def inverse(A, out) -> bool:
    """out = A^-1 (n, n) by Gauss-Jordan elimination with partial pivoting (np.linalg.inv:
    LAPACK gesv, LU with partial pivoting); False, out untouched, if A is singular."""
    n = A.shape[0]
    Ab = np.zeros((n, 2 * n))
    for i in range(n):
        for j in range(n):
            Ab[i, j] = A[i, j]
        Ab[i, n + i] = 1.0
    if not eliminate(Ab):
        return False
    for i in range(n - 1, -1, -1):
        for j in range(i + 1, n):
            f = Ab[i, j]
            for m in range(n, 2 * n):
                Ab[i, m] -= f * Ab[j, m]
        for m in range(n, 2 * n):
            Ab[i, m] /= Ab[i, i]
    for i in range(n):
        for j in range(n):
            out[i, j] = Ab[i, n + j]
    return True


@njit(cache=True)
def det3(M) -> float:
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@njit(cache=True)
def max_eigenvalue_sym3(C) -> float:
    """The largest eigenvalue of a symmetric 3x3 (np.linalg.eigvalsh(C).max()), by cyclic
    Jacobi rotations (Numerical Recipes' jacobi)."""
    a = C.copy()
    for _ in range(50):
        off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
        if off <= 1e-32 * (a[0, 0] ** 2 + a[1, 1] ** 2 + a[2, 2] ** 2) or not np.isfinite(off):
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            a[p, p] -= t * apq
            a[q, q] += t * apq
            a[p, q] = a[q, p] = 0.0
            r = 3 - p - q  # the third index
            arp, arq = a[r, p], a[r, q]
            a[r, p] = a[p, r] = c * arp - s * arq
            a[r, q] = a[q, r] = s * arp + c * arq
    return max(a[0, 0], a[1, 1], a[2, 2])


@njit(cache=True)
def quat_xyzw(m, q):
    """tracker.geometry.transforms.matrix_to_quat_xyzw (Shepperd), the same branches: m (3, 3)
    -> q (4,) (x, y, z, w), w >= 0."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q0, q1, q2, q3 = (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q0, q1, q2, q3 = 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q0, q1, q2, q3 = (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q0, q1, q2, q3 = (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s
    nq = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    sign = 1.0 if q3 / nq >= 0 else -1.0
    q[0], q[1], q[2], q[3] = sign * q0 / nq, sign * q1 / nq, sign * q2 / nq, sign * q3 / nq

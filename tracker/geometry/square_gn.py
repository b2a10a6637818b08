"""The square fit's Gauss-Newton iterations, compiled (numba).

Why compiled: the fit is 6 unknowns and 8 V residuals per tag, a few iterations each. In
numpy, batched over the joints of a frame set, its ~40 array operations per iteration cost
numpy's per-call overhead, not arithmetic: the fit was half of fusion's time per frame set
(benchmarks/results.md, hot path). Here each fit runs as plain loops; the maths is the one
tracker/geometry/square_fit.py documents, step for step (the same damping, acceptance and
stopping rules), and tests hold it to scipy's least_squares.

Shapes: B fits, V views, N = 4 V corner observations; pixels are ideal (undistorted).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tracker.geometry.small_linalg import eliminate


@njit(cache=True)
def _system(R, t, M, uv, local, scale, r, J):
    """Residuals r (N, 2) and Jacobian J (N, 2, 6) of one fit at (R, t), for the perturbation
    X = exp(d) R l + t + dt; rows scaled by scale (N,)."""
    V = M.shape[0]
    for v in range(V):
        for p in range(4):
            n = 4 * v + p
            RL0 = R[0, 0] * local[p, 0] + R[0, 1] * local[p, 1] + R[0, 2] * local[p, 2]
            RL1 = R[1, 0] * local[p, 0] + R[1, 1] * local[p, 1] + R[1, 2] * local[p, 2]
            RL2 = R[2, 0] * local[p, 0] + R[2, 1] * local[p, 1] + R[2, 2] * local[p, 2]
            X0, X1, X2 = RL0 + t[0], RL1 + t[1], RL2 + t[2]
            h0 = M[v, 0, 0] * X0 + M[v, 0, 1] * X1 + M[v, 0, 2] * X2 + M[v, 0, 3]
            h1 = M[v, 1, 0] * X0 + M[v, 1, 1] * X1 + M[v, 1, 2] * X2 + M[v, 1, 3]
            w = M[v, 2, 0] * X0 + M[v, 2, 1] * X1 + M[v, 2, 2] * X2 + M[v, 2, 3]
            u0, u1 = h0 / w, h1 / w
            s = scale[n]
            r[n, 0] = (u0 - uv[v, p, 0]) * s
            r[n, 1] = (u1 - uv[v, p, 1]) * s
            for k in range(2):
                uk = u0 if k == 0 else u1
                d0 = (M[v, k, 0] - uk * M[v, 2, 0]) / w
                d1 = (M[v, k, 1] - uk * M[v, 2, 1]) / w
                d2 = (M[v, k, 2] - uk * M[v, 2, 2]) / w
                # d/d(rotation) = RL x dproj_k; d/d(translation) = dproj_k
                J[n, k, 0] = (RL1 * d2 - RL2 * d1) * s
                J[n, k, 1] = (RL2 * d0 - RL0 * d2) * s
                J[n, k, 2] = (RL0 * d1 - RL1 * d0) * s
                J[n, k, 3] = d0 * s
                J[n, k, 4] = d1 * s
                J[n, k, 5] = d2 * s


@njit(cache=True)
def _robust(r, huber, f_scale, wts) -> float:
    """Huber on each corner's 2-D distance (weights for iterative reweighting) or squares;
    returns the cost, fills wts (N,)."""
    cost = 0.0
    for n in range(r.shape[0]):
        d = np.sqrt(r[n, 0] ** 2 + r[n, 1] ** 2)
        if huber and d > f_scale:
            wts[n] = f_scale / max(d, 1e-12)
            cost += 2 * f_scale * d - f_scale**2
        else:
            wts[n] = 1.0
            cost += d * d
    return cost


@njit(cache=True)
def _normal(r, J, wts, A, g):
    """A = J^T W J (6, 6), g = J^T W r (6,)."""
    A[:] = 0.0
    g[:] = 0.0
    for n in range(r.shape[0]):
        for k in range(2):
            wn = wts[n]
            for i in range(6):
                ji = J[n, k, i] * wn
                g[i] += ji * r[n, k]
                for j in range(6):
                    A[i, j] += ji * J[n, k, j]


@njit(cache=True)
def _solve6(A, b, x) -> bool:
    """x = A^-1 b by Gaussian elimination with partial pivoting; False (x NaN) if singular.
    Scalar loops, no temporaries: this runs every iteration of every fit."""
    n = 6
    Ab = np.empty((n, n + 1))
    for i in range(n):
        for j in range(n):
            Ab[i, j] = A[i, j]
        Ab[i, n] = b[i]
    if not eliminate(Ab):
        x[:] = np.nan
        return False
    ok = True
    for i in range(n - 1, -1, -1):
        acc = 0.0
        for j in range(i + 1, n):
            acc += Ab[i, j] * x[j]
        x[i] = (Ab[i, n] - acc) / Ab[i, i]
        ok = ok and np.isfinite(x[i])
    return ok


@njit(cache=True)
def _rotate(w, R, out):
    """out = exp([w]x) R (Rodrigues), 3x3 products as scalar loops."""
    th = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    s_th = max(th, 1e-300)
    k0, k1, k2 = w[0] / s_th, w[1] / s_th, w[2] / s_th
    K = ((0.0, -k2, k1), (k2, 0.0, -k0), (-k1, k0, 0.0))
    sn, cs = np.sin(th), 1.0 - np.cos(th)
    dR = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            kk = K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j]
            dR[i, j] = (1.0 if i == j else 0.0) + sn * K[i][j] + cs * kk
    for i in range(3):
        for j in range(3):
            out[i, j] = dR[i, 0] * R[0, j] + dR[i, 1] * R[1, j] + dR[i, 2] * R[2, j]


@njit(cache=True)
def gauss_newton_squares(Ms, corners_uv, local, scale, R, t, active, huber, f_scale, max_iter):
    """Iterate B square fits in place from (R (B, 3, 3), t (B, 3)); active (B,) those to
    iterate. Returns (A (B, 6, 6) the normal matrices J^T W J and r (B, N, 2) the scaled
    residuals, both at the final state)."""
    B, V = Ms.shape[0], Ms.shape[1]
    N = 4 * V
    A_out = np.zeros((B, 6, 6))
    r_out = np.zeros((B, N, 2))
    r, J = np.empty((N, 2)), np.empty((N, 2, 6))
    r_new, J_new = np.empty((N, 2)), np.empty((N, 2, 6))
    wts, w_new = np.empty(N), np.empty(N)
    A, g, delta, neg_g, damped = np.empty((6, 6)), np.empty(6), np.empty(6), np.empty(6), np.empty((6, 6))
    R_new, t_new = np.empty((3, 3)), np.empty(3)
    for b in range(B):
        _system(R[b], t[b], Ms[b], corners_uv[b], local[b], scale[b], r, J)
        cost = _robust(r, huber, f_scale, wts)
        lam = 1e-3
        go = active[b]
        for _ in range(max_iter):
            if not go:
                break
            _normal(r, J, wts, A, g)
            for i in range(6):
                for j in range(6):
                    damped[i, j] = A[i, j]
                damped[i, i] += lam * (A[i, i] + 1e-12)
                neg_g[i] = -g[i]
            if not _solve6(damped, neg_g, delta):
                break  # broken: the state stays as it was
            _rotate(delta, R[b], R_new)
            for i in range(3):
                t_new[i] = t[b, i] + delta[3 + i]
            _system(R_new, t_new, Ms[b], corners_uv[b], local[b], scale[b], r_new, J_new)
            cost_new = _robust(r_new, huber, f_scale, w_new)
            accept = cost_new <= cost
            # a step under 1e-7 rad / 1e-7 m is far below anything a camera resolves; a
            # rejected tiny step is the minimum's rounding noise: stopping there changes nothing
            step = 0.0
            for i in range(6):
                step = max(step, abs(delta[i]))
            tiny = step < 1e-7
            converged = tiny or (accept and cost - cost_new <= 1e-12 * max(cost, 1e-30))
            if accept:
                R[b] = R_new
                t[b] = t_new
                r[:] = r_new
                J[:] = J_new
                wts[:] = w_new
                cost = cost_new
                lam = max(lam / 10, 1e-9)
            else:
                lam *= 10
            go = not converged and lam <= 1e6
        _normal(r, J, wts, A, g)
        A_out[b] = A
        r_out[b] = r
    return A_out, r_out


@njit(cache=True)
def noise_matrix(M, uv, local, scale, R, t, huber, f_scale, ind_px2, common_px2, out):
    """The middle of one fit's sandwich covariance, J^T W Cov W J (6, 6) into out, at (R, t):
    M (V, 3, 4), uv (V, 4, 2), local (4, 3), scale (N,) as gauss_newton_squares; Cov the
    corners' pixel noise, independent per corner (ind_px2 (N,), px^2 per axis) plus a shift
    common to a view's four corners (common_px2 (V,)): a calibration error moves a tag's
    image as a whole. cov = A^-1 out A^-1 (A the normal matrix at the same state)."""
    V = M.shape[0]
    N = 4 * V
    r, J, wts = np.empty((N, 2)), np.empty((N, 2, 6)), np.empty(N)
    _system(R, t, M, uv, local, scale, r, J)
    _robust(r, huber, f_scale, wts)
    out[:] = 0.0
    G = np.empty((2, 6))
    for v in range(V):
        G[:] = 0.0
        for p in range(4):
            n = 4 * v + p
            ws = wts[n] * scale[n]  # d(scaled, weighted residual) / d(pixel)
            for k in range(2):
                for i in range(6):
                    G[k, i] += ws * J[n, k, i]
                    for j in range(6):
                        out[i, j] += ws * ws * ind_px2[n] * J[n, k, i] * J[n, k, j]
        for k in range(2):
            for i in range(6):
                for j in range(6):
                    out[i, j] += common_px2[v] * G[k, i] * G[k, j]


@njit(cache=True)
def noise_matrices(Ms, corners_uv, local, scale, R, t, active, huber, f_scale, ind_px2, common_px2):
    """noise_matrix of B fits (shapes of gauss_newton_squares; ind_px2 (B, N), common_px2
    (B, V)) -> (B, 6, 6), zero where not active."""
    out = np.zeros((Ms.shape[0], 6, 6))
    for b in range(Ms.shape[0]):
        if active[b]:
            noise_matrix(Ms[b], corners_uv[b], local[b], scale[b], R[b], t[b], huber, f_scale, ind_px2[b],
                         common_px2[b], out[b])
    return out

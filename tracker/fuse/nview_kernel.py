"""nview for every joint of one frame set in one compiled call (numba): the chi2 view gate
(tracker/fuse/stat_gate.py), the ray-angle check, the tag square fit with its noise-model
weights, Huber loss and covariance (tracker/geometry/square_fit.py, square_gn.py), the depth
and confidence checks, and every camera pair's residual (fusion.py _with_pair_residuals).

Why compiled: per frame set this is a few hundred small array operations (one weighted DLT
per view subset, one per corner, one per camera pair, kabsch, the fit's bookkeeping); numpy's
per-call overhead, not arithmetic, made it ~1.5 ms of the tracking loop's per-set cost
(benchmarks/results.md, hot path). The maths is the numpy path's, step for step, and
tests/test_nview_kernel.py holds the two equal. Two things differ in float order only: the
DLTs' smallest singular vector and kabsch's SVD come from a one-sided Jacobi SVD here
(LAPACK's gesdd there; LAPACK called from numba costs ~7 us a call), and the 6x6 inverse is
Gaussian elimination with partial pivoting (gesv there).

Shapes: J joints, V views (padded: joint j uses views 0..n_views[j]-1), ideal pixels.
Every array float64 and C-contiguous, counts int64: one signature, compiled once and cached.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tracker.geometry.small_linalg import inverse, jacobi_svd, kabsch4, max_eigenvalue_sym3, quat_xyzw
from tracker.geometry.square_gn import gauss_newton_squares, noise_matrix

# status of a joint, as returned by nview_set
FITTED, MONO_ALL, MONO_USED, REJECTED, CENTRE_ONLY = 0, 1, 2, 3, 4
# params, in order (nview_params builds it)
PARAM_NAMES = ("gate_px", "gate_tail", "corner_sigma_px", "ref_side_px", "min_ray_angle_deg",
               "max_position_sigma_m", "robust_k", "max_iter")


@njit(cache=True)
def _dlt(Ms, uv, views, k, sigma, out, A, Q):
    """The DLT point (3,) metres of views[:k] (Ms (V, 3, 4), uv (V, 2) ideal px), each view's
    rows normalised and divided by sigma[view] (1 for the plain DLT); NaN at infinity.
    A (2V, 4), Q (4, 4) scratch."""
    for r in range(k):
        v = views[r]
        for row in range(2):
            nn = 0.0
            for c in range(4):
                x = uv[v, row] * Ms[v, 2, c] - Ms[v, row, c]
                A[2 * r + row, c] = x
                nn += x * x
            d = np.sqrt(nn) * sigma[v]
            for c in range(4):
                A[2 * r + row, c] /= d
    jacobi_svd(A, 2 * k, 4, Q)
    best, low = 0, np.inf
    for c in range(4):
        s = 0.0
        for i in range(2 * k):
            s += A[i, c] * A[i, c]
        if s < low:
            best, low = c, s
    w = Q[3, best]
    for i in range(3):
        out[i] = np.nan if abs(w) < 1e-12 else Q[i, best] / w


@njit(cache=True)
def _reproject(M, X, uv):
    """(the pixel distance of X's projection from uv, its depth)."""
    h0 = M[0, 0] * X[0] + M[0, 1] * X[1] + M[0, 2] * X[2] + M[0, 3]
    h1 = M[1, 0] * X[0] + M[1, 1] * X[1] + M[1, 2] * X[2] + M[1, 3]
    h2 = M[2, 0] * X[0] + M[2, 1] * X[1] + M[2, 2] * X[2] + M[2, 3]
    du, dv = h0 / h2 - uv[0], h1 / h2 - uv[1]
    return np.sqrt(du * du + dv * dv), h2


@njit(cache=True)
def _next_subset(idx, k, n) -> bool:
    """idx[:k] to the next k-subset of range(n) in itertools.combinations order."""
    i = k - 1
    while i >= 0 and idx[i] == i + n - k:
        i -= 1
    if i < 0:
        return False
    idx[i] += 1
    for j in range(i + 1, k):
        idx[j] = idx[j - 1] + 1
    return True


@njit(cache=True)
def _gate(Ms, uv, n, sigma, gates, limit, chi2_test, prior, info, used, X, A, Q):
    """The largest subset passing the chi2 test (chi2_test: sigma the views' tail x noise,
    limit[k] the k-view limit; the lowest chi2 of its size, or with a prediction prior (3,)
    m (NaN: none) of information info (3, 3), the point nearest it) or, with chi2_test
    False, the fixed pixel gate (every view within gates, the lowest RMS): used (V,) bool,
    X (3,). False when no subset of two or more views passes."""
    idx, best = np.empty(n, np.int64), np.empty(n, np.int64)
    Xs = np.empty(3)
    ones = np.ones(n)
    near = chi2_test and np.isfinite(prior[0])
    for k in range(n, 1, -1):
        for i in range(k):
            idx[i] = i
        low = np.inf
        while True:
            _dlt(Ms, uv, idx, k, sigma if chi2_test else ones, Xs, A, Q)
            ok, stat = True, 0.0
            for i in range(k):
                v = idx[i]
                r, depth = _reproject(Ms[v], Xs, uv[v])
                ok = ok and depth > 0
                if chi2_test:
                    stat += r * r / (sigma[v] * sigma[v])
                else:
                    ok = ok and r <= gates[v]
                    stat += r * r
            if not chi2_test:
                stat = np.sqrt(stat / k)
            elif not stat <= limit[k]:
                ok = False
            if ok and near:  # stat_gate.select_views_chi2's tie-break
                stat = 0.0
                for a in range(3):
                    for b in range(3):
                        stat += (Xs[a] - prior[a]) * info[a, b] * (Xs[b] - prior[b])
            if ok and stat < low:
                low = stat
                for i in range(k):
                    best[i] = idx[i]
                X[0], X[1], X[2] = Xs[0], Xs[1], Xs[2]
            if not _next_subset(idx, k, n):
                break
        if low < np.inf:
            for i in range(n):
                used[i] = False
            for i in range(k):
                used[best[i]] = True
            return True
    return False




@njit(cache=True)
def _side_px(kuv) -> float:
    """The mean edge length of a tag's image (noise.tag_side_px): kuv (4, 2) px."""
    s = 0.0
    for p in range(4):
        q = (p + 3) % 4
        s += np.sqrt((kuv[p, 0] - kuv[q, 0]) ** 2 + (kuv[p, 1] - kuv[q, 1]) ** 2)
    return s / 4.0


@njit(cache=True)
def _median_used(values, used, n) -> float:
    """The median of values[:n] where used (of all n where none is): noise.pooled_scale."""
    anyused = False
    for i in range(n):
        anyused = anyused or used[i]
    vals = np.empty(n)
    m = 0
    for i in range(n):
        if used[i] or not anyused:
            x = values[i]  # insertion sort: at most 16 values
            k = m
            while k > 0 and vals[k - 1] > x:
                vals[k] = vals[k - 1]
                k -= 1
            vals[k] = x
            m += 1
    return (vals[(m - 1) // 2] + vals[m // 2]) / 2.0


@njit(cache=True)
def _min_ray_angle_deg(rays, cuv, used, n) -> float:
    """The largest angle (degrees) between two used viewing rays (max_ray_angles_deg)."""
    d = np.empty((n, 3))
    for v in range(n):
        for i in range(3):
            d[v, i] = rays[v, i, 0] * cuv[v, 0] + rays[v, i, 1] * cuv[v, 1] + rays[v, i, 2]
        nd = np.sqrt(d[v, 0] ** 2 + d[v, 1] ** 2 + d[v, 2] ** 2)
        for i in range(3):
            d[v, i] /= nd
    lowest = 1.0
    for a in range(n):
        for b in range(n):
            if a != b and used[a] and used[b]:
                lowest = min(lowest, d[a, 0] * d[b, 0] + d[a, 1] * d[b, 1] + d[a, 2] * d[b, 2])
    return np.degrees(np.arccos(min(max(lowest, -1.0), 1.0)))


@njit(cache=True)
def nview_set(Ms, cuv, kuv, align_px, scale_px, ray_mats, n_views, local, prior_pos, prior_info, params, limits):
    """Every joint of a frame set, nview with the chi2 gate and the square fit.

    Ms: (J, V, 3, 4); cuv: (J, V, 2) centres, ideal px; kuv: (J, V, 4, 2) corners, ideal px;
    align_px: (J, V) time-alignment noise; scale_px: (J, V) each view's camera residual scale
    s_c; ray_mats: (J, V, 3, 3) ideal pixel -> world ray; n_views: (J,) int64, >= 2 each;
    local: (J, 4, 3) m tag corners in the tag frame; prior_pos: (J, 3) m each joint's
    predicted position (NaN: none), prior_info: (J, 3, 3) m^-2 its information (the gate's
    tie-break, stat_gate.prior_arrays); params: (8,) as PARAM_NAMES; limits:
    (17,) the chi2 limit of a k-view subset at index k (stat_gate.chi2_limits).

    Returns (status (J,) int64 (FITTED, MONO_ALL, MONO_USED, REJECTED, CENTRE_ONLY), used
    (J, V) bool, X0 (J, 3) m the gate's point, R_world_tag (J, 3, 3), t (J, 3) m, cov
    (J, 3, 3) m^2, rms_px (J,), quat_xyzw (J, 4), corner_sigma_px (J, V), other_var_px2
    (J, V), residual_px (J, V) the used views' centre residuals, pair_px (J, V, V) at [a, b],
    a < b, the RMS residual of the centre triangulated from views a and b alone, NaN at
    infinity). Rows of joints that were not FITTED hold what was computed before they left.
    """
    J, V = Ms.shape[0], Ms.shape[1]
    gate_px, tail, c_sigma, ref_side = params[0], params[1], params[2], params[3]
    min_angle, max_sigma, robust_k, max_iter = params[4], params[5], params[6], int(params[7])
    status, n_used = np.full(J, -1, np.int64), np.zeros(J, np.int64)
    used = np.zeros((J, V), np.bool_)
    X0, R, t = np.full((J, 3), np.nan), np.zeros((J, 3, 3)), np.full((J, 3), np.nan)
    cov, rms, quat = np.full((J, 3, 3), np.inf), np.full(J, np.nan), np.full((J, 4), np.nan)
    corner_sig, other, det2 = np.zeros((J, V)), np.zeros((J, V)), np.zeros((J, V))
    pooled = np.zeros(J)
    resid, pair = np.full((J, V), np.nan), np.full((J, V, V), np.nan)
    A, Q = np.empty((2 * V, 4)), np.empty((4, 4))
    sig, gates = np.empty(V), np.empty(V)
    for j in range(J):  # the gate (fusion._nview_gate, stat_gate.select_views_chi2)
        n = n_views[j]
        for v in range(n):
            cs = c_sigma * np.sqrt(ref_side / max(_side_px(kuv[j, v]), 4.0))
            det2[j, v] = cs * cs
            other[j, v] = det2[j, v] / 4.0 + align_px[j, v] ** 2
            sig[v] = tail * np.sqrt(scale_px[j, v] ** 2 + other[j, v])
            gates[v] = np.sqrt(gate_px ** 2 + (3.0 * align_px[j, v]) ** 2)
        if not _gate(Ms[j], cuv[j], n, sig, gates, limits, True, prior_pos[j], prior_info[j], used[j], X0[j], A, Q):
            _gate(Ms[j], cuv[j], n, sig, gates, limits, False, prior_pos[j], prior_info[j], used[j], X0[j], A, Q)
        pooled[j] = _median_used(scale_px[j], used[j], n)  # noise.pooled_scale
        for v in range(n):
            corner_sig[j, v] = np.sqrt(pooled[j] ** 2 + det2[j, v] + align_px[j, v] ** 2)
        for v in range(n):
            n_used[j] += used[j, v]
        if n_used[j] < 2:
            status[j] = MONO_ALL
        elif _min_ray_angle_deg(ray_mats[j], cuv[j], used[j], n) < min_angle:
            status[j] = MONO_USED
    # the square fits, batched by number of used views as fusion._fit_squares: the noise
    # floor, the Huber threshold and whether any view is weighted are the batch's
    floors = np.full(V + 1, np.inf)
    extra_any = np.zeros(V + 1, np.bool_)
    for j in range(J):
        for v in range(n_views[j]):
            if status[j] == -1 and used[j, v]:
                floors[n_used[j]] = min(floors[n_used[j]], corner_sig[j, v])
    for j in range(J):
        for v in range(n_views[j]):
            if status[j] == -1 and used[j, v] and corner_sig[j, v] ** 2 - floors[n_used[j]] ** 2 > 0:
                extra_any[n_used[j]] = True
    for j in range(J):
        if status[j] == -1:
            k = n_used[j]
            status[j] = _fit(Ms[j], cuv[j], kuv[j], n_views[j], used[j], local[j], corner_sig[j], pooled[j], floors[k],
                             extra_any[k], robust_k, max_iter, max_sigma, R[j], t[j], cov[j], rms[j:j + 1], quat[j],
                             resid[j], A, Q)
    both = np.empty(2, np.int64)
    ones, Xp = np.ones(V), np.empty(3)
    for j in range(J):  # every camera pair (fusion._with_pair_residuals)
        for a in range(n_views[j]):
            for b in range(a + 1, n_views[j]):
                both[0], both[1] = a, b
                _dlt(Ms[j], cuv[j], both, 2, ones, Xp, A, Q)
                if np.isfinite(Xp[0]):
                    ra, _ = _reproject(Ms[j, a], Xp, cuv[j, a])
                    rb, _ = _reproject(Ms[j, b], Xp, cuv[j, b])
                    pair[j, a, b] = np.sqrt((ra * ra + rb * rb) / 2.0)
    return status, used, X0, R, t, cov, rms, quat, corner_sig, other, resid, pair


@njit(cache=True)
def _fit(Ms, cuv, kuv, n, used, local, corner_sig, common, floor, extra_any, robust_k, max_iter, max_sigma,
         R, t, cov, rms, quat, resid, A, Q):
    """One joint's square fit (square_fit.fit_tag_squares) and its checks
    (estimates.nview_estimate); returns its status. common: the part (px) of each corner's noise
    corner_sig shared by a view's four corners (the pooled camera scale). Scalar loops:
    numba compiles them fast."""
    k = 0
    views = np.empty(n, np.int64)
    for v in range(n):
        if used[v]:
            views[k] = v
            k += 1
    N = 4 * k
    Mu, ku = np.empty((1, k, 3, 4)), np.empty((1, k, 4, 2))
    scale, uvp, ones, order = np.ones((1, N)), np.empty((k, 2)), np.ones(k), np.arange(k)
    ind2, common2 = np.empty(N), np.full(k, common ** 2)
    fl = max(floor, 1e-6)
    for i in range(k):
        v = views[i]
        for a in range(3):
            for b in range(4):
                Mu[0, i, a, b] = Ms[v, a, b]
        for p in range(4):
            ku[0, i, p, 0], ku[0, i, p, 1] = kuv[v, p, 0], kuv[v, p, 1]
        if extra_any:
            e = np.sqrt(max(corner_sig[v] ** 2 - floor ** 2, 0.0))
            for p in range(4):
                scale[0, 4 * i + p] = fl / np.sqrt(fl ** 2 + e ** 2)
    corners = np.empty((4, 3))
    for p in range(4):  # each corner's DLT over the used views (square_fit.corners_dlt)
        for i in range(k):
            uvp[i, 0], uvp[i, 1] = ku[0, i, p, 0], ku[0, i, p, 1]
        _dlt(Mu[0], uvp, order, k, ones, corners[p], A, Q)
        if not (np.isfinite(corners[p, 0]) and np.isfinite(corners[p, 1]) and np.isfinite(corners[p, 2])):
            return CENTRE_ONLY
    Rb, tb, loc = np.empty((1, 3, 3)), np.empty((1, 3)), np.empty((1, 4, 3))
    for p in range(4):
        for i in range(3):
            loc[0, p, i] = local[p, i]
    kabsch4(local, corners, Rb[0], tb[0])
    f_scale = robust_k * floor
    An, r = gauss_newton_squares(Mu, ku, loc, scale, Rb, tb, np.ones(1, np.bool_), True, f_scale, max_iter)
    s2, sp = 0.0, 0.0
    for i in range(N):
        d2 = r[0, i, 0] ** 2 + r[0, i, 1] ** 2
        d = np.sqrt(d2)
        s2 += f_scale * d if d > f_scale else d2
        sp += (r[0, i, 0] / scale[0, i]) ** 2 + (r[0, i, 1] / scale[0, i]) ** 2
    sigma2 = max(s2 / max(2 * N - 6, 1), floor ** 2)
    rms[0] = np.sqrt(sp / N)
    finite = True
    for i in range(3):
        t[i] = tb[0, i]
        finite = finite and np.isfinite(t[i])
        for j in range(3):
            R[i, j] = Rb[0, i, j]
    inv, mid = np.empty((6, 6)), np.empty((6, 6))
    if inverse(An[0], inv):
        # the sandwich inv mid inv (square_gn.noise_matrix); the residuals' excess over the
        # floor raises the independent part (square_fit.fit_tag_squares)
        for i in range(k):
            c2 = corner_sig[views[i]] ** 2
            shown = sigma2 / fl ** 2 * (fl ** 2 + max(c2 - floor ** 2, 0.0))
            for p in range(4):
                ind2[4 * i + p] = max(shown - common ** 2, c2 - common ** 2)
        noise_matrix(Mu[0], ku[0], loc[0], scale[0], Rb[0], tb[0], True, f_scale, ind2, common2, mid)
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for a in range(6):
                    row = 0.0
                    for b in range(6):
                        row += mid[a, b] * inv[b, 3 + j]
                    acc += inv[3 + i, a] * row
                cov[i, j] = acc
                finite = finite and np.isfinite(cov[i, j])
    else:
        finite = False
    quat_xyzw(R, quat)
    if not finite:
        return REJECTED
    for i in range(k):
        res, depth = _reproject(Ms[views[i]], t, cuv[views[i]])
        resid[views[i]] = res
        if depth <= 0:
            return REJECTED
    if np.sqrt(max(max_eigenvalue_sym3(cov), 0.0)) > max_sigma:
        return REJECTED
    return FITTED

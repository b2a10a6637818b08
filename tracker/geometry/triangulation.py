"""Triangulation: pure functions over numpy arrays, no I/O.

Every function here works in *ideal* pixels (distortion already removed with the camera's
own model, same K), so that a camera is fully described by its projection matrix
M = K [R | t] (3, 4). Shapes: V views, P points.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy.optimize import least_squares

from tracker.geometry.transforms import rotvec_to_matrix


# ---------------------------------------------------------------------------- linear methods
def _paper_rows(M: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two rows of the paper's eqs. 4-7 for one camera: C (2, 3), D (2,).

    (u m3 - m1) . X = m14 - u m34 ;  (v m3 - m2) . X = m24 - v m34
    with m1, m2, m3 the first three entries of rows 1-3 of M.
    """
    u, v = uv
    C = np.array([u * M[2, :3] - M[0, :3], v * M[2, :3] - M[1, :3]])
    D = np.array([M[0, 3] - u * M[2, 3], M[1, 3] - v * M[2, 3]])
    return C, D


def triangulate_lsq(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """The paper's linear least squares X = (C^T C)^-1 C^T D over the given views.

    Ms: (V, 3, 4) projection matrices; uvs: (V, 2) ideal pixels -> (3,) metres.
    With V = 2 this is exactly the paper's two-view solution.
    """
    rows = [_paper_rows(M, uv) for M, uv in zip(Ms, uvs)]
    C = np.vstack([r[0] for r in rows])
    D = np.concatenate([r[1] for r in rows])
    return np.linalg.solve(C.T @ C, C.T @ D)


def pairwise_centroid(Ms: np.ndarray, uvs: np.ndarray, pairs: list[tuple[int, int]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's method: one least-squares point per camera pair, fused by their centroid.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels; pairs: index pairs to use (default: all).
    Returns (X (3,) metres, pair_points (len(pairs), 3) metres).
    """
    if pairs is None:
        pairs = list(combinations(range(len(Ms)), 2))
    if not pairs:
        raise ValueError("pairwise_centroid needs at least one camera pair")
    P = np.array([triangulate_lsq(Ms[[i, j]], uvs[[i, j]]) for i, j in pairs])
    # Eqs. 10-12: argmin_X sum ||X - P_k||^2 is the centroid.
    return P.mean(axis=0), P


def _dlt_homogeneous(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """N linear triangulations at once (smallest singular vector of the stacked rows).

    Ms: (N, V, 3, 4); uvs: (N, V, 2) ideal pixels -> (N, 4) homogeneous points. Rows are
    normalised per view so that distant cameras are not under-weighted."""
    N, V = uvs.shape[:2]
    A = np.empty((N, 2 * V, 4))
    A[:, 0::2] = uvs[:, :, 0:1] * Ms[:, :, 2] - Ms[:, :, 0]
    A[:, 1::2] = uvs[:, :, 1:2] * Ms[:, :, 2] - Ms[:, :, 1]
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    return np.linalg.svd(A)[2][:, -1]


def _dehomogenise(X: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 3) metres, NaN for points at infinity."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[:, :3] / X[:, 3:]
    out[np.abs(X[:, 3]) < 1e-12] = np.nan
    return out


def triangulate_dlt(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Homogeneous linear triangulation (DLT) over all views.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels -> (3,) metres (NaN if the point is at infinity).
    """
    return _dehomogenise(_dlt_homogeneous(Ms[None], uvs[None]))[0]


def triangulate_points_dlt(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); uvs: (V, P, 2) ideal pixels -> (P, 3) metres, one DLT per point (as
    triangulate_dlt, batched: one SVD call for all points)."""
    P = uvs.shape[1]
    return _dehomogenise(_dlt_homogeneous(np.broadcast_to(Ms, (P, *Ms.shape)), uvs.transpose(1, 0, 2)))


def pair_residuals(Ms: np.ndarray, uvs: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    """For each pair of views, the RMS reprojection residual (px) of the point triangulated
    (DLT) from that pair alone: how well the two cameras agree. Ms: (V, 3, 4); uvs: (V, 2)
    ideal pixels -> (len(pairs),) pixels, NaN where a pair's point is at infinity."""
    idx = np.array(pairs).reshape(-1, 2)
    return two_view_residuals(Ms[idx], uvs[idx])


def two_view_residuals(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """M: (P, 2, 3, 4), uv: (P, 2, 2) ideal pixels -> (P,) the RMS reprojection residual
    (px) of each two-view DLT point, NaN where it is at infinity."""
    X = _dlt_homogeneous(M, uv)  # (P, 4)
    h = np.einsum("pvij,pj->pvi", M, X)  # (P, 2, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(h[..., :2] / h[..., 2:3] - uv, axis=2)  # (P, 2)
    out = np.sqrt(np.mean(r**2, axis=1))
    out[np.abs(X[:, 3]) < 1e-12] = np.nan
    return out


# ---------------------------------------------------------------------------- projection
def project_points(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """M: (3, 4); X: (P, 3) metres -> (P, 2) ideal pixels."""
    h = X @ M[:, :3].T + M[:, 3]
    return h[:, :2] / h[:, 2:3]


def reprojection_residuals(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); uvs: (V, 2); X: (3,) -> (V,) pixel distances."""
    h = Ms[:, :, :3] @ X + Ms[:, :, 3]
    proj = h[:, :2] / h[:, 2:3]
    return np.linalg.norm(proj - uvs, axis=1)


def depths(Ms: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(V,) the third homogeneous coordinate of M X: > 0 means in front of the camera
    (for M = K [R | t] with K[2] = (0, 0, 1) it is the depth in metres)."""
    return Ms[:, 2, :3] @ X + Ms[:, 2, 3]


def ray_directions(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); uvs: (V, 2) ideal pixels -> (V, 3) unit viewing-ray directions in the world."""
    h = np.concatenate([uvs, np.ones((len(uvs), 1))], axis=1)
    d = np.array([np.linalg.solve(M[:, :3], x) for M, x in zip(Ms, h)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def max_ray_angle_deg(rays: np.ndarray) -> float:
    """Largest angle (degrees) between any two viewing rays (V, 3) unit vectors. For rays
    that meet, it is the triangulation angle; small means near-parallel rays and a poorly
    determined depth. It is taken from the rays themselves, not from a triangulated point:
    a wild point near the cameras would make any rays look divergent."""
    best = 0.0
    for i, j in combinations(range(len(rays)), 2):
        best = max(best, float(np.degrees(np.arccos(np.clip(rays[i] @ rays[j], -1.0, 1.0)))))
    return best


# ---------------------------------------------------------------------------- nonlinear refinement
def _point_residuals_and_jacobian(X: np.ndarray, Ms: np.ndarray, uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = Ms[:, :, :3] @ X + Ms[:, :, 3]  # (V, 3)
    w = h[:, 2:3]
    r = (h[:, :2] / w - uvs).reshape(-1)
    # d(h_k / w)/dX = (M_k - (h_k / w) M_3) / w
    J = (Ms[:, :2, :3] - (h[:, :2] / w)[:, :, None] * Ms[:, 2:3, :3]) / w[:, :, None]
    return r, J.reshape(-1, 3)


def refine_point(Ms: np.ndarray, uvs: np.ndarray, X0: np.ndarray, loss: str = "huber", f_scale_px: float = 1.0) -> np.ndarray:
    """Minimise the reprojection error of one point over all views.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels; X0: (3,) metres start -> (3,) metres.
    A robust loss down-weights a view whose residual is far above f_scale_px.
    """
    res = least_squares(
        lambda X: _point_residuals_and_jacobian(X, Ms, uvs)[0],
        X0,
        jac=lambda X: _point_residuals_and_jacobian(X, Ms, uvs)[1],
        loss=loss,
        f_scale=f_scale_px,
        method="trf",
        x_scale="jac",
        xtol=1e-12,
        ftol=1e-12,
        max_nfev=50,
    )
    return res.x


def point_covariance(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray, sigma_floor_px: float = 0.1,
                     view_sigma_px: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """First-order position covariance of a triangulated point.

    Returns (cov (3, 3) m^2, rms_px). The pixel noise is estimated from the residuals
    (with the degrees of freedom left), never below sigma_floor_px, the detector's noise.
    view_sigma_px: (V,) extra noise per view (time alignment), weighting as in fit_tag_squares.
    """
    r, J = _point_residuals_and_jacobian(X, Ms, uvs)
    rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2 @ np.ones(2))))
    if view_sigma_px is not None and np.any(view_sigma_px > 0):
        floor = max(sigma_floor_px, 1e-6)
        s = np.repeat(floor / np.sqrt(floor**2 + np.asarray(view_sigma_px, dtype=np.float64) ** 2), 2)
        r, J = r * s, J * s[:, None]
    dof = max(r.size - 3, 1)
    sigma2 = max(float(r @ r) / dof, sigma_floor_px**2)
    JtJ = J.T @ J
    try:
        cov = sigma2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    return cov, rms


# ---------------------------------------------------------------------------- view gating
def select_views(
    Ms: np.ndarray, uvs: np.ndarray, gate_px: float, min_views: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Choose the largest subset of views whose DLT point reprojects within gate_px in every
    view of the subset; among equally large subsets the lowest RMS wins.

    Ms: (V, 3, 4); uvs: (V, 2). Returns (inlier indices (k,), X (3,) metres); k == 0 if no
    subset of at least min_views passes. Every subset is tried, so with up to 6 cameras a
    single bad view can never pull the result the way it spoils pairs in the centroid.
    gate_px: one gate for every view, or (V,) one per view.
    """
    V = len(Ms)
    gate = np.broadcast_to(np.asarray(gate_px, dtype=np.float64), (V,))
    for k in range(V, min_views - 1, -1):
        best: tuple[float, tuple[int, ...], np.ndarray] | None = None
        for subset in combinations(range(V), k):
            idx = list(subset)
            X = triangulate_dlt(Ms[idx], uvs[idx])
            if not np.all(np.isfinite(X)) or np.any(depths(Ms[idx], X) <= 0):
                continue
            r = reprojection_residuals(Ms[idx], uvs[idx], X)
            if np.any(r > gate[idx]):
                continue
            rms = float(np.sqrt(np.mean(r**2)))
            if best is None or rms < best[0]:
                best = (rms, subset, X)
        if best is not None:
            return np.array(best[1]), best[2]
    return np.array([], dtype=int), np.full(3, np.nan)


# ---------------------------------------------------------------------------- tag square fit
def kabsch(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising ||R local + t - world||: local, world (P, 3) -> R (3, 3), t (3,).
    Batched too: local (P, 3) or (B, P, 3), world (B, P, 3) -> R (B, 3, 3), t (B, 3)."""
    cl, cw = local.mean(axis=-2), world.mean(axis=-2)
    H = np.swapaxes(local - cl[..., None, :], -1, -2) @ (world - cw[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    d = np.sign(np.linalg.det(V @ Ut))
    D = np.zeros(H.shape)
    D[..., 0, 0] = D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ Ut
    return R, cw - (R @ cl[..., None])[..., 0]


def _square_residuals(params: np.ndarray, Ms: np.ndarray, corners_uv: np.ndarray, local: np.ndarray) -> np.ndarray:
    """The square fit's residuals for scipy (params: rotation vector, translation): the
    reference the tests hold fit_tag_square to."""
    R = rotvec_to_matrix(params[:3])
    Xw = local @ R.T + params[3:]
    h = np.einsum("vij,pj->vpi", Ms[:, :, :3], Xw) + Ms[:, None, :, 3]
    return (h[..., :2] / h[..., 2:3] - corners_uv).reshape(-1)


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """(B, 3) rotation vectors -> (B, 3, 3), without scipy's per-call overhead (hot path)."""
    th = np.sqrt(np.sum(w * w, axis=1))
    k = w / np.maximum(th, 1e-300)[:, None]
    K = _skew(k)
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def _square_system(R: np.ndarray, t: np.ndarray, Ms: np.ndarray, corners_uv: np.ndarray, local: np.ndarray):
    """B fits at once: R (B, 3, 3), t (B, 3), Ms (B, V, 3, 4), corners_uv (B, V, 4, 2),
    local (B, 4, 3) -> residuals (B, V*4, 2) px and Jacobian (B, V*4, 2, 6) for the
    perturbation X = exp(d) R l + t + dt."""
    RL = local @ np.swapaxes(R, 1, 2)  # (B, 4, 3)
    A = Ms[..., :3]  # (B, V, 3, 3)
    h = (RL + t[:, None])[:, None] @ np.swapaxes(A, 2, 3) + Ms[:, :, None, :, 3]  # (B, V, 4, 3)
    w = h[..., 2:3]
    uv = h[..., :2] / w
    B = len(R)
    r = (uv - corners_uv).reshape(B, -1, 2)
    dproj = (A[:, :, None, :2] - uv[..., None] * A[:, :, None, 2:3]) / w[..., None]  # (B, V, 4, 2, 3)
    J = np.concatenate([dproj @ -_skew(RL)[:, None], dproj], axis=4)  # d/d(rotation), d/d(translation)
    return r, J.reshape(B, -1, 2, 6)


def _robust_cost(r: np.ndarray, loss: str, f_scale_px: float) -> tuple[np.ndarray, np.ndarray]:
    """r (B, N, 2) px -> (cost (B,), weights (B, N)): Huber on each corner's 2-D distance
    by iterative reweighting, or plain squares."""
    d = np.sqrt(np.sum(r * r, axis=2))
    if loss == "huber":
        wts = np.where(d <= f_scale_px, 1.0, f_scale_px / np.maximum(d, 1e-12))
        rho = np.where(d <= f_scale_px, d**2, 2 * f_scale_px * d - f_scale_px**2)
    else:
        wts = np.ones_like(d)
        rho = d**2
    return rho.sum(axis=1), wts


def _normal_equations(r: np.ndarray, J: np.ndarray, wts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J^T W J (B, 6, 6), J^T W r (B, 6)) of a batch of square fits."""
    B = len(r)
    Jf = J.reshape(B, -1, 6)
    wf = np.repeat(wts, 2, axis=1)
    return np.swapaxes(Jf, 1, 2) @ (Jf * wf[..., None]), np.einsum("bni,bn->bi", Jf, r.reshape(B, -1) * wf)


def _solve_each(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve; a singular system gives NaN for that item only."""
    try:
        return np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.nan)
        for i in range(len(A)):
            try:
                out[i] = np.linalg.solve(A[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out


def fit_tag_squares(
    Ms: np.ndarray,
    corners_uv: np.ndarray,
    local: np.ndarray,
    loss: str = "huber",
    f_scale_px: float = 1.0,
    sigma_floor_px: float = 0.1,
    max_iter: int = 20,
    view_sigma_px: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """B squares of known size, each fitted to its corners seen in the same number V of
    views (multi-view PnP), all at once.

    Ms: (B, V, 3, 4); corners_uv: (B, V, 4, 2) ideal pixels; local: (B, 4, 3) metres, the
    corners in each tag's frame. Returns (R_world_tag (B, 3, 3), t (B, 3) metres = the tag
    centres, cov_t (B, 3, 3) m^2, rms_px (B,), ok (B,) bool: False where the corners could
    not be triangulated or the fit broke down).

    Gauss-Newton with Levenberg damping and a Huber loss by iterative reweighting, on an
    analytic Jacobian: 6 unknowns and 8 V residuals per square, where scipy's least_squares
    spends ~5 ms a call on finite differences and bookkeeping (a test holds this to scipy's
    minimum). Batched because numpy's per-call overhead, not arithmetic, is the cost here:
    the joints of a frame set are fitted in one pass.

    view_sigma_px: (B, V) pixel noise of each view beyond the detector's (time alignment,
    tracker/align/timeline.py), or None: each view's residuals are weighted by
    sigma_floor / sqrt(sigma_floor^2 + view_sigma^2), so a view brought from another
    instant counts less and the covariance says so; rms_px stays unweighted.
    """
    B, V = Ms.shape[:2]
    scale = None
    if view_sigma_px is not None and np.any(view_sigma_px > 0):
        floor = max(sigma_floor_px, 1e-6)
        scale = np.repeat(floor / np.sqrt(floor**2 + np.asarray(view_sigma_px, dtype=np.float64) ** 2), 4, axis=1)

    def system(R_, t_):
        r_, J_ = _square_system(R_, t_, Ms, corners_uv, local)
        if scale is None:
            return r_, J_
        return r_ * scale[..., None], J_ * scale[..., None, None]

    X0 = np.array([triangulate_points_dlt(Ms[b], corners_uv[b]) for b in range(B)]).reshape(B, 4, 3)
    ok = np.all(np.isfinite(X0), axis=(1, 2))
    X0[~ok] = local[~ok]  # placeholders, never reported
    R, t = kabsch(local, X0)
    lam = np.full(B, 1e-3)
    active = ok.copy()
    r, J = system(R, t)
    cost, wts = _robust_cost(r, loss, f_scale_px)
    for _ in range(max_iter):
        if not active.any():
            break
        A, g = _normal_equations(r, J, wts)
        diag = np.einsum("bii->bi", A) + 1e-12
        damped = A + lam[:, None, None] * (np.eye(6) * diag[:, None, :])
        delta = -_solve_each(damped, g)
        broken = active & ~np.all(np.isfinite(delta), axis=1)
        active &= ~broken
        delta[~active] = 0.0
        R_new = _rodrigues(delta[:, :3]) @ R
        t_new = t + delta[:, 3:]
        r_new, J_new = system(R_new, t_new)
        cost_new, w_new = _robust_cost(r_new, loss, f_scale_px)
        accept = active & (cost_new <= cost)
        # a step under 1e-7 rad / 1e-7 m is far below anything a camera resolves
        converged = accept & ((cost - cost_new <= 1e-12 * np.maximum(cost, 1e-30)) | (np.abs(delta).max(axis=1) < 1e-7))
        R[accept], t[accept], r[accept], J[accept], wts[accept] = (R_new[accept], t_new[accept], r_new[accept],
                                                                   J_new[accept], w_new[accept])
        cost[accept] = cost_new[accept]
        lam[accept] = np.maximum(lam[accept] / 10, 1e-9)
        lam[active & ~accept] *= 10
        active &= ~converged & (lam <= 1e6)
    rf = r.reshape(B, -1)
    dof = max(rf.shape[1] - 6, 1)
    sigma2 = np.maximum(np.sum(rf * rf, axis=1) / dof, sigma_floor_px**2)
    r_px = r if scale is None else r / scale[..., None]
    rms = np.sqrt(np.mean(np.sum(r_px * r_px, axis=2), axis=1))
    A, _ = _normal_equations(r, J, wts)
    cov = np.full((B, 6, 6), np.inf)
    for b in np.flatnonzero(ok):
        try:
            cov[b] = sigma2[b] * np.linalg.inv(A[b])
        except np.linalg.LinAlgError:
            pass
    return R, t, cov[:, 3:, 3:], rms, ok


def fit_tag_square(
    Ms: np.ndarray,
    corners_uv: np.ndarray,
    local: np.ndarray,
    loss: str = "huber",
    f_scale_px: float = 1.0,
    sigma_floor_px: float = 0.1,
    max_iter: int = 20,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One square: Ms (V, 3, 4); corners_uv (V, 4, 2) ideal pixels; local (4, 3) metres ->
    (R_world_tag (3, 3), t (3,) metres, cov_t (3, 3) m^2, rms_px). See fit_tag_squares."""
    R, t, cov, rms, ok = fit_tag_squares(Ms[None], corners_uv[None], local[None], loss, f_scale_px, sigma_floor_px,
                                         max_iter)
    if not ok[0]:
        raise ValueError("fit_tag_square: corners could not be triangulated")
    return R[0], t[0], cov[0], float(rms[0])

"""Triangulation: pure functions over numpy arrays, no I/O.

Every function here works in *ideal* pixels (distortion already removed with the camera's
own model, same K), so that a camera is fully described by its projection matrix
M = K [R | t] (3, 4). Shapes: V views, P points.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy.optimize import least_squares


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


def lsq_jacobian(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's least-squares point over the given views and its exact first-order
    sensitivity to the pixels.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels; X: (3,) the solution if already known.
    Returns (X (3,) metres, J (3, 2 V) metres per pixel, columns u_0, v_0, u_1, ...). From
    the normal equations A^T (A X - b) = 0: the row of u is a_u = u m3 - m1 with residual
    rho_u = u w - (m1 . X + m14), w = m3 . X + m34, so dX/du = -(A^T A)^-1 (w a_u + rho_u m3).
    """
    rows = [_paper_rows(M, uv) for M, uv in zip(Ms, uvs)]
    A = np.vstack([r[0] for r in rows])  # (2 V, 3)
    b = np.concatenate([r[1] for r in rows])
    N = A.T @ A
    if X is None:
        X = np.linalg.solve(N, A.T @ b)
    rho = A @ X - b  # (2 V,)
    w = np.repeat(Ms[:, 2, :3] @ X + Ms[:, 2, 3], 2)  # (2 V,) each row's depth
    m3 = np.repeat(Ms[:, 2, :3], 2, axis=0)  # (2 V, 3)
    J = -np.linalg.solve(N, (w[:, None] * A + rho[:, None] * m3).T)
    return X, J


def pairwise_centroid_covariance(Ms: np.ndarray, uvs: np.ndarray, pairs: list[tuple[int, int]],
                                 sigma_px: np.ndarray) -> np.ndarray:
    """First-order covariance (3, 3) m^2 of pairwise_centroid's point: the centroid is the
    mean of the pair points, each a function of its two views' pixels, so its Jacobian is
    the mean of theirs (every view's columns summed over the pairs it is in), and the
    covariance J Sigma J^T with Sigma each view's independent pixel noise: sigma_px (V,) px
    per image axis, or (V, 2, 2) px^2 each view's own covariance. It is not the covariance
    of a point fitted to all views at once (point_covariance): the centroid weights every
    pair alike, and a view in several pairs moves all of them together.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels; pairs: the index pairs that were used."""
    V = len(Ms)
    J = np.zeros((3, 2 * V))
    for i, j in pairs:
        _, Jk = lsq_jacobian(Ms[[i, j]], uvs[[i, j]])
        J[:, 2 * i:2 * i + 2] += Jk[:, :2]
        J[:, 2 * j:2 * j + 2] += Jk[:, 2:]
    J /= len(pairs)
    sigma = np.asarray(sigma_px, dtype=np.float64)
    if sigma.ndim == 1:
        return (J * np.repeat(sigma**2, 2)) @ J.T
    Jv = J.reshape(3, V, 2).transpose(1, 0, 2)  # (V, 3, 2)
    return np.einsum("vij,vjk,vlk->il", Jv, sigma, Jv)


def dlt_homogeneous(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray | None = None) -> np.ndarray:
    """N linear triangulations at once (smallest singular vector of the stacked rows).

    Ms: (N, V, 3, 4); uvs: (N, V, 2) ideal pixels -> (N, 4) homogeneous points. Rows are
    normalised per view so that distant cameras are not under-weighted (a row's residual is
    then close to a pixel residual times one factor for all views); sigma_px (N, V): each
    view's rows divided by it as well (stat_gate.weighted_dlt)."""
    N, V = uvs.shape[:2]
    A = np.empty((N, 2 * V, 4))
    A[:, 0::2] = uvs[:, :, 0:1] * Ms[:, :, 2] - Ms[:, :, 0]
    A[:, 1::2] = uvs[:, :, 1:2] * Ms[:, :, 2] - Ms[:, :, 1]
    if sigma_px is None:
        A /= np.linalg.norm(A, axis=2, keepdims=True)
    else:
        A /= np.linalg.norm(A, axis=2, keepdims=True) * np.repeat(sigma_px, 2, axis=1)[..., None]
    return np.linalg.svd(A)[2][:, -1]


def dehomogenise(X: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 3) metres, NaN for points at infinity."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[:, :3] / X[:, 3:]
    out[np.abs(X[:, 3]) < 1e-12] = np.nan
    return out


def triangulate_dlt(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Homogeneous linear triangulation (DLT) over all views.

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels -> (3,) metres (NaN if the point is at infinity).
    """
    return dehomogenise(dlt_homogeneous(Ms[None], uvs[None]))[0]


def triangulate_points_dlt(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); uvs: (V, P, 2) ideal pixels -> (P, 3) metres, one DLT per point (as
    triangulate_dlt, batched: one SVD call for all points)."""
    P = uvs.shape[1]
    return dehomogenise(dlt_homogeneous(np.broadcast_to(Ms, (P, *Ms.shape)), uvs.transpose(1, 0, 2)))


def pair_residuals(Ms: np.ndarray, uvs: np.ndarray, pairs: list[tuple[int, int]]) -> np.ndarray:
    """For each pair of views, the RMS reprojection residual (px) of the point triangulated
    (DLT) from that pair alone: how well the two cameras agree. Ms: (V, 3, 4); uvs: (V, 2)
    ideal pixels -> (len(pairs),) pixels, NaN where a pair's point is at infinity."""
    idx = np.array(pairs).reshape(-1, 2)
    return two_view_residuals(Ms[idx], uvs[idx])


def two_view_residuals(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """M: (P, 2, 3, 4), uv: (P, 2, 2) ideal pixels -> (P,) the RMS reprojection residual
    (px) of each two-view DLT point, NaN where it is at infinity."""
    X = dlt_homogeneous(M, uv)  # (P, 4)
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


def project_points_views(Ms: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); X: (P, 3) metres -> (V, P, 2) ideal pixels: every point in every view."""
    h = np.einsum("vij,pj->vpi", Ms[:, :, :3], X) + Ms[:, None, :, 3]
    return h[..., :2] / h[..., 2:3]


def reprojection_residuals(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Ms: (V, 3, 4); uvs: (V, 2); X: (3,) -> (V,) pixel distances."""
    h = Ms[:, :, :3] @ X + Ms[:, :, 3]
    proj = h[:, :2] / h[:, 2:3]
    return np.linalg.norm(proj - uvs, axis=1)


def residual_variance_ratio(Ms: np.ndarray, centre_residuals_px: np.ndarray, corners_uv: np.ndarray,
                            centre_cov_px2: np.ndarray, corner_sigma_px: np.ndarray) -> float:
    """By how much (variance ratio, >= 1) a tag's views disagree beyond the noise assumed:
    the centres' residuals at the fused point and the four corners' at their own DLT points,
    each against its own noise (chi-square over 5 (2V - 3) degrees of freedom). The corners
    are there for the degrees of freedom: two views' centres alone have one, and cannot tell
    0.3 px pixels from 0.1 px (tests/test_robustness.py's property test).

    Ms: (V, 3, 4); centre_residuals_px: (V, 2) each centre's projected point minus its pixels;
    corners_uv: (V, 4, 2) ideal pixels; centre_cov_px2: (V, 2, 2) each centre's noise;
    corner_sigma_px: (V,) each corner's, px."""
    if not np.all(np.isfinite(centre_cov_px2)):
        return 1.0
    r_c = centre_residuals_px
    chi2 = float(np.einsum("vi,vij,vj->", r_c, np.linalg.inv(centre_cov_px2), r_c))
    Xk = triangulate_points_dlt(Ms, corners_uv)  # (4, 3)
    if np.all(np.isfinite(Xk)):
        r_k = project_points_views(Ms, Xk) - corners_uv  # (V, 4, 2)
        chi2 += float(np.sum((r_k / corner_sigma_px[:, None, None]) ** 2))
    return max(1.0, chi2 / (5.0 * max(2 * len(Ms) - 3, 1)))


def depths(Ms: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(V,) the third homogeneous coordinate of M X: > 0 means in front of the camera
    (for M = K [R | t] with K[2] = (0, 0, 1) it is the depth in metres)."""
    return Ms[:, 2, :3] @ X + Ms[:, 2, 3]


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
def residuals_jacobian(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ms (..., V, 3, 4); uvs (..., V, 2) ideal pixels; X (..., 3) metres -> (r (..., V, 2) px,
    each view's projection of X minus uvs; J (..., V, 2, 3) px/m, the projection's Jacobian)."""
    h = np.einsum("...vij,...j->...vi", Ms[..., :3], X) + Ms[..., 3]
    w = h[..., 2:3]
    proj = h[..., :2] / w
    # d(h_k / w)/dX = (M_k - (h_k / w) M_3) / w
    J = (Ms[..., :2, :3] - proj[..., :, None] * Ms[..., 2:3, :3]) / w[..., None]
    return proj - uvs, J


def refine_points(Ms: np.ndarray, uvs: np.ndarray, X0: np.ndarray, sigma_px: np.ndarray, used: np.ndarray,
                  robust_k: float = 4.5, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Huber fit of B points (iteratively reweighted Gauss-Newton) on each view's residual
    distance / sigma: a view beyond robust_k counts as robust_k / distance of itself.

    Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels; X0 (B, 3) metres; sigma_px (B, V); used (B, V)
    bool. Returns (X (B, 3) metres, cov (B, 3, 3) m^2): the inverse information of the noise
    model, scaled up by chi2 / dof when the residuals show more noise than it says."""
    X = X0.copy()
    wv = np.where(used, 1.0 / sigma_px**2, 0.0)  # (B, V)
    for _ in range(iterations):
        r, J = residuals_jacobian(Ms, uvs, X)
        d = np.linalg.norm(r, axis=2) / sigma_px  # (B, V) normalised distance
        hub = np.where(d > robust_k, robust_k / np.maximum(d, 1e-12), 1.0)
        W = wv * hub
        A = np.einsum("bv,bvki,bvkj->bij", W, J, J)
        g = np.einsum("bv,bvki,bvk->bi", W, J, r)
        ok = np.all(np.isfinite(A), axis=(1, 2)) & (np.abs(np.linalg.det(A)) > 0)
        step = np.zeros_like(X)
        step[ok] = np.linalg.solve(A[ok], g[ok][..., None])[..., 0]
        X = X - step
        if np.max(np.abs(step)) < 1e-9:
            break
    r, J = residuals_jacobian(Ms, uvs, X)
    A = np.einsum("bv,bvki,bvkj->bij", wv, J, J)
    chi2 = np.sum(wv * np.sum(r**2, axis=2), axis=1)
    dof = np.maximum(2 * used.sum(axis=1) - 3, 1)
    cov = np.full((len(X), 3, 3), np.inf)
    ok = np.all(np.isfinite(A), axis=(1, 2)) & (np.abs(np.linalg.det(A)) > 0)
    cov[ok] = np.linalg.inv(A[ok]) * np.maximum(chi2[ok] / dof[ok], 1.0)[:, None, None]
    return X, cov


def _flat_residuals_jacobian(X: np.ndarray, Ms: np.ndarray, uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """residuals_jacobian of one point flattened for least_squares: r (2 V,) px, J (2 V, 3)."""
    r, J = residuals_jacobian(Ms, uvs, X)
    return r.reshape(-1), J.reshape(-1, 3)


def refine_point(Ms: np.ndarray, uvs: np.ndarray, X0: np.ndarray, loss: str = "huber", f_scale_px: float = 1.0) -> np.ndarray:
    """Minimise the reprojection error of one point over all views (scipy's least_squares).

    Ms: (V, 3, 4); uvs: (V, 2) ideal pixels; X0: (3,) metres start -> (3,) metres.
    A robust loss down-weights each pixel residual (u and v apart) far above f_scale_px.
    Not refine_points with robust_k 1 at sigma f_scale_px: that Huber is on a view's residual
    distance, and a kept outlier view moves the two apart (on the realistic four-camera scene,
    centre only, a whole tag 5 px off: up to 2.4 mm); without one beyond f_scale_px they are
    one least-squares point (tests/test_triangulation.py holds them equal there).
    """
    res = least_squares(
        lambda X: _flat_residuals_jacobian(X, Ms, uvs)[0],
        X0,
        jac=lambda X: _flat_residuals_jacobian(X, Ms, uvs)[1],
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
    r, J = _flat_residuals_jacobian(X, Ms, uvs)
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
def select_views_batch(Ms: np.ndarray, uvs: np.ndarray, gate_px: np.ndarray, min_views: int = 2
                       ) -> tuple[np.ndarray, np.ndarray]:
    """For each of B points, the largest subset of its V views whose DLT point reprojects
    within the gate in every view of the subset; among equally large subsets the lowest RMS
    wins (the first in combination order on a tie).

    Ms: (B, V, 3, 4); uvs: (B, V, 2) ideal pixels; gate_px: (B, V) pixels, one per view.
    Returns (inliers (B, V) bool, X (B, 3) metres): no inliers and NaN where no subset of
    at least min_views passes. Every subset is tried, so with up to 6 cameras a single bad
    view can never pull the result the way it spoils pairs in the centroid; all points and
    all subsets of one size are solved in one batched call.
    """
    B, V = uvs.shape[:2]
    inliers = np.zeros((B, V), dtype=bool)
    X = np.full((B, 3), np.nan)
    todo = np.ones(B, dtype=bool)
    for k in range(V, min_views - 1, -1):
        S = np.array(list(combinations(range(V), k)))  # (n_sub, k)
        Msub, usub = Ms[:, S], uvs[:, S]  # (B, n_sub, k, 3, 4), (B, n_sub, k, 2)
        Xs = dehomogenise(dlt_homogeneous(Msub.reshape(-1, k, 3, 4), usub.reshape(-1, k, 2))).reshape(B, len(S), 3)
        h = np.einsum("bskij,bsj->bski", Msub[..., :3], Xs) + Msub[..., 3]  # (B, n_sub, k, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.linalg.norm(h[..., :2] / h[..., 2:3] - usub, axis=3)  # (B, n_sub, k)
            ok = np.all(h[..., 2] > 0, axis=2) & np.all(r <= gate_px[:, S], axis=2)
        rms = np.where(ok, np.sqrt(np.mean(np.where(ok[..., None], r, 0.0) ** 2, axis=2)), np.inf)
        best = np.argmin(rms, axis=1)
        take = todo & ok.any(axis=1)
        b = np.flatnonzero(take)
        inliers[b[:, None], S[best[b]]] = True
        X[b] = Xs[b, best[b]]
        todo &= ~take
        if not todo.any():
            break
    return inliers, X


def max_ray_angles_deg(rays: np.ndarray, used: np.ndarray) -> np.ndarray:
    """rays: (B, V, 3) unit viewing rays; used: (B, V) bool -> (B,) the largest angle
    (degrees) between two used rays of each point (0 with fewer than two)."""
    V = rays.shape[1]
    dots = np.einsum("bvi,bwi->bvw", rays, rays)
    pair = used[:, :, None] & used[:, None, :] & ~np.eye(V, dtype=bool)
    lowest = np.min(np.where(pair, dots, 1.0), axis=(1, 2))
    return np.degrees(np.arccos(np.clip(lowest, -1.0, 1.0)))

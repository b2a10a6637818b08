"""Single points (board corners, tag centres) triangulated from many views, the nview way:
the statistical gate (stat_gate.py) on each view's noise, then a Huber fit weighted by it,
and the position covariance of the same noise model. Pure functions, ideal pixels.

Shapes: B points, each seen in the same number V of views (group points by view count).
"""

from __future__ import annotations

import numpy as np

from tracker.fuse.stat_gate import DEFAULT_ALPHA, select_views_chi2
from tracker.geometry.triangulation import dehomogenise, dlt_homogeneous, select_views_batch


def dlt_points(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Plain DLT over all views: Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels -> (B, 3) metres."""
    return dehomogenise(dlt_homogeneous(Ms, uvs))


def _residuals_jacobian(Ms: np.ndarray, uvs: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """r (B, V, 2) px and J (B, V, 2, 3) px/m at X (B, 3)."""
    h = np.einsum("bvij,bj->bvi", Ms[..., :3], X) + Ms[..., 3]
    w = h[..., 2:3]
    proj = h[..., :2] / w
    J = (Ms[..., :2, :3] - proj[..., :, None] * Ms[..., 2:3, :3]) / w[..., None]
    return proj - uvs, J


def refine_points(Ms: np.ndarray, uvs: np.ndarray, X0: np.ndarray, sigma_px: np.ndarray, used: np.ndarray,
                  robust_k: float = 4.5, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Huber fit of B points (iteratively reweighted Gauss-Newton) on residuals / sigma.

    Ms (B, V, 3, 4); uvs (B, V, 2); X0 (B, 3) metres; sigma_px (B, V); used (B, V) bool.
    Returns (X (B, 3) metres, cov (B, 3, 3) m^2): the inverse information of the noise
    model, scaled up by chi2 / dof when the residuals show more noise than it says."""
    X = X0.copy()
    wv = np.where(used, 1.0 / sigma_px**2, 0.0)  # (B, V)
    for _ in range(iterations):
        r, J = _residuals_jacobian(Ms, uvs, X)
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
    r, J = _residuals_jacobian(Ms, uvs, X)
    A = np.einsum("bv,bvki,bvkj->bij", wv, J, J)
    chi2 = np.sum(wv * np.sum(r**2, axis=2), axis=1)
    dof = np.maximum(2 * used.sum(axis=1) - 3, 1)
    cov = np.full((len(X), 3, 3), np.inf)
    ok = np.all(np.isfinite(A), axis=(1, 2)) & (np.abs(np.linalg.det(A)) > 0)
    cov[ok] = np.linalg.inv(A[ok]) * np.maximum(chi2[ok] / dof[ok], 1.0)[:, None, None]
    return X, cov


def nview_points(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray, gate_px: float = 3.0,
                 alpha: float = DEFAULT_ALPHA, robust_k: float = 4.5, gate: str = "chi2"
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels; sigma_px (B, V) each view's noise ->
    (X (B, 3) metres, cov (B, 3, 3) m^2, used (B, V) bool); NaN where no two views agree.
    gate "threshold": every view within gate_px instead of the chi2 test (the older rule)."""
    B, V = uvs.shape[:2]
    if gate == "threshold":
        used, X0 = select_views_batch(Ms, uvs, np.full((B, V), gate_px))
    else:
        used, X0, _ = select_views_chi2(Ms, uvs, sigma_px, np.full((B, V), gate_px), alpha)
    X = np.full((B, 3), np.nan)
    cov = np.full((B, 3, 3), np.nan)
    ok = used.sum(axis=1) >= 2
    if ok.any():  # the fit's weights pooled over the views, as fusion's square fit (fusion.py noise_sigmas)
        pooled = np.broadcast_to(np.median(sigma_px[ok], axis=1, keepdims=True), sigma_px[ok].shape)
        X[ok], cov[ok] = refine_points(Ms[ok], uvs[ok], X0[ok], pooled, used[ok], robust_k)
    return X, cov, used

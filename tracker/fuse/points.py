"""Single points (board corners, tag centres) triangulated from many views, the nview way:
the statistical gate (stat_gate.py) on each view's noise, then the point from the views it
kept (plain DLT by default, or a Huber fit weighted by the noise), and the position
covariance of the same noise model. Pure functions, ideal pixels.

Why the DLT of the kept views and not a fit of the pixel residuals (measured on two real
recordings of one 4-camera rig, benchmarks/real_fusion.py, results.md `real_fusion`): on the
footage's own board corners every fit of the pixel residuals we tried (equal or learnt
weights, Huber, Cauchy, over all views or the kept ones) lost to plain DLT on at least one
half (board-distance RMS 0.329 against 0.253 mm, first half, pixel-weighted least squares
over all views), while weighting each view by (depth / focal length)^2 (the DLT's own
weighting, near enough: a metric error at the point) tied it; on caliscope's xy.csv the
pixel weighting won instead (0.799 against 1.039 mm, second half). Which camera's pixels to
trust more differs between the two sessions; the DLT's weighting was the one never worse.

A drop must leave views that measure the point well: the gate (tail 2 x sigma, chosen
earlier on xy.csv) finds the largest subset that passes, and the drop is kept only where
that subset also passes at the views' own noise (DEFAULT_CLEAN_TAIL), else every view is
used. On the footage two drops left a second view 3 px off (two views disagreeing with the
rest: dropping either is a guess) and made the 2nd half worse than DLT (0.487 against 0.481
mm); a gross outlier leaves clean views and is still dropped (realistic simulator, four
cameras, a whole tag 5 px off: p96 0.42 against DLT's 5.27 mm). Measured and not chosen
(results.md `real_fusion`): a metric part of the gate's noise (motion_m; it kept the
footage's drops out but let that 5 px tag in) and a drop kept only where the rest's largest
standard deviation is within 1.5-2x of all views' (it refused the simulator's outliers).

Shapes: B points, each seen in the same number V of views (group points by view count).
"""

from __future__ import annotations

import numpy as np

from tracker.fuse.stat_gate import DEFAULT_ALPHA, DEFAULT_TAIL, chi2_limits, select_views_chi2
from tracker.geometry.triangulation import dehomogenise, dlt_homogeneous, select_views_batch

# A drop is kept only where the views left agree within their own noise (the chi2 test at
# 1 x sigma, not the gate's 2 x): chosen on xy.csv (the strictest of 1.5, 1, 0.75 no worse
# than DLT on each half there: 0.75 made its 2nd half 1.081 mm against DLT's 1.039), checked
# on the footage (tests/test_real_footage_fusion.py).
DEFAULT_CLEAN_TAIL = 1.0
FITS = ("dlt", "huber")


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


def lateral_px_per_m(Ms: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Ms (B, V, 3, 4); X (B, 3) m -> (B, V): how many pixels a metre of displacement across
    each view's ray moves the point's image (the RMS of the projection Jacobian's two singular
    values: f / depth for square pixels)."""
    _, J = _residuals_jacobian(Ms, np.zeros(Ms.shape[:2] + (2,)), X)
    return np.sqrt(np.sum(J**2, axis=(2, 3)) / 2.0)


def information(Ms: np.ndarray, X: np.ndarray, sigma_px: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(B, 3, 3) m^-2: the information of the used views about X (B, 3) at noise sigma_px (B, V)."""
    _, J = _residuals_jacobian(Ms, np.zeros(Ms.shape[:2] + (2,)), X)
    return np.einsum("bv,bvki,bvkj->bij", np.where(used, 1.0 / sigma_px**2, 0.0), J, J)


def dlt_of_kept(Ms: np.ndarray, uvs: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Plain DLT of each point's kept views: Ms (B, V, 3, 4); uvs (B, V, 2); used (B, V) ->
    (B, 3) m, NaN where fewer than two are kept. Points that keep all V views get exactly
    dlt_points of all views (the same call on the same batch)."""
    B, V = used.shape
    X = dlt_points(Ms, uvs)
    n = used.sum(axis=1)
    X[n < 2] = np.nan
    for k in range(2, V):
        rows = np.flatnonzero(n == k)
        if rows.size:
            idx = np.argsort(~used[rows], axis=1, kind="stable")[:, :k]  # the kept views, in order
            X[rows] = dlt_points(np.take_along_axis(Ms[rows], idx[:, :, None, None], 1),
                                 np.take_along_axis(uvs[rows], idx[:, :, None], 1))
    return X


def nview_points(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray, gate_px: float = 3.0,
                 alpha: float = DEFAULT_ALPHA, robust_k: float = 4.5, gate: str = "chi2", fit: str = "dlt",
                 tail: float = DEFAULT_TAIL, clean_tail: float | None = DEFAULT_CLEAN_TAIL, motion_m: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels; sigma_px (B, V) each view's noise ->
    (X (B, 3) metres, cov (B, 3, 3) m^2, used (B, V) bool); NaN where no two views agree.
    gate "chi2" (stat_gate.py, at tail x sigma), a drop kept only where the views left pass
    the test at clean_tail x sigma (None: every drop kept); gate "threshold": every view
    within gate_px instead (the older rule). fit "dlt": plain DLT of the kept views, "huber":
    the older Huber fit of their pixel residuals (weights pooled over the views, at robust_k
    sigma). motion_m: a metric part of the gate's noise, (motion_m x lateral_px_per_m)^2
    (measured, not the default: module doc)."""
    if fit not in FITS:
        raise ValueError(f"fit: expected one of {FITS}, got {fit!r}")
    B, V = uvs.shape[:2]
    if gate == "threshold":
        used, X0 = select_views_batch(Ms, uvs, np.full((B, V), gate_px))
    else:
        gate_sigma = sigma_px
        if motion_m > 0:
            lateral = np.nan_to_num(lateral_px_per_m(Ms, np.nan_to_num(dlt_points(Ms, uvs))))
            gate_sigma = np.sqrt(sigma_px**2 + (motion_m * lateral) ** 2)
        used, X0, chi2_kept = select_views_chi2(Ms, uvs, gate_sigma, np.full((B, V), gate_px), alpha, tail=tail)
        if clean_tail is not None:  # chi2_kept is at tail x sigma; NaN where the pixel gate decided
            n = used.sum(axis=1)
            limit = chi2_limits(float(alpha))[np.minimum(n, 16)]
            refuse = (n >= 2) & (n < V) & (chi2_kept * (tail / clean_tail) ** 2 > limit)
            used[refuse] = True
            X0[refuse] = dlt_points(Ms[refuse], uvs[refuse])
    X = np.full((B, 3), np.nan)
    cov = np.full((B, 3, 3), np.nan)
    ok = used.sum(axis=1) >= 2
    if ok.any():  # the weights pooled over the views, as fusion's square fit (fusion.py noise_sigmas)
        pooled = np.broadcast_to(np.median(sigma_px[ok], axis=1, keepdims=True), sigma_px[ok].shape)
        if fit == "dlt":
            X = dlt_of_kept(Ms, uvs, used)
            _, cov[ok] = refine_points(Ms[ok], uvs[ok], X[ok], pooled, used[ok], robust_k, iterations=0)
        else:
            X[ok], cov[ok] = refine_points(Ms[ok], uvs[ok], X0[ok], pooled, used[ok], robust_k)
    return X, cov, used

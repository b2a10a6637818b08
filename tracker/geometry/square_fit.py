"""The tag square fit: a square of known size fitted to its corners seen in several views
(multi-view PnP), batched over the joints of a frame set. Pure functions, ideal pixels (see
tracker/geometry/triangulation.py); shapes: B fits, V views each, 4 corners.
"""

from __future__ import annotations

import numpy as np

from tracker.geometry.transforms import rotvec_to_matrix
from tracker.geometry.triangulation import dehomogenise, dlt_homogeneous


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


def corners_dlt(Ms: np.ndarray, corners_uv: np.ndarray) -> np.ndarray:
    """Ms: (B, V, 3, 4); corners_uv: (B, V, 4, 2) ideal pixels -> (B, 4, 3) metres: each
    corner triangulated (DLT) over its V views, all in one batched solve."""
    B, V = Ms.shape[:2]
    M = np.broadcast_to(Ms[:, None], (B, 4, V, 3, 4)).reshape(B * 4, V, 3, 4)
    uv = corners_uv.transpose(0, 2, 1, 3).reshape(B * 4, V, 2)
    return dehomogenise(dlt_homogeneous(M, uv)).reshape(B, 4, 3)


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

    X0 = corners_dlt(Ms, corners_uv)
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
        tiny = np.abs(delta).max(axis=1) < 1e-7
        # a rejected tiny step is the minimum's rounding noise: stopping there changes nothing
        converged = (accept & ((cost - cost_new <= 1e-12 * np.maximum(cost, 1e-30)) | tiny)) | (active & ~accept & tiny)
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
    b_ok = np.flatnonzero(ok)
    try:
        cov[b_ok] = sigma2[b_ok, None, None] * np.linalg.inv(A[b_ok])
    except np.linalg.LinAlgError:  # one singular system: the others one by one
        for b in b_ok:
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

"""The tag square fit: a square of known size fitted to its corners seen in several views
(multi-view PnP), batched over the joints of a frame set. Pure functions, ideal pixels (see
tracker/geometry/triangulation.py); shapes: B fits, V views each, 4 corners.
"""

from __future__ import annotations

import numpy as np

from tracker.geometry.square_gn import gauss_newton_squares, noise_matrices
from tracker.geometry.transforms import rotvec_to_matrix
from tracker.geometry.triangulation import dehomogenise, dlt_homogeneous, project_points_views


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
    return (project_points_views(Ms, Xw) - corners_uv).reshape(-1)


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
    corner_noise_px: tuple[np.ndarray, np.ndarray] | None = None,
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
    minimum). The iterations are compiled (tracker/geometry/square_gn.py): in numpy their
    per-call overhead, not arithmetic, was half of fusion's time per frame set.

    view_sigma_px: (B, V) pixel noise of each view beyond the detector's (time alignment,
    tracker/align/timeline.py), or None: each view's residuals are weighted by
    sigma_floor / sqrt(sigma_floor^2 + view_sigma^2), so a view brought from another
    instant counts less and the covariance says so; rms_px stays unweighted.

    corner_noise_px: (independent (B, V), common (B, V)) px per axis, or None. None: the
    covariance takes every corner's noise (sigma_floor, view_sigma) as independent,
    sigma2 A^-1. Given: each view's corners have independent noise plus a shift common to
    the four (a calibration error moves the whole tag's image), and the covariance is the
    sandwich A^-1 (J^T W Cov W J) A^-1 (square_gn.noise_matrix), raised by the same factor
    sigma2 / sigma_floor^2 when the residuals show more noise than the floor.
    """
    B, V = Ms.shape[:2]
    scale = np.ones((B, 4 * V))
    if view_sigma_px is not None and np.any(view_sigma_px > 0):
        floor = max(sigma_floor_px, 1e-6)
        scale = np.repeat(floor / np.sqrt(floor**2 + np.asarray(view_sigma_px, dtype=np.float64) ** 2), 4, axis=1)
    X0 = corners_dlt(Ms, corners_uv)
    ok = np.all(np.isfinite(X0), axis=(1, 2))
    X0[~ok] = local[~ok]  # placeholders, never reported
    R, t = kabsch(local, X0)
    R, t = np.ascontiguousarray(R), np.ascontiguousarray(t)  # iterated in place
    A, r = gauss_newton_squares(np.ascontiguousarray(Ms, dtype=np.float64),
                                np.ascontiguousarray(corners_uv, dtype=np.float64),
                                np.ascontiguousarray(np.broadcast_to(local, (B, 4, 3)), dtype=np.float64),
                                scale, R, t, ok, loss == "huber",
                                float(f_scale_px), int(max_iter))
    d2 = np.sum(r * r, axis=2)  # (B, N) squared corner distances, scaled
    if loss == "huber":  # the noise the residuals show, with a Huber-downweighted corner counted as such
        d = np.sqrt(d2)
        d2 = np.where(d > f_scale_px, f_scale_px * d, d2)
    dof = max(2 * r.shape[1] - 6, 1)
    sigma2 = np.maximum(np.sum(d2, axis=1) / dof, sigma_floor_px**2)
    r_px = r / scale[..., None]
    rms = np.sqrt(np.mean(np.sum(r_px * r_px, axis=2), axis=1))
    cov = np.full((B, 6, 6), np.inf)
    b_ok = np.flatnonzero(ok)
    inv = np.full((B, 6, 6), np.inf)
    try:
        inv[b_ok] = np.linalg.inv(A[b_ok])
    except np.linalg.LinAlgError:  # one singular system: the others one by one
        for b in b_ok:
            try:
                inv[b] = np.linalg.inv(A[b])
            except np.linalg.LinAlgError:
                pass
    if corner_noise_px is None:
        cov[b_ok] = sigma2[b_ok, None, None] * inv[b_ok]
    else:
        # what the residuals show beyond the floor raises the independent part: a shift common
        # to a view's corners hardly shows in them
        ind, common = (np.asarray(a, dtype=np.float64) for a in corner_noise_px)
        fl = max(sigma_floor_px, 1e-6)
        vs2 = np.zeros((B, V)) if view_sigma_px is None else np.asarray(view_sigma_px, dtype=np.float64) ** 2
        shown = (sigma2 / fl**2)[:, None] * (fl**2 + vs2)  # (B, V) px^2: the old model's corner variance
        ind2 = np.maximum(shown - common**2, ind**2)
        mid = noise_matrices(np.ascontiguousarray(Ms, dtype=np.float64),
                             np.ascontiguousarray(corners_uv, dtype=np.float64),
                             np.ascontiguousarray(np.broadcast_to(local, (B, 4, 3)), dtype=np.float64),
                             scale, R, t, ok, loss == "huber", float(f_scale_px),
                             np.ascontiguousarray(np.repeat(ind2, 4, axis=1)), np.ascontiguousarray(common**2))
        cov[b_ok] = inv[b_ok] @ mid[b_ok] @ inv[b_ok]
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

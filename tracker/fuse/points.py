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
that subset also passes at the views' own noise (DEFAULT_CLEAN_TAIL) and no other subset of
as many views does (refused_drops), else every view is used. On the footage two drops left
a second view 3 px off (dropping either of two disagreeing views is a guess) and made the
2nd half worse than DLT (0.487 against 0.481 mm); on xy.csv a drop from three views to two
whose pair could not say which view was off put a corner 11 mm from the board (DLT: 3.7):
with both rules xy.csv's 2nd half is 0.867 mm (every drop kept: 0.992, DLT 1.039). A gross
outlier leaves one clean subset and is still dropped (realistic simulator, four cameras, a
whole tag 5 px off: p96 0.42 against DLT's 5.27 mm). Measured and not chosen (results.md
`real_fusion`): a metric part of the gate's noise (motion_m; it kept the footage's drops out
but let that 5 px tag in) and a drop kept only where the rest's largest standard deviation
is within 1.5-2x of all views' (it refused the simulator's outliers).

Shapes: B points, each seen in the same number V of views (group points by view count).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from tracker.fuse.noise import pooled_scale
from tracker.fuse.stat_gate import DEFAULT_ALPHA, DEFAULT_TAIL, chi2_limits, select_views_chi2, weighted_dlt
from tracker.geometry.triangulation import (dehomogenise, dlt_homogeneous, refine_points, residuals_jacobian,
                                            select_views_batch)

# The views left by a drop must agree within their own noise: the chi2 test at 1 x sigma (the
# learnt scale itself; the gate's 2 x allows for real residuals' heavy tail). Not tuned, but
# both recordings bound it (results.md `real_fusion`): 1.5 loses to DLT on the footage (2nd
# half 0.490 against 0.481 mm), 0.75 holds on both and gives back most of xy.csv's gain (2nd
# half 0.967 against 0.867, DLT 1.039).
DEFAULT_CLEAN_TAIL = 1.0
FITS = ("dlt", "huber")


def dlt_points(Ms: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """Plain DLT over all views: Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels -> (B, 3) metres."""
    return dehomogenise(dlt_homogeneous(Ms, uvs))


def lateral_px_per_m(Ms: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Ms (B, V, 3, 4); X (B, 3) m -> (B, V): how many pixels a metre of displacement across
    each view's ray moves the point's image (the RMS of the projection Jacobian's two singular
    values: f / depth for square pixels)."""
    _, J = residuals_jacobian(Ms, np.zeros(Ms.shape[:2] + (2,)), X)
    return np.sqrt(np.sum(J**2, axis=(2, 3)) / 2.0)


def information(Ms: np.ndarray, X: np.ndarray, sigma_px: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(B, 3, 3) m^-2: the information of the used views about X (B, 3) at noise sigma_px (B, V)."""
    _, J = residuals_jacobian(Ms, np.zeros(Ms.shape[:2] + (2,)), X)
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


def refused_drops(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray, used: np.ndarray, alpha: float,
                  unique: bool = True) -> np.ndarray:
    """(B,) bool: points whose gate dropped views (2 <= k < V kept: used (B, V)) but whose kept
    views do not pass the chi2 test at sigma_px (B, V), or, with unique, another subset of k
    views passes it too (the test cannot say which view is wrong: with three views, two pairs
    each with a view off along the other's epipolar line). Ms (B, V, 3, 4); uvs (B, V, 2)."""
    B, V = used.shape
    n = used.sum(axis=1)
    refuse = np.zeros(B, dtype=bool)
    limits = chi2_limits(float(alpha))
    for k in range(2, V):
        rows = np.flatnonzero(n == k)
        if not rows.size:
            continue
        S = np.array(list(combinations(range(V), k)))  # (n_sub, k)
        member = np.zeros((len(S), V), dtype=bool)
        member[np.arange(len(S))[:, None], S] = True
        Msub, usub, ssub = Ms[rows][:, S], uvs[rows][:, S], sigma_px[rows][:, S]
        Xs = weighted_dlt(Msub.reshape(-1, k, 3, 4), usub.reshape(-1, k, 2), ssub.reshape(-1, k)).reshape(
            len(rows), len(S), 3)
        h = np.einsum("bskij,bsj->bski", Msub[..., :3], Xs) + Msub[..., 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            c2 = np.sum(np.sum((h[..., :2] / h[..., 2:3] - usub) ** 2, axis=3) / ssub**2, axis=2)
            passing = np.all(h[..., 2] > 0, axis=2) & (c2 <= limits[k])  # (rows, n_sub)
        mine = np.all(member[None] == used[rows][:, None], axis=2)  # the gate's subset
        refuse[rows] = ~np.any(passing & mine, axis=1) | (unique & (passing.sum(axis=1) > 1))
    return refuse


def nview_points(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray, gate_px: float = 3.0,
                 alpha: float = DEFAULT_ALPHA, robust_k: float = 4.5, gate: str = "chi2", fit: str = "dlt",
                 tail: float = DEFAULT_TAIL, clean_tail: float | None = DEFAULT_CLEAN_TAIL, unique: bool = True,
                 motion_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ms (B, V, 3, 4); uvs (B, V, 2) ideal pixels; sigma_px (B, V) each view's noise ->
    (X (B, 3) metres, cov (B, 3, 3) m^2, used (B, V) bool); NaN where no two views agree.
    gate "chi2" (stat_gate.py, at tail x sigma), a drop kept only where the views left pass
    the test at clean_tail x sigma and, with unique, no other subset of as many views does
    (refused_drops; clean_tail None: every drop kept); gate "threshold": every view
    within gate_px instead (the older rule). fit "dlt": plain DLT of the kept views, "huber":
    the older Huber fit of their pixel residuals (weights pooled over the kept views, at robust_k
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
        if clean_tail is not None:  # where the pixel gate decided (chi2_kept NaN) its drops stand
            refuse = np.isfinite(chi2_kept) & refused_drops(Ms, uvs, clean_tail * sigma_px, used, alpha, unique)
            used[refuse] = True
            X0[refuse] = dlt_points(Ms[refuse], uvs[refuse])
    X = np.full((B, 3), np.nan)
    cov = np.full((B, 3, 3), np.nan)
    ok = used.sum(axis=1) >= 2
    if ok.any():  # one scale for every view: the kept views' pooled, as fusion's (noise.pooled_scale)
        pooled = np.broadcast_to(pooled_scale(sigma_px[ok], used[ok])[:, None], sigma_px[ok].shape)
        if fit == "dlt":
            X = dlt_of_kept(Ms, uvs, used)
            _, cov[ok] = refine_points(Ms[ok], uvs[ok], X[ok], pooled, used[ok], robust_k, iterations=0)
        else:
            X[ok], cov[ok] = refine_points(Ms[ok], uvs[ok], X0[ok], pooled, used[ok], robust_k)
    return X, cov, used

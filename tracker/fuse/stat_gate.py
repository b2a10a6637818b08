"""The statistical view gate: which of a point's views agree, judged against each view's own
noise (tracker/fuse/noise.py) instead of one pixel threshold.

For a subset S of k views, the weighted DLT point X_S and its normalised residual sum
chi2_S = sum_v |r_v|^2 / sigma_v^2 follow a chi-square law with 2k - 3 degrees of freedom
when every view in S is good. The views kept are the largest subset whose chi2 passes the
test at the false-rejection rate alpha (the lowest chi2 among subsets of that size): all V
views whenever they pass, so a view is dropped only when the views agree significantly
worse with it than without it. Among the passing subsets of that size, a point given a
predicted position (the joint's track, tracker/fuse/track_prior.py; only with
fusion.track_tiebreak, off by default: see FusionSettings) takes the subset whose point is
nearest the prediction (Mahalanobis) instead: with three views and one tag off along an
epipolar line two pairs pass, and their chi2 cannot tell which is right. Where no subset of
two or more views passes (two views that disagree: nothing says which is wrong; or a noise
model far too optimistic), the fixed pixel gate of tracker/geometry/triangulation.py
decides, as before.

Shapes: B points, V views each, batched over all points and all subsets of one size.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np
from scipy.stats import chi2

from tracker.fuse.settings import DEFAULT_TAIL  # the chi2 test's tail: why 2, there
from tracker.geometry.triangulation import dehomogenise, dlt_homogeneous, select_views_batch

DEFAULT_ALPHA = 1e-3  # the stated false-rejection rate: one good point in a thousand loses a view


@lru_cache(maxsize=16)
def chi2_limits(alpha: float, max_views: int = 16) -> np.ndarray:
    """(max_views + 1,) the chi2 limit of a k-view subset (2k - 3 dof) at rate alpha; index k."""
    if not 0 < alpha < 1:
        raise ValueError(f"false_rejection_rate: expected a probability in (0, 1), got {alpha}")
    out = np.full(max_views + 1, np.inf)
    for k in range(2, max_views + 1):
        out[k] = chi2.isf(alpha, 2 * k - 3)
    out.setflags(write=False)
    return out


def weighted_dlt(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
    """N linear triangulations, each view's rows weighted by 1 / sigma.

    Ms: (N, V, 3, 4); uvs: (N, V, 2) ideal pixels; sigma_px: (N, V) -> (N, 3) metres (NaN at
    infinity). Rows are normalised first (as dlt_homogeneous), so that a row's residual is
    close to a pixel residual times one factor for all views."""
    return dehomogenise(dlt_homogeneous(Ms, uvs, sigma_px))


def prior_arrays(priors: list | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """priors: n entries, each (position (3,) m, covariance (3, 3) m^2) or None (or priors
    None) -> (positions (n, 3) m, NaN where none; information matrices (n, 3, 3) m^-2)."""
    pos, info = np.full((n, 3), np.nan), np.zeros((n, 3, 3))
    idx = [i for i, p in enumerate(priors or ()) if p is not None]
    if idx:
        try:
            info[idx] = np.linalg.inv(np.array([priors[i][1] for i in idx], dtype=np.float64))
            pos[idx] = np.array([priors[i][0] for i in idx], dtype=np.float64)
        except np.linalg.LinAlgError:  # a singular prediction: no tie-break for any of them
            info[idx] = 0.0
    return pos, info


def select_views_chi2(Ms: np.ndarray, uvs: np.ndarray, sigma_px: np.ndarray, fallback_gate_px: np.ndarray,
                      alpha: float = DEFAULT_ALPHA, min_views: int = 2, tail: float = DEFAULT_TAIL,
                      prior_pos: np.ndarray | None = None, prior_info: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ms: (B, V, 3, 4); uvs: (B, V, 2) ideal pixels; sigma_px: (B, V) each view's noise (px
    per axis); fallback_gate_px: (B, V) the fixed gate for points where no subset passes;
    tail: the test is on residuals / (tail x sigma) (see DEFAULT_TAIL); prior_pos (B, 3) m,
    NaN where none, and prior_info (B, 3, 3) m^-2: each point's predicted position and its
    inverse covariance (prior_arrays), the tie-break among passing subsets of one size.

    Returns (inliers (B, V) bool, X (B, 3) metres, chi2 (B,) of the kept subset, NaN where
    the fixed gate decided); no inliers and NaN where nothing passes either test."""
    B, V = uvs.shape[:2]
    if V > 16:
        raise ValueError(f"select_views_chi2: at most 16 views, got {V}")
    limits = chi2_limits(float(alpha))
    inliers = np.zeros((B, V), dtype=bool)
    X = np.full((B, 3), np.nan)
    stat = np.full(B, np.nan)
    todo = np.ones(B, dtype=bool)
    for k in range(V, min_views - 1, -1):
        rows = np.flatnonzero(todo)  # only the points still undecided: most pass with all views
        S = np.array(list(combinations(range(V), k)))  # (n_sub, k)
        Msub, usub, ssub = Ms[rows][:, S], uvs[rows][:, S], tail * sigma_px[rows][:, S]
        n = len(rows)
        Xs = weighted_dlt(Msub.reshape(-1, k, 3, 4), usub.reshape(-1, k, 2), ssub.reshape(-1, k)).reshape(n, len(S), 3)
        h = np.einsum("bskij,bsj->bski", Msub[..., :3], Xs) + Msub[..., 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            r2 = np.sum((h[..., :2] / h[..., 2:3] - usub) ** 2, axis=3)  # (n, n_sub, k)
            c2 = np.sum(r2 / ssub**2, axis=2)
            ok = np.all(h[..., 2] > 0, axis=2) & (c2 <= limits[k])
        c2 = np.where(ok, c2, np.inf)
        best = np.argmin(c2, axis=1)
        if prior_pos is not None:
            has = np.isfinite(prior_pos[rows, 0])
            if has.any():
                d = np.where(ok[..., None], Xs - np.nan_to_num(prior_pos[rows])[:, None], 0.0)  # (n, n_sub, 3)
                m2 = np.where(ok, np.einsum("bsi,bij,bsj->bs", d, prior_info[rows], d), np.inf)
                best = np.where(has, np.argmin(m2, axis=1), best)
        t = np.flatnonzero(ok.any(axis=1))  # positions in rows
        b = rows[t]
        inliers[b[:, None], S[best[t]]] = True
        X[b] = Xs[t, best[t]]
        stat[b] = c2[t, best[t]]
        todo[b] = False
        if not todo.any():
            break
    if todo.any():
        b = np.flatnonzero(todo)
        inl, Xf = select_views_batch(Ms[b], uvs[b], fallback_gate_px[b], min_views)
        inliers[b], X[b] = inl, Xf
    return inliers, X, stat

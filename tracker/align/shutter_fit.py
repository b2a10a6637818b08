"""Clock offsets and rolling-shutter line delays from the moving joint tags' own shape.

The centres' epipolar regression (offsets.py) sees how the cameras' timing errors differ,
but hardly a line delay common to all cameras: when every camera sees a tag at similar rows,
all views are late by about the same and agree with one another on where the tag was,
only at the wrong instant. What does show it is the tag itself: its top corners and bottom
corners were captured at different instants, so the corners brought to one instant with a
wrong line delay are not a square of the tag's size any more, in every camera alike. This
fit takes every camera's corners of every joint tag, brought to the reference camera's
frame instants with the current clocks (timeline.py, rolling.py), fits the known square to
all views at once (the multi-view square fit of fusion, tracker/geometry/square_fit.py)
and adjusts the clocks (offsets of the non-reference cameras, line delays of all) to
minimise the fits' pixel residuals: Gauss-Newton with a finite-difference Jacobian, since
the residuals go through the interpolation, Huber-weighted per square; standard errors
robust to the correlation of neighbouring instants (a sandwich over blocks of instants).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tracker.align.timeline import CameraTimeline, align_frame_set
from tracker.geometry.camera import Camera
from tracker.geometry.square_fit import fit_tag_squares
from tracker.geometry.transforms import tag_corners_local
from tracker.geometry.triangulation import project_points_views

STEP_OFFSET_S = 0.5e-3  # finite-difference steps
STEP_LINE_DELAY_S = 1e-6
HUBER_MEDIANS = 2.0  # squares whose RMS residual is beyond this many times the median weigh less
CLUSTER_INSTANTS = 10  # blocks of instants taken as independent for the standard errors


@dataclass(frozen=True)
class ShutterFit:
    time_offsets_s: dict[str, float]  # added lateness of each non-reference camera (s)
    line_delays_s: dict[str, float]  # each fitted camera's line delay (s per row)
    sigmas: dict[tuple[str, str], float]  # ("off" | "ld", camera) -> standard error
    rms_px: float  # the square fits' RMS residual at the estimate
    rms_start_px: float  # ... with the clocks as they were
    squares: int  # tag squares (instants x tags seen by every camera) fitted


def _residuals(timelines: dict[str, CameraTimeline], cameras: dict[str, Camera], sizes: dict[int, float],
               instants: np.ndarray, keys: list[tuple[int, int]] | None
               ) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    """The square fits' residuals (K, V, 4, 2) px, for keys (instant index, tag id) seen by
    every camera (keys None: all such, found here), NaN where a key is not seen now; and
    the tags' centres (K, V, 2) ideal px."""
    names = list(timelines)
    tag_ids = sorted(sizes)
    per: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    wanted = None if keys is None else set(keys)
    for i, t in enumerate(instants):
        if wanted is not None and not any((i, tid) in wanted for tid in tag_ids):
            continue
        fs = align_frame_set(timelines, tag_ids, i, float(t))
        for cam, dets in fs.detections.items():
            for d in dets:
                per.setdefault((i, d.tag_id), {})[cam] = d.corners_px
    if keys is None:
        keys = sorted(k for k, v in per.items() if len(v) == len(names))
    K, V = len(keys), len(names)
    corners = np.full((K, V, 4, 2), np.nan)
    for k, key in enumerate(keys):
        for v, cam in enumerate(names):
            c = per.get(key, {}).get(cam)
            if c is not None:
                corners[k, v] = c
    for v, cam in enumerate(names):  # undistorted in one call per camera
        flat = corners[:, v].reshape(-1, 2)
        ok = np.isfinite(flat[:, 0])
        if ok.any():
            flat[ok] = cameras[cam].undistort_pixels(flat[ok])
        corners[:, v] = flat.reshape(K, 4, 2)
    good = np.all(np.isfinite(corners), axis=(1, 2, 3))
    res = np.full((K, V, 4, 2), np.nan)
    if good.any():
        Ms = np.broadcast_to(np.array([cameras[c].projection_matrix for c in names]), (int(good.sum()), V, 3, 4))
        local = np.array([tag_corners_local(sizes[tid]) for _, tid in np.array(keys)[good]])
        R, t, _, _, ok = fit_tag_squares(np.ascontiguousarray(Ms), corners[good], local, loss="linear")
        Xw = np.einsum("bij,bkj->bki", R, local) + t[:, None, :]
        proj = np.stack([project_points_views(Ms[b], Xw[b]) for b in range(len(Xw))])  # (G, V, 4, 2)
        r = proj - corners[good]
        r[~ok] = np.nan
        res[good] = r
    return keys, res, corners.mean(axis=2)


def _apply(timelines: dict[str, CameraTimeline], offsets: dict[str, float], delays: dict[str, float]
           ) -> dict[str, CameraTimeline]:
    out = {}
    for n, tl in timelines.items():
        out[n] = replace(tl, times_s=tl.times_s - offsets.get(n, 0.0), line_delay_s=delays.get(n, tl.line_delay_s))
    return out


def fit_shutters(timelines: dict[str, CameraTimeline], cameras: dict[str, Camera], sizes: dict[int, float],
                 reference: str, fit_delays: list[str], iterations: int = 4, max_instants: int = 300) -> ShutterFit:
    """Offsets (every camera but the reference) and line delays (fit_delays, from the
    timelines' own) that make the joint tags' corners, brought to the reference camera's
    frame instants, most nearly squares of their sizes in all views at once."""
    ref = timelines[reference]
    lo = max(tl.times_s[0] for tl in timelines.values())
    hi = min(tl.times_s[-1] for tl in timelines.values())
    instants = ref.times_s[(ref.times_s > lo + 0.1) & (ref.times_s < hi - 0.1)][:max_instants]
    offs = [n for n in timelines if n != reference]
    params = [("off", n) for n in offs] + [("ld", n) for n in fit_delays]
    steps = np.array([STEP_OFFSET_S if k == "off" else STEP_LINE_DELAY_S for k, _ in params])
    x = np.zeros(len(params))  # offsets' lateness added (s), line delays (s/row)
    x[len(offs):] = [timelines[n].line_delay_s for n in fit_delays]

    def evaluate(xv: np.ndarray, keys):
        o = {n: xv[i] for i, (k, n) in enumerate(params) if k == "off"}
        d = {n: xv[i] for i, (k, n) in enumerate(params) if k == "ld"}
        return _residuals(_apply(timelines, o, d), cameras, sizes, instants, keys)

    keys, r0, _ = evaluate(x, None)
    rms_start = float(np.sqrt(np.nanmean(np.sum(r0**2, axis=-1))))
    cov = np.full((len(params), len(params)), np.inf)
    for _ in range(iterations):
        keys, r, _ = evaluate(x, keys)
        cols = []
        for i in range(len(params)):
            xp = x.copy()
            xp[i] += steps[i]
            cols.append(((evaluate(xp, keys)[1] - r) / steps[i]).reshape(-1))
        J = np.column_stack(cols)
        # Huber weights per square: a few fast instants whose interpolation is off (or a
        # detection outlier) must not pull the clocks
        rms_k = np.sqrt(np.nanmean(np.sum(r**2, axis=-1), axis=(1, 2)))
        c = HUBER_MEDIANS * float(np.nanmedian(rms_k))
        w = np.sqrt(np.where(rms_k > c, c / np.maximum(rms_k, 1e-12), 1.0))
        per_square = r[0].size
        wv = np.repeat(w, per_square)
        cluster = np.repeat(np.array([i for i, _ in keys]) // CLUSTER_INSTANTS, per_square)
        rv = r.reshape(-1) * wv
        J = J * wv[:, None]
        ok = np.isfinite(rv) & np.all(np.isfinite(J), axis=1)
        J, rv, cluster = J[ok], rv[ok], cluster[ok]
        scale = np.sqrt((J**2).sum(axis=0)) + 1e-30
        Jn = J / scale
        A = Jn.T @ Jn
        dx = -np.linalg.solve(A, Jn.T @ rv) / scale
        x = x + dx
        # standard errors robust to the residuals' correlation: each detection enters up to
        # four instants' interpolation, so neighbouring instants are not independent; the
        # scores are summed over blocks of CLUSTER_INSTANTS consecutive instants (a sandwich)
        g = Jn * rv[:, None]
        blocks = np.array([g[cluster == b].sum(axis=0) for b in np.unique(cluster)])
        Ainv = np.linalg.inv(A)
        n_b = len(blocks)
        cov = Ainv @ (blocks.T @ blocks) @ Ainv * (n_b / max(n_b - len(params), 1)) / np.outer(scale, scale)
        if np.all(np.abs(dx) < 0.02 * steps):
            break
    keys, r, _ = evaluate(x, keys)
    rms = float(np.sqrt(np.nanmean(np.sum(r**2, axis=-1))))
    return ShutterFit({n: float(x[i]) for i, (k, n) in enumerate(params) if k == "off"},
                      {n: float(x[i]) for i, (k, n) in enumerate(params) if k == "ld"},
                      {p: float(np.sqrt(cov[i, i])) for i, p in enumerate(params)}, rms, rms_start, len(keys))

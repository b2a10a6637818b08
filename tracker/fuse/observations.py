"""Points seen by several cameras, in distorted pixels, -> world points: the nview single-point
rule (points.py) or plain DLT over every view, with each camera's noise learnt from the points
themselves. Pure functions; the cameras are any name -> Camera mapping (a rig's `cameras`).

Observations: key -> {camera name: (2,) distorted pixels}. Keys are the caller's (caliscope's
(sync_index, keypoint_id), or a point's index): the points are grouped by their view count.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping

import numpy as np

from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.points import dlt_points, nview_points
from tracker.geometry.camera import Camera

METHODS = ("dlt", "nview")


def triangulate_observations(cameras: Mapping[str, Camera], obs: Mapping[Hashable, Mapping[str, np.ndarray]],
                             method: str, noise: NoiseModel | None = None, learn: bool = True, gate: str = "chi2",
                             fuse: Callable = nview_points, **options
                             ) -> tuple[dict, dict, dict[str, float]]:
    """Every point seen by two or more of the cameras: method "dlt" (all views) or "nview"
    (options: points.py nview_points' fit, tail, clean_tail, motion_m, robust_k); fuse: nview's
    point function, nview_points' signature (benchmarks/real_fusion.py measures others).

    nview's noise is the cameras' (calibration RMS / sqrt 2 each) unless given; with learn, a
    first pass learns each camera's residual scale from its views (RunningNoise, as while
    measuring; 20 views of a camera at least) and a second pass uses it. Returns (points: key ->
    (3,) metres, covariances: key -> (3, 3) m^2 (nview only), the scales used: camera -> px)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    names_all = list(cameras)
    groups: dict[int, list] = {}
    for key, o in obs.items():
        n = len([c for c in o if c in cameras])
        if n >= 2:
            groups.setdefault(n, []).append(key)
    ideal = {key: {c: cameras[c].undistort_pixels(np.asarray(p, float)[None])[0] for c, p in o.items() if c in cameras}
             for key, o in obs.items()}
    noise = noise or NoiseModel.from_cameras(cameras)

    def run(model: NoiseModel, learner: RunningNoise | None):
        pts, covs = {}, {}
        for V, keys in groups.items():
            names = [sorted(ideal[k]) for k in keys]
            Ms = np.array([[cameras[c].projection_matrix for c in ns] for ns in names])
            uvs = np.array([[ideal[k][c] for c in ns] for k, ns in zip(keys, names)])
            if method == "dlt":
                X, C = dlt_points(Ms, uvs), None
            else:
                sig = np.array([model.camera_scales(ns) for ns in names])
                X, C, used = fuse(Ms, uvs, sig, gate=gate, **options)
                if learner is not None:
                    h = np.einsum("bvij,bj->bvi", Ms[..., :3], np.nan_to_num(X)) + Ms[..., 3]
                    r = np.linalg.norm(h[..., :2] / h[..., 2:3] - uvs, axis=2)
                    for b, ns in enumerate(names):  # every view, used or not: the median is robust
                        for v, c in enumerate(ns):
                            if np.isfinite(r[b, v]):
                                learner.add(c, float(r[b, v]), V, 0.0)
            for b, k in enumerate(keys):
                if np.all(np.isfinite(X[b])):
                    pts[k] = X[b]
                    if C is not None:
                        covs[k] = C[b]
        return pts, covs

    if method == "nview" and learn:
        learner = RunningNoise(noise, window=100000, min_views=20)
        run(noise, learner)
        learner._refresh()
        noise = learner.model()
    pts, covs = run(noise, None)
    return pts, covs, {c: float(s) for c, s in zip(names_all, noise.camera_scales(names_all))}


def triangulate_pixels(cameras: Mapping[str, Camera], points_by_camera: Mapping[str, np.ndarray],
                       method: str = "nview", **options) -> tuple[np.ndarray, np.ndarray]:
    """points_by_camera: camera name -> (N, 2) distorted pixels, NaN where that camera did not
    see the point (aniposelib's layout, by name) -> (points_w (N, 3) metres, covariance
    (N, 3, 3) m^2), NaN where fewer than two views agree (covariance NaN too for "dlt").
    options: triangulate_observations' (noise, learn, gate, nview_points' options)."""
    arrays = {}
    for cam, p in points_by_camera.items():
        if cam not in cameras:
            raise KeyError(f"points_by_camera: no camera {cam!r} in the rig; it has {sorted(cameras)}")
        a = np.asarray(p, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"points_by_camera[{cam!r}]: expected (N, 2) pixels, got shape {a.shape}")
        arrays[cam] = a
    counts = {a.shape[0] for a in arrays.values()}
    if len(counts) > 1:
        raise ValueError(f"points_by_camera: every camera needs the same N points, got {sorted(counts)}")
    n = counts.pop() if counts else 0
    obs = {i: {c: a[i] for c, a in arrays.items() if np.all(np.isfinite(a[i]))} for i in range(n)}
    pts, covs, _ = triangulate_observations(cameras, obs, method, **options)
    points_w = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    for i, x in pts.items():
        points_w[i] = x
        if i in covs:
            cov[i] = covs[i]
    return points_w, cov

"""Real multi-camera point data against a known board: caliscope's recordings (camera
array TOML + per-camera 2-D board corners, xy.csv), triangulated by plain DLT or nview
(tracker/fuse/points.py) through ArmTrack's camera model, and scored by the board's
geometry (the distance between two corners seen at one instant is known).

Point observations: key -> {camera name: (2,) distorted pixels}; board: key -> (2,) or
(3,) metres on the board; keys group by their first element (one instant).
"""

from __future__ import annotations

import csv
import tomllib
from collections.abc import Callable, Mapping
from itertools import combinations
from pathlib import Path

import numpy as np

from tracker.errors import DataError
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.points import dlt_points, nview_points
from tracker.geometry.camera import Camera, Intrinsics
from tracker.io.rig import CameraRig

Key = tuple[int, int]


def read_caliscope(folder: str | Path) -> tuple[CameraRig, dict[Key, dict[str, np.ndarray]], dict[Key, np.ndarray]]:
    """caliscope's camera_array.toml and xy.csv -> (rig, observations, board points).
    Keys are (sync_index, keypoint_id); cameras are named cam<cam_id>."""
    folder = Path(folder)
    try:
        arr = tomllib.loads((folder / "camera_array.toml").read_text())["cameras"]
        cams = [Camera(f"cam{k}", Intrinsics(np.array(c["matrix"], float), np.array(c["distortions"], float),
                                             (int(c["size"][0]), int(c["size"][1]))),
                       np.array(c["rotation"], float), np.array(c["translation"], float), float(c["error"]))
                for k, c in arr.items()]
    except (OSError, KeyError, ValueError, tomllib.TOMLDecodeError) as exc:
        raise DataError(f"{folder / 'camera_array.toml'}: not a caliscope camera array ({exc})") from None
    obs: dict[Key, dict[str, np.ndarray]] = {}
    board: dict[Key, np.ndarray] = {}
    path = folder / "xy.csv"
    try:
        with open(path, newline="") as fh:
            for line, row in enumerate(csv.DictReader(fh), start=2):
                key = (int(row["sync_index"]), int(row["keypoint_id"]))
                obs.setdefault(key, {})[f"cam{row['cam_id']}"] = np.array([float(row["img_loc_x"]), float(row["img_loc_y"])])
                board[key] = np.array([float(row["obj_loc_x"]), float(row["obj_loc_y"])])
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(f"{path}: line {locals().get('line', '?')}: expected caliscope's xy.csv columns ({exc})") from None
    return CameraRig.from_cameras(cams), obs, board


def triangulate_observations(rig: CameraRig, obs: Mapping[Key, Mapping[str, np.ndarray]], method: str,
                             noise: NoiseModel | None = None, learn: bool = True, gate: str = "chi2",
                             fuse: Callable = nview_points, **options
                             ) -> tuple[dict[Key, np.ndarray], dict[Key, np.ndarray], dict[str, float]]:
    """Every point seen by two or more cameras: method "dlt" (all views) or "nview" (options:
    tracker/fuse/points.py nview_points' fit, tail, clean_tail, motion_m, robust_k); fuse: nview's point
    function, nview_points' signature (benchmarks/real_fusion.py measures others).

    nview's noise is the rig's (calibration RMS / sqrt 2 per camera) unless given; with
    learn, a first pass learns each camera's residual scale from its accepted views
    (RunningNoise, as while measuring) and a second pass uses it. Returns (points key ->
    (3,) m, covariances key -> (3, 3) m^2 (nview only), the scales used, px)."""
    if method not in ("dlt", "nview"):
        raise ValueError(f"method: expected 'dlt' or 'nview', got {method!r}")
    groups: dict[int, list[Key]] = {}
    for key, o in obs.items():
        if len([c for c in o if c in rig.cameras]) >= 2:
            groups.setdefault(len([c for c in o if c in rig.cameras]), []).append(key)
    ideal = {key: {c: rig[c].undistort_pixels(p[None])[0] for c, p in o.items() if c in rig.cameras}
             for key, o in obs.items()}
    noise = noise or NoiseModel.from_cameras(rig.cameras)

    def run(model: NoiseModel, learner: RunningNoise | None):
        pts, covs = {}, {}
        for V, keys in groups.items():
            names = [sorted(ideal[k]) for k in keys]
            Ms = np.array([[rig[c].projection_matrix for c in ns] for ns in names])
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
    return pts, covs, {c: float(s) for c, s in zip(rig.names, noise.camera_scales(rig.names))}


def board_distance_errors(points: Mapping[Key, np.ndarray], board: Mapping[Key, np.ndarray],
                          covs: Mapping[Key, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """For every pair of points of one instant: triangulated distance minus the board's (m),
    and, given covariances, each error divided by its predicted standard deviation."""
    by: dict[int, list[Key]] = {}
    for k in points:
        by.setdefault(k[0], []).append(k)
    errs, z = [], []
    for keys in by.values():
        for a, b in combinations(sorted(keys), 2):
            d = points[a] - points[b]
            L = float(np.linalg.norm(d))
            ba, bb = np.asarray(board[a], float), np.asarray(board[b], float)
            e = L - float(np.linalg.norm(ba - bb))
            errs.append(e)
            if covs is not None:
                u = d / max(L, 1e-12)
                z.append(e / np.sqrt(max(float(u @ (covs[a] + covs[b]) @ u), 1e-30)))
    return np.array(errs), (np.array(z) if covs is not None else None)

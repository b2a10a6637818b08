"""Real multi-camera point data against a known board: caliscope's recordings (camera
array TOML + per-camera 2-D board corners, xy.csv), to be triangulated by plain DLT or nview
(tracker/fuse/observations.py) through ArmTrack's camera model, and scored by the board's
geometry (the distance between two corners seen at one instant is known).

Point observations: key -> {camera name: (2,) distorted pixels}; board: key -> (2,) or
(3,) metres on the board; keys group by their first element (one instant).
"""

from __future__ import annotations

import csv
import tomllib
from collections.abc import Mapping
from itertools import combinations
from pathlib import Path

import numpy as np

from tracker.errors import DataError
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

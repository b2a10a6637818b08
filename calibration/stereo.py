"""Relative pose of two cameras from synchronised board views, intrinsics fixed
(cv2.stereoCalibrate: the well-kept solver for exactly this)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import Board, BoardView
from calibration.dataset import intrinsics_from_folder
from tracker.errors import DataError
from tracker.geometry.camera import Camera, Intrinsics
from tracker.io.rig import CameraRig


@dataclass(frozen=True)
class StereoResult:
    R: np.ndarray  # (3, 3) left camera -> right camera
    t: np.ndarray  # (3,) board units (metres if the square size was)
    rms_px: float
    pairs: int

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.t))

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(cv2.Rodrigues(self.R)[0])))


def calibrate_stereo(left: list[BoardView], right: list[BoardView], intr_l: Intrinsics, intr_r: Intrinsics) -> StereoResult:
    """left/right: views with the same names (the same instant) -> right <- left pose."""
    by_r = {v.name: v for v in right}
    pairs = [(v, by_r[v.name]) for v in left if v.name in by_r and len(v.object_m) == len(by_r[v.name].object_m)]
    if len(pairs) < 3:
        raise DataError(f"stereo: the board was found in both cameras in only {len(pairs)} pairs (need 3)")
    obj = [a.object_m.astype(np.float32).reshape(-1, 1, 3) for a, _ in pairs]
    il = [a.image_px.astype(np.float32).reshape(-1, 1, 2) for a, _ in pairs]
    ir = [b.image_px.astype(np.float32).reshape(-1, 1, 2) for _, b in pairs]
    rms, *_, R, T, _, _ = cv2.stereoCalibrate(obj, il, ir, intr_l.K.copy(), intr_l.dist.copy(), intr_r.K.copy(), intr_r.dist.copy(),
                                              intr_l.image_size, flags=cv2.CALIB_FIX_INTRINSIC)
    return StereoResult(R, T.reshape(3), float(rms), len(pairs))


@dataclass(frozen=True)
class StereoPhotos:
    """A stereo pair calibrated from its own photos, and every board corner both cameras saw."""

    rig: CameraRig  # "left" at the origin, "right" at the stereo pose
    stereo: StereoResult
    observations: dict[tuple[int, int], dict[str, np.ndarray]]  # (view, corner) -> camera -> (2,) pixel
    board_points: dict[tuple[int, int], np.ndarray]  # (view, corner) -> (3,) board frame, board units


def stereo_from_photos(folder: Path, board: Board, workdir: Path) -> StereoPhotos:
    """Photos named left*.jpg and right*.jpg in folder (one pair per suffix, as OpenCV's stereo
    samples): each camera's intrinsics from its own photos, then the pair's relative pose.
    workdir: an empty folder for the two cameras' copies."""
    res = {}
    for side in ("left", "right"):
        d = Path(workdir) / side
        d.mkdir(parents=True)
        for p in sorted(Path(folder).glob(f"{side}*.jpg")):
            shutil.copy(p, d / p.name.replace(side, ""))
        res[side] = intrinsics_from_folder(d, board)
    st = calibrate_stereo(res["left"].views, res["right"].views, res["left"].intrinsics, res["right"].intrinsics)
    rig = CameraRig.from_cameras([Camera("left", res["left"].intrinsics, np.eye(3), np.zeros(3), res["left"].rms_px),
                                  Camera("right", res["right"].intrinsics, st.R, st.t, res["right"].rms_px)])
    right = {v.name: v for v in res["right"].views}
    obs, pts = {}, {}
    for k, v in enumerate(res["left"].views):
        if v.name not in right:
            continue
        for i, (pl, pr, ob) in enumerate(zip(v.image_px, right[v.name].image_px, v.object_m)):
            obs[(k, i)] = {"left": pl, "right": pr}
            pts[(k, i)] = ob
    return StereoPhotos(rig, st, obs, pts)

"""Relative pose of two cameras from synchronised board views, intrinsics fixed
(cv2.stereoCalibrate: the well-kept solver for exactly this)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import BoardView
from tracker.errors import DataError
from tracker.geometry.camera import Intrinsics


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

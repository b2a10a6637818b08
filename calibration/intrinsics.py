"""Intrinsics by Zhang's method (OpenCV), with per-view errors, outlier views dropped and
recalibrated, rejected images with a reason each, and a coverage check."""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.boards import Board, BoardView
from tracker.errors import DataError
from tracker.geometry.camera import Intrinsics

log = logging.getLogger("armtrack.calibration")

MIN_VIEWS = 3
RECOMMENDED_VIEWS = 20  # the paper's number


@dataclass
class IntrinsicsResult:
    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: dict[str, float]
    used: list[str]
    rejected: dict[str, str]  # image name -> reason
    dropped_outliers: dict[str, str]
    coverage: np.ndarray  # (rows, cols) count of board corners per image cell
    std_fx_px: float
    std_fy_px: float
    std_cx_px: float
    std_cy_px: float
    warnings: list[str] = field(default_factory=list)
    views: list[BoardView] = field(default_factory=list)

    def report_lines(self) -> list[str]:
        i = self.intrinsics
        K = i.K
        out = [
            f"image size: {i.image_size[0]} x {i.image_size[1]} px; lens model: {i.model}",
            f"views used: {len(self.used)}; RMS reprojection error: {self.rms_px:.3f} px",
            f"fx = {K[0, 0]:.2f} +/- {self.std_fx_px:.2f} px, fy = {K[1, 1]:.2f} +/- {self.std_fy_px:.2f} px",
            f"cx = {K[0, 2]:.2f} +/- {self.std_cx_px:.2f} px, cy = {K[1, 2]:.2f} +/- {self.std_cy_px:.2f} px",
            "distortion: " + ", ".join(f"{v:.5f}" for v in i.dist),
            "per-view RMS (px): " + ", ".join(f"{k} {v:.3f}" for k, v in self.per_view_rms_px.items()),
        ]
        for k, v in self.rejected.items():
            out.append(f"rejected {k}: {v}")
        for k, v in self.dropped_outliers.items():
            out.append(f"dropped outlier view {k}: {v}")
        out.append("coverage (board corners per image cell):")
        out += ["  " + " ".join(f"{int(c):4d}" for c in row) for row in self.coverage]
        out += [f"WARNING: {w}" for w in self.warnings]
        return out


def blur_score(gray: np.ndarray) -> float:
    """Variance of the Laplacian: low for blurred images."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def find_board_views(images: Iterable[tuple[str, np.ndarray | None]], board: Board, subpix_win: int = 11,
                     min_blur_score: float = 5.0) -> tuple[list[BoardView], dict[str, str], tuple[int, int] | None]:
    """Detect the board in each image. Returns (views, rejected {name: reason}, image size)."""
    views, rejected = [], {}
    size = None
    for name, img in images:
        if img is None:
            rejected[name] = "unreadable image"
            continue
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif (gray.shape[1], gray.shape[0]) != size:
            rejected[name] = f"image is {gray.shape[1]}x{gray.shape[0]} px, the others {size[0]}x{size[1]} px"
            continue
        v = board.detect(gray, name, subpix_win)
        if v is not None and len(views) < 3:
            larger = board.larger_pattern(gray)
            if larger is not None:
                sq = board.spec
                raise DataError(
                    f"{name}: the board has {larger[0]} x {larger[1]} inner corners ({larger[0] + 1} x {larger[1] + 1} "
                    f"squares as printed), more than the {board.pattern[0]} x {board.pattern[1]} of the given "
                    f"{sq.squares_x} x {sq.squares_y} squares: a wrong board size gives a wrong calibration")
        if v is None:
            score = blur_score(gray)
            if score < min_blur_score:
                rejected[name] = f"blurred (Laplacian variance {score:.1f} < {min_blur_score}) and no board found"
            else:
                rejected[name] = f"no {board.describe()} found"
            continue
        views.append(v)
    return views, rejected, size


def coverage_grid(views: list[BoardView], image_size: tuple[int, int], cols: int = 4, rows: int = 3) -> np.ndarray:
    w, h = image_size
    grid = np.zeros((rows, cols), int)
    for v in views:
        c = np.clip((v.image_px[:, 0] / w * cols).astype(int), 0, cols - 1)
        r = np.clip((v.image_px[:, 1] / h * rows).astype(int), 0, rows - 1)
        np.add.at(grid, (r, c), 1)
    return grid


def _calibrate(views: list[BoardView], image_size, model: str, flags: int):
    obj = [v.object_m.reshape(-1, 1, 3).astype(np.float32) for v in views]
    img = [v.image_px.reshape(-1, 1, 2).astype(np.float32) for v in views]
    if model == "fisheye":
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        fflags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            [o.reshape(1, -1, 3).astype(np.float64) for o in obj], [i.reshape(1, -1, 2).astype(np.float64) for i in img],
            image_size, None, None, flags=fflags, criteria=crit)
        std = np.full(4, np.nan)
        errs = []
        for o, i, r, t in zip(obj, img, rvecs, tvecs):
            p, _ = cv2.fisheye.projectPoints(o.reshape(-1, 1, 3).astype(np.float64), r, t, K, D)
            errs.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, axis=1)))))
        return rms, K, D.reshape(-1), np.array(errs), std
    rms, K, D, rvecs, tvecs, std_int, _, per_view = cv2.calibrateCameraExtended(obj, img, image_size, None, None, flags=flags)
    return rms, K, D.reshape(-1), per_view.reshape(-1), std_int.reshape(-1)[:4]


def calibrate_intrinsics(
    images: Iterable[tuple[str, np.ndarray | None]],
    board: Board,
    model: str = "pinhole",
    n_coeffs: int = 5,
    subpix_win: int = 11,
    outlier_factor: float = 3.0,
    outlier_min_px: float = 1.5,
) -> IntrinsicsResult:
    """Calibrate one camera from board images (see calibrate_views)."""
    views, rejected, size = find_board_views(images, board, subpix_win)
    if size is None:
        raise DataError("no readable images to calibrate from")
    return calibrate_views(views, size, board, rejected, model, n_coeffs, outlier_factor, outlier_min_px)


def calibrate_views(
    views: list[BoardView],
    size: tuple[int, int],
    board: Board,
    rejected: dict[str, str] | None = None,
    model: str = "pinhole",
    n_coeffs: int = 5,
    outlier_factor: float = 3.0,
    outlier_min_px: float = 1.5,
) -> IntrinsicsResult:
    """Zhang's method on detected board views.

    A view whose RMS exceeds both outlier_factor x the median view RMS and outlier_min_px is
    dropped, and the camera recalibrated without it (once). The absolute floor keeps
    ordinary views of a real board (OpenCV's own samples reach 1.2 px) in the solution.
    """
    rejected = dict(rejected or {})
    if len(views) < MIN_VIEWS:
        reasons = "; ".join(f"{k}: {v}" for k, v in list(rejected.items())[:5])
        raise DataError(f"the board ({board.describe()}) was found in {len(views)} image(s), at least {MIN_VIEWS} "
                        f"are needed. Check the board size (squares as printed) and the images. {reasons}")
    flags = cv2.CALIB_RATIONAL_MODEL if n_coeffs == 8 else 0
    rms, K, D, per_view, std = _calibrate(views, size, model, flags)
    dropped = {}
    med = float(np.median(per_view))
    bad = [i for i, e in enumerate(per_view) if e > outlier_factor * med and e > outlier_min_px]
    if bad and len(views) - len(bad) >= MIN_VIEWS:
        for i in bad:
            dropped[views[i].name] = f"RMS {per_view[i]:.2f} px > {outlier_factor:g} x median {med:.2f} px"
        views = [v for i, v in enumerate(views) if i not in bad]
        rms, K, D, per_view, std = _calibrate(views, size, model, flags)
    intr = Intrinsics(K, D, size, model, float(rms))
    result = IntrinsicsResult(
        intrinsics=intr, rms_px=float(rms),
        per_view_rms_px={v.name: float(e) for v, e in zip(views, per_view)},
        used=[v.name for v in views], rejected=rejected, dropped_outliers=dropped,
        coverage=coverage_grid(views, size),
        std_fx_px=float(std[0]), std_fy_px=float(std[1]), std_cx_px=float(std[2]), std_cy_px=float(std[3]),
        views=views,
    )
    if len(views) < RECOMMENDED_VIEWS:
        result.warnings.append(f"only {len(views)} usable views; {RECOMMENDED_VIEWS} or more are recommended")
    empty = int((result.coverage == 0).sum())
    if empty:
        result.warnings.append(f"{empty} of {result.coverage.size} image cells have no board corners: "
                               "move the board into every part of the image, corners included")
    return result

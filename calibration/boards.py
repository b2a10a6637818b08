"""Calibration boards: the paper's chessboard and OpenCV's ChArUco board.

Boards are described as printed (conventions.md): squares_x x squares_y squares, so a
chessboard has (squares_x - 1) x (squares_y - 1) inner corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracker.errors import ConfigError
from tracker.io.scene import BoardSpec


@dataclass(frozen=True)
class BoardView:
    """Board corners found in one image: image_px (N, 2) OpenCV pixels of the image as
    given, object_m (N, 3) metres in the board's frame, corner_ids (N,) the corners' indices
    on the board (the same physical corner has the same id in every camera). mirrored: the
    board was found only in the horizontally flipped image (a mirrored video), and image_px
    were mapped back to the image as given."""

    name: str
    image_px: np.ndarray
    object_m: np.ndarray
    corner_ids: np.ndarray | None = None
    mirrored: bool = False


class Board:
    def __init__(self, spec: BoardSpec):
        self.spec = spec
        if spec.type == "chessboard":
            self.pattern = (spec.squares_x - 1, spec.squares_y - 1)  # inner corners
            gx, gy = np.meshgrid(np.arange(self.pattern[0]), np.arange(self.pattern[1]))
            self.object_m = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) * spec.square_m
            self._charuco = None
        else:
            name = spec.dictionary or "DICT_5X5_100"
            if not hasattr(cv2.aruco, name):
                raise ConfigError(f"board.dictionary: unknown aruco dictionary {name!r} (e.g. DICT_5X5_100)")
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
            marker = spec.marker_m or spec.square_m * 0.75
            self._charuco = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_m, marker, d)
            self._charuco_detector = cv2.aruco.CharucoDetector(self._charuco)
            self.object_m = np.asarray(self._charuco.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
            self.pattern = (spec.squares_x - 1, spec.squares_y - 1)

    @property
    def n_corners(self) -> int:
        return self.pattern[0] * self.pattern[1]

    def describe(self) -> str:
        s = self.spec
        return (f"{s.type} of {s.squares_x} x {s.squares_y} squares ({self.pattern[0]} x {self.pattern[1]} inner "
                f"corners), square {s.square_m * 1000:.1f} mm")

    def detect(self, gray: np.ndarray, name: str = "", subpix_win: int = 11, mirrored: bool = False) -> BoardView | None:
        """Find the board's corners (sub-pixel). None when the board is not (fully) found.

        A board printed inverted (spec.inverted: white on black) is looked for in the inverted
        image. mirrored: when the board is not found, look in the horizontally flipped image
        too (a mirrored video: its markers read only flipped) and map the corners back,
        u = width - 1 - u'."""
        if self.spec.inverted:
            gray = 255 - gray
        view = self._detect(gray, name, subpix_win)
        if view is not None or not mirrored:
            return view
        flipped = self._detect(np.ascontiguousarray(gray[:, ::-1]), name, subpix_win)
        if flipped is None:
            return None
        px = flipped.image_px.copy()
        px[:, 0] = gray.shape[1] - 1 - px[:, 0]
        return BoardView(name, px, flipped.object_m, flipped.corner_ids, mirrored=True)

    def _detect(self, gray: np.ndarray, name: str, subpix_win: int) -> BoardView | None:
        if self._charuco is None:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            found, corners = cv2.findChessboardCorners(gray, self.pattern, flags=flags)
            if not found:
                return None
            # the search window must stay inside one square: at most ~40% of the square's size
            c = corners.reshape(self.pattern[1], self.pattern[0], 2)
            spacing = float(np.median(np.linalg.norm(np.diff(c, axis=1), axis=2)))
            win = int(np.clip(0.4 * spacing, 2, subpix_win))
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
            corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
            return BoardView(name, corners.reshape(-1, 2).astype(np.float64), self.object_m.copy(),
                             np.arange(self.n_corners))
        ch_corners, ch_ids, _, _ = self._charuco_detector.detectBoard(gray)
        if ch_ids is None or len(ch_ids) < 6:
            return None
        ids = ch_ids.reshape(-1)
        return BoardView(name, ch_corners.reshape(-1, 2).astype(np.float64), self.object_m[ids].copy(), ids.copy())

    def larger_pattern(self, gray: np.ndarray) -> tuple[int, int] | None:
        """Inner corners of the board actually in the image when it is larger than this
        spec (OpenCV's sector-based detector with CALIB_CB_LARGER), else None. A sub-grid of
        a larger board is otherwise found silently and gives a wrong calibration."""
        if self._charuco is not None:
            return None
        if self.spec.inverted:
            gray = 255 - gray
        ok, corners, meta = cv2.findChessboardCornersSBWithMeta(gray, self.pattern, flags=cv2.CALIB_CB_LARGER)
        if not ok or corners is None or len(corners) <= self.n_corners:
            return None
        a, b = meta.shape
        larger = (max(a, b), min(a, b)) if self.pattern[0] >= self.pattern[1] else (min(a, b), max(a, b))
        # the sector detector can take a thin white margin on a dark background for one more
        # row of squares; the quad-based detector finding the larger grid too confirms it
        found, _ = cv2.findChessboardCorners(gray, larger, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        return larger if found else None

    def charuco_image(self, px_per_square: int = 40) -> np.ndarray:
        """The printed ChArUco board (uint8) with a one-square white margin."""
        if self._charuco is None:
            raise ValueError("charuco_image: this board is a chessboard")
        s = self.spec
        size = ((s.squares_x + 2) * px_per_square, (s.squares_y + 2) * px_per_square)
        return self._charuco.generateImage(size, marginSize=px_per_square)


def parse_squares(text: str) -> tuple[int, int]:
    """'12x9' -> (12, 9): squares as printed."""
    try:
        a, b = text.lower().split("x")
        sx, sy = int(a), int(b)
    except ValueError:
        raise ValueError(f"--squares: expected COLSxROWS of printed squares such as 12x9, got {text!r}") from None
    if sx < 3 or sy < 3:
        raise ValueError(f"--squares: a board needs at least 3x3 squares, got {text!r}")
    return sx, sy

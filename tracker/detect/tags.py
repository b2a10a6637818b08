"""AprilTag bitmaps in the official orientation (conventions.md).

OpenCV's aruco generator for DICT_APRILTAG_36h11 returns the official image rotated by
180 degrees; ``tag_bitmap`` undoes that, so that the detector's corners on a rendered
upright tag come back as bottom-left, bottom-right, top-right, top-left.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

_ARUCO_FAMILIES = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}


@lru_cache(maxsize=256)
def tag_bitmap(tag_id: int, family: str = "tag36h11", border_cells: int = 1) -> np.ndarray:
    """(n, n) uint8 cells (0 black, 255 white): the black square plus ``border_cells`` of white
    quiet zone on each side. For tag36h11 the black square is 8 cells (6 data + 2 border)."""
    if family not in _ARUCO_FAMILIES:
        raise ValueError(f"tag family: expected one of {sorted(_ARUCO_FAMILIES)}, got {family!r}")
    d = cv2.aruco.getPredefinedDictionary(_ARUCO_FAMILIES[family])
    n_black = d.markerSize + 2
    if not 0 <= tag_id < d.bytesList.shape[0]:
        raise ValueError(f"tag id {tag_id} is not in {family} (0..{d.bytesList.shape[0] - 1})")
    cells = d.generateImageMarker(int(tag_id), n_black)
    cells = np.rot90(cells, 2)  # OpenCV's 36h11 image is the official one turned by 180 degrees
    out = np.full((n_black + 2 * border_cells,) * 2, 255, np.uint8)
    out[border_cells:border_cells + n_black, border_cells:border_cells + n_black] = cells
    out.setflags(write=False)
    return out


def black_cells(family: str = "tag36h11") -> int:
    """Edge of the black square in cells (tag size / cell size)."""
    d = cv2.aruco.getPredefinedDictionary(_ARUCO_FAMILIES[family])
    return d.markerSize + 2

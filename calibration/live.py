"""Collecting board views from a stream (live camera or video file): a view is captured
automatically when the board's pose in the image is new enough."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator

import numpy as np

from calibration.boards import Board, BoardView


def view_signature(v: BoardView, image_size: tuple[int, int]) -> np.ndarray:
    """(4,): board centre (x, y as fractions of the image), apparent size, and tilt
    (aspect of the corner spread), all roughly in [0, 1]."""
    w, h = image_size
    c = v.image_px.mean(axis=0)
    spread = np.ptp(v.image_px, axis=0)
    return np.array([c[0] / w, c[1] / h, spread.max() / max(w, h), spread[0] / max(spread[1], 1e-6) / 4])


def is_new_view(sig: np.ndarray, taken: list[np.ndarray], min_distance: float) -> bool:
    return all(np.linalg.norm(sig - s) >= min_distance for s in taken)


def collect_views(frames: Iterator[np.ndarray], board: Board, n_views: int = 20, min_distance: float = 0.08,
                  status: Callable[[str], None] | None = None) -> tuple[list[BoardView], tuple[int, int] | None, int]:
    """Detect the board in each frame; keep a view when its signature is at least
    min_distance from every kept one, until n_views. Returns (views, image size, frames read)."""
    views: list[BoardView] = []
    sigs: list[np.ndarray] = []
    size = None
    n = detections = 0
    for img in frames:
        n += 1
        gray = img if img.ndim == 2 else img.mean(axis=2).astype(np.uint8)
        size = (gray.shape[1], gray.shape[0])
        v = board.detect(gray, f"frame{n - 1:05d}")
        if v is not None:
            detections += 1
            sig = view_signature(v, size)
            if is_new_view(sig, sigs, min_distance):
                views.append(v)
                sigs.append(sig)
        if status is not None:
            status(f"frames {n}, board detected {detections}, views captured {len(views)}/{n_views}")
        if len(views) >= n_views:
            break
    return views, size, n


def terminal_status(msg: str) -> None:
    sys.stderr.write("\r" + msg + " " * 8)
    sys.stderr.flush()

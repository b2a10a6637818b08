"""Where predicted joint tags fall in each camera's image, so that a camera that missed a
tag looks for it again there (the second look, tracker/detect/frameset.py; the live
cameras' hints, tracker/live/hints.py)."""

from __future__ import annotations

import numpy as np

from tracker.geometry.camera import Camera


def predicted_pixels(cameras: dict[str, Camera], positions_w: dict[int, np.ndarray], size_m: dict[int, float]
                     ) -> dict[str, dict[int, tuple[np.ndarray, float]]]:
    """camera -> tag id -> (predicted centre (2,) distorted px, expected edge px) for the tags
    whose predicted position (3,) m falls inside that camera's image."""
    out: dict[str, dict[int, tuple[np.ndarray, float]]] = {}
    for name, cam in cameras.items():
        w, h = cam.image_size
        for tid, X in positions_w.items():
            Z = float((cam.R @ X + cam.t)[2])
            if Z <= 0.05:
                continue
            uv = cam.project(X[None])[0]
            if not np.all(np.isfinite(uv)) or not (0 <= uv[0] < w and 0 <= uv[1] < h):
                continue
            out.setdefault(name, {})[tid] = (uv, float(cam.K[0, 0]) * size_m[tid] / Z)
    return out

"""One tag's views, as fusion uses them: the cameras that saw it, its centre and corners with
the lens distortion removed (ideal pixels), the projection matrices and viewing rays, and
each view's time-alignment noise. Undistortion is batched: one call per camera for all the
tags it saw in a frame set."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker.datatypes import TagDetection
from tracker.geometry.camera import Camera


@dataclass(frozen=True)
class JointViews:
    """One tag in the cameras that saw it (sorted by name), distortion removed."""

    names: tuple[str, ...]
    Ms: np.ndarray  # (V, 3, 4)
    centers_uv: np.ndarray  # (V, 2) ideal pixels
    corners_uv: np.ndarray  # (V, 4, 2) ideal pixels
    sigma_px: np.ndarray  # (V,) pixel noise the time alignment added to each view
    ray_mats: np.ndarray  # (V, 3, 3) ideal pixel -> world ray direction (Camera.pixel_to_ray)

    def take(self, idx) -> JointViews:
        idx = list(idx)
        return JointViews(tuple(self.names[i] for i in idx), self.Ms[idx], self.centers_uv[idx], self.corners_uv[idx],
                      self.sigma_px[idx], self.ray_mats[idx])

    def rays(self) -> np.ndarray:
        """(V, 3) unit viewing rays of the tag centre."""
        return unit_rays(self.ray_mats, self.centers_uv)


def unit_rays(ray_mats: np.ndarray, centers_uv: np.ndarray) -> np.ndarray:
    """ray_mats (..., 3, 3), centers_uv (..., 2) ideal pixels -> (..., 3) unit rays."""
    h = np.concatenate([centers_uv, np.ones(centers_uv.shape[:-1] + (1,))], axis=-1)
    d = np.einsum("...ij,...j->...i", ray_mats, h)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def undistorted_joint_views(dets_per_joint: list[dict[str, TagDetection]], cameras: dict[str, Camera]) -> list[JointViews]:
    """Every joint's tag in every camera that saw it, distortion removed: one undistortion
    call per camera for all the tags it saw (centre and corners: 5 points a tag)."""
    by_cam: dict[str, list[tuple[int, TagDetection]]] = {}
    for j, dets in enumerate(dets_per_joint):
        for n, d in dets.items():
            by_cam.setdefault(n, []).append((j, d))
    ideal: dict[tuple[int, str], np.ndarray] = {}
    for n, items in by_cam.items():
        raw = np.empty((len(items), 5, 2))
        for k, (_, d) in enumerate(items):
            raw[k, 0] = d.center_px
            raw[k, 1:] = d.corners_px
        pts = cameras[n].undistort_pixels(raw.reshape(-1, 2)).reshape(-1, 5, 2)
        for k, (j, _) in enumerate(items):
            ideal[(j, n)] = pts[k]
    out = []
    for j, dets in enumerate(dets_per_joint):
        names = tuple(sorted(dets))
        pts = np.array([ideal[(j, n)] for n in names]).reshape(-1, 5, 2)
        out.append(JointViews(names, np.array([cameras[n].projection_matrix for n in names]).reshape(-1, 3, 4),
                          pts[:, 0], pts[:, 1:], np.array([dets[n].alignment_sigma_px for n in names], dtype=np.float64),
                          np.array([cameras[n].pixel_to_ray for n in names]).reshape(-1, 3, 3)))
    return out

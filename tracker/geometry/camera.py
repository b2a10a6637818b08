"""Camera model: intrinsics, lens distortion and world -> camera extrinsics.

Conventions (../shared/conventions.md): OpenCV camera frame (+x right, +y down, +z
forward); extrinsics map world points into the camera, ``x_cam = R @ x_world + t``;
pixel coordinates put the centre of the top-left pixel at (0, 0) (OpenCV's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import cv2
import numpy as np

LENS_MODELS = ("pinhole", "fisheye")


def _as_rotation(R: np.ndarray, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"{what}: expected a 3x3 rotation matrix, got shape {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise ValueError(f"{what}: not a rotation matrix (R R^T != I or det(R) != +1)")
    return R


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics plus lens distortion.

    K: (3, 3) camera matrix in pixels; dist: OpenCV coefficients, (k1, k2, p1, p2[, k3, ...])
    for ``model="pinhole"`` or (k1, k2, k3, k4) for ``model="fisheye"`` (equidistant);
    image_size: (width, height) pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    model: str = "pinhole"
    reprojection_error_px: float | None = None

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera_matrix: expected 3x3, got shape {K.shape}")
        if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(K[2, 2] - 1.0) > 1e-9 or np.any(K[2, :2] != 0):
            raise ValueError(
                "camera_matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 "
                f"(a singular or malformed matrix was given: {K.tolist()})"
            )
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if self.model not in LENS_MODELS:
            raise ValueError(f"lens model: expected one of {LENS_MODELS}, got {self.model!r}")
        allowed = (4,) if self.model == "fisheye" else (0, 4, 5, 8, 12, 14)
        if dist.size not in allowed:
            raise ValueError(
                f"distortion_coefficients: expected {allowed} values for the {self.model} model, "
                f"got {dist.size}"
            )
        if not np.all(np.isfinite(K)) or not np.all(np.isfinite(dist)):
            raise ValueError("camera_matrix / distortion_coefficients: values must be finite")
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image size: expected positive width and height, got {self.image_size}")
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", (w, h))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])


@dataclass(frozen=True)
class Camera:
    """A named, calibrated camera: intrinsics plus world -> camera pose (R, t metres)."""

    name: str
    intrinsics: Intrinsics
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    reprojection_error_px: float | None = None
    # its capture times are late by this (s) against the common clock (temporal calibration)
    time_offset_s: float = 0.0
    # px per image axis: how far a good view of this camera is from the fused point's projection
    # (calibration residue plus detection noise), tracker/fuse/noise.py; None = not known
    residual_scale_px: float | None = None
    # rolling shutter: seconds from one row's exposure to the next (0: a global shutter); its
    # timestamps are row 0's, a point at row v was captured v x line_delay_s later
    line_delay_s: float = 0.0
    # the line delay's uncertainty (s per row): the alignment noise grows with it (timeline.py)
    line_delay_sigma_s: float = 0.0

    def __post_init__(self) -> None:
        R = _as_rotation(self.R, f"camera {self.name!r} R")
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"camera {self.name!r} t: expected 3 finite values (metres), got {t}")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ------------------------------------------------------------------ geometry
    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def image_size(self) -> tuple[int, int]:
        return self.intrinsics.image_size

    @property
    def center_w(self) -> np.ndarray:
        """(3,) metres: the optical centre in the world frame, -R^T t."""
        return -self.R.T @ self.t

    @cached_property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4): M = K [R | t], mapping homogeneous world points to undistorted pixels
        (computed once: fusion asks for it for every view of every frame set)."""
        M = self.K @ np.hstack([self.R, self.t[:, None]])
        M.setflags(write=False)
        return M

    @cached_property
    def pixel_to_ray(self) -> np.ndarray:
        """(3, 3): (K R)^-1, mapping an ideal pixel (u, v, 1) to its viewing ray's direction
        in the world (not normalised)."""
        A = np.linalg.inv(self.K @ self.R)
        A.setflags(write=False)
        return A

    def with_pose(self, R: np.ndarray, t: np.ndarray, reprojection_error_px: float | None = None) -> Camera:
        return replace(self, R=R, t=t, reprojection_error_px=reprojection_error_px)

    def with_time_offset(self, time_offset_s: float) -> Camera:
        return replace(self, time_offset_s=float(time_offset_s))

    def with_line_delay(self, line_delay_s: float, line_delay_sigma_s: float = 0.0) -> Camera:
        return replace(self, line_delay_s=float(line_delay_s), line_delay_sigma_s=float(line_delay_sigma_s))

    def world_to_camera(self, points_w: np.ndarray) -> np.ndarray:
        """points_w: (N, 3) metres -> (N, 3) metres in the camera frame."""
        return np.asarray(points_w, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.t

    def project(self, points_w: np.ndarray) -> np.ndarray:
        """points_w: (N, 3) metres -> (N, 2) distorted pixels. Points behind the camera give NaN."""
        p = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
        pc = self.world_to_camera(p)
        out = project_camera_points(pc, self.intrinsics)
        out[pc[:, 2] <= 1e-9] = np.nan
        return out

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """pixels: (N, 2) distorted -> (N, 2) ideal (undistorted) pixels in the same K."""
        return undistort_pixels(pixels, self.intrinsics)


def project_camera_points(points_c: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """points_c: (N, 3) metres in the camera frame -> (N, 2) distorted pixels."""
    pc = np.asarray(points_c, dtype=np.float64).reshape(-1, 1, 3)
    if pc.shape[0] == 0:
        return np.zeros((0, 2))
    rvec = np.zeros(3)
    tvec = np.zeros(3)
    if intr.model == "fisheye":
        px, _ = cv2.fisheye.projectPoints(pc, rvec, tvec, intr.K, intr.dist)
    else:
        px, _ = cv2.projectPoints(pc, rvec, tvec, intr.K, intr.dist)
    return px.reshape(-1, 2)


def normalize_pixels(pixels: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """pixels: (N, 2) distorted -> (N, 2) normalised coordinates, distortion removed iteratively."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if px.shape[0] == 0:
        return np.zeros((0, 2))
    if intr.model == "fisheye":
        n = cv2.fisheye.undistortPoints(px, intr.K, intr.dist)
    elif intr.dist.size == 0 or not np.any(intr.dist):
        Kinv = np.linalg.inv(intr.K)
        h = np.concatenate([px.reshape(-1, 2), np.ones((px.shape[0], 1))], axis=1) @ Kinv.T
        return h[:, :2] / h[:, 2:3]
    else:
        # The default 5 iterations leave ~0.05 px of residual for strong distortion.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
        n = cv2.undistortPoints(px, intr.K, intr.dist, None, None, None, crit)
    return n.reshape(-1, 2)


def undistort_pixels(pixels: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """pixels: (N, 2) distorted -> (N, 2) ideal pixels (K applied to the normalised rays)."""
    n = normalize_pixels(pixels, intr)
    return n @ intr.K[:2, :2].T + intr.K[:2, 2]


def look_at(center_w: np.ndarray, target_w: np.ndarray, up_w=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, t) for a camera at center_w (3,) metres looking at target_w (3,).

    The camera's +y (image down) is aligned with -up_w as far as possible.
    """
    c = np.asarray(center_w, dtype=np.float64)
    z = np.asarray(target_w, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    up = np.asarray(up_w, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return R, -R @ c

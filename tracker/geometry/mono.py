"""Monocular fallback: a tag of known size seen by one camera gives its pose by PnP
(the knowledge-based monocular paper, 2.1 and 2.3). Depth is the weak direction."""

from __future__ import annotations

import cv2
import numpy as np

from tracker.geometry.transforms import rotvec_to_matrix


def tag_pose_pnp(corners_uv: np.ndarray, K: np.ndarray, local: np.ndarray, return_alternative: bool = False):
    """IPPE for a square tag, in ideal (undistorted) pixels.

    corners_uv: (4, 2) ideal pixels in detector order; K: (3, 3); local: (4, 3) metres.
    Returns (R_cam_tag, t_cam_tag metres, rms_px of the best solution, rms_px of the other
    IPPE solution): when the two errors are close the pose is ambiguous. With
    return_alternative, also the other solution's t_cam_tag (or None).
    """
    # IPPE_SQUARE wants the corners as (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2):
    # top-left first, clockwise; the detector's order is bottom-left first, counter-clockwise.
    order = [3, 2, 1, 0]
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        local[order].astype(np.float64), corners_uv[order].reshape(4, 1, 2).astype(np.float64), K, None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE,
    )
    if n == 0:
        raise ValueError("tag_pose_pnp: IPPE found no solution")
    errs = np.asarray(errs).reshape(-1)
    order = np.argsort(errs)
    best = order[0]
    other = float(errs[order[1]]) if n > 1 else float("inf")
    out = (rotvec_to_matrix(rvecs[best].reshape(3)), tvecs[best].reshape(3), float(errs[best]), other)
    if return_alternative:
        return (*out, tvecs[order[1]].reshape(3) if n > 1 else None)
    return out


# The pixel noise a one-view covariance assumes at least: AprilTag's corners on sharp images
# are good to ~0.1 px (tracker/fuse/fusion.py FusionSettings.pixel_sigma_px says the same).
MIN_CORNER_SIGMA_PX = 0.1
# The error of a detected square's size (its span, px: about its diagonal) that the corners'
# residuals do not show: blur moves all four edges of a dark square out or in together.
# Measured against the truth: the span +0.05 px in full light; in poor light +0.12-0.18 px
# on spans of 36-50 px at 1.9 m (the occluded wrist of tests/test_covariance_honesty.py:
# depth -0.3%) and +0.48 px on spans of 25-36 px at 2.9 m (tests/test_recall.py's far
# cameras: -1.5%). The largest is assumed everywhere (cautious for large tags: too confident
# is worse, and those far one-view estimates, 40-50 mm off, stay above the 5 cm limit).
SIZE_SIGMA_PX = 0.6
# Depth from size scales with the focal length: a real calibration's is good to 0.3-0.5%
# (tracker/sim/realism.py), and with the print's size.
SCALE_SIGMA_REL = 0.004


def mono_position(
    corners_uv: np.ndarray, K: np.ndarray, R_cw: np.ndarray, t_cw: np.ndarray, local: np.ndarray,
    sigma_px: float = MIN_CORNER_SIGMA_PX, size_sigma_px: float = SIZE_SIGMA_PX, scale_sigma_rel: float = SCALE_SIGMA_REL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """World position of a single-view tag.

    corners_uv: (4, 2) ideal pixels; R_cw, t_cw: world -> camera. Returns (position_w (3,)
    metres, R_world_tag (3, 3), cov (3, 3) m^2, rms_px). The covariance is the pinhole
    first-order one, in the world frame, with the corners' noise s (px per axis; at least
    sigma_px): across the ray from the camera to the tag, sigma = (s / 2) r / f (the centre
    is the mean of four corners; r the range); along it, where depth from the tag's apparent
    size is weak, sigma = r ((s^2 + size_sigma_px^2) / span_px^2 + scale_sigma_rel^2)^0.5
    (r = f S / span: the span's noise is about one corner's plus the square's size error, so
    this grows as r^2 / size with the pixel noise).
    """
    R_ct, t_ct, rms, rms_alt, t_alt = tag_pose_pnp(corners_uv, K, local, return_alternative=True)
    pos_w = R_cw.T @ (t_ct - t_cw)
    R_wt = R_cw.T @ R_ct
    r = float(np.linalg.norm(t_ct))
    ray = t_ct / max(r, 1e-12)
    f = float((K[0, 0] + K[1, 1]) / 2)
    span_px = 2.0 * float(np.mean(np.linalg.norm(corners_uv - corners_uv.mean(axis=0), axis=1)))
    # IPPE fits 6 parameters to 8 coordinates: its RMS underestimates the corners' noise by
    # sqrt(8 / 2) for the degrees of freedom; never below sigma_px
    s = max(sigma_px, rms * 2.0)
    lateral = 0.5 * s * r / f
    depth = r * float(np.sqrt((s**2 + size_sigma_px**2) / max(span_px, 1e-6) ** 2 + scale_sigma_rel**2))
    cov_c = lateral**2 * (np.eye(3) - np.outer(ray, ray)) + depth**2 * np.outer(ray, ray)
    if t_alt is not None and rms_alt < 3.0 * max(rms, s):
        # the other IPPE pose fits nearly as well: its position is as plausible as ours
        d = t_alt - t_ct
        cov_c = cov_c + np.outer(d, d)
    cov_w = R_cw.T @ cov_c @ R_cw
    return pos_w, R_wt, cov_w, rms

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


def mono_position(
    corners_uv: np.ndarray, K: np.ndarray, R_cw: np.ndarray, t_cw: np.ndarray, local: np.ndarray,
    sigma_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """World position of a single-view tag.

    corners_uv: (4, 2) ideal pixels; R_cw, t_cw: world -> camera. Returns (position_w (3,)
    metres, R_world_tag (3, 3), cov (3, 3) m^2, rms_px). The covariance is the pinhole
    first-order one, lateral sigma Z / f and depth sigma Z / span_px, in the world frame.
    """
    R_ct, t_ct, rms, rms_alt, t_alt = tag_pose_pnp(corners_uv, K, local, return_alternative=True)
    pos_w = R_cw.T @ (t_ct - t_cw)
    R_wt = R_cw.T @ R_ct
    Z = float(t_ct[2])
    f = float((K[0, 0] + K[1, 1]) / 2)
    span_px = 2.0 * float(np.mean(np.linalg.norm(corners_uv - corners_uv.mean(axis=0), axis=1)))
    # IPPE fits 6 parameters to 8 coordinates: its RMS underestimates the pixel noise (by
    # sqrt(8 / 2) for the degrees of freedom) and says nothing of blur shrinking the square, so the noise
    # is taken as at least sigma_px (found by tests/test_robustness.py's property test)
    s = max(sigma_px, rms * 2.0)
    lateral = s * Z / f
    # Depth comes from the apparent size: Z = f S / span, so sigma_Z / Z = sigma_span / span.
    depth = s * Z / max(span_px, 1e-6)
    cov_c = np.diag([lateral**2, lateral**2, depth**2])
    if t_alt is not None and rms_alt < 3.0 * max(rms, s):
        # the other IPPE pose fits nearly as well: its position is as plausible as ours
        d = t_alt - t_ct
        cov_c = cov_c + np.outer(d, d)
    cov_w = R_cw.T @ cov_c @ R_cw
    return pos_w, R_wt, cov_w, rms

"""JointEstimates from what fusion decided: the one-view fallback (mono), nview's estimate
from its square fit or from the centre alone, the confidence check and the orientation from
the corners. Shared by fusion.py (the numpy path) and nview_compiled.py (the kernel's), so
that the two build their estimates the one way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker.datatypes import JointEstimate
from tracker.fuse.settings import FusionSettings
from tracker.fuse.views import JointViews
from tracker.geometry.camera import Camera
from tracker.geometry.mono import mono_position
from tracker.geometry.square_fit import kabsch
from tracker.geometry.transforms import matrix_to_quat_xyzw
from tracker.geometry.triangulation import (
    depths,
    point_covariance,
    refine_point,
    reprojection_residuals,
    triangulate_points_dlt,
)



@dataclass(frozen=True)
class Gated:
    """A joint whose views passed the gate and the ray-angle check: ready for the fit."""

    views: JointViews
    rejected: tuple[str, ...]
    X0: np.ndarray  # (3,) metres, the DLT point of the centres
    # gate chi2, per used view: the square fit's corner noise (px) and the variance (px^2) of
    # the centre's noise that is not its camera's own (detection, alignment)
    corner_sigma_px: np.ndarray | None = None
    other_var_px2: np.ndarray | None = None
    # and the parts of the corners' noise: independent per corner (detection, alignment) and
    # common to a view's four corners (its camera's scale s_c), px; for the covariance
    independent_px: np.ndarray | None = None
    common_px: np.ndarray | None = None


def orientation_from_corners(v: JointViews, local: np.ndarray) -> np.ndarray | None:
    """quat_xyzw (4,) of the tag from its corners' DLT points (local (4, 3) m in the tag frame),
    None where a corner could not be triangulated."""
    X = triangulate_points_dlt(v.Ms, v.corners_uv)
    if not np.all(np.isfinite(X)):
        return None
    R, _ = kabsch(local, X)
    return matrix_to_quat_xyzw(R)


def confident(cov: np.ndarray, settings: FusionSettings) -> bool:
    """cov (3, 3) m^2 finite and its largest standard deviation within max_position_sigma_m."""
    if not np.all(np.isfinite(cov)):
        return False
    return float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0))) <= settings.max_position_sigma_m


def mono_estimate(name: str, tag_id: int, v: JointViews, cameras: dict[str, Camera], local: np.ndarray,
                  settings: FusionSettings, rejected: tuple[str, ...]) -> JointEstimate | None:
    """One view left: the camera whose tag looks largest (best depth from size)."""
    if not settings.allow_mono or len(v.names) == 0:
        return None
    spans = [np.ptp(c, axis=0).max() for c in v.corners_uv]
    i = int(np.argmax(spans))
    cam = cameras[v.names[i]]
    try:
        pos, R_wt, cov, rms = mono_position(v.corners_uv[i], cam.K, cam.R, cam.t, local)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not np.all(np.isfinite(pos)) or not confident(cov, settings):
        return None
    others = tuple(n for n in v.names if n != v.names[i])
    return JointEstimate(name, tag_id, pos, (v.names[i],), rms, "mono", cov, matrix_to_quat_xyzw(R_wt),
                         rejected + others)


def nview_estimate(name: str, tag_id: int, g: Gated, local: np.ndarray, settings: FusionSettings,
                   square: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None) -> JointEstimate | None:
    """The estimate from the square fit (R_world_tag, t, cov, rms), or, without corners or
    when that fit failed, from the centre alone."""
    u = g.views
    if square is not None:
        R_wt, X, cov, rms = square
        quat = matrix_to_quat_xyzw(R_wt)
    else:
        X = refine_point(u.Ms, u.centers_uv, g.X0, f_scale_px=settings.robust_f_scale_px)
        cov, rms = point_covariance(u.Ms, u.centers_uv, X, settings.pixel_sigma_px, u.sigma_px)
        quat = orientation_from_corners(u, local)
    if not np.all(np.isfinite(X)) or np.any(depths(u.Ms, X) <= 0) or not confident(cov, settings):
        return None
    # each used view's centre residual and the variance of its noise that is not its camera's
    # own (detection at this tag size, alignment): what tracker/fuse/noise.py RunningNoise learns from
    view_noise = None
    if g.other_var_px2 is not None:
        r = reprojection_residuals(u.Ms, u.centers_uv, X)
        view_noise = dict(zip(u.names, zip(r.tolist(), g.other_var_px2.tolist())))
    return JointEstimate(name, tag_id, X, u.names, float(rms), "nview", cov, quat, g.rejected,
                         view_noise_px=view_noise)

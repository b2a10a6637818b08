"""Fusion: one joint's detections in several cameras -> one JointEstimate.

Methods (the "method" key of the poses schema):
- "pairwise_centroid": the paper's. Every camera pair gives a least-squares point from the
  tag centres; the centroid of the pair points is the answer.
- "nview": ours. DLT over all views, views chosen by reprojection gating over every subset,
  then a robust fit minimising the reprojection error of the tag's four corners as a
  square of the known size (or of its centre alone, ``use_corners=False``).
- "mono": the fallback when one camera sees the tag: PnP from the known tag size.
A joint that no camera sees is not estimated at all (the caller leaves it out).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import combinations

import numpy as np

from tracker.datatypes import JointEstimate, TagDetection
from tracker.fuse.estimates import Gated, confident, mono_estimate, nview_estimate, orientation_from_corners
from tracker.fuse.noise import NoiseModel, pooled_scale, tag_side_px
from tracker.fuse.nview_compiled import fuse_nview_compiled
from tracker.fuse.settings import METHODS, FusionSettings
from tracker.fuse.stat_gate import prior_arrays, select_views_chi2
from tracker.fuse.views import JointViews, undistorted_joint_views, unit_rays
from tracker.geometry.camera import Camera
from tracker.geometry.square_fit import fit_tag_squares
from tracker.geometry.transforms import quad_center_jacobian, tag_corners_local
from tracker.geometry.triangulation import (
    depths,
    max_ray_angle_deg,
    max_ray_angles_deg,
    pairwise_centroid,
    pairwise_centroid_covariance,
    project_points_views,
    residual_variance_ratio,
    select_views_batch,
    two_view_residuals,
)



def _usable_pairs(v: JointViews, settings: FusionSettings) -> list[tuple[int, int]]:
    rays = v.rays()
    return [(i, j) for i, j in combinations(range(len(v.names)), 2)
            if max_ray_angle_deg(rays[[i, j]]) >= settings.min_ray_angle_deg]


def _centroid_view_covariances(u: JointViews, noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """Each view's centre noise for the centroid's covariance: (V, 2, 2) px^2, and the noise
    of one of its corners, (V,) px per axis. Per camera, s_c^2 + sigma_align^2 common to the
    tag's image (the camera's scale is a shift of the whole tag, its centre with it, as nview's
    covariance counts it: tracker/fuse/noise.py), plus each corner's detection noise
    sigma_corner(L)^2 carried to the centre through the crossing of the diagonals
    (quad_center_jacobian): for a square image half a corner's variance, for a tag seen edge-on
    without bound (a centre 60 px off its true place from 0.3 px corners is then not a
    confident point). Over six calibration draws the full scale against the quarter counted
    until the eighth session: median z 1.06 / 1.06 (3 / 4 cameras) against 1.36 / 1.40, p96
    4.1 / 3.1 against 5.4 / 4.3 (honest: 1.54, 2.9): the tail more honest, the median more
    cautious, as nview's (tests/test_covariance_honesty.py)."""
    s_c, side = noise.camera_scales(u.names), tag_side_px(u.corners_uv)
    shared = s_c**2 + u.sigma_px**2
    corner_var = noise.corner_sigma(side) ** 2
    J = quad_center_jacobian(u.corners_uv)
    cov = shared[:, None, None] * np.eye(2) + corner_var[:, None, None] * (J @ np.swapaxes(J, -1, -2))
    return cov, np.sqrt(shared + corner_var)


def fuse_pairwise_centroid(name: str, tag_id: int, v: JointViews, local: np.ndarray, settings: FusionSettings,
                           cameras: dict[str, Camera], noise: NoiseModel | None = None) -> JointEstimate | None:
    """The paper's method on the views given (no outlier rejection, as in the paper)."""
    if len(v.names) < 2:
        return mono_estimate(name, tag_id, v, cameras, local, settings, ())
    pairs = _usable_pairs(v, settings)
    if not pairs:
        return mono_estimate(name, tag_id, v, cameras, local, settings, ())
    X, _ = pairwise_centroid(v.Ms, v.centers_uv, pairs)
    used = sorted({i for p in pairs for i in p})
    u = v.take(used)
    if np.any(depths(u.Ms, X) <= 0):
        return mono_estimate(name, tag_id, v, cameras, local, settings, ())
    # the covariance of the centroid itself (pairwise_centroid_covariance: not that of a point
    # fitted to all views), each view's centre noise from the noise model, raised by the factor
    # the residuals show beyond it (as nview's square fit is); gate "threshold": the residuals'
    # own scale, at least pixel_sigma_px, as a square tag's centre noise, carried through the
    # view's diagonals (2 J J^T is I for a square image), with each view's alignment noise added
    idx = {k: n for n, k in enumerate(used)}
    upairs = [(idx[i], idx[j]) for i, j in pairs]
    r_uv = project_points_views(u.Ms, X[None])[:, 0] - u.centers_uv  # (V, 2) px
    r = np.linalg.norm(r_uv, axis=1)
    if settings.gate == "chi2" and noise is not None:
        centre_cov, corner_sigma = _centroid_view_covariances(u, noise)
        view_cov = centre_cov * residual_variance_ratio(u.Ms, r_uv, u.corners_uv, centre_cov, corner_sigma)
    else:
        dof = max(2 * len(u.names) - 3, 1)
        J = quad_center_jacobian(u.corners_uv)
        view_cov = (max(float(r @ r) / dof, settings.pixel_sigma_px**2) * 2.0 * (J @ np.swapaxes(J, -1, -2))
                    + (u.sigma_px**2)[:, None, None] * np.eye(2))
    if not np.all(np.isfinite(view_cov)):  # a view's diagonals parallel: its centre says nothing
        return None
    cov = pairwise_centroid_covariance(u.Ms, u.centers_uv, upairs, view_cov)
    rms = float(np.sqrt(np.mean(r**2)))
    if not confident(cov, settings):
        return None
    rejected = tuple(n for n in v.names if n not in u.names)
    return JointEstimate(name, tag_id, X, u.names, rms, "pairwise_centroid", cov,
                         orientation_from_corners(u, local), rejected)


def _nview_gate(joints: list[tuple[str, int, JointViews, np.ndarray]], settings: FusionSettings,
                cameras: dict[str, Camera], noise: NoiseModel,
                priors: tuple[np.ndarray, np.ndarray]) -> list[JointEstimate | Gated | None]:
    """Gate every joint's views on its centre's DLT residuals (joints with the same number of
    views in one batch); too few views or rays too parallel end in the mono fallback (a
    JointEstimate or None), else the views go on to the fit. priors: each joint's predicted
    position and its information (stat_gate.prior_arrays), the gate's tie-break."""
    out: list[JointEstimate | Gated | None] = [None] * len(joints)
    by_views: dict[int, list[int]] = {}
    for i, (name, tag_id, v, local) in enumerate(joints):
        if len(v.names) < 2:
            out[i] = mono_estimate(name, tag_id, v, cameras, local, settings, ())
        else:
            by_views.setdefault(len(v.names), []).append(i)
    for idx in by_views.values():
        vs = [joints[i][2] for i in idx]
        Ms, uvs = np.array([v.Ms for v in vs]), np.array([v.centers_uv for v in vs])
        align = np.array([v.sigma_px for v in vs])
        gates = np.sqrt(settings.gate_px**2 + (3.0 * align) ** 2)  # each view's gate widened by 3 sigma of its alignment noise
        corner_sig = other = indep = common = None
        if settings.gate == "chi2":  # every view's noise at once (noise.py): (B, V) arrays
            s_c = np.array([noise.camera_scales(v.names) for v in vs])
            side = tag_side_px(np.array([v.corners_uv for v in vs]))
            det2 = noise.corner_sigma(side) ** 2
            other = det2 / 4 + align**2
            inliers, X0, _ = select_views_chi2(Ms, uvs, np.sqrt(s_c**2 + other), gates, settings.false_rejection_rate,
                                               tail=settings.gate_tail, prior_pos=priors[0][idx],
                                               prior_info=priors[1][idx])
            pooled = pooled_scale(s_c, inliers)[:, None]  # the fit's weights: the kept views' scales pooled
            corner_sig = np.sqrt(pooled**2 + det2 + align**2)
            indep, common = np.sqrt(det2 + align**2), np.broadcast_to(pooled, s_c.shape)
        else:
            inliers, X0 = select_views_batch(Ms, uvs, gates)
        angles = max_ray_angles_deg(unit_rays(np.array([v.ray_mats for v in vs]), np.array([v.centers_uv for v in vs])),
                                    inliers)
        for k, i in enumerate(idx):
            name, tag_id, v, local = joints[i]
            keep = np.flatnonzero(inliers[k])
            if keep.size < 2:
                out[i] = mono_estimate(name, tag_id, v, cameras, local, settings, ())
                continue
            u = v.take(keep) if keep.size < len(v.names) else v
            rejected = tuple(n for n in v.names if n not in u.names)
            if angles[k] < settings.min_ray_angle_deg:
                out[i] = mono_estimate(name, tag_id, u, cameras, local, settings, rejected)
            else:
                out[i] = Gated(u, rejected, X0[k], *(None if a is None else a[k, keep]
                                                       for a in (corner_sig, other, indep, common)))
    return out


def _fit_squares(gated: list[Gated], locals_: list[np.ndarray], settings: FusionSettings, noise: NoiseModel) -> list:
    """Square fits of the gated joints, batched by number of views: (R, t, cov, rms) or
    None where a fit failed."""
    out: list = [None] * len(gated)
    by_views: dict[int, list[int]] = {}
    for i, g in enumerate(gated):
        by_views.setdefault(len(g.views.names), []).append(i)
    for idx in by_views.values():
        floor, f_scale = settings.pixel_sigma_px, settings.robust_f_scale_px
        extra = np.array([gated[i].views.sigma_px for i in idx])
        split = None
        if settings.gate == "chi2":  # each view weighted by its noise model: scale floor / sigma_v
            sig = np.array([gated[i].corner_sigma_px for i in idx])
            floor = float(sig.min())
            extra, f_scale = np.sqrt(np.maximum(sig**2 - floor**2, 0.0)), settings.robust_k * floor
            split = (np.array([gated[i].independent_px for i in idx]), np.array([gated[i].common_px for i in idx]))
        R, t, cov, rms, ok = fit_tag_squares(np.array([gated[i].views.Ms for i in idx]),
                                             np.array([gated[i].views.corners_uv for i in idx]),
                                             np.array([locals_[i] for i in idx]),
                                             f_scale_px=f_scale, sigma_floor_px=floor, view_sigma_px=extra,
                                             corner_noise_px=split)
        for k, i in enumerate(idx):
            if ok[k]:
                out[i] = (R[k], t[k], cov[k], float(rms[k]))
    return out


def fuse_nview_joints(joints: list[tuple[str, int, JointViews, np.ndarray]], settings: FusionSettings,
                      cameras: dict[str, Camera], noise: NoiseModel | None = None,
                      priors: list | None = None) -> list[JointEstimate | None]:
    """nview for several joints (name, tag_id, views, local corners (4, 3) m) of one frame
    set, gated and fitted in batches; one result (or None) per joint, in order. noise: the
    rig's noise model (default: from the cameras' calibration figures); priors: per joint,
    its track's prediction (position (3,) m, covariance (3, 3) m^2) or None."""
    noise = noise if noise is not None else NoiseModel.from_cameras(cameras, settings.pixel_sigma_px)
    gated = _nview_gate(joints, settings, cameras, noise, prior_arrays(priors, len(joints)))
    out: list[JointEstimate | None] = [None if isinstance(g, Gated) else g for g in gated]
    pending = [i for i, g in enumerate(gated) if isinstance(g, Gated)]
    if pending:
        squares = (_fit_squares([gated[i] for i in pending], [joints[i][3] for i in pending], settings, noise)
                   if settings.use_corners else [None] * len(pending))
        for i, sq in zip(pending, squares):
            name, tag_id = joints[i][0], joints[i][1]
            out[i] = nview_estimate(name, tag_id, gated[i], joints[i][3], settings, sq)
    return out


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")


def fuse_joints(joints: list[tuple[str, int, float, dict[str, TagDetection]]], cameras: dict[str, Camera],
                method: str = "nview", settings: FusionSettings = FusionSettings(),
                noise: NoiseModel | None = None, priors: list | None = None) -> list[JointEstimate | None]:
    """Several joints of one frame set: (name, tag_id, size_m, camera -> detection) each,
    every joint seen by at least one camera; one JointEstimate or None per joint, in order
    (nview gates and fits them in batches). priors: per joint, None or its track's predicted
    (position (3,) m, covariance (3, 3) m^2): nview's gate breaks ties with it (stat_gate.py)."""
    _check_method(method)
    views = undistorted_joint_views([dets for _, _, _, dets in joints], cameras)
    prepared = [(name, tag_id, v, tag_corners_local(size)) for (name, tag_id, size, _), v in zip(joints, views)]
    if method == "pairwise_centroid":
        noise = noise if noise is not None else NoiseModel.from_cameras(cameras, settings.pixel_sigma_px)
        out = [fuse_pairwise_centroid(name, tag_id, v, local, settings, cameras, noise)
               for name, tag_id, v, local in prepared]
    elif settings.compiled and settings.gate == "chi2" and settings.use_corners:
        noise = noise if noise is not None else NoiseModel.from_cameras(cameras, settings.pixel_sigma_px)
        return fuse_nview_compiled(prepared, settings, cameras, noise, prior_arrays(priors, len(prepared)))
    else:
        out = fuse_nview_joints(prepared, settings, cameras, noise, priors)
    return _with_pair_residuals(out, views)


def _with_pair_residuals(estimates: list[JointEstimate | None], views: list[JointViews]) -> list[JointEstimate | None]:
    """The estimates, each with the epipolar consistency of every pair of cameras that saw
    its tag: the RMS reprojection residual (px) of the centre triangulated from that pair
    alone (all pairs of all joints in one call). A pair of well-calibrated cameras agrees to
    noise level (tenths of a pixel) whatever the fused estimate did;
    tracker/fuse/calib_check.py finds the camera common to the pairs that do not."""
    rows = []  # (estimate index, name a, name b)
    Ms, uvs = [], []
    for i, (e, v) in enumerate(zip(estimates, views)):
        if e is None or len(v.names) < 2:
            continue
        for a, b in combinations(range(len(v.names)), 2):
            rows.append((i, v.names[a], v.names[b]))
            Ms.append(v.Ms[[a, b]])
            uvs.append(v.centers_uv[[a, b]])
    if not rows:
        return estimates
    r = two_view_residuals(np.array(Ms), np.array(uvs))
    pairs: dict[int, dict[tuple[str, str], float]] = {}
    for (i, a, b), x in zip(rows, r.tolist()):
        if np.isfinite(x):
            pairs.setdefault(i, {})[(a, b)] = x
    return [e if e is None or len(v.names) < 2 else replace(e, pair_residuals_px=pairs.get(i, {}))
            for i, (e, v) in enumerate(zip(estimates, views))]


def fuse_joint(name: str, tag_id: int, size_m: float, dets: dict[str, TagDetection],
               cameras: dict[str, Camera], method: str = "nview",
               settings: FusionSettings = FusionSettings()) -> JointEstimate | None:
    """dets: camera name -> this tag's detection in that camera. None when nothing can be said."""
    if not dets:
        _check_method(method)
        return None
    return fuse_joints([(name, tag_id, size_m, dets)], cameras, method, settings)[0]

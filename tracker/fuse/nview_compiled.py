"""nview for the joints of one frame set through the compiled kernel (nview_kernel.py): the
joints' views packed into padded arrays, one kernel call, JointEstimates built from what it
returns. The default path (gate chi2, square fit on the corners); fusion.py keeps the numpy
path (FusionSettings.compiled False) as the reference the kernel is tested against.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tracker.datatypes import JointEstimate
from tracker.fuse.estimates import Gated, mono_estimate, nview_estimate
from tracker.fuse.noise import REF_SIDE_PX, NoiseModel
from tracker.fuse.nview_kernel import CENTRE_ONLY, FITTED, MONO_ALL, MONO_USED, nview_set
from tracker.fuse.settings import FusionSettings
from tracker.fuse.stat_gate import chi2_limits
from tracker.fuse.views import JointViews
from tracker.geometry.camera import Camera

MAX_VIEWS = 16  # stat_gate.select_views_chi2's limit
MAX_ITER = 20  # square_fit.fit_tag_squares' default


def kernel_inputs(views: list[JointViews], locals_: list[np.ndarray], noise: NoiseModel) -> tuple:
    """The kernel's array arguments (before params, limits) for joints of >= 2 views each:
    Ms (J, V, 3, 4), centres (J, V, 2), corners (J, V, 4, 2), alignment noise (J, V), camera
    scales (J, V), ray matrices (J, V, 3, 3), n_views (J,) int64, local corners (J, 4, 3);
    V the most views of any joint, the rest of each row zero."""
    J, V = len(views), max(len(v.names) for v in views)
    Ms, cuv, kuv = np.zeros((J, V, 3, 4)), np.zeros((J, V, 2)), np.zeros((J, V, 4, 2))
    align, scale, rays = np.zeros((J, V)), np.ones((J, V)), np.zeros((J, V, 3, 3))
    n_views = np.empty(J, np.int64)
    names = sorted({c for v in views for c in v.names})
    scales = dict(zip(names, noise.camera_scales(names).tolist()))
    for j, v in enumerate(views):
        n = n_views[j] = len(v.names)
        Ms[j, :n], cuv[j, :n], kuv[j, :n], align[j, :n], rays[j, :n] = v.Ms, v.centers_uv, v.corners_uv, v.sigma_px, \
            v.ray_mats
        scale[j, :n] = [scales[c] for c in v.names]
    return Ms, cuv, kuv, align, scale, rays, n_views, np.array(locals_, dtype=np.float64).reshape(J, 4, 3)


def kernel_params(settings: FusionSettings, noise: NoiseModel) -> np.ndarray:
    """(8,) the kernel's scalar settings, in nview_kernel.PARAM_NAMES order."""
    return np.array([settings.gate_px, settings.gate_tail, noise.corner_sigma_px, REF_SIDE_PX,
                     settings.min_ray_angle_deg, settings.max_position_sigma_m, settings.robust_k, MAX_ITER],
                    dtype=np.float64)


def fuse_nview_compiled(joints: list[tuple[str, int, JointViews, np.ndarray]], settings: FusionSettings,
                        cameras: dict[str, Camera], noise: NoiseModel, priors: tuple[np.ndarray, np.ndarray]
                        ) -> list[JointEstimate | None]:
    """fusion.fuse_nview_joints followed by fusion._with_pair_residuals, for gate chi2 and
    use_corners: one JointEstimate (or None) per joint (name, tag_id, views, local corners
    (4, 3) m), in order; priors: (positions (J, 3) m, NaN where none; information (J, 3, 3))
    of the joints' tracks (stat_gate.prior_arrays). The one-view fallback and the estimate
    from the centre alone (where the corners could not be triangulated) are estimates.py's,
    as on the numpy path."""
    out: list[JointEstimate | None] = [None] * len(joints)
    multi = [i for i, j in enumerate(joints) if len(j[2].names) >= 2]
    for i, (name, tag_id, v, local) in enumerate(joints):
        if len(v.names) < 2:
            out[i] = mono_estimate(name, tag_id, v, cameras, local, settings, ())
    if not multi:
        return out
    if max(len(joints[i][2].names) for i in multi) > MAX_VIEWS:
        raise ValueError(f"select_views_chi2: at most {MAX_VIEWS} views")
    args = kernel_inputs([joints[i][2] for i in multi], [joints[i][3] for i in multi], noise)
    status, used, X0, R, t, cov, rms, quat, corner_sig, other, resid, pair = nview_set(
        *args, np.ascontiguousarray(priors[0][multi]), np.ascontiguousarray(priors[1][multi]),
        kernel_params(settings, noise), chi2_limits(float(settings.false_rejection_rate)))
    # as Python lists: indexing numpy arrays element by element costs more than the kernel
    status_l, used_l, rms_l, resid_l, other_l, pair_l = (a.tolist() for a in (status, used, rms, resid, other, pair))
    for k, i in enumerate(multi):
        name, tag_id, v, local = joints[i]
        names, st = v.names, status_l[k]
        n = len(names)
        pk = pair_l[k]
        pairs = {(names[a], names[b]): pk[a][b] for a in range(n) for b in range(a + 1, n) if pk[a][b] == pk[a][b]}
        keep = [c for c in range(n) if used_l[k][c]]
        if st == MONO_ALL:
            e = mono_estimate(name, tag_id, v, cameras, local, settings, ())
        else:
            u_names = tuple(names[c] for c in keep)
            rejected = tuple(names[c] for c in range(n) if not used_l[k][c])
            if st == FITTED:
                view_noise = {names[c]: (resid_l[k][c], other_l[k][c]) for c in keep}
                e = JointEstimate(name, tag_id, t[k], u_names, rms_l[k], "nview", cov[k], quat[k], rejected,
                                  pair_residuals_px=pairs, view_noise_px=view_noise)
            elif st in (MONO_USED, CENTRE_ONLY):
                u = v.take(keep) if len(keep) < n else v
                e = (mono_estimate(name, tag_id, u, cameras, local, settings, rejected) if st == MONO_USED else
                     nview_estimate(name, tag_id, Gated(u, rejected, X0[k], corner_sig[k, keep], other[k, keep]),
                                    local, settings, None))
            else:  # REJECTED: not finite, behind a camera or not confident
                e = None
        if e is not None and st != FITTED:
            e = replace(e, pair_residuals_px=pairs)
        out[i] = e
    return out

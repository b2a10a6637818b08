"""The maths fusion (tracker/fuse/fusion.py), the compiled kernel (nview_kernel.py) and the
point fusion (points.py) share, held equal where it exists twice: the pooled camera scale
(noise.pooled_scale, the kernel's _median_used), the projection Jacobian
(triangulation.residuals_jacobian) and the two robust point refinements (refine_point,
scipy's, and the batched refine_points, whose Huber differ only beyond the threshold)."""

import numpy as np
import pytest

from tracker.datatypes import TagDetection
from tracker.fuse.fusion import _nview_gate
from tracker.fuse.noise import NoiseModel, pooled_scale
from tracker.fuse.settings import FusionSettings
from tracker.fuse.nview_kernel import _median_used
from tracker.fuse.points import nview_points
from tracker.fuse.stat_gate import prior_arrays
from tracker.fuse.views import undistorted_joint_views
from tracker.geometry.transforms import make_transform, rotvec_to_matrix, tag_corners_local, transform_points
from tracker.geometry.triangulation import refine_point, refine_points, residuals_jacobian
from tracker.sim.settings import default_sim_settings
from tracker.sim.scene import true_rig

RIG = true_rig(default_sim_settings())


def test_pooled_scale_is_the_kernels_median_of_the_kept_views():
    rng = np.random.default_rng(0)
    for V in range(2, 7):
        s = rng.uniform(0.05, 1.0, (200, V))
        kept = rng.random((200, V)) < 0.6
        kept[:10] = False  # none kept: the median of all
        got = pooled_scale(s, kept)
        want = [_median_used(s[b], kept[b], V) for b in range(len(s))]
        assert np.array_equal(got, want)
        assert np.array_equal(got[:10], np.median(s[:10], axis=1))


def _views_with_an_outlier(rng):
    """Three cameras' views of one tag, the third camera's 6 px off, and a noise model whose
    scales differ by camera so that pooling over all views and over the kept ones differ."""
    T = make_transform(rotvec_to_matrix([np.pi / 2 - 0.4, 0.1, 0.0]), np.array([0.0, 0.35, 0.3]))
    corners = transform_points(T, tag_corners_local(0.06))
    dets = {}
    for k, name in enumerate(RIG.names[:3]):
        c = RIG[name].project(corners) + rng.normal(0, 0.1, (4, 2)) + (6.0 if k == 2 else 0.0)
        dets[name] = TagDetection(name, 0, 1, c, c.mean(axis=0))
    noise = NoiseModel(dict(zip(RIG.names[:3], (0.1, 0.2, 0.9))))
    return dets, noise


def test_fusion_and_points_pool_the_kept_views_scales():
    """The same pooled scale in fusion's gate (the square fit's common noise) and in
    points.nview_points' covariance, over the views the gate kept: a dropped camera's scale
    (0.9 px) does not count (over all three the median would be 0.2, over the kept 0.15)."""
    dets, noise = _views_with_an_outlier(np.random.default_rng(1))
    (v,) = undistorted_joint_views([dets], RIG.cameras)
    (g,) = _nview_gate([("j", 1, v, tag_corners_local(0.06))], FusionSettings(compiled=False), RIG.cameras, noise,
                       prior_arrays(None, 1))
    assert g.rejected == (RIG.names[2],)
    s_c = noise.camera_scales(v.names)
    assert np.array_equal(g.common_px, np.full(2, pooled_scale(s_c[None], np.array([[True, True, False]]))[0]))
    assert g.common_px[0] == pytest.approx(0.15)
    Ms, uvs, sig = v.Ms[None], v.centers_uv[None], s_c[None]
    X, cov, used = nview_points(Ms, uvs, sig)
    assert used.tolist() == [[True, True, False]]
    _, want = refine_points(Ms, uvs, X, np.full((1, 3), g.common_px[0]), used, iterations=0)
    _, over_all = refine_points(Ms, uvs, X, np.full((1, 3), np.median(s_c)), used, iterations=0)
    assert np.array_equal(cov, want) and not np.allclose(cov, over_all, rtol=0.1)


def test_residuals_jacobian_is_the_projections_derivative():
    rng = np.random.default_rng(2)
    Ms = np.array([RIG[n].projection_matrix for n in RIG.names])
    X = np.array([0.05, 0.3, 0.25])
    uvs = rng.normal(0, 1, (len(Ms), 2))
    r, J = residuals_jacobian(Ms, uvs, X)
    h = 1e-6
    num = np.stack([(residuals_jacobian(Ms, uvs, X + h * e)[0] - residuals_jacobian(Ms, uvs, X - h * e)[0]) / (2 * h)
                    for e in np.eye(3)], axis=-1)
    assert np.allclose(J, num, rtol=1e-6, atol=1e-6 * np.abs(J).max())
    rb, Jb = residuals_jacobian(np.stack([Ms, Ms]), np.stack([uvs, uvs]), np.stack([X, X]))  # batched: the same
    assert np.allclose(rb[1], r, rtol=1e-13, atol=1e-12) and np.allclose(Jb[1], J, rtol=1e-13, atol=1e-9)


def test_the_two_point_refinements_are_one_least_squares_point_within_the_threshold():
    """refine_point (scipy, Huber on each pixel residual) and refine_points (Huber on each
    view's distance) fit one point where no residual is beyond the threshold: the same
    point to 1e-9 m (measured 1e-13). Beyond it they differ by design (refine_point's doc)."""
    rng = np.random.default_rng(3)
    Ms = np.array([RIG[n].projection_matrix for n in RIG.names])
    worst = 0.0
    for _ in range(20):
        X = rng.uniform([-0.15, 0.2, 0.1], [0.15, 0.5, 0.5])
        uvs = residuals_jacobian(Ms, np.zeros((len(Ms), 2)), X)[0] + rng.normal(0, 0.2, (len(Ms), 2))
        X0 = X + rng.normal(0, 0.003, 3)
        a = refine_point(Ms, uvs, X0, f_scale_px=3.0)
        b, _ = refine_points(Ms[None], uvs[None], X0[None], np.full((1, len(Ms)), 3.0), np.ones((1, len(Ms)), bool),
                             robust_k=1.0, iterations=50)
        assert np.all(np.linalg.norm(residuals_jacobian(Ms, uvs, a)[0], axis=1) < 3.0)
        worst = max(worst, float(np.abs(a - b[0]).max()))
    assert worst < 1e-9

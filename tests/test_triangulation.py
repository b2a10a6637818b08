"""Triangulation and fusion against exact synthetic projections (no images)."""

from itertools import combinations

import numpy as np
import pytest

from tracker.datatypes import TagDetection
from tracker.fuse.fusion import fuse_joint
from tracker.fuse.settings import FusionSettings
from tracker.geometry.transforms import (
    make_transform,
    matrix_to_quat_xyzw,
    quad_center,
    quad_center_jacobian,
    rotvec_to_matrix,
    tag_corners_local,
    transform_points,
)
from tracker.geometry.triangulation import (
    pairwise_centroid,
    triangulate_dlt,
    triangulate_lsq,
)
from tracker.sim.scene import true_rig
from tracker.sim.settings import default_sim_settings

RIG = true_rig(default_sim_settings())
SIZE = 0.06


def tag_pose(rng):
    R = rotvec_to_matrix([np.pi / 2 - 0.4 + rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    return make_transform(R, rng.uniform([-0.15, 0.2, 0.1], [0.15, 0.5, 0.5]))


def detections(T, cams, noise_px=0.0, rng=None, offsets=None):
    corners_w = transform_points(T, tag_corners_local(SIZE))
    out = {}
    for name in cams:
        cam = RIG[name]
        c = cam.project(corners_w)
        m = cam.project(T[:3, 3][None])[0]
        if noise_px:
            c = c + rng.normal(0, noise_px, c.shape)
            m = m + rng.normal(0, noise_px, 2)
        if offsets and name in offsets:
            c = c + offsets[name]
            m = m + offsets[name]
        out[name] = TagDetection(name, 0, 1, c, m)
    return out


def test_paper_equations_hand_worked():
    # camera 1 at the origin, camera 2 one metre along +x, K = I; point (0.5, 0.25, 2)
    M1 = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]])
    M2 = np.array([[1.0, 0, 0, -1], [0, 1, 0, 0], [0, 0, 1, 0]])
    Ms = np.array([M1, M2])
    assert np.allclose(triangulate_lsq(Ms, np.array([[0.25, 0.125], [-0.25, 0.125]])), [0.5, 0.25, 2.0], atol=1e-12)
    # an inconsistent v2 = 0.175: worked by hand from the normal equations
    # C^T C = [[2,0,0],[0,2,-0.3],[0,-0.3,0.17125]], C^T D = [1, 0, 0.25]
    X = triangulate_lsq(Ms, np.array([[0.25, 0.125], [-0.25, 0.175]]))
    assert np.allclose(X, [0.5, 0.075 / 0.2525, 0.5 / 0.2525], atol=1e-12)


def test_pairwise_centroid_is_mean_of_pair_points():
    rng = np.random.default_rng(3)
    Ms = np.array([RIG[c].projection_matrix for c in RIG.names])
    uvs = rng.uniform([500, 300], [700, 400], size=(3, 2))
    X, P = pairwise_centroid(Ms, uvs)
    expected = []
    for i, j in combinations(range(3), 2):
        A, b = [], []
        for k in (i, j):
            M, (u, v) = Ms[k], uvs[k]
            A += [u * M[2, :3] - M[0, :3], v * M[2, :3] - M[1, :3]]
            b += [M[0, 3] - u * M[2, 3], M[1, 3] - v * M[2, 3]]
        expected.append(np.linalg.lstsq(np.array(A), np.array(b), rcond=None)[0])
    assert np.allclose(P, expected, atol=1e-9)
    assert np.allclose(X, np.mean(expected, axis=0), atol=1e-9)


def test_quad_center_jacobian_is_the_diagonals_crossings_derivative():
    """Against finite differences on skewed quads; a square image gives J J^T = I / 2; a quad
    flattened towards a line (a tag seen edge-on) a centre ~100x more sensitive than that."""
    rng = np.random.default_rng(1)
    square = np.array([[0.0, 0], [40, 0], [40, 40], [0, 40]]) + 300
    quads = np.array([square + rng.normal(0, 5, (4, 2)) for _ in range(6)])
    J = quad_center_jacobian(quads)
    assert J.shape == (6, 2, 8)
    eps = 1e-6
    for q, Jq in zip(quads, J):
        a, b, c, d = q  # the crossing written out: a + s (c - a) on the diagonal b-d
        s = np.linalg.solve(np.array([c - a, b - d]).T, b - a)[0]
        assert np.allclose(quad_center(q), a + s * (c - a), atol=1e-9)
        Jn = np.array([(quad_center(q + eps * np.eye(8)[k].reshape(4, 2)) - quad_center(q)) / eps
                       for k in range(8)]).T
        assert np.abs(Jq - Jn).max() < 1e-6
    Js = quad_center_jacobian(square)
    assert np.allclose(Js @ Js.T, np.eye(2) / 2, atol=1e-12)
    flat = square * [1.0, 0.01] + [0, 300]
    flat[1, 1] += 0.2  # not quite a parallelogram: the diagonals meet, far along
    Jf = quad_center_jacobian(flat)
    assert np.linalg.eigvalsh(Jf @ Jf.T).max() > 100 * 0.5


@pytest.mark.parametrize("method", ["nview", "pairwise_centroid"])
@pytest.mark.parametrize("cams", [("cam0", "cam1"), ("cam1", "cam2"), ("cam0", "cam1", "cam2")])
def test_noise_free_round_trip(method, cams):
    rng = np.random.default_rng(len(cams))
    for _ in range(10):
        T = tag_pose(rng)
        est = fuse_joint("j", 1, SIZE, detections(T, cams), RIG.cameras, method)
        assert est is not None and est.method == method
        assert np.linalg.norm(est.position_w - T[:3, 3]) < 1e-6
        assert sorted(est.views) == sorted(cams)
        if method == "nview":
            q_true = matrix_to_quat_xyzw(T[:3, :3])
            assert min(np.linalg.norm(est.quat_xyzw_w - q_true), np.linalg.norm(est.quat_xyzw_w + q_true)) < 1e-6
            assert est.reprojection_error_px < 1e-4


def test_dlt_matches_exact_point():
    X = np.array([0.1, 0.3, 0.25])
    Ms = np.array([c.projection_matrix for c in RIG])
    uvs = np.array([RIG[n].undistort_pixels(RIG[n].project(X[None]))[0] for n in RIG.names])
    assert np.linalg.norm(triangulate_dlt(Ms, uvs) - X) < 1e-9


def test_one_bad_view_is_gated_out_by_nview_but_spoils_the_centroid():
    rng = np.random.default_rng(7)
    T = tag_pose(rng)
    dets = detections(T, RIG.names, 0.1, rng, offsets={"cam2": np.array([25.0, -10.0])})
    nv = fuse_joint("j", 1, SIZE, dets, RIG.cameras, "nview")
    pc = fuse_joint("j", 1, SIZE, dets, RIG.cameras, "pairwise_centroid")
    assert nv.rejected_views == ("cam2",) and "cam2" not in nv.views
    err_nv = np.linalg.norm(nv.position_w - T[:3, 3])
    err_pc = np.linalg.norm(pc.position_w - T[:3, 3])
    assert err_nv < 1e-3
    assert err_pc > 5 * err_nv


def test_fewer_views_change_the_method_flag():
    rng = np.random.default_rng(11)
    T = tag_pose(rng)
    one = fuse_joint("j", 1, SIZE, detections(T, ["cam1"], 0.1, rng), RIG.cameras, "nview")
    assert one.method == "mono" and one.views == ("cam1",)
    assert np.linalg.norm(one.position_w - T[:3, 3]) < 0.02  # depth from size is the weak axis
    # its covariance says so: the largest sigma is along the camera's optical axis
    w, v = np.linalg.eigh(one.covariance_m2)
    axis = RIG["cam1"].R[2]
    assert abs(v[:, -1] @ axis) > 0.95
    assert fuse_joint("j", 1, SIZE, {}, RIG.cameras, "nview") is None


def test_near_parallel_rays_are_never_a_confident_number():
    from tracker.geometry.camera import Camera

    base = RIG["cam1"]
    twin = Camera("twin", base.intrinsics, base.R, base.t + np.array([0.0005, 0, 0]))
    cams = {"cam1": base, "twin": twin}
    rng = np.random.default_rng(5)
    T = tag_pose(rng)
    corners_w = transform_points(T, tag_corners_local(SIZE))
    dets = {n: TagDetection(n, 0, 1, c.project(corners_w) + rng.normal(0, 0.2, (4, 2)),
                            c.project(T[:3, 3][None])[0] + rng.normal(0, 0.2, 2)) for n, c in cams.items()}
    for method in ("nview", "pairwise_centroid"):
        est = fuse_joint("j", 1, SIZE, dets, cams, method)
        assert est is None or est.method == "mono", est
        none = fuse_joint("j", 1, SIZE, dets, cams, method, FusionSettings(allow_mono=False))
        assert none is None


def _trace_ratio(rng, shift_px: float) -> float:
    """Reported / empirical position covariance trace over 300 noisy fusions of one tag: 0.3 px
    independent per corner, plus a shift of the whole tag image per view (shift_px per axis)."""
    T = tag_pose(rng)
    pos, covs = [], []
    for _ in range(300):
        offsets = {n: rng.normal(0, shift_px, 2) for n in RIG.names} if shift_px else None
        est = fuse_joint("j", 1, SIZE, detections(T, RIG.names, 0.3, rng, offsets), RIG.cameras, "nview")
        pos.append(est.position_w)
        covs.append(est.covariance_m2)
    return float(np.trace(np.mean(covs, axis=0)) / np.trace(np.cov(np.array(pos).T)))


def test_reported_covariance_matches_the_scatter():
    """These cameras have no calibration figure, so each has the prior scale (0.15 px), which
    the covariance counts as a shift common to a tag's corners (tracker/fuse/noise.py). With
    that shift in the noise, the covariance matches the scatter: measured 0.94 (0.92-1.01 over
    seeds 21-23). Without it (noise independent per corner only) the covariance is cautious by
    what it assumes: measured 1.81 (1.72-1.81). Held near both figures; the bound had been
    widened from 1.6 to 2.2 to pass the second case as if it were the first."""
    matched = _trace_ratio(np.random.default_rng(21), 0.15)
    independent = _trace_ratio(np.random.default_rng(21), 0.0)
    print(f"trace ratio {matched:.3f} with the common shift, {independent:.3f} without")
    assert 1 / 1.3 < matched < 1.3, matched
    assert 1.5 < independent < 2.1, independent


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_square_fit_reaches_the_scipy_minimum(loss):
    """The analytic Gauss-Newton of fit_tag_square against scipy's least_squares on the same
    cost (noisy corners, one view with a 3 px offset so that the Huber loss is active)."""
    from scipy.optimize import least_squares

    from tracker.geometry.square_fit import _square_residuals, fit_tag_square
    from tracker.geometry.transforms import matrix_to_rotvec

    rng = np.random.default_rng(5)
    local = tag_corners_local(SIZE)
    for trial in range(10):
        T = tag_pose(rng)
        dets = detections(T, RIG.names, 0.3, rng, offsets={"cam2": np.array([3.0, -1.0])} if trial % 2 else None)
        Ms = np.array([RIG[n].projection_matrix for n in RIG.names])
        uv = np.array([RIG[n].undistort_pixels(dets[n].corners_px) for n in RIG.names])
        R, t, cov, rms = fit_tag_square(Ms, uv, local, loss=loss)
        ref = least_squares(_square_residuals, np.concatenate([matrix_to_rotvec(T[:3, :3]), T[:3, 3]]),
                            args=(Ms, uv, local), loss=loss, f_scale=1.0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        # scipy's huber is per residual component, ours per corner (a 2-D distance): with the
        # loss active the minima differ by a fraction of the noise; without, they coincide
        tol = 1e-6 if loss == "linear" or trial % 2 == 0 else 2e-4
        assert np.linalg.norm(t - ref.x[3:]) < tol, (trial, np.linalg.norm(t - ref.x[3:]))
        if trial % 2 == 0:  # no biased view: near the truth
            assert np.linalg.norm(t - T[:3, 3]) < 1e-3
        assert np.all(np.linalg.eigvalsh(cov) > 0) and rms < 5


def test_pair_residuals_match_two_view_triangulation():
    """The batched pairwise agreement equals triangulating each pair on its own; exact
    projections agree to ~0 px, a 2 px shift in one camera shows in its pairs only."""
    from tracker.geometry.triangulation import pair_residuals, reprojection_residuals

    rng = np.random.default_rng(3)
    T = tag_pose(rng)
    dets = detections(T, RIG.names, offsets={"cam2": np.array([2.0, 0.0])})
    Ms = np.array([RIG[n].projection_matrix for n in RIG.names])
    uv = np.array([RIG[n].undistort_pixels(dets[n].center_px[None])[0] for n in RIG.names])
    pairs = list(combinations(range(3), 2))
    got = pair_residuals(Ms, uv, pairs)
    for (i, j), g in zip(pairs, got):
        X = triangulate_dlt(Ms[[i, j]], uv[[i, j]])
        assert g == pytest.approx(np.sqrt(np.mean(reprojection_residuals(Ms[[i, j]], uv[[i, j]], X) ** 2)), abs=1e-9)
    assert got[0] < 1e-6 and got[1] > 0.2 and got[2] > 0.2  # (cam0, cam1) exact; the pairs with cam2 are not

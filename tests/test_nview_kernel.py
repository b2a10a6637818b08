"""The compiled nview kernel (tracker/fuse/nview_kernel.py) against the numpy path it
replaces (FusionSettings(compiled=False)), on real detections of rendered frames: the
four-camera scene, realistic (calibration 0.5 px off, noisy blurred images) and ideal, with
2, 3 and 4 cameras, the noise model learnt while measuring, and the outliers of
tests/test_noise_model.py (a corner 5 px off, a whole tag 5 px off, a tag in the wrong
place, a camera knocked 1 degree), too few views (mono) and near-parallel rays.

What must be equal: which estimates exist, their method, views used and rejected, and the
pair residuals' keys; positions to 1e-9 m, covariances to 1e-9 of their largest element
(99% of them, all to 1e-7: see below). Not to the last bit: the Gauss-Newton starts differ
in their last bits (the kernel's DLT and kabsch SVDs are Jacobi's, numpy's LAPACK gesdd, and
kabsch's products are summed in another order; with LAPACK's SVD in the kernel the
differences stayed as large), and the fit stops once a step or the cost's decrease is
negligible (square_gn.py), which leaves the two results up to a fraction of that last step
apart. Measured: positions up to 3.0e-10 m apart (median 6e-17 m), covariances 1e-15
relative (median). A covariance can move more than its position: a corner in the Huber
region is weighted threshold / distance, which follows the fit's end point ~100 times more
steeply than the position does: for the estimates with a corner 5 px off (1-2 of 792 above 1e-9) the
largest difference was 2.2e-8, 7.9e-10 and 1.3e-8 in successive builds that changed rounding
only (kabsch's SVD stopping earlier, then a recompile), hence the 1e-7 bound on all of them.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from tracker.datatypes import FrameSet, TagDetection
from tracker.fuse.fusion import fuse_joints
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.settings import FusionSettings
from tracker.fuse.track_prior import JointTracks
from tracker.geometry.camera import Camera
from tracker.io.rig import CameraRig
from tracker.sim.realism import knocked, spoilt_detection, spoilt_views

N_SETS = 24
NUMPY, COMPILED = FusionSettings(compiled=False), FusionSettings()
POSITION_M, PAIR_PX = 1e-9, 1e-9
COV_REL, COV_REL_ALL = 1e-9, 1e-7  # 99% of the covariances, all of them (see above)
RESIDUAL_PX = 1e-6  # view_noise_px's centre residuals: 1e-9 m of position is ~1e-6 px at 1 m


@pytest.fixture(scope="module")
def realistic(four_camera_realistic):
    assert len(four_camera_realistic[2]) == N_SETS
    return four_camera_realistic


@pytest.fixture(scope="module")
def ideal(four_camera_ideal):
    assert len(four_camera_ideal[2]) == N_SETS
    return four_camera_ideal


def _joints(fs: FrameSet, scene, cams) -> list:
    by: dict[int, dict[str, TagDetection]] = {}
    for c in cams:
        for d in fs.detections.get(c, []):
            by.setdefault(d.tag_id, {})[c] = d
    return [(j.name, j.tag_id, j.size_m, by[j.tag_id]) for j in scene.joints if by.get(j.tag_id)]


def _compare(world, rig: CameraRig, sets: list[FrameSet], cams, figures: dict, numpy_settings=NUMPY,
             compiled_settings=COMPILED) -> None:
    """Both paths on every frame set, the noise model learnt from the numpy path's estimates
    (so that the cameras' scales differ); asserts what must be equal, keeps the largest
    differences in figures."""
    noise = RunningNoise(NoiseModel.from_cameras(rig.cameras, NUMPY.pixel_sigma_px))
    tracks = JointTracks()  # the gate's tie-break, with track_tiebreak (as Tracker.fuse)
    for fs in sets:
        joints = _joints(fs, world.scene_spec(), cams)
        pred = tracks.predict_all(fs.timestamp) if numpy_settings.track_tiebreak else {}
        priors = [pred.get(j[0]) for j in joints]
        ref = fuse_joints(joints, rig.cameras, "nview", numpy_settings, noise.model(), priors)
        new = fuse_joints(joints, rig.cameras, "nview", compiled_settings, noise.model(), priors)
        noise.add_estimates([e for e in ref if e is not None])
        tracks.update(fs.timestamp, [e for e in ref if e is not None])
        for a, b in zip(ref, new):
            assert (a is None) == (b is None), (a, b)
            figures["methods"][None if a is None else a.method] += 1
            if a is None:
                continue
            assert (b.method, b.views, b.rejected_views) == (a.method, a.views, a.rejected_views)
            figures["rejected"] += len(a.rejected_views)
            figures["position_m"] = max(figures["position_m"], np.abs(a.position_w - b.position_w).max())
            figures["cov_rel"].append(np.abs(a.covariance_m2 - b.covariance_m2).max() / np.abs(a.covariance_m2).max())
            figures["rms_px"] = max(figures["rms_px"], abs(a.reprojection_error_px - b.reprojection_error_px))
            if a.quat_xyzw_w is not None:
                figures["quat"] = max(figures["quat"], np.abs(a.quat_xyzw_w - b.quat_xyzw_w).max())
            assert (a.pair_residuals_px is None) == (b.pair_residuals_px is None)
            if a.pair_residuals_px is not None:
                assert a.pair_residuals_px.keys() == b.pair_residuals_px.keys()
                for k, x in a.pair_residuals_px.items():
                    figures["pair_px"] = max(figures["pair_px"], abs(x - b.pair_residuals_px[k]))
            assert (a.view_noise_px or {}).keys() == (b.view_noise_px or {}).keys()
            for k, (r, other) in (a.view_noise_px or {}).items():
                assert b.view_noise_px[k][1] == pytest.approx(other, rel=1e-12)
                figures["residual_px"] = max(figures["residual_px"], abs(r - b.view_noise_px[k][0]))


def _new_figures() -> dict:
    return {"methods": Counter(), "rejected": 0, "position_m": 0.0, "cov_rel": [], "rms_px": 0.0, "quat": 0.0,
            "pair_px": 0.0, "residual_px": 0.0}


def _check(figures: dict, label: str) -> None:
    cov = np.array(figures["cov_rel"] or [0.0])
    print(f"{label}: {dict(figures['methods'])}, {figures['rejected']} views rejected; largest differences: position "
          f"{figures['position_m']:.2e} m, covariance {cov.max():.2e} rel ({np.mean(cov > COV_REL):.1%} above "
          f"{COV_REL:.0e}, median {np.median(cov):.1e}), rms {figures['rms_px']:.2e} px, "
          f"quaternion {figures['quat']:.2e}, pair residuals {figures['pair_px']:.2e} px, centre residuals "
          f"{figures['residual_px']:.2e} px")
    assert figures["position_m"] <= POSITION_M
    assert cov.max() <= COV_REL_ALL and np.mean(cov > COV_REL) <= 0.01 and np.median(cov) < 1e-13
    assert figures["pair_px"] <= PAIR_PX and figures["residual_px"] <= RESIDUAL_PX
    assert figures["rms_px"] <= 1e-6 and figures["quat"] <= 1e-6


def _one_view_wrong(sets: list[FrameSet], cams) -> list[FrameSet]:
    """Two cameras, the second's every tag decoded in the wrong place: no two views agree."""
    rng = np.random.default_rng(3)
    return [FrameSet(fs.frame, fs.timestamp, {cams[0]: fs.detections[cams[0]],
                                              cams[1]: [spoilt_detection(d, "wrong_place", 1.0, rng)
                                                        for d in fs.detections[cams[1]]]}) for fs in sets]


def test_kernel_equals_numpy_on_realistic_renders_with_outliers(realistic):
    world, rig, sets = realistic
    figures = _new_figures()
    for n in (2, 3, 4):
        _compare(world, rig, sets, rig.names[:n], figures)
    for n in (3, 4):
        for kind in ("5px_corner", "5px_tag", "wrong_place"):
            _compare(world, rig, spoilt_views(sets, kind, rig.names[:n], seed=n), rig.names[:n], figures)
        _compare(world, knocked(rig, rig.names[n - 1], 1.0), sets, rig.names[:n], figures)
    _compare(world, rig, [FrameSet(fs.frame, fs.timestamp, {rig.names[1]: fs.detections[rig.names[1]]})
                          for fs in sets], rig.names, figures)  # one camera: mono
    _compare(world, rig, _one_view_wrong(sets, rig.names[:2]), rig.names[:2], figures)  # two that disagree: mono
    _check(figures, "realistic")
    assert figures["methods"]["nview"] > 700 and figures["methods"]["mono"] > 50 and figures["rejected"] > 100


def test_kernel_equals_numpy_with_the_track_tiebreak(realistic):
    """fusion.track_tiebreak: the gate's choice among passing subsets by the joints' track
    predictions, in both paths (gate tails 2 and 1, where ties are common)."""
    world, rig, sets = realistic
    figures = _new_figures()
    for tail in (2.0, 1.0):
        ns = NUMPY.model_copy(update=dict(track_tiebreak=True, gate_tail=tail))
        cs = COMPILED.model_copy(update=dict(track_tiebreak=True, gate_tail=tail))
        for n in (3, 4):
            _compare(world, rig, sets, rig.names[:n], figures, ns, cs)
            _compare(world, rig, spoilt_views(sets, "5px_tag", rig.names[:n], seed=n), rig.names[:n], figures, ns, cs)
    _check(figures, "track tie-break")
    assert figures["methods"]["nview"] > 500 and figures["rejected"] > 50


def test_kernel_equals_numpy_on_ideal_renders_and_parallel_rays(ideal):
    world, rig, sets = ideal
    figures = _new_figures()
    for n in (2, 3, 4):
        _compare(world, rig, sets, rig.names[:n], figures)
    _check(figures, "ideal")
    strict = _new_figures()  # estimates not confident enough: None from both
    _compare(world, rig, sets, rig.names[:3], strict, NUMPY.model_copy(update=dict(max_position_sigma_m=3.5e-4)),
             COMPILED.model_copy(update=dict(max_position_sigma_m=3.5e-4)))
    _check(strict, "max_position_sigma_m 0.35 mm")
    assert strict["methods"][None] > 0 and strict["methods"]["nview"] > 0
    # near-parallel rays: a twin of cam1 0.5 mm beside it, given cam1's detections
    base = rig[rig.names[1]]
    twin = Camera("twin", base.intrinsics, base.R, base.t + np.array([0.0005, 0.0, 0.0]), base.reprojection_error_px)
    pair = CameraRig({base.name: base, "twin": twin})
    twins = [FrameSet(fs.frame, fs.timestamp, {base.name: fs.detections[base.name], "twin": [
        TagDetection("twin", d.frame, d.tag_id, d.corners_px, d.center_px, d.decision_margin)
        for d in fs.detections[base.name]]}) for fs in sets]
    parallel = _new_figures()
    _compare(world, pair, twins, [base.name, "twin"], parallel)
    _check(parallel, "parallel rays")
    assert set(parallel["methods"]) <= {"mono", None} and parallel["methods"]["mono"] > 0


def test_corners_not_triangulated_fall_back_to_the_centre(realistic, monkeypatch):
    """A joint whose corners the kernel could not triangulate (CENTRE_ONLY) gets the numpy
    path's estimate from its centre alone (as use_corners False)."""
    from tracker.fuse import nview_compiled, nview_kernel

    def no_corners(*args):
        out = nview_kernel.nview_set(*args)
        out[0][out[0] == nview_kernel.FITTED] = nview_kernel.CENTRE_ONLY
        return out

    monkeypatch.setattr(nview_compiled, "nview_set", no_corners)
    world, rig, sets = realistic
    figures = _new_figures()
    _compare(world, rig, sets[:6], rig.names, figures, NUMPY.model_copy(update=dict(use_corners=False)))
    _check(figures, "centre only")
    assert figures["methods"]["nview"] > 10


def test_kernel_compiles_once():
    """One signature (float64 arrays, int64 counts) whatever the number of joints and views."""
    from tracker.fuse.nview_kernel import nview_set

    rng = np.random.default_rng(0)
    from tracker.sim.scene import true_rig
    from tracker.sim.settings import default_sim_settings

    cams = true_rig(default_sim_settings()).cameras
    for n_cams in (2, 3):
        dets = {}
        for name in list(cams)[:n_cams]:
            c = cams[name].project(np.array([[0.0, 0.35, 0.3]]) + rng.normal(0, 0.01, (5, 3)))
            dets[name] = TagDetection(name, 0, 1, c[1:], c[0])
        fuse_joints([("j", 1, 0.06, dets)] * n_cams, cams, "nview", COMPILED)
    assert len(nview_set.signatures) == 1


def test_small_linalg_matches_numpy():
    from tracker.geometry.small_linalg import inverse, jacobi_svd, kabsch4, max_eigenvalue_sym3, quat_xyzw
    from tracker.geometry.square_fit import kabsch
    from tracker.geometry.transforms import matrix_to_quat_xyzw, rotvec_to_matrix, tag_corners_local

    rng = np.random.default_rng(1)
    for _ in range(50):
        A = rng.normal(size=(6, 4))
        W, Q = A.copy(), np.empty((4, 4))
        jacobi_svd(W, 6, 4, Q)
        s = np.linalg.norm(W, axis=0)
        ref = np.linalg.svd(A)
        assert np.sort(s)[::-1] == pytest.approx(ref[1], rel=1e-12)
        v = Q[:, np.argmin(s)]
        assert abs(v @ ref[2][-1]) == pytest.approx(1.0, abs=1e-12)
        local = tag_corners_local(0.06)
        R_true = rotvec_to_matrix(rng.normal(size=3))
        world = local @ R_true.T + rng.normal(size=3) + rng.normal(0, 1e-4, (4, 3))
        R, t = np.empty((3, 3)), np.empty(3)
        kabsch4(local, world, R, t)
        R_ref, t_ref = kabsch(local, world)
        assert np.abs(R - R_ref).max() < 1e-12 and np.abs(t - t_ref).max() < 1e-12
        q = np.empty(4)
        quat_xyzw(R_ref, q)
        assert np.abs(q - matrix_to_quat_xyzw(R_ref)).max() < 1e-15
        M = rng.normal(size=(6, 6))
        M = M @ M.T + 0.1 * np.eye(6)
        inv = np.empty((6, 6))
        assert inverse(M, inv) and np.abs(inv - np.linalg.inv(M)).max() <= 1e-12 * np.abs(inv).max()
        C = M[:3, :3] * 1e-6
        assert max_eigenvalue_sym3(C) == pytest.approx(np.linalg.eigvalsh(C).max(), rel=1e-12)
    assert not inverse(np.zeros((6, 6)), inv)


def test_config_switch():
    """The config file's fusion.compiled is what fusion reads (one settings type)."""
    from tracker.io.config import ArmtrackConfig
    from tracker.sim.settings import default_sim_settings

    sim = default_sim_settings().model_dump()
    assert ArmtrackConfig.model_validate({"sim": sim}).fusion.compiled
    assert not ArmtrackConfig.model_validate({"sim": sim, "fusion": {"compiled": False}}).fusion.compiled


def test_ahead_of_time_warm_up_fuses_its_synthetic_tag():
    """`python -m tracker.fuse.warm` (run by make venv and the Docker build) goes through
    both nview paths; its synthetic tag, seen by three cameras, is where it was put."""
    from tracker.fuse.warm import _synthetic_joints, warm_up

    warm_up()
    joints, cams = _synthetic_joints()
    est = fuse_joints(joints, cams, "nview", FusionSettings())
    assert est[0].method == "nview" and np.allclose(est[0].position_w, [0.0, 0.0, 0.3], atol=1e-9)
    assert est[1].method == "mono" and np.linalg.norm(est[1].position_w - [0.0, 0.0, 0.3]) < 1e-6

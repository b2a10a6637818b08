"""The reported covariances against the actual errors (issue 12: "honest about what it did not
see"): the paper's pairwise centroid, the one-view (mono) fallback and nview over calibration
draws (its single-draw figures: tests/test_noise_model.py). A 3-d error normalised by an
honest covariance, sqrt(e' C^-1 e), has median 1.538 (sqrt of chi2_3's median) and p96 2.9.
Frames come from the tests' render cache.

A rig's calibration error is one draw that every frame of a session shares (the errors of one
session are correlated), so the centroid is judged over several draws of the realistic rig's
calibration error (realism.seed) on one rendered scene: the median of one draw alone ranged
0.4-4.0 over eight draws (today's figures: tests/test_noise_model.py's rig, draw 0, is the
kindest of them, its cameras' errors largely common)."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.datatypes import FrameSet
from tracker.detect.settings import DetectorSettings
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.pipeline import Tracker
from tracker.fuse.settings import FusionSettings
from tracker.fuse.stage import fuse_frameset
from tracker.geometry.camera import Camera, Intrinsics, look_at
from tracker.geometry.mono import mono_position
from tracker.geometry.transforms import make_transform, rotvec_to_matrix, tag_corners_local, transform_points
from tracker.geometry.triangulation import (
    lsq_jacobian,
    pairwise_centroid,
    pairwise_centroid_covariance,
    project_points,
    triangulate_lsq,
)
from tracker.sim.cache import cache_root, cached_sim_frames
from tracker.sim.realism import realistic_rig
from tracker.sim.scene import SimWorld
from tracker.sim.settings import SimOcclusion, default_sim_settings, poor_light

Z_MEDIAN, Z_P96 = 1.538, 2.9  # of sqrt(chi2_3)
N_SETS = 24
DRAWS = 6  # calibration-error draws of the realistic rig


def _z(e: np.ndarray, C: np.ndarray) -> float:
    return float(np.sqrt(e @ np.linalg.solve(C, e)))


def _four_cameras(target: np.ndarray) -> np.ndarray:
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    cams = [Camera(f"c{i}", Intrinsics(K, [], (1280, 720)), *look_at(np.array(c), target))
            for i, c in enumerate([(1.5, 0, 1), (0, 1.6, 1.2), (-1.4, -0.3, 0.9), (0.2, -1.5, 1.1)])]
    return np.array([c.projection_matrix for c in cams])


def test_pairwise_centroid_covariance_is_the_centroids_scatter():
    """The propagation itself: each pair point's Jacobian equals finite differences, and the
    covariance equals the scatter of the centroid under pixel noise of a different sigma per
    camera (Monte Carlo, 3000 draws)."""
    rng = np.random.default_rng(0)
    X = np.array([0.1, 0.2, 0.3])
    Ms = _four_cameras(X)
    uv0 = np.array([project_points(M, X[None])[0] for M in Ms])
    uv = uv0 + rng.normal(0, 0.3, uv0.shape)
    X01, J = lsq_jacobian(Ms[:2], uv[:2])
    eps = 1e-5
    Jn = np.array([(triangulate_lsq(Ms[:2], uv[:2] + eps * np.eye(4)[k].reshape(2, 2)) - X01) / eps
                   for k in range(4)]).T
    assert np.abs(J - Jn).max() < 1e-6 * np.abs(J).max()
    sig = np.array([0.2, 0.3, 0.25, 0.4])
    for pairs in ([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)], [(0, 1), (1, 2)]):
        C = pairwise_centroid_covariance(Ms, uv0, pairs, sig)
        S = np.array([pairwise_centroid(Ms, uv0 + rng.normal(0, 1, (4, 2)) * sig[:, None], pairs)[0]
                      for _ in range(3000)])
        emp = np.cov(S.T)
        assert np.trace(emp) / np.trace(C) == pytest.approx(1.0, abs=0.08)
        assert np.median([_z(s - X, C) for s in S]) == pytest.approx(Z_MEDIAN, rel=0.06)


def _fused_z(world, rig, sets, cams, method="pairwise_centroid") -> np.ndarray:
    """Normalised errors of `method`, the noise model learnt from nview's accepted views while
    measuring (as the Tracker learns it, whatever the method)."""
    settings = FusionSettings()
    sub = rig.subset(cams)
    noise = RunningNoise(NoiseModel.from_cameras(sub.cameras, settings.pixel_sigma_px))
    z = []
    for fs in sets:
        truth = world.true_centers(fs.frame)
        fs2 = FrameSet(fs.frame, fs.timestamp, {c: fs.detections[c] for c in cams})
        model = noise.model()
        for e in fuse_frameset(fs2, sub, world.scene_spec(), method, settings, model):
            z.append(_z(e.position_w - truth[e.tag_id], e.covariance_m2))
        noise.add_estimates(fuse_frameset(fs2, sub, world.scene_spec(), "nview", settings, model))
    return np.array(z)


@pytest.fixture(scope="module")
def realistic(four_camera_realistic):
    assert len(four_camera_realistic[2]) == N_SETS
    return four_camera_realistic


def _z_over_draws(world, sets, cams: int, draws: int, method: str) -> np.ndarray:
    """Normalised errors of the first `cams` cameras, pooled over `draws` calibration-error
    draws of the realistic rig (seeds 0..draws-1)."""
    zs = []
    for k in range(draws):
        sim = world.sim.model_copy(update={"realism": world.sim.realism.model_copy(update={"seed": k})})
        rig = realistic_rig(sim, world.rig)
        zs.append(_fused_z(world, rig, sets, rig.names[:cams], method=method))
    z = np.concatenate(zs)
    print(f"{method} {cams} cams: median z {np.median(z):.2f}, p96 {np.percentile(z, 96):.2f}; per draw "
          f"{', '.join(f'{np.median(x):.2f}' for x in zs)}")
    return z


@pytest.mark.parametrize("cams", [3, 4])
def test_pairwise_centroid_covariance_honest_on_realistic_rigs(realistic, cams):
    """Realistic mode (rig 0.5 px RMS off, bowed tags), six draws of the calibration error:
    the pooled median within 1.538 / 2 and 1.538 x 1.5, p96 under 1.75 x 2.9 (as nview's).
    Measured (eighth session, the camera's full scale on the centre): 3 cameras 1.06 / p96
    4.1, 4 cameras 1.06 / 3.1 (the quarter of it before: 1.36 / 5.4 and 1.40 / 4.3, the p96
    bound was 2 x 2.9 and the median's lower bound 1.538 / 1.5). Earlier: 3 cameras
    1.18 / p96 4.9, 4 cameras 1.41 / 3.5 over eight draws (and 1.27 / 4.3, 1.48 / 3.7 on
    another rendered scene, sim seed 7); before (the DLT point's covariance of the centres)
    0.64 and 0.54 on draw 0 alone, 2.4-2.8x too large there. With the centre's noise carried
    through the diagonals and the corners' residuals in the scale (eighth session), these six
    draws: 1.36 / p96 5.4 and 1.40 / 4.3 (before: 1.27 / 5.3, 1.40 / 4.2)."""
    world, _, sets = realistic
    z = _z_over_draws(world, sets, cams, DRAWS, "pairwise_centroid")
    assert len(z) >= 0.95 * DRAWS * N_SETS * 3
    assert Z_MEDIAN / 2 < np.median(z) < Z_MEDIAN * 1.5
    assert np.percentile(z, 96) < 1.75 * Z_P96


NVIEW_DRAWS = 8


@pytest.mark.parametrize("cams", [3, 4])
def test_nview_covariance_not_over_confident_over_calibration_draws(realistic, cams):
    """nview's square-fit covariance over eight calibration-error draws, the camera's scale
    counted as a shift common to a tag's four corners (tracker/fuse/noise.py). Before (a
    quarter of it on the centre, the corners taken as independent): pooled median 1.87 / 2.08
    (3 / 4 cameras), p96 7.8 / 6.0, one draw's median 6.3. Now 0.97 / 1.11, p96 4.2 / 3.4,
    draws 0.56-3.40. With each camera's true calibration shift at the tags as its scale
    (instead of the learnt one; not a test: measured once) the medians were 1.12 / 1.30, p96
    3.3 / 2.8 (the quarter: 2.04 / 2.31, p96 6.4 / 5.6), and over 40 draws 1.35 / 1.47, p96
    2.93 / 2.91: the model is near honest, what is left is the learnt scales (some 1.5x the
    true shift, the draws with the largest z under it: errors the residuals do not show).
    Held: median within 1.538 / 2 and 1.538 x 1.1, p96 under 1.75 x 2.9 (the quarter failed
    both)."""
    world, _, sets = realistic
    z = _z_over_draws(world, sets, cams, NVIEW_DRAWS, "nview")
    assert len(z) >= 0.95 * NVIEW_DRAWS * N_SETS * 3
    assert Z_MEDIAN / 2 < np.median(z) < Z_MEDIAN * 1.1
    assert np.percentile(z, 96) < 1.75 * Z_P96


def test_pairwise_centroid_covariance_sane_on_ideal_renders(four_camera_ideal):
    """The true rig: within a factor of 2 (measured 1.01 and 1.08 with the camera's full scale
    on the centre; 1.17 and 1.20 with a quarter of it; earlier 1.27 and 1.41, sim seed 7: 0.85,
    1.05)."""
    world, rig, sets = four_camera_ideal
    assert len(sets) == N_SETS
    for cams in (3, 4):
        z = _fused_z(world, rig, sets, rig.names[:cams])
        print(f"ideal, {cams} cams: median z {np.median(z):.2f}, p96 {np.percentile(z, 96):.2f}")
        assert Z_MEDIAN / 2 < np.median(z) < Z_MEDIAN * 2
        assert np.percentile(z, 96) < 2 * Z_P96


def test_mono_covariance_matches_corner_noise():
    """One view, corners with Gaussian noise and no scale error: the normalised errors of
    mono_position follow chi_3 (the depth along the ray, the weak direction, and the two
    directions across it); its size error term (scale_sigma_rel) is left out here. Measured:
    0.1 px median 1.27 / p96 2.7, 0.2 px 1.66 / 4.2; the noise is estimated from IPPE's two
    degrees of freedom, so the tail grows with it: 0.3 px 1.75 / 5.7, 0.4 px 1.79 / 6.3."""
    rng = np.random.default_rng(4)
    K = np.array([[1100.0, 0, 640], [0, 1100.0, 360], [0, 0, 1]])
    local = tag_corners_local(0.06)
    for noise in (0.1, 0.2):
        z = []
        for _ in range(400):
            R, t = look_at(np.array([0.0, -1.5, 1.0]), rng.uniform(-0.2, 0.2, 3))
            T = make_transform(rotvec_to_matrix(rng.normal(0, 0.3, 3)) @ rotvec_to_matrix([np.pi / 2, 0, 0]),
                               R.T @ (np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(1.2, 2.2)]) - t))
            truth = T[:3, 3]
            uv = project_points(K @ np.hstack([R, t[:, None]]), transform_points(T, local))
            pos, _, C, _ = mono_position(uv + rng.normal(0, noise, uv.shape), K, R, t, local, size_sigma_px=0.0, scale_sigma_rel=0.0)
            z.append(_z(pos - truth, C))
        print(f"corner noise {noise} px: median z {np.median(z):.2f}, p96 {np.percentile(z, 96):.2f}")
        assert Z_MEDIAN / 1.5 < np.median(z) < Z_MEDIAN * 1.5
        assert np.percentile(z, 96) < 2 * Z_P96


def occluded_wrist():
    """benchmarks/poor_light.py's scene: poor light, the wrist tag (3) occluded in cam0 and cam2,
    so one view is left for it in every frame (mono, with the track and link priors)."""
    return poor_light(default_sim_settings(frames=120, seed=1, occlusions=[
        SimOcclusion(camera="cam0", tag_id=3), SimOcclusion(camera="cam2", tag_id=3)]))


def test_mono_covariance_honest_on_the_occluded_wrist():
    """The one-view estimates of the occluded wrist against the truth. Before: median z 0.74
    over 30 frames (NEES 0.23 of honest: the depth's sigma assumed 1 px of corner noise, 37 mm
    at 1.9 m, and lay along the optical axis rather than the ray, so that it leaked across it).
    Now 0.99, p96 2.3 (seed 2: 0.36 -> 0.51, p96 1.8); these 16 frames 0.83. Not within 1.5x:
    the depth error here is mostly one bias of the whole scene (the blurred tag's span ~0.3%
    large: -6 mm, that every frame shares), and the size error assumed (mono.SIZE_SIGMA_PX) is
    the one measured on spans of 25-36 px at 2.9 m (1.5%), 3x this one's; with no size error
    term (the corners' noise and the focal length's 0.4% alone) the median was 1.15 (seed 2:
    0.81), but the far cameras' one-view estimates (40-50 mm off) were then reported with
    sigma ~15 mm (tests/test_recall.py).
    The cautious side is held to a factor 2, the confident one to 1.5."""
    sim = occluded_wrist()
    n = 16
    world = SimWorld(sim)
    frames = cached_sim_frames(sim, n, cache_dir=cache_root() / "tests", progress=False)
    tracker = Tracker(world.rig, sim.scene_spec(), DetectorSettings(), FusionSettings())
    z = []
    try:
        for f in range(n):
            _, poses = tracker.process(f, f / sim.fps, {c: np.asarray(frames[c][f]) for c in world.rig.names})
            truth = world.true_centers(f)
            for j in poses[tracker.methods[0]].joints:
                if j.method == "mono":
                    z.append(_z(np.array(j.position_m) - truth[j.tag_id], np.array(j.covariance_m2)))
    finally:
        tracker.close()
    print(f"occluded wrist: {len(z)} mono, median z {np.median(z):.2f}, p96 {np.percentile(z, 96):.2f}")
    assert len(z) >= n - 2
    assert Z_MEDIAN / 2 < np.median(z) < Z_MEDIAN * 1.5
    assert np.percentile(z, 96) < 2 * Z_P96

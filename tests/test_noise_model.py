"""The noise model and the statistical gate against truth: the simulator's realistic mode
(calibration errors of 0.5 px RMS, bowed tags, noisier images) with 3 and 4 cameras, with
and without a genuine outlier view; covariances against the actual errors. Frames are
rendered once and kept in the sim cache (its own folder: the demo's entries stay)."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.datatypes import FrameSet
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.settings import FusionSettings
from tracker.fuse.stage import fuse_frameset
from tracker.fuse.track_prior import JointTracks
from tracker.geometry.camera import Camera
from tracker.io.rig import CameraRig
from tracker.sim.evaluate import dlt_center_errors
from tracker.sim.realism import knocked, reprojection_rms_px, spoilt_views, working_volume
from tracker.sim.scene import SimWorld
from tracker.sim.settings import default_sim_settings

N_SETS = 24


@pytest.fixture(scope="module")
def realistic(four_camera_realistic):
    """(world, rig given to the tracker, detections per frame set) of the realistic 4-camera
    scene (rendered and detected once per session: conftest.py)."""
    assert len(four_camera_realistic[2]) == N_SETS
    return four_camera_realistic


def _nview(world, rig, sets, cams, settings=FusionSettings()):
    """nview through the noise model as the Tracker runs it (learnt while measuring):
    (errors m, normalised errors |e| / sqrt(e' C^-1 e) per estimate)."""
    noise = RunningNoise(NoiseModel.from_cameras(rig.cameras, settings.pixel_sigma_px))
    tracks = JointTracks()  # the joints' predictions, with settings.track_tiebreak (as Tracker.fuse)
    sub = rig.subset(cams)
    errs, z = [], []
    for fs in sets:
        truth = world.true_centers(fs.frame)
        fs2 = FrameSet(fs.frame, fs.timestamp, {c: fs.detections[c] for c in cams})
        est = fuse_frameset(fs2, sub, world.scene_spec(), "nview", settings, noise.model(),
                            tracks.predict_all(fs.timestamp) if settings.track_tiebreak else None)
        noise.add_estimates(est)
        tracks.update(fs.timestamp, est)
        for e in est:
            d = e.position_w - truth[e.tag_id]
            errs.append(np.linalg.norm(d))
            z.append(float(np.sqrt(d @ np.linalg.solve(e.covariance_m2, d))))
    return np.array(errs), np.array(z)


def test_realistic_rig_has_real_calibration_sized_errors(realistic):
    world, rig, _ = realistic
    vol = working_volume(world.sim)
    for cam in world.rig:
        given = rig[cam.name]
        assert reprojection_rms_px(cam, given, vol) == pytest.approx(0.5, abs=0.02)
        assert abs(given.K[0, 0] / cam.K[0, 0] - 1) < 0.02
    assert 0.2e-3 <= min(abs(b) for b in world.bows.values()) and max(abs(b) for b in world.bows.values()) <= 0.5e-3


@pytest.mark.parametrize("cams", [3, 4])
def test_realistic_nview_never_worse_than_dlt_and_covariance_honest(realistic, cams):
    world, rig, sets = realistic
    names = rig.names[:cams]
    dlt = dlt_center_errors(world, rig, sets, names)
    nv, z = _nview(world, rig, sets, names)
    print(f"{cams} cams: dlt median {1e3 * np.median(dlt):.3f} p96 {1e3 * np.percentile(dlt, 96):.3f} mm; nview median "
          f"{1e3 * np.median(nv):.3f} p96 {1e3 * np.percentile(nv, 96):.3f} mm; median z {np.median(z):.2f}")
    assert len(nv) >= 0.95 * len(dlt)
    assert np.median(nv) <= np.median(dlt) and np.percentile(nv, 96) <= np.percentile(dlt, 96)
    draw0_z_bounds(z)


def draw0_z_bounds(z: np.ndarray) -> None:
    """This rig (realism seed 0) is the kindest of the calibration-error draws, so its
    covariances are cautious: a 3-d normalised error has median 1.538 where honest; held
    within 1.538 / 4 and 1.538 x 1.25 here, and judged honest over eight draws in
    tests/test_covariance_honesty.py. Measured (median z): 0.59 / 0.78 (3 / 4 cameras), the
    outlier rows 0.49-1.17; 0.93 / 1.10 and 0.93-1.82 while the square fit's covariance
    took a quarter of the camera's scale on the centre (over-confident over the draws)."""
    assert 1.538 / 4 < np.median(z) < 1.538 * 1.25


NOT_MET = pytest.mark.xfail(strict=True, reason="not met: with three views, a whole tag 5 px off: in 35 of 72 "
                             "estimates the gate keeps all three views (the learnt scales climb to 0.9-1.4 px, "
                             "fed by the accepted outlier views, and the 3-view test at gate_tail 2 passes); no wrong "
                             "pair is ever chosen, so the track tie-break has nothing to break (measured p96 8.8 mm, "
                             "DLT 8.9 mm; with it 9.7 mm; four cameras 0.42 vs 5.3 mm). See the tie-break test below")
KINDS = ["5px_corner", "5px_tag", "wrong_place", "bumped"]


@pytest.mark.parametrize("cams, kind", [pytest.param(c, k, marks=NOT_MET) if (c, k) == (3, "5px_tag") else (c, k)
                                        for c in (3, 4) for k in KINDS])
def test_realistic_genuine_outlier_nview_20pct_better_at_p96(realistic, cams, kind):
    world, rig, sets = realistic
    names = rig.names[:cams]
    if kind == "bumped":
        rig = knocked(rig, names[-1], 1.0)
        bad = sets
    else:
        bad = spoilt_views(sets, kind, names, seed=cams)
    dlt = dlt_center_errors(world, rig, bad, names)
    nv, z = _nview(world, rig, bad, names)
    print(f"{cams} cams {kind}: dlt p96 {1e3 * np.percentile(dlt, 96):.2f} mm, nview p96 "
          f"{1e3 * np.percentile(nv, 96):.2f} mm, median z {np.median(z):.2f}")
    assert np.percentile(nv, 96) <= 0.8 * np.percentile(dlt, 96)
    assert np.median(nv) <= np.median(dlt)
    draw0_z_bounds(z)


def test_track_tiebreak_mends_three_views_where_the_gate_rejects_the_full_set(realistic):
    """The NOT_MET case, gate_tail 1 (a test on each view's learnt scale itself): the full
    three-view set no longer passes with the 5 px view, and in 7 of 72 estimates the gate
    kept the wrong pair (the two pairs with a view on the other's epipolar line agree); the
    joints' track predictions pick the right one (fusion.track_tiebreak). Measured p96: 15.53
    mm without, 0.86 mm with (DLT 8.85). Not the default: tail 1 cost caliscope's board
    distances 0.75 -> 1.40 mm (stat_gate.DEFAULT_TAIL), and at tail 2 the tie-break makes
    this case worse (median 0.89 -> 3.1 mm: the prediction, extrapolated from estimates
    8 mm off, is 8-24 mm off itself)."""
    world, rig, sets = realistic
    names = rig.names[:3]
    bad = spoilt_views(sets, "5px_tag", names, seed=3)
    dlt = dlt_center_errors(world, rig, bad, names)
    without, _ = _nview(world, rig, bad, names, FusionSettings(gate_tail=1.0))
    nv, z = _nview(world, rig, bad, names, FusionSettings(gate_tail=1.0, track_tiebreak=True))
    print(f"3 cams 5px_tag, tail 1: dlt p96 {1e3 * np.percentile(dlt, 96):.2f} mm, without the tie-break "
          f"{1e3 * np.percentile(without, 96):.2f} mm, with {1e3 * np.percentile(nv, 96):.2f} mm, "
          f"median z {np.median(z):.2f}")
    assert np.percentile(without, 96) > np.percentile(dlt, 96)
    assert np.percentile(nv, 96) <= 0.2 * np.percentile(dlt, 96) and np.median(nv) <= np.median(dlt)


def test_ideal_nominal_scene_keeps_its_accuracy_with_honest_covariances(nominal_dataset, tmp_path):
    """The ideal renders (true rig): p96 within 10% of the threshold gate's 0.111 mm
    (measured before this change on the same data set), covariances within a factor 3 of
    honest (the older 0.3 px floor made them 4x too large: median normalised error 0.25).
    Measured: median z 0.55, cautious: with no calibration error the camera's learnt scale
    is the detector's noise beyond the model's, independent per corner, and the square
    fit's covariance counts the scale as common to a tag's corners (tracker/fuse/noise.py);
    0.91 while it counted a quarter of it on the centre."""
    from tracker.io.poses import read_poses
    from tracker.offline.accuracy import read_gt

    from tracker.offline.track import track_dataset

    summary, _ = track_dataset(nominal_dataset, nominal_dataset / "rig_true.yaml", tmp_path / "p.jsonl", ["nview"],
                               progress=False)
    gt = read_gt(nominal_dataset / "gt.csv")
    errs, z = [], []
    for p in read_poses(summary.outputs["nview"]):
        for j in p.joints:
            d = np.array(j.position_m) - gt[(p.frame, j.name)]
            errs.append(np.linalg.norm(d))
            z.append(float(np.sqrt(d @ np.linalg.solve(np.array(j.covariance_m2), d))))
    p96 = np.percentile(errs, 96) * 1e3
    print(f"ideal nominal: nview p96 {p96:.4f} mm, median z {np.median(z):.2f}")
    assert len(errs) == 180
    assert p96 <= 1.1 * 0.111
    assert 1.538 / 3.5 < np.median(z) < 1.538 * 2


def test_rig_file_residual_scale_key(tmp_path):
    """The optional per-camera rig key residual_scale_px: written, read back, preferred by the
    noise model over the calibration RMS, and a bad value is an error naming the field."""
    from tracker.io.rig import CalibrationFileError, read_rig, rig_to_dict, write_rig

    rig = SimWorld(default_sim_settings(frames=1)).rig
    cams = dict(rig.cameras)
    c0 = cams["cam0"]
    cams["cam0"] = Camera("cam0", c0.intrinsics, c0.R, c0.t, 0.5, 0.0, 0.27)
    cams["cam1"] = cams["cam1"].with_pose(cams["cam1"].R, cams["cam1"].t, 0.4)
    path = tmp_path / "rig.yaml"
    write_rig(path, CameraRig(cams))
    back = read_rig(path)
    assert back["cam0"].residual_scale_px == 0.27 and back["cam1"].residual_scale_px is None
    model = NoiseModel.from_cameras(back.cameras, pixel_sigma_px=0.3)
    assert model.camera_scales(["cam0", "cam1", "cam2"]) == pytest.approx([0.27, 0.4 / np.sqrt(2), 0.15])
    d = rig_to_dict(back)
    d["cameras"]["cam2"]["residual_scale_px"] = -1
    import yaml

    path.write_text(yaml.safe_dump(d))
    with pytest.raises(CalibrationFileError, match=r"cameras\.cam2: residual_scale_px: expected a positive number"):
        read_rig(path)
    with pytest.raises(ValueError, match="gate\n  Input should be 'chi2' or 'threshold'"):
        FusionSettings(gate="strict")

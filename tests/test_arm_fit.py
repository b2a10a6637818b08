"""Joint angles from rendered images of a four-joint arm (real AprilTag detection, the true
rig, URDF and mounts), against the simulator's exact truth; a joint tag hidden from every
camera for 1 s comes from the chain, flagged "kinematic"."""

from __future__ import annotations

import numpy as np
import pytest

from tests.arm_data import HIDDEN, HIDE_S, angle_errors_deg, arm_sim, cached_dataset, end_effector_errors_mm, \
    occluded_sim, track
from tracker.offline.accuracy import read_gt

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    ds = cached_dataset(tmp_path_factory, "nominal", arm_sim())
    return ds, track(ds, tmp_path_factory.mktemp("arm_fit") / "poses.jsonl")


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    """The occluded set tracked twice: with arm.kinematic_joints (the hidden tag from the
    chain, in `joints`) and with the default (left out of `joints`, as the conventions ask)."""
    from tracker.io.scene import read_scene

    ds = cached_dataset(tmp_path_factory, "occluded", occluded_sim())
    arm = read_scene(ds / "scene.json").arm
    filled = track(ds, tmp_path_factory.mktemp("arm_occ") / "poses.jsonl",
                   arm=arm.model_copy(update={"kinematic_joints": True}))
    default = track(ds, tmp_path_factory.mktemp("arm_occ_default") / "poses.jsonl")
    return ds, filled, default


def test_joint_angles_and_end_effector_against_truth(nominal):
    ds, poses = nominal
    assert all(p.arm is not None for p in poses) and len(poses) == 40
    err = np.abs(angle_errors_deg(ds, poses))
    assert np.median(err) < 0.1 and np.percentile(err, 96) < 0.3, (np.median(err), np.percentile(err, 96))
    ee = end_effector_errors_mm(ds, poses)
    print(f"nominal: angle error median {np.median(err):.4f} deg, p96 {np.percentile(err, 96):.4f} deg; "
          f"end effector p96 {np.percentile(ee, 96):.4f} mm")
    assert np.percentile(ee, 96) < 1.0, np.percentile(ee, 96)
    a = poses[10].arm
    assert set(a.joint_angles_rad) == {"base_yaw", "pitch1", "pitch2", "pitch3"}
    assert a.tags_seen == ["joint1", "joint2", "joint3", "joint4"] and 0 < a.rms_px < 0.5
    assert a.end_effector.link == "tool" and len(a.end_effector.orientation_xyzw) == 4
    # the standard deviations are honest: the errors are within 3 of them (they may be generous:
    # they assume fusion's 0.3 px corner noise floor)
    std = np.degrees(np.array([[p.arm.joint_std_rad[j] for j in sorted(p.arm.joint_std_rad)] for p in poses]))
    assert np.mean(err <= 3 * std) > 0.97
    assert np.all(std < 0.5)


def test_hidden_tag_comes_from_the_chain(nominal, occluded):
    ds, poses, default = occluded
    gt = read_gt(ds / "gt.csv")
    hidden = [p for p in poses if HIDE_S[0] + 0.05 < p.timestamp < HIDE_S[1] - 0.05]
    assert len(hidden) >= 25
    errs, sig = [], []
    for p in hidden:
        j = next(j for j in p.joints if j.name == HIDDEN)
        assert j.method == "kinematic" and j.views == [], (p.frame, j.method, j.views)
        e = np.linalg.norm(np.array(j.position_m) - gt[(p.frame, HIDDEN)])
        errs.append(e)
        sig.append(np.sqrt(np.linalg.eigvalsh(np.array(j.covariance_m2)).max()))
        assert HIDDEN not in p.arm.tags_seen
    errs = np.array(errs) * 1e3
    print(f"hidden {HIDDEN}: kinematic position error median {np.median(errs):.3f} mm, max {errs.max():.3f} mm")
    assert errs.max() < 2.0, errs.max()
    assert np.mean(errs <= 3 * np.array(sig) * 1e3 + 0.05) > 0.9  # an honest covariance
    # by default the unmeasured joint is left out of `joints`, and is in the arm block's tags only
    hidden_default = [p for p in default if HIDE_S[0] + 0.05 < p.timestamp < HIDE_S[1] - 0.05]
    assert len(hidden_default) == len(hidden)
    for p in hidden_default:
        assert HIDDEN not in [j.name for j in p.joints] and HIDDEN in p.arm.tags, p.frame
    # outside the window it is measured again
    assert all(next(j for j in p.joints if j.name == HIDDEN).method == "nview" for p in poses if p.timestamp > HIDE_S[1] + 0.1)
    # the other joints: their angles and the other tags no worse than with the tag visible
    frames = {p.frame for p in hidden}
    ds0, poses0 = nominal
    vis = [p for p in poses0 if p.frame in frames]
    e_hid = np.abs(angle_errors_deg(ds, hidden))
    e_vis = np.abs(angle_errors_deg(ds0, vis))
    print("angle error (deg) median / p96 per joint, tag hidden:", np.median(e_hid, 0), np.percentile(e_hid, 96, 0),
          "visible:", np.median(e_vis, 0), np.percentile(e_vis, 96, 0))
    # pitch2 and pitch3 then rest on joint4's tag alone: less certain, and their std says so
    assert np.median(e_hid) < 0.1 and np.percentile(e_hid, 96) < 0.6, (np.median(e_hid), np.percentile(e_hid, 96))
    for joint in ("joint1", "joint2", "joint4"):
        a = [np.linalg.norm(np.array(j.position_m) - gt[(p.frame, joint)]) for p in hidden for j in p.joints if j.name == joint]
        b = [np.linalg.norm(np.array(j.position_m) - gt[(p.frame, joint)]) for p in vis for j in p.joints if j.name == joint]
        assert len(a) == len(b) == len(hidden)
        assert np.median(a) <= np.median(b) * 1.2 + 2e-5, (joint, np.median(a), np.median(b))
    # the chain's estimate of the base yaw and shoulder, which the hidden tag hardly constrains, is unchanged
    assert np.median(e_hid[:, :2]) <= np.median(e_vis[:, :2]) * 1.5 + 0.01

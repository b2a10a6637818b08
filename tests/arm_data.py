"""Simulated data sets of a rigid four-joint arm for the tests/test_arm*.py files, rendered
once per test session (on disk under pytest's base temp folder, so every arm test file
reuses them), and the truth comparisons they share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracker.sim.settings import SimArmSpec, SimOcclusion, SimSettings, default_sim_settings
from tracker.io.scene import JointSpec

JOINTS = [JointSpec(name=f"joint{k + 1}", tag_id=k + 1, size_m=0.06) for k in range(4)]
SCALE = 0.75  # 960 x 540 images (the default rig's cameras, focal lengths scaled): rendering is the slow part
HIDDEN = "joint3"  # hidden from every camera in the occluded set (a middle joint: the chain still fixes it)
HIDE_S = (0.2, 1.2)  # for 1 s


def arm_sim(**overrides) -> SimSettings:
    base = default_sim_settings(joints=JOINTS, arm=SimArmSpec(rigid_tags=True), hold_frames=4, move_frames=8,
                                n_hold_poses=5, frames=40, seed=1)
    cams = [c.model_copy(update={
        "fx_px": c.fx_px * SCALE, "fy_px": c.fy_px * SCALE,
        "cx_px": None if c.cx_px is None else (c.cx_px + 0.5) * SCALE - 0.5,
        "cy_px": None if c.cy_px is None else (c.cy_px + 0.5) * SCALE - 0.5}) for c in base.cameras]
    return SimSettings(**{**base.model_dump(), "image_size": (960, 540), "cameras": [c.model_dump() for c in cams],
                          **overrides})


def occluded_sim() -> SimSettings:
    tag = next(j.tag_id for j in JOINTS if j.name == HIDDEN)
    return arm_sim(occlusions=[SimOcclusion(camera=c, tag_id=tag, distance_m=0.4, size_m=0.09, start_s=HIDE_S[0],
                                            end_s=HIDE_S[1]) for c in ("cam0", "cam1", "cam2")])


def calib_sim() -> SimSettings:
    """A 10 s motion sampled at 5 frame sets/s: five poses, every joint swinging."""
    return arm_sim(fps=5.0, frames=50, hold_frames=2, move_frames=8, n_hold_poses=5, seed=2)


def cached_dataset(tmp_path_factory, name: str, sim: SimSettings) -> Path:
    from tracker.sim.dataset import write_dataset

    out = tmp_path_factory.getbasetemp() / "arm_data" / name
    done = out / ".complete"
    if not done.is_file():
        write_dataset(sim, out, with_calib=False, progress=False)
        done.write_text("ok\n")
    return out


def track(ds: Path, out: Path, arm=None):
    from tracker.io.poses import read_poses
    from tracker.offline.track import track_dataset

    track_dataset(ds, ds / "rig_true.yaml", out, ["nview"], progress=False, arm=arm)
    return list(read_poses(out))


def angle_errors_deg(ds: Path, poses) -> np.ndarray:
    """(F, n) signed joint-angle errors, degrees, against gt_joints.csv (frames with an arm block)."""
    from tracker.sim.urdf import read_gt_joints

    gt = read_gt_joints(ds / "gt_joints.csv")
    rows = []
    for p in poses:
        if p.arm is not None:
            rows.append([np.degrees(p.arm.joint_angles_rad[j] - gt[p.frame][j]) for j in sorted(gt[p.frame])])
    return np.array(rows)


def end_effector_errors_mm(ds: Path, poses) -> np.ndarray:
    """End-effector position errors, mm, against the exact chain at the true angles."""
    from tracker.arm.model import forward_kinematics, load_arm_model
    from tracker.io.scene import read_scene
    from tracker.sim.urdf import read_gt_joints

    gt = read_gt_joints(ds / "gt_joints.csv")
    m = load_arm_model(read_scene(ds / "scene.json"))
    out = []
    for p in poses:
        if p.arm is None:
            continue
        T, _, _ = forward_kinematics(m.chain, np.array([gt[p.frame][j] for j in m.chain.joint_names]), m.T_world_base)
        out.append(np.linalg.norm(np.array(p.arm.end_effector.position_m) - m.tip_pose(T)[:3, 3]) * 1e3)
    return np.array(out)

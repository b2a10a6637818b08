"""The arm's kinematic model: the simulator's URDF read back through yourdfpy reproduces
the simulator's exact tag poses; the Jacobians match finite differences; the fast solver
agrees with scipy's least_squares; bad arm blocks are errors naming the field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.arm_data import JOINTS, arm_sim
from tracker.arm.fit import ArmFitSettings, fit_angles, gather_observations
from tracker.arm.model import forward_kinematics, load_arm_model, point_jacobian, read_arm_file
from tracker.datatypes import FrameSet, TagDetection
from tracker.errors import ConfigError
from tracker.io.scene import SceneSpec
from tracker.sim.scene import SimWorld
from tracker.sim.urdf import sim_arm_spec, write_sim_urdf


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    sim = arm_sim()
    d = tmp_path_factory.mktemp("urdf")
    write_sim_urdf(sim, d / "arm.urdf")
    scene = sim.scene_spec().model_copy(update={"arm": sim_arm_spec(sim, str(d / "arm.urdf"))})
    return sim, scene, load_arm_model(scene), d


def test_urdf_forward_kinematics_is_the_simulators_arm(arm):
    sim, _, m, _ = arm
    world = SimWorld(sim)
    assert m.chain.joint_names == ("base_yaw", "pitch1", "pitch2", "pitch3")
    assert np.allclose(m.chain.lower, [-0.5, -0.3, -0.2, -0.3]) and np.allclose(m.chain.upper, [0.5, 0.5, 0.9, 0.6])
    worst = 0.0
    for f in range(0, sim.frames, 3):
        tr = world.truth(f)
        T, _, _ = forward_kinematics(m.chain, tr.q_rad, m.T_world_base)
        for t, tid in enumerate(m.tag_ids):
            worst = max(worst, float(np.abs(m.tag_poses(T)[t] - tr.T_world_tags[tid]).max()))
    assert worst < 1e-12


def test_point_jacobian_matches_finite_differences(arm):
    _, _, m, _ = arm
    q = np.array([0.2, 0.1, 0.5, -0.2])
    T, axes, origins = forward_kinematics(m.chain, q, m.T_world_base)
    P = m.corners_world(T)
    J = point_jacobian(m.chain, axes, origins, P, m.corner_nodes)
    h = 1e-7
    for i in range(4):
        dq = np.zeros(4)
        dq[i] = h
        num = (m.corners_world(forward_kinematics(m.chain, q + dq, m.T_world_base)[0]) - P) / h
        assert np.abs(num - J[:, :, i]).max() < 1e-6


def _synthetic_frame_set(sim, m, f: int, noise_px: float, rng) -> FrameSet:
    world = SimWorld(sim)
    tr = world.truth(f)
    dets = {}
    for cam in world.rig:
        out = []
        for t, tid in enumerate(m.tag_ids):
            T = tr.T_world_tags[tid]
            px = cam.project(m.corners_tag[t] @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, noise_px, (4, 2))
            out.append(TagDetection(cam.name, f, tid, px, px.mean(axis=0)))
        dets[cam.name] = out
    return FrameSet(f, f / sim.fps, dets)


def test_fast_solver_agrees_with_scipy_least_squares(arm):
    sim, _, m, _ = arm
    rng = np.random.default_rng(3)
    rig = SimWorld(sim).rig
    for f in (5, 17, 30):
        obs = gather_observations(_synthetic_frame_set(sim, m, f, 0.2, rng), m, rig.cameras, 0.3)
        # an outlier corner, which the robust loss must handle the same way in both
        obs.uv[3] += 6.0
        q0 = SimWorld(sim).truth(f).q_rad + 0.05
        a = fit_angles(m, obs, q0, q0, ArmFitSettings(), solver="gn")
        b = fit_angles(m, obs, q0, q0, ArmFitSettings(), solver="scipy")
        assert np.abs(a.q - b.q).max() < 2e-6
        assert np.abs(a.q - SimWorld(sim).truth(f).q_rad).max() < np.radians(0.6)  # 0.2 px noise, 960 x 540
        assert np.allclose(a.cov, b.cov, rtol=1e-3, atol=1e-12)


def test_bad_arm_blocks_name_the_field(arm, tmp_path):
    sim, scene, _, d = arm
    good = scene.model_dump()
    bad = json.loads(json.dumps(good))
    bad["arm"]["tags"]["joint9"] = bad["arm"]["tags"]["joint1"]
    with pytest.raises(ValueError, match=r"arm\.tags: \['joint9'\] are not joints"):
        SceneSpec.model_validate(bad)
    bad = json.loads(json.dumps(good))
    bad["arm"]["tags"]["joint2"]["T_link_tag"][0][0] = 2.0
    with pytest.raises(ValueError, match="T_link_tag: the upper-left 3x3 block is not a rotation"):
        SceneSpec.model_validate(bad)
    bad = json.loads(json.dumps(good))
    bad["arm"]["tags"]["joint2"]["link"] = "forearm"
    with pytest.raises(ConfigError, match=r"arm\.tags\.joint2\.link: 'forearm' is not a link of arm\.urdf"):
        load_arm_model(SceneSpec.model_validate(bad))
    bad = json.loads(json.dumps(good))
    bad["arm"]["urdf"] = str(d / "missing.urdf")
    with pytest.raises(ConfigError, match=r"arm\.urdf: file not found"):
        load_arm_model(SceneSpec.model_validate(bad))
    bad = json.loads(json.dumps(good))
    bad["arm"]["base_link"] = "link2"
    with pytest.raises(ConfigError, match=r"arm\.tags\.joint1\.link: link 'link0' is not below base_link 'link2'"):
        load_arm_model(SceneSpec.model_validate(bad))
    (tmp_path / "arm.json").write_text(json.dumps({"arm": {**good["arm"], "prior_sigma_rad": -1}}))
    with pytest.raises(ConfigError, match=r"arm\.json: prior_sigma_rad: Input should be greater than 0"):
        read_arm_file(tmp_path / "arm.json")
    with pytest.raises(ValueError, match="rigid_tags"):
        write_sim_urdf(arm_sim(arm={"rigid_tags": False}), tmp_path / "x.urdf")


def test_dataset_has_urdf_mounts_and_joint_truth(tmp_path):
    from tracker.io.scene import read_scene
    from tracker.sim.dataset import write_dataset
    from tracker.sim.urdf import read_gt_joints

    sim = arm_sim(frames=2, image_size=(320, 180))
    write_dataset(sim, tmp_path, with_calib=False, progress=False)
    scene = read_scene(tmp_path / "scene.json")
    assert json.loads((tmp_path / "scene.json").read_text())["arm"]["urdf"] == "arm/arm.urdf"  # relative, as written
    assert scene.arm.urdf == str((tmp_path / "arm" / "arm.urdf").resolve())
    assert sorted(scene.arm.tags) == [j.name for j in JOINTS]
    gt = read_gt_joints(tmp_path / "gt_joints.csv")
    world = SimWorld(sim)
    assert (tmp_path / "gt_joints.csv").read_text().splitlines()[0] == "frame,timestamp_s,joint,angle_rad"
    for f in (0, 1):
        assert np.allclose([gt[f][j] for j in ("base_yaw", "pitch1", "pitch2", "pitch3")], world.truth(f).q_rad)
    m = load_arm_model(scene)
    T, _, _ = forward_kinematics(m.chain, world.truth(1).q_rad, m.T_world_base)
    assert np.allclose(m.tag_poses(T)[2], world.truth(1).T_world_tags[3], atol=1e-9)


def test_unseen_tag_from_the_chain_or_only_in_the_arm_block(arm):
    from tracker.arm.fit import ArmFitter

    sim, _, m, _ = arm
    world = SimWorld(sim)
    fs = _synthetic_frame_set(sim, m, 12, 0.1, np.random.default_rng(2))
    fs = FrameSet(fs.frame, fs.timestamp, {c: [d for d in ds if d.tag_id != 3] for c, ds in fs.detections.items()})
    block, filled = ArmFitter(m, world.rig.cameras, ArmFitSettings(kinematic_joints=True)).fit(fs, [])
    assert [e.method for e in filled] == ["kinematic"] * 4  # fusion measured nothing here: all four from the chain
    e = next(e for e in filled if e.tag_id == 3)
    assert e.views == () and np.linalg.norm(e.position_w - world.truth(12).T_world_tags[3][:3, 3]) < 1e-3
    assert block["tags_seen"] == ["joint1", "joint2", "joint4"]
    block, filled = ArmFitter(m, world.rig.cameras, ArmFitSettings(kinematic_joints=False)).fit(fs, [])
    assert filled == [] and np.allclose(block["tags"]["joint3"]["position_m"], e.position_w, atol=1e-9)

"""Mount and base calibration (`armtrack calibrate arm`) from a rendered 10 s motion of the
four-joint arm, starting from a nominal arm block off by ~1 cm and a few degrees; then the
joint angles of another session with the calibrated block (`armtrack track --arm`)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.arm_data import angle_errors_deg, arm_sim, cached_dataset, calib_sim, end_effector_errors_mm
from tracker.cli import main
from tracker.geometry.transforms import make_transform, rotation_angle_deg, rotvec_to_matrix
from tracker.io.poses import read_poses
from tracker.io.scene import read_scene, write_scene

pytestmark = pytest.mark.slow


def _perturbed(arm, rng):
    def p(T, dt_m, dr_rad):
        T = np.array(T)
        return make_transform(rotvec_to_matrix(rng.normal(0, dr_rad, 3)) @ T[:3, :3],
                              T[:3, 3] + rng.normal(0, dt_m, 3)).tolist()

    return arm.model_copy(update={
        "T_world_base": p(arm.T_world_base, 0.01, 0.05),
        "tags": {n: m.model_copy(update={"T_link_tag": p(m.T_link_tag, 0.006, 0.05)}) for n, m in arm.tags.items()}})


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    src = cached_dataset(tmp_path_factory, "calib", calib_sim())
    ds = tmp_path_factory.mktemp("arm_calib_ds")
    (ds / "frames").symlink_to(src / "frames")
    shutil.copytree(src / "arm", ds / "arm")
    shutil.copy(src / "rig_true.yaml", ds / "rig.yaml")
    true = read_scene(src / "scene.json")
    nominal = true.model_copy(update={"arm": _perturbed(true.arm, np.random.default_rng(7)).model_copy(
        update={"urdf": "arm/arm.urdf"})})
    write_scene(ds / "scene.json", nominal)
    # the robot's encoder readings, here its true angles (gt_joints.csv has their format)
    shutil.copy(src / "gt_joints.csv", ds / "encoders.csv")
    assert main(["calibrate", "arm", "--dataset", str(ds), "--joints", str(ds / "encoders.csv"), "--quiet"]) == 0
    return true.arm, read_scene(ds / "scene.json").arm, json.loads((ds / "arm.json").read_text()), ds


def test_base_and_mounts_within_bounds(calibrated):
    true, nominal, doc, ds = calibrated
    Tb, Te, Tn = np.array(true.T_world_base), np.array(doc["arm"]["T_world_base"]), np.array(nominal.T_world_base)
    assert np.linalg.norm(Tn[:3, 3] - Tb[:3, 3]) > 0.005  # the start was off
    print(f"base error {np.linalg.norm(Te[:3, 3] - Tb[:3, 3]) * 1e3:.3f} mm, "
          f"{rotation_angle_deg(Te[:3, :3], Tb[:3, :3]):.4f} deg")
    assert np.linalg.norm(Te[:3, 3] - Tb[:3, 3]) < 1e-3
    assert rotation_angle_deg(Te[:3, :3], Tb[:3, :3]) < 0.1
    for name, m in true.tags.items():
        T, E = np.array(m.T_link_tag), np.array(doc["arm"]["tags"][name]["T_link_tag"])
        print(f"{name} mount error {np.linalg.norm(E[:3, 3] - T[:3, 3]) * 1e3:.3f} mm, "
              f"{rotation_angle_deg(E[:3, :3], T[:3, :3]):.4f} deg")
        assert np.linalg.norm(E[:3, 3] - T[:3, 3]) < 1e-3, name
        # the reported uncertainty covers the error
        std = np.linalg.norm(doc["std"][name]["position_mm"]) * 1e-3
        assert np.linalg.norm(E[:3, 3] - T[:3, 3]) < 3 * std + 1e-4, name
    assert doc["fit"]["frame_sets"] >= 45 and doc["fit"]["rms_px"] < 0.3
    assert doc["arm"]["urdf"] == "arm/arm.urdf"
    assert (ds / "arm.report.md").read_text().startswith("# Arm calibration")


def test_joint_angles_with_the_calibrated_mounts(calibrated, tmp_path_factory):
    *_, ds = calibrated
    session = cached_dataset(tmp_path_factory, "nominal", arm_sim())
    out = tmp_path_factory.mktemp("arm_calib_track") / "poses.jsonl"
    assert main(["track", "--dataset", str(session), "--rig", str(session / "rig_true.yaml"), "--out", str(out),
                 "--arm", str(ds / "arm.json"), "--quiet"]) == 0
    poses = list(read_poses(out))
    err = np.abs(angle_errors_deg(session, poses))
    assert len(err) == len(poses) == 40
    print(f"calibrated mounts: angle error median {np.median(err):.4f} deg, p96 {np.percentile(err, 96):.4f} deg")
    assert np.median(err) < 0.1 and np.percentile(err, 96) < 0.3, (np.median(err), np.percentile(err, 96))
    assert np.percentile(end_effector_errors_mm(session, poses), 96) < 1.0


def test_arm_calibration_errors_are_one_line(calibrated, tmp_path, capsys):
    *_, ds = calibrated
    scene = read_scene(ds / "scene.json")
    write_scene(tmp_path / "scene.json", scene.model_copy(update={"arm": None}))
    shutil.copy(ds / "rig.yaml", tmp_path / "rig.yaml")
    assert main(["calibrate", "arm", "--dataset", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "scene.json: no 'arm' block" in err and len(err.splitlines()) == 1


def test_zero_offsets_from_encoder_readings(calibrated, tmp_path):
    """Encoders that read 0.6 degrees low on pitch1 and 0.4 high on pitch2: `--zero-offsets`
    finds both (base_yaw's and the last joint's zeros are not observable, see calibration/arm.py)."""
    *_, ds = calibrated
    off = {"pitch1": np.radians(0.6), "pitch2": -np.radians(0.4)}
    lines = (ds / "encoders.csv").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        f, t, j, a = line.split(",")
        out.append(f"{f},{t},{j},{float(a) - off.get(j, 0.0):.9f}")
    (tmp_path / "enc.csv").write_text("\n".join(out) + "\n")
    assert main(["calibrate", "arm", "--dataset", str(ds), "--joints", str(tmp_path / "enc.csv"), "--zero-offsets",
                 "--out", str(tmp_path / "arm.json"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "arm.json").read_text())
    for j, v in off.items():
        assert abs(np.degrees(doc["zero_offsets_rad"][j] - v)) < 0.05, (j, doc["zero_offsets_rad"][j], v)

"""ISO 9283 report (`armtrack report --commanded`) on a simulated robot with a known accuracy
error (0.5 mm per pose) and repeatability (0.05 mm), 5 poses x 30 cycles.

The poses file holds the robot's exact attained end-effector positions and joint angles
(tracker/sim/robot.py), not camera measurements: rendering 150 holds would cost minutes,
and the camera's own error is measured elsewhere (tests/test_arm_fit.py: end effector p96
~0.1 mm per frame set, which averaging over a hold lowers). The numbers compared here are
computed by the report code from that file; the truth is the simulator's construction."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from tests.arm_data import arm_sim
from tracker.arm.model import load_arm_model
from tracker.cli import main
from tracker.errors import DataError
from tracker.io.poses import PosesFrame, PosesWriter, read_poses
from tracker.io.scene import write_scene
from tracker.offline.iso9283 import build_iso_report
from tracker.sim.robot import RobotSpec, run_robot, tip_position
from tracker.sim.scene import Trajectory
from tracker.sim.urdf import sim_arm_spec, write_sim_urdf

FPS = 10.0


def tip_pose(model, q):
    from tracker.arm.model import forward_kinematics

    T, _, _ = forward_kinematics(model.chain, q, model.T_world_base)
    return model.tip_pose(T)
HOLD, MOVE = 4, 2  # frames per hold and per move between poses
ENCODER_OFFSET = {"pitch2": 0.002}  # rad the encoder reads low on pitch2


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    d = tmp_path_factory.mktemp("iso_arm")
    sim = arm_sim(n_hold_poses=5)
    write_sim_urdf(sim, d / "arm" / "arm.urdf")
    scene = sim.scene_spec().model_copy(update={"arm": sim_arm_spec(sim, "arm/arm.urdf")})
    write_scene(d / "scene.json", scene)
    model = load_arm_model(scene.with_arm_paths(d))
    return d, model, Trajectory(sim).poses[:5, :4]


def _session(d, model, q_c, run, names, commanded_in_joints=(0, 2)):
    """poses.jsonl (one poses object per frame: the arm block at the attained pose during
    holds, interpolated between them), commanded.yaml, encoders.csv."""
    frames, holds = [], {p: [] for p in range(len(q_c))}
    q_prev = x_prev = None
    for c, p in run.sequence:
        q, x = run.q_attained[c, p], run.x_attained[c, p]
        if q_prev is not None:
            for k in range(1, MOVE + 1):
                s = k / (MOVE + 1)
                frames.append(((1 - s) * q_prev + s * q, (1 - s) * x_prev + s * x))
        t0 = len(frames) / FPS
        frames += [(q, x)] * HOLD
        holds[p].append([t0, (len(frames) - 1) / FPS])
        q_prev, x_prev = q, x
    with PosesWriter(d / "poses.jsonl") as w:
        for f, (q, x) in enumerate(frames):
            quat = Rotation.from_matrix(tip_pose(model, q)[:3, :3]).as_quat()
            arm = {"joint_angles_rad": {n: float(v) for n, v in zip(names, q)},
                   "joint_std_rad": {n: 1e-4 for n in names}, "rms_px": 0.1, "corners": 0, "tags_seen": [],
                   "end_effector": {"link": "tool", "position_m": [float(v) for v in x],
                                    "orientation_xyzw": [round(float(v), 9) for v in quat],
                                    "covariance_m2": np.zeros((3, 3)).tolist(), "orientation_std_rad": [0.0] * 3},
                   "tags": {}}
            w.write(PosesFrame(frame=f, timestamp=f / FPS, joints=[], arm=arm))
    cmd = {"units": "mm", "poses": []}
    for p in range(len(q_c)):
        entry = {"name": f"P{p + 1}", "holds": holds[p]}
        if p in commanded_in_joints:
            entry["joint_angles_rad"] = {n: float(v) for n, v in zip(names, q_c[p])}
        else:
            entry["position_m"] = [float(v) * 1e3 for v in run.x_commanded[p]]  # units: mm
        cmd["poses"].append(entry)
    (d / "commanded.yaml").write_text(yaml.safe_dump(cmd))
    with open(d / "encoders.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["frame", "timestamp_s", "joint", "angle_rad"])
        for f, (q, _) in enumerate(frames):
            for n, v in zip(names, q):
                wr.writerow([f, f / FPS, n, v + ENCODER_OFFSET.get(n, 0.0)])


def test_ap_and_rp_of_a_known_robot(arm, tmp_path):
    d, model, q_c = arm
    run = run_robot(model, q_c, 30, RobotSpec(bias_m=0.5e-3, repeatability_m=0.05e-3, seed=3))
    assert np.allclose([tip_position(model, q) for q in run.q_attained[7]], run.x_attained[7], atol=1e-12)
    _session(tmp_path, model, q_c, run, list(model.chain.joint_names))
    out = tmp_path / "report"
    assert main(["report", "--poses", str(tmp_path / "poses.jsonl"), "--commanded", str(tmp_path / "commanded.yaml"),
                 "--encoders", str(tmp_path / "encoders.csv"), "--arm", str(d / "scene.json"),
                 "--out", str(out)]) == 0
    doc = json.loads((out / "iso9283.json").read_text())
    assert [p["pose"] for p in doc["poses"]] == ["P1", "P2", "P3", "P4", "P5"] and doc["warnings"] == []
    print("AP (mm):", [round(p["AP_mm"], 4) for p in doc["poses"]], "RP (mm):", [round(p["RP_mm"], 4) for p in doc["poses"]])
    for p in doc["poses"]:
        assert p["cycles"] == 30
        assert abs(p["AP_mm"] - 0.5) < 0.05, (p["pose"], p["AP_mm"])
        assert abs(p["RP_mm"] - 0.05) < 0.005, (p["pose"], p["RP_mm"])
    # orientation, for the poses commanded in joint angles (P1, P3): from the simulator's exact rotations
    for k in (0, 2):
        Rc = tip_pose(model, q_c[k])[:3, :3]
        d = np.degrees([Rotation.from_matrix(Rc.T @ tip_pose(model, run.q_attained[c, k])[:3, :3]).as_rotvec()
                        for c in range(30)])
        res = doc["poses"][k]
        assert np.allclose(res["AP_abc_deg"], d.mean(axis=0), atol=1e-4)
        assert np.allclose(res["RP_abc_deg"], 3 * d.std(axis=0, ddof=1), atol=1e-4)
        assert max(res["RP_abc_deg"]) > 1e-3  # the cycles did turn the tool
    assert "AP_abc_deg" not in doc["poses"][1]  # commanded by position alone: no orientation to compare
    # the per-joint difference to the encoders: the offset they were given, nothing else
    enc = doc["encoders"]
    assert abs(enc["pitch2"]["mean_deg"] + np.degrees(0.002)) < 1e-6
    assert all(abs(enc[j]["max_abs_deg"]) < 1e-6 for j in ("base_yaw", "pitch1", "pitch3"))
    md = (out / "iso9283.md").read_text()
    assert "| P3 | 30 |" in md and "RP (mm)" in md
    assert all((out / f"iso9283_P{k}.png").stat().st_size > 5000 for k in range(1, 6))


def test_multi_directional_variation(arm, tmp_path):
    d, model, q_c = arm
    k = 0.1e-3
    run = run_robot(model, q_c, 30, RobotSpec(bias_m=0.3e-3, repeatability_m=0.02e-3, backlash_m=k, seed=5),
                    reverse_every=2)
    _session(tmp_path, model, q_c, run, list(model.chain.joint_names), commanded_in_joints=())
    out = tmp_path / "report"
    assert main(["report", "--poses", str(tmp_path / "poses.jsonl"), "--commanded", str(tmp_path / "commanded.yaml"),
                 "--out", str(out)]) == 0
    doc = json.loads((out / "iso9283.json").read_text())
    for p, res in enumerate(doc["poses"]):
        # the directions the simulator approached this pose from, and the backlash along them
        prevs = sorted({b for (c, q), b in run.approach_from.items() if q == p})
        u = [np.zeros(3) if b < 0 else (run.x_commanded[p] - run.x_commanded[b]) / np.linalg.norm(
            run.x_commanded[p] - run.x_commanded[b]) for b in prevs]
        expected = max(np.linalg.norm(k * (a - b)) for i, a in enumerate(u) for b in u[i + 1:]) * 1e3
        assert res["approach_directions"] == len(prevs) >= 2
        assert abs(res["vAP_mm"] - expected) < 0.1 * expected + 0.01, (res["pose"], res["vAP_mm"], expected)


def test_bad_commanded_file_is_one_line(arm, tmp_path, capsys):
    d, model, q_c = arm
    run = run_robot(model, q_c[:2], 3, RobotSpec(seed=1))
    _session(tmp_path, model, q_c[:2], run, list(model.chain.joint_names))
    (tmp_path / "bad.yaml").write_text("poses:\n  - {name: P1, position_m: [1, 2], holds: [[0, 1]]}\n")
    assert main(["report", "--poses", str(tmp_path / "poses.jsonl"), "--commanded", str(tmp_path / "bad.yaml"),
                 "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.yaml: poses[0].position_m: expected [x, y, z]" in err and len(err.splitlines()) == 1
    # joint-angle commands need the arm's URDF
    assert main(["report", "--poses", str(tmp_path / "poses.jsonl"), "--commanded", str(tmp_path / "commanded.yaml"),
                 "--out", str(tmp_path / "r")]) == 2
    assert "given in joint angles; the arm's URDF is needed (--arm)" in capsys.readouterr().err


def test_holds_given_in_frames_equal_holds_in_seconds(arm, tmp_path):
    """`frames: [[f0, f1], ...]` holds are read against the poses' own frame numbers and
    timestamps (README's form; it failed with 'the frame rate is unknown' before): the same
    report as the holds in seconds, and a hold beyond the poses' frames is one line."""
    d, model, q_c = arm
    run = run_robot(model, q_c, 3, RobotSpec(bias_m=0.5e-3, repeatability_m=0.05e-3, seed=4))
    _session(tmp_path, model, q_c, run, list(model.chain.joint_names))
    cmd = yaml.safe_load((tmp_path / "commanded.yaml").read_text())
    for p in cmd["poses"]:
        p["frames"] = [[round(a * FPS), round(b * FPS)] for a, b in p.pop("holds")]
    (tmp_path / "frames.yaml").write_text(yaml.safe_dump(cmd))
    docs = {}
    for name in ("commanded", "frames"):
        out = tmp_path / f"report_{name}"
        assert main(["report", "--poses", str(tmp_path / "poses.jsonl"), "--commanded", str(tmp_path / f"{name}.yaml"),
                     "--arm", str(d / "scene.json"), "--out", str(out)]) == 0
        doc = json.loads((out / "iso9283.json").read_text())
        docs[name] = doc["poses"]
        # three cycles: RP is flagged, in the JSON and the Markdown (ISO 9283 asks for 30)
        assert doc["warnings"] == [f"pose P{k}: RP from 3 cycles (ISO 9283 asks for 30): its S_l, and so RP, is uncertain"
                                   for k in range(1, 6)]
        assert "**Warning**: pose P1: RP from 3 cycles" in (out / "iso9283.md").read_text()
    assert [p["cycles"] for p in docs["frames"]] == [3] * 5
    assert [p["AP_mm"] for p in docs["frames"]] == [p["AP_mm"] for p in docs["commanded"]]
    assert [p["RP_mm"] for p in docs["frames"]] == [p["RP_mm"] for p in docs["commanded"]]
    cmd["poses"][0]["frames"] = [[10000, 10010]]
    (tmp_path / "late.yaml").write_text(yaml.safe_dump(cmd))
    with pytest.raises(DataError, match=r"poses\[0\]\.frames: no hold within the poses' frames 0\.\."):
        build_iso_report(list(read_poses(tmp_path / "poses.jsonl")), tmp_path / "late.yaml", tmp_path / "late")

"""Accuracy on rendered images against the simulator's exact truth (true camera parameters)."""

import json

import numpy as np
import pytest

from tracker.sim.settings import default_sim_settings
from tracker.io.poses import read_poses
from tracker.offline.accuracy import error_stats_mm, position_errors, read_gt
from tracker.offline.track import track_dataset
from tracker.sim.dataset import write_dataset


@pytest.fixture(scope="module")
def nominal_tracked(nominal_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "poses.jsonl"
    summary, _ = track_dataset(nominal_dataset, nominal_dataset / "rig_true.yaml", out,
                               ["nview", "pairwise_centroid"], progress=False)
    gt = read_gt(nominal_dataset / "gt.csv")
    res = {}
    for m, p in summary.outputs.items():
        errs = position_errors(list(read_poses(p)), gt)
        res[m] = (errs, error_stats_mm(np.concatenate(list(errs.values()))))
    return summary, res


def test_nominal_nview_accuracy(nominal_tracked):
    summary, res = nominal_tracked
    _, s = res["nview"]
    print("nview", s, "pairwise_centroid", res["pairwise_centroid"][1])
    assert s["n"] == 60 * 3  # every joint in every frame set
    # measured (seeded renders, the same on every run): median 0.048 mm, p96 0.112 mm, max 0.148
    # mm; was < 1 mm and < 3 mm
    assert s["median_mm"] < 0.1
    assert s["p96_mm"] < 0.25


def test_nview_at_least_as_accurate_as_the_paper(nominal_tracked):
    _, res = nominal_tracked
    nv, pc = res["nview"][1], res["pairwise_centroid"][1]
    assert pc["n"] == nv["n"]
    assert nv["median_mm"] <= pc["median_mm"]
    assert nv["p96_mm"] <= pc["p96_mm"]


def test_poses_lines_follow_the_conventions(nominal_tracked, nominal_dataset):
    summary, _ = nominal_tracked
    lines = summary.outputs["nview"].read_text().splitlines()
    assert len(lines) == 60
    first = json.loads(lines[0])
    assert first["frame"] == 0 and first["timestamp"] == 0.0
    assert json.loads(lines[3])["timestamp"] == pytest.approx(3 / 30.0, abs=1e-6)
    j = first["joints"][0]
    assert set(j) >= {"name", "tag_id", "position_m", "views", "reprojection_error_px", "method"}
    assert [x["name"] for x in first["joints"]] == ["joint1", "joint2", "joint3"]
    assert j["method"] == "nview" and j["views"] == ["cam0", "cam1", "cam2"]
    assert len(j["covariance_m2"]) == 3 and len(j["orientation_xyzw"]) == 4


def test_orientation_matches_truth(nominal_dataset, nominal_tracked):
    from scipy.spatial.transform import Rotation

    from tracker.sim.scene import SimWorld

    summary, _ = nominal_tracked
    world = SimWorld(default_sim_settings(frames=60, seed=1))
    angles = []
    for p in read_poses(summary.outputs["nview"]):
        T = world.truth(p.frame).T_world_tags
        for j in p.joints:
            R_est = Rotation.from_quat(j.orientation_xyzw)
            angles.append(np.degrees((R_est.inv() * Rotation.from_matrix(T[j.tag_id][:3, :3])).magnitude()))
    assert np.median(angles) < 1.0


def test_occlusion_scene_reports_the_right_methods(tmp_path):
    """joint1: hidden from every camera -> absent; joint2: hidden from cam1 -> two views;
    joint3: hidden from cam1 and cam2 -> one view, mono."""
    occ = [{"camera": c, "tag_id": 1} for c in ("cam0", "cam1", "cam2")]
    occ += [{"camera": "cam1", "tag_id": 2}, {"camera": "cam1", "tag_id": 3}, {"camera": "cam2", "tag_id": 3}]
    sim = default_sim_settings(frames=8, seed=2, occlusions=occ)
    write_dataset(sim, tmp_path, with_calib=False, progress=False)
    summary, _ = track_dataset(tmp_path, tmp_path / "rig_true.yaml", tmp_path / "p.jsonl", ["nview", "pairwise_centroid"],
                               progress=False)
    gt = read_gt(tmp_path / "gt.csv")
    for m in ("nview", "pairwise_centroid"):
        frames = list(read_poses(summary.outputs[m]))
        assert len(frames) == 8
        for p in frames:
            by = {j.name: j for j in p.joints}
            assert "joint1" not in by
            assert by["joint2"].method == m and sorted(by["joint2"].views) == ["cam0", "cam2"]
            assert by["joint3"].method == "mono" and by["joint3"].views == ["cam0"]
            # measured max 0.131 mm (nview) / 0.174 mm (pairwise_centroid), mono 4.03 mm (median 3.04,
            # its sigma up to 24 mm along the ray); were 3 mm and 30 mm
            assert np.linalg.norm(np.array(by["joint2"].position_m) - gt[(p.frame, "joint2")]) < 0.00035
            assert np.linalg.norm(np.array(by["joint3"].position_m) - gt[(p.frame, "joint3")]) < 0.008

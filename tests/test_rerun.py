"""Rerun recordings, read back through Rerun's own reader (not by trusting the logger)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from live_helpers import serve_cache_args
from rerun.chunk import RrdReader

BIN = Path(sys.executable).parent / "armtrack"


def read_rrd(path):
    """entity path -> list of record batches."""
    out = {}
    for ch in RrdReader(path).stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def points_by_frame(batches, column="Points3D:positions"):
    """frame -> the first point (Points3D) or the value vector (Scalars) logged at it."""
    rows = {}
    for rb in batches:
        if column not in rb.schema.names:
            continue
        frames = rb.column("frame").to_pylist()
        for f, pts in zip(frames, rb.column(column).to_pylist()):
            if pts:
                rows[f] = np.array(pts[0] if column.startswith("Points3D") else pts)
    return rows


def test_offline_track_recording_matches_json_lines(nominal_dataset, tmp_path):
    rrd = tmp_path / "track.rrd"
    r = subprocess.run([str(BIN), "track", "--dataset", nominal_dataset, "--rig", nominal_dataset / "rig_true.yaml",
                        "--out", tmp_path / "p.jsonl", "--quiet", "--rerun", "save", rrd],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    data = read_rrd(rrd)
    for cam in ("cam0", "cam1", "cam2"):
        assert f"/world/cameras/{cam}" in data and f"/world/cameras/{cam}/image" in data
        assert f"/world/cameras/{cam}/image/tags" in data
    lines = [json.loads(x) for x in (tmp_path / "p.jsonl").read_text().splitlines()]
    for j in ("joint1", "joint2", "joint3"):
        logged = points_by_frame(data[f"/world/joints/{j}"])
        assert len(logged) == len(lines) == 60  # one logged frame set per JSON line
        truth = points_by_frame(data[f"/world/truth/{j}"])
        assert len(truth) == 60
        errors_m = []
        for line in lines[::7]:
            pos = next(x["position_m"] for x in line["joints"] if x["name"] == j)
            assert np.allclose(logged[line["frame"]], pos, atol=1e-6)  # stored as float32
            errors_m.append(float(np.linalg.norm(truth[line["frame"]] - np.array(pos))))
        print(f"{j}: logged truth to the poses, max {1e3 * max(errors_m):.3f} mm")
        # measured max 0.078 / 0.102 / 0.148 mm (joint1-3; test_sim_accuracy's data set); was < 3 mm
        assert max(errors_m) < 0.0003
    assert "/world/arm" in data and "/plots/joint1/quality" in data
    plotted = points_by_frame(data["/plots/joint1/position_m"], column="Scalars:scalars")
    assert len(plotted) == 60  # plots are sent in columns: every frame set is there
    line = lines[30]
    pos = next(x["position_m"] for x in line["joints"] if x["name"] == "joint1")
    assert np.allclose(plotted[line["frame"]], pos, atol=1e-6)


@pytest.mark.slow
def test_live_demo_recording_matches_its_poses_record(tmp_path):
    rrd = tmp_path / "demo.rrd"
    rec = tmp_path / "rec"
    cfg = tmp_path / "sim.yaml"
    src = (Path(__file__).resolve().parents[1] / "configs" / "sim.yaml").read_text()
    cfg.write_text(src.replace("frames: 120 ", "frames: 10 "))  # the serve tests' config: frames from the cache
    # a count of frame sets, not a duration: on a busy machine the cameras take seconds to come up
    r = subprocess.run([str(BIN), "demo", "--config", cfg, "--frame-sets", "70", "--rerun", "save", rrd, "--record", rec,
                        "--rerun-images", *serve_cache_args()],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"rerun {rrd}" in r.stdout
    lines = [json.loads(x) for x in (rec / "poses.jsonl").read_text().splitlines()]
    assert len(lines) > 60
    data = read_rrd(rrd)
    logged = points_by_frame(data["/world/joints/joint2"])
    measured = {x["frame"]: x for x in lines if any(j["name"] == "joint2" for j in x["joints"])}
    assert set(logged) == set(measured)
    images = [rb for rb in data["/world/cameras/cam1/image"] if any("EncodedImage" in n for n in rb.schema.names)]
    assert images, "camera images were asked for (--rerun-images) but not logged"
    f = sorted(measured)[len(measured) // 2]
    pos = next(j["position_m"] for j in measured[f]["joints"] if j["name"] == "joint2")
    assert np.allclose(logged[f], pos, atol=1e-6)


def test_a_saved_recording_rotates_at_its_size_cap(tmp_path):
    """--rerun save with a cap (the demo's default 200 MB; it grew ~0.9 GB an hour): once the
    file reaches the cap it becomes FILE.1.rrd and FILE starts again with the static scene;
    disk use stays under ~2 caps and the two files hold consecutive frame sets, every one of
    the newest part."""
    from tracker.datatypes import JointEstimate
    from tracker.io.poses import poses_frame
    from tracker.io.rerun_log import RerunLogger
    from tracker.sim.scene import SimWorld
    from tracker.sim.settings import default_sim_settings

    world = SimWorld(default_sim_settings(frames=20))
    path, cap = tmp_path / "r.rrd", 300_000
    logger = RerunLogger(world.rig, world.sim.scene_spec(), "save", str(path), max_bytes=cap)
    for k in range(915):  # not a multiple of 30: the newest part holds frame sets
        c = world.true_centers(k % 20)
        est = [JointEstimate(j.name, j.tag_id, c[j.tag_id], ("cam0", "cam1"), 0.1, "nview", np.eye(3) * 1e-8)
               for j in world.sim.joints]
        logger.log_frame_set(None, poses_frame(k, k / 30, est))
    logger.close()
    older = path.with_suffix(".1.rrd")
    # measured: 6 rotations; the parts 0.3-0.4 MB (size checked every 30 frame sets, ~3.5 kB each here)
    assert logger.rotations >= 3 and older.stat().st_size < 2 * cap and path.stat().st_size < 2 * cap
    new, old = read_rrd(path), read_rrd(older)
    assert "/world/axes" in new and "/world/cameras/cam0" in new  # the static scene, again
    f_new = sorted(points_by_frame(new["/world/joints/joint1"]))
    f_old = sorted(points_by_frame(old["/world/joints/joint1"]))
    assert f_new[-1] == 914 and f_new == list(range(f_new[0], 915)) and f_old[-1] == f_new[0] - 1

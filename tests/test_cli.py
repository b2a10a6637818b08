"""The armtrack command as a user runs it (a real subprocess)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent / "armtrack"


def run(*args, cwd=None):
    return subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_lists_every_subcommand():
    r = run("--help")
    assert r.returncode == 0
    for cmd in ("sim", "track", "calibrate", "serve", "demo", "watch", "report"):
        assert cmd in r.stdout


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """`armtrack sim` of 6 frame sets (its result, the data set), run once for this file's tests."""
    ds = tmp_path_factory.mktemp("cli_sim") / "ds"
    return run("sim", "--out", ds, "--frames", 6, "--no-calib"), ds


def _copy_of(simulated, tmp_path) -> Path:
    """The simulated data set, copied for a test that spoils it."""
    r, ds = simulated
    assert r.returncode == 0, r.stderr
    return Path(shutil.copytree(ds, tmp_path / "ds"))


def test_sim_then_track_prints_error_against_truth(simulated, tmp_path):
    r, ds = simulated
    assert r.returncode == 0, r.stderr
    assert (ds / "scene.json").is_file() and (ds / "gt.csv").is_file()
    assert len(list((ds / "frames" / "cam0").glob("*.png"))) == 6
    r = run("track", "--dataset", ds, "--rig", ds / "rig_true.yaml", "--out", tmp_path / "p.jsonl", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "6 frame sets" in r.stdout and "error vs truth: median" in r.stdout and "mm" in r.stdout
    lines = (tmp_path / "p.jsonl").read_text().splitlines()
    assert [json.loads(x)["frame"] for x in lines] == list(range(6))


def test_track_skips_an_unreadable_frame_and_goes_on(simulated, tmp_path):
    _copy_of(simulated, tmp_path)
    bad = tmp_path / "ds" / "frames" / "cam1" / "000002.png"
    bad.write_bytes(b"not a png")
    r = run("track", "--dataset", tmp_path / "ds", "--rig", tmp_path / "ds" / "rig_true.yaml", "--out", tmp_path / "p.jsonl",
            "--quiet")
    assert r.returncode == 0, r.stderr
    assert "000002.png: unreadable image, skipped" in r.stderr
    frames = [json.loads(x) for x in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert len(frames) == 6
    assert frames[2]["missing_cameras"] == ["cam1"] and all("cam1" not in j["views"] for j in frames[2]["joints"])
    assert len(frames[2]["joints"]) == 3


def test_user_errors_are_one_clear_line(tmp_path):
    r = run("track", "--dataset", tmp_path, "--rig", tmp_path / "rig.yaml", "--out", tmp_path / "p.jsonl")
    assert r.returncode == 2 and "scene.json: scene file not found" in r.stderr and "Traceback" not in r.stderr
    r = run("track", "--dataset", tmp_path, "--out", tmp_path / "p.jsonl", "--method", "centroid")
    assert r.returncode == 2 and "--method: expected" in r.stderr
    # a Rerun file that cannot be written is said before the service starts (Rerun itself only warns)
    r = run("serve", "--config", Path(__file__).resolve().parents[1] / "configs" / "sim.yaml", "--duration", "1",
            "--rerun", "save", tmp_path / "no" / "such" / "x.rrd")
    assert r.returncode == 2 and "folder" in r.stderr and "does not exist" in r.stderr and "Traceback" not in r.stderr
    assert "rendering" not in r.stderr


def test_a_joint_tag_that_never_appears_is_named(simulated, tmp_path):
    _copy_of(simulated, tmp_path)
    scene = tmp_path / "ds" / "scene.json"
    d = json.loads(scene.read_text())
    d["joints"].append({"name": "wrist", "tag_id": 42, "size_m": 0.06})
    scene.write_text(json.dumps(d))
    r = run("track", "--dataset", tmp_path / "ds", "--rig", tmp_path / "ds" / "rig_true.yaml", "--out", tmp_path / "p.jsonl",
            "--quiet")
    assert r.returncode == 0
    assert "wrist (tag 42) were never measured" in r.stderr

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


def _config(tmp_path, name, **blocks):
    """A config YAML of three image-folder cameras (never read: the error comes first)."""
    d = {"rig": "rig.yaml", "scene_file": "scene.json", "cameras": {c: {"source": f"frames/{c}"} for c in ("cam0", "cam1", "cam2")}}
    d.update(blocks)
    p = tmp_path / f"{name}.yaml"
    p.write_text(json.dumps(d))  # JSON is YAML
    return p


def _scene(simulated, tmp_path, **changes):
    d = json.loads((simulated[1] / "scene.json").read_text())
    for k, v in changes.items():
        if k == "joint0_tag_id":
            d["joints"][0]["tag_id"] = v
        else:
            d[k] = v
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(d))
    return p


# (name, arguments from tmp_path and the simulated data set, what the one line must say)
BAD_INPUTS = [
    ("serve reference_camera", lambda t, s: ["serve", "--config", _config(t, "c", sync={"reference_camera": "cam9"}),
                                             "--duration", 1], ["c.yaml: sync.reference_camera:", "'cam9'", "cam0"]),
    ("track reference_camera", lambda t, s: ["track", "--config", _config(t, "c", sync={"reference_camera": "cam9"}),
                                             "--out", t / "p.jsonl"], ["c.yaml: sync.reference_camera:", "'cam9'"]),
    ("sim reference_camera", lambda t, s: ["serve", "--config", _config(t, "c", cameras={}, scene_file=None,
                                           sim=_sim_block(), sync={"reference_camera": "cam9"}), "--duration", 1],
     ["c.yaml: sync.reference_camera:", "cam2"]),
    ("detector family", lambda t, s: ["track", "--config", _config(t, "c", detector={"family": "tag36h10"}),
                                      "--out", t / "p.jsonl"], ["c.yaml: detector.family:", "tag36h11", "'tag36h10'"]),
    ("camera_workers", lambda t, s: ["serve", "--config", _config(t, "c", live={"camera_workers": "threads"}),
                                     "--duration", 1], ["c.yaml: live.camera_workers:", "'threads'"]),
    ("scene tag_family", lambda t, s: ["track", "--config", _config(t, "c", scene_file=str(_scene(s, t, tag_family="tag99"))),
                                       "--out", t / "p.jsonl"], ["scene.json: tag_family:", "'tag99'"]),
    ("scene tag id", lambda t, s: ["track", "--config", _config(t, "c", scene_file=str(_scene(s, t, joint0_tag_id=9999))),
                                   "--out", t / "p.jsonl"], ["scene.json: joints: tag ids [9999]", "0..586"]),
    ("sim frames", lambda t, s: ["sim", "--out", t / "ds", "--frames", 0, "--no-calib"], ["--frames:", "got 0"]),
    ("board dictionary", lambda t, s: ["calibrate", "intrinsics", "--images", t, "--board", "charuco", "--squares", "12x9",
                                       "--square-m", 0.03, "--dictionary", "DICT_BAD", "--out", t / "i.yaml"],
     ["board.dictionary:", "'DICT_BAD'"]),
]


def _sim_block():
    from tracker.io.config import load_config

    return load_config(Path(__file__).resolve().parents[1] / "configs" / "sim.yaml").sim.model_dump()


@pytest.mark.parametrize("name,args,says", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_one_line_naming_the_field_exit_2(name, args, says, simulated, tmp_path):
    """Before: a typo in sync.reference_camera was a 25-line traceback and exit 1 (serve) or
    ignored (track); a bad tag family a traceback; --frames 0 an empty data set."""
    r = run(*args(tmp_path, simulated))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"armtrack {args(tmp_path, simulated)[0]}: error: ")
    for s in says:
        assert s in lines[0], lines[0]

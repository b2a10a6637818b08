"""The armtrack command as a user runs it (a real subprocess)."""

import json
import shutil
import socket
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


# of BAD_INPUTS, those run as a real subprocess of the installed command (a core command and a
# plugin's); the others through the CLI's main() in this process, as the table below (an
# interpreter start each, ~2 s of CPU, was most of this test's time)
AS_SUBPROCESS = {"serve reference_camera", "detector family"}


@pytest.mark.parametrize("name,args,says", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_one_line_naming_the_field_exit_2(name, args, says, simulated, tmp_path, capsys):
    """Before: a typo in sync.reference_camera was a 25-line traceback and exit 1 (serve) or
    ignored (track); a bad tag family a traceback; --frames 0 an empty data set."""
    if name in AS_SUBPROCESS:
        r = run(*args(tmp_path, simulated))
        rc, err = r.returncode, r.stderr
    else:
        from tracker.cli import main

        try:
            rc = main([str(a) for a in args(tmp_path, simulated)])
        except SystemExit as exc:  # argparse's own errors exit
            rc = exc.code
        err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"armtrack {args(tmp_path, simulated)[0]}: error: ")
    for s in says:
        assert s in lines[0], lines[0]


def _table_inputs(t: Path, ds: Path) -> dict:
    """name -> a function making (arguments, what the one line must say), each a bad input a
    user can give; t: a scratch folder, ds: a good data set (rig_true.yaml, scene.json, gt.csv,
    frames/)."""
    import yaml

    def cfg(name, **blocks):
        d = {"rig": str(ds / "rig_true.yaml"), "scene_file": str(ds / "scene.json"),
             "cameras": {c: {"source": str(ds / "frames" / c)} for c in ("cam0", "cam1", "cam2")}, **blocks}
        p = t / f"{name}.yaml"
        p.write_text(json.dumps(d))
        return p

    def text(name, body):
        (t / name).write_text(body)
        return t / name

    def rig(name, change):
        d = yaml.safe_load((ds / "rig_true.yaml").read_text())
        change(d["cameras"])
        return text(f"{name}.yaml", yaml.safe_dump(d))

    def scene(name, change):
        d = json.loads((ds / "scene.json").read_text())
        change(d)
        return text(f"{name}.json", json.dumps(d))

    def poses():
        return text("p.jsonl", '{"frame": 0, "timestamp": 0.0, "joints": []}\n')

    out = ["--out", t / "o.jsonl"]
    return {
        "track --dataset without --rig": lambda: (["track", "--dataset", ds, *out], ["--rig: required"]),
        "track without a source": lambda: (["track", *out], ["give --dataset"]),
        "config not found": lambda: (["track", "--config", t / "none.yaml", *out], ["none.yaml: config file not found"]),
        "config invalid YAML": lambda: (["track", "--config", text("b.yaml", "a: [1, 2\n"), *out],
                                ["b.yaml: invalid YAML at line 2"]),
        "config not a mapping": lambda: (["track", "--config", text("l.yaml", "- 1\n"), *out], ["l.yaml: expected a mapping"]),
        "fusion.gate_px": lambda: (["track", "--config", cfg("c", fusion={"gate_px": -1}), *out],
                           ["c.yaml: fusion.gate_px: Input should be greater than 0 (got -1)"]),
        "unknown key": lambda: (["track", "--config", cfg("c", fusion={"gate_pix": 2}), *out], ["c.yaml: fusion.gate_pix: Extra"]),
        "rig not found": lambda: (["track", "--config", cfg("c", rig=str(t / "norig.yaml")), *out], ["norig.yaml: rig file not found"]),
        "rig R": lambda: (["track", "--config", cfg("c", rig=str(rig("r", lambda c: c["cam0"].update(R=[[2, 0, 0], [0, 1, 0],
                                                                                          [0, 0, 1]])))), *out],
                  ["r.yaml: cameras.cam0: ", "not a rotation matrix"]),
        "rig camera_matrix": lambda: (["track", "--config", cfg("c", rig=str(rig("r", lambda c: c["cam0"].update(
            camera_matrix=[[1, 0], [0, 1]])))), *out], ["r.yaml: cameras.cam0: camera_matrix: expected 3x3"]),
        "rig time_offset_s": lambda: (["track", "--config", cfg("c", rig=str(rig("r", lambda c: c["cam0"].update(
            time_offset_s="soon")))), *out], ["r.yaml: cameras.cam0: time_offset_s: expected seconds"]),
        "rig residual_scale_px": lambda: (["track", "--config", cfg("c", rig=str(rig("r", lambda c: c["cam0"].update(
            residual_scale_px=-1)))), *out], ["r.yaml: cameras.cam0: residual_scale_px: expected a positive"]),
        "rig lacks a camera": lambda: (["track", "--config", cfg("c", rig=str(rig("r", lambda c: c.pop("cam2")))), *out],
                               ["cameras ['cam2']", "not in the rig"]),
        "scene not found": lambda: (["track", "--config", cfg("c", scene_file=str(t / "none.json")), *out],
                            ["none.json: scene file not found"]),
        "scene invalid JSON": lambda: (["track", "--config", cfg("c", scene_file=str(text("b.json", '{"a": ]'))), *out],
                               ["b.json: invalid JSON at line 1 column 7"]),
        "scene joints repeated": lambda: (["track", "--config", cfg("c", scene_file=str(scene("s", lambda d: d["joints"].append(
            dict(d["joints"][0]))))), *out], ["s.json: joints: joint names and tag ids must be unique"]),
        "scene size_m": lambda: (["track", "--config", cfg("c", scene_file=str(scene("s", lambda d: d["joints"][0].update(
            size_m=-0.06)))), *out], ["s.json: joints.0.size_m: Input should be greater than 0"]),
        "zenoh source": lambda: (["track", "--config", cfg("c", cameras={"cam0": {"source": "zenoh://a b/c"}}), *out],
                         ["c.yaml: cameras.cam0: source: expected zenoh://<rig>/<camera>", "'zenoh://a b/c'"]),
        "track --rerun mode": lambda: (["track", "--dataset", ds, "--rig", ds / "rig_true.yaml", *out, "--rerun", "spawn", "x"],
                               ["--rerun: offline tracking supports"]),
        "track --arm not found": lambda: (["track", "--dataset", ds, "--rig", ds / "rig_true.yaml", *out, "--arm", t / "a.json"],
                                  ["a.json: arm file not found"]),
        "report no truth": lambda: (["report", "--poses", poses(), "--out", t / "rep"], ["give a truth source"]),
        "report poses not found": lambda: (["report", "--poses", t / "none.jsonl", "--gt", ds / "gt.csv", "--out", t / "rep"],
                                   ["none.jsonl: poses file not found"]),
        "report gt header": lambda: (["report", "--poses", poses(), "--gt", ds / "scene.json", "--out", t / "rep"],
                             ["scene.json: expected the header frame,timestamp_s"]),
        "serve config not found": lambda: (["serve", "--config", t / "none.yaml"], ["none.yaml: config file not found"]),
        "serve server.port": lambda: (["serve", "--config", cfg("c", server={"port": 70000})], ["c.yaml: server.port:"]),
        # an explicit port that is taken: one line (the demo served on a random port instead, issue 27)
        "serve --port in use": lambda: (["serve", "--config", cfg("c"), "--port", (p := _busy_port())],
                                [f"--port {p}: already in use on 127.0.0.1"]),
        "demo --port in use": lambda: (["demo", "--port", (p := _busy_port())], [f"--port {p}: already in use on 127.0.0.1"]),
        "demo --rerun-max-mb": lambda: (["demo", "--rerun-max-mb", 0], ["--rerun-max-mb: expected a positive size in MB"]),
        "serve server.port in use": lambda: (["serve", "--config", cfg("c", server={"port": (p := _busy_port())})],
                                     [f"c.yaml: server.port {p}: already in use"]),
        "serve live.camera_nice": lambda: (["serve", "--config", cfg("c", live={"camera_nice": 30})], ["c.yaml: live.camera_nice:"]),
        "calibrate --squares": lambda: (["calibrate", "intrinsics", "--images", t, "--squares", "2x2", "--square-m", 0.03,
                                 "--out", t / "i.yaml"], ["--squares: a board needs at least 3x3"]),
        "calibrate without --squares": lambda: (["calibrate", "intrinsics", "--images", t, "--out", t / "i.yaml"],
                                        ["--squares and --square-m are required"]),
        "calibrate --square-m": lambda: (["calibrate", "intrinsics", "--images", t, "--squares", "12x9", "--square-m", -1,
                                  "--out", t / "i.yaml"], ["--square-m: expected a positive edge length"]),
        "calibrate --frames": lambda: (["calibrate", "extrinsics", "--scene", ds / "scene.json", "--frames", "cam0",
                                "--out", t / "r.yaml"], ["--frames: expected CAMERA=PATH, got 'cam0'"]),
        "calibrate without a step": lambda: (["calibrate"], ["give --dataset DIR --out rig.yaml, or a subcommand"]),
        "calibrate --dataset not found": lambda: (["calibrate", "--dataset", t / "nods", "--out", t / "r.yaml"],
                                          ["nods/scene.json: scene file not found"]),
        "camera zenoh source": lambda: (["camera", "--config", cfg("c", cameras={"cam0": {"source": "zenoh://x/y"}})],
                                ["a camera host runs local sources, not zenoh://"]),
        "camera config not found": lambda: (["camera", "--config", t / "none.yaml"], ["none.yaml: config file not found"]),
        "sim config without sim": lambda: (["sim", "--config", cfg("c"), "--out", t / "s"], ["c.yaml: no 'sim' block"]),
    }


_HELD: list[socket.socket] = []  # ports held busy for the table's "port in use" rows


def _busy_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    _HELD.append(s)
    return s.getsockname()[1]


TABLE = list(_table_inputs(Path("t"), Path("ds")))


@pytest.mark.parametrize("name", TABLE)
def test_bad_input_table_one_line_exit_2(name, simulated, tmp_path, capsys):
    """35 more bad inputs across track, report, serve, calibrate, camera and sim through the
    CLI's own main() in this process (the subprocess test above holds the installed command):
    exit 2 and one line naming the file and field. Found so: a YAML error took 8 lines, a rig's
    time_offset_s or residual_scale_px error named its file and camera twice, a validator's
    message carried "Value error," and the whole input."""
    from tracker.cli import main

    assert simulated[0].returncode == 0, simulated[0].stderr
    args, says = _table_inputs(tmp_path, simulated[1])[name]()
    rc = main([str(a) for a in args])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"armtrack {args[0]}: error: ")
    for s in says:
        assert s in lines[0], lines[0]

"""armtrack report against an independent computation from the JSON Lines and the truth."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent / "armtrack"


def run(*args):
    return subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def tracked(nominal_dataset, tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    r = run("track", "--dataset", nominal_dataset, "--rig", nominal_dataset / "rig_true.yaml", "--out", d / "p.jsonl",
            "--method", "nview,pairwise_centroid", "--camera-pairs", "--quiet")
    assert r.returncode == 0, r.stderr
    return d


def test_track_computes_methods_and_camera_pairs_in_one_pass(tracked):
    names = sorted(p.name for p in tracked.glob("*.jsonl"))
    assert "p.jsonl" in names and "p.pairwise_centroid.jsonl" in names
    assert "p.nview.cam0+cam1.jsonl" in names and "p.pairwise_centroid.cam1+cam2.jsonl" in names
    pair = [json.loads(x) for x in (tracked / "p.nview.cam0+cam1.jsonl").read_text().splitlines()]
    assert all(set(j["views"]) <= {"cam0", "cam1"} for f in pair for j in f["joints"])


def test_report_numbers_match_an_independent_computation(tracked, nominal_dataset, tmp_path):
    out = tmp_path / "rep"
    r = run("report", "--poses", f"nview={tracked / 'p.jsonl'}", "--poses", f"paper={tracked / 'p.pairwise_centroid.jsonl'}",
            "--poses", f"nview cam0+cam1={tracked / 'p.nview.cam0+cam1.jsonl'}",
            "--gt", nominal_dataset / "gt.csv", "--rig", nominal_dataset / "rig_true.yaml", "--out", out)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    # independent: straight from the files, no ArmTrack code
    gt = {}
    for line in (nominal_dataset / "gt.csv").read_text().splitlines()[1:]:
        f, _, _, j, x, y, z = line.split(",")
        gt[(int(f), j)] = np.array([float(x), float(y), float(z)])
    errs = []
    for line in (tracked / "p.jsonl").read_text().splitlines():
        p = json.loads(line)
        for j in p["joints"]:
            errs.append(np.linalg.norm(np.array(j["position_m"]) - gt[(p["frame"], j["name"])]) * 1000)
    errs = np.array(errs)
    run0 = next(x for x in rep["runs"] if x["label"] == "nview")
    s = run0["stats_mm"]["all"]
    assert s["n"] == len(errs) == 180
    assert s["median_mm"] == pytest.approx(np.median(errs), rel=1e-9)
    assert s["p96_mm"] == pytest.approx(np.percentile(errs, 96), rel=1e-9)
    assert s["max_mm"] == pytest.approx(errs.max(), rel=1e-9)
    assert s["pct_under_1mm"] == pytest.approx(100 * np.mean(errs < 1), rel=1e-9)
    # the truth points table: holds are found in gt.csv; the mean over a hold vs its truth
    table = run0["truth_table"]
    assert len(table) >= 3 and {t["joint"] for t in table} == {"joint1", "joint2", "joint3"}
    t = table[0]
    assert t["n"] >= 10 and t["distance_error_mm"] < 1.0
    assert len(run0["jitter"]) == len(table) and all(j["std_3d_mm"] < 0.5 for j in run0["jitter"])
    assert run0["coverage_pct"] == {"joint1": 100.0, "joint2": 100.0, "joint3": 100.0}
    md = (out / "report.md").read_text()
    assert "median (mm)" in md and "Truth points" in md and "nview cam0+cam1" in md
    for fig in ("error_cdf", "axis_error_time", "error_distance", "views_hist", "top_view"):
        assert (out / f"{fig}.png").stat().st_size > 5000
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5 and "<table>" in html


def test_report_with_fixed_truth_points_in_millimetres(tracked, nominal_dataset, tmp_path):
    import yaml

    tp = yaml.safe_load((nominal_dataset / "truth_points.yaml").read_text())
    for p in tp["poses"]:
        p["joints"] = {j: [v * 1000 for v in xyz] for j, xyz in p["joints"].items()}
    tp["units"] = "mm"
    path = tmp_path / "truth_mm.yaml"
    path.write_text(yaml.safe_dump(tp))
    r = run("report", "--poses", tracked / "p.jsonl", "--truth-points", path, "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    s = rep["runs"][0]["stats_mm"]["all"]
    assert 0 < s["n"] < 180 and s["median_mm"] < 1.0  # only frames inside the holds have truth
    assert f"Truth: {path} (fixed points held over frames)." in (tmp_path / "rep" / "report.md").read_text()
    # both: the statistics are gt.csv's (every frame), the heading says which file does what
    r = run("report", "--poses", tracked / "p.jsonl", "--gt", nominal_dataset / "gt.csv", "--truth-points", path,
            "--out", tmp_path / "both")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "both" / "report.json").read_text())["runs"][0]["stats_mm"]["all"]["n"] == 180
    md = (tmp_path / "both" / "report.md").read_text()
    assert f"Truth: {nominal_dataset / 'gt.csv'} (per frame: the error statistics); {path} (fixed points: " in md


def test_report_bad_input(tracked, nominal_dataset, tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    r = run("report", "--poses", empty, "--gt", nominal_dataset / "gt.csv", "--out", tmp_path / "r1")
    assert r.returncode == 2 and "empty.jsonl: the poses file is empty" in r.stderr
    shifted = tmp_path / "shifted.jsonl"
    shifted.write_text("\n".join(line.replace('"frame":', '"frame":1000', 1)
                                 for line in (tracked / "p.jsonl").read_text().splitlines()) + "\n")
    r = run("report", "--poses", shifted, "--gt", nominal_dataset / "gt.csv", "--out", tmp_path / "r2")
    assert r.returncode == 2 and "no frame of the poses has a truth value" in r.stderr
    bad = tmp_path / "truth.yaml"
    bad.write_text("units: m\nposes:\n  - name: pose1\n    frames: [0, 5]\n    joints: {wrist: [0, 0, 0]}\n")
    r = run("report", "--poses", tracked / "p.jsonl", "--truth-points", bad, "--out", tmp_path / "r3")
    assert r.returncode == 2 and "joint 'wrist' is not in the poses" in r.stderr


def test_report_html_renders_in_headless_chromium(tracked, nominal_dataset, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Chromium not installed (Debian package 'chromium'); the HTML is checked structurally above")
    out = tmp_path / "rep"
    assert run("report", "--poses", tracked / "p.jsonl", "--gt", nominal_dataset / "gt.csv", "--out", out).returncode == 0
    shot = tmp_path / "shot.png"
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync", "--no-first-run",
                        f"--user-data-dir={tmp_path / 'prof'}", f"--screenshot={shot}", "--window-size=1200,1600",
                        (out / "report.html").as_uri()], capture_output=True, text=True, timeout=120)
    assert shot.is_file() and shot.stat().st_size > 20000, r.stderr

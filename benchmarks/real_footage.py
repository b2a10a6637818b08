"""Board-wave calibration (calibration/wave_calibration.py) on the real footage and on the
simulator. Writes the `real_footage` section of benchmarks/results.md.

Real: caliscope-4cam's four webcams' videos (1280x720, 6 fps, free-running), scored by the
board: the distance between two corners of one instant triangulated by plain DLT through the
rig, against the board's. Every configuration is scored on all the wave (in-sample) and
calibrated on one half of the wave, scored on the other (held out); caliscope's own rig
on the same detections beside it. Simulated: a ChArUco board waved through three
free-running cameras (and a fourth that sees it in 5 frames), camera poses against the
truth; and a full simulated data set (`armtrack sim --wave`) tracked through the rig
calibrated from its wave, against gt.csv.

    python benchmarks/real_footage.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from calibration.boards import Board  # noqa: E402
from calibration.dataset import load_intrinsics_dir  # noqa: E402
from calibration.wave import group_moments, read_wave  # noqa: E402
from calibration.wave_calibration import board_distance_rms, calibrate_wave_cameras  # noqa: E402
from tracker.detect.detector import TagDetector  # noqa: E402
from tracker.detect.settings import DetectorSettings  # noqa: E402
from tracker.geometry.transforms import rotation_angle_deg  # noqa: E402
from tracker.io.rig import read_rig  # noqa: E402
from tracker.io.scene import read_scene  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402
from tracker.sim.settings import SimCameraSpec, default_sim_settings  # noqa: E402
from tracker.sim.wave import write_wave_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ARMTRACK_SHARED", REPO.parent / "shared")) / "data"
BIN = Path(sys.executable).parent / "armtrack"
CONFIGS = {  # label -> (intrinsics given, calibrate_wave_cameras options)
    "intrinsics given, corners interpolated, clock offsets (default)": (True, {}),
    "intrinsics given, each camera's nearest frame as taken": (True, {"align": "nearest"}),
    "intrinsics given, interpolated, no clock offsets": (True, {"time_offsets": False}),
    "intrinsics given, refined in the adjustment (--refine-intrinsics)": (True, {"refine_intrinsics": True}),
    "videos alone: intrinsics from the wave, refined in the adjustment (default)": (False, {}),
    "videos alone: intrinsics from the wave, not refined": (False, {"refine_intrinsics": False}),
}


def split(cams, keep):
    """The waves with only the frames `keep(frame)` says (views and frame times alike)."""
    return {c: replace(w, views=tuple(v for v in w.views if keep(v.frame))) for c, w in cams.items()}


def footage_rows() -> tuple[list, str]:
    d = SHARED / "caliscope-4cam" / "footage"
    scene = read_scene(d / "scene.json")
    cams, problems = read_wave(d, scene.cameras, Board(scene.board), scene.fps, progress=False)
    given = load_intrinsics_dir(d / "intrinsics", scene.cameras)
    caliscope = read_rig(d / "caliscope_rig.yaml")
    mid = max(len(w.frame_times_s) for w in cams.values()) // 2
    halves = (split(cams, lambda f: f < mid), split(cams, lambda f: f >= mid))
    scored = [group_moments(h) for h in halves]
    rows = []
    for label, (with_intr, opts) in CONFIGS.items():
        t0 = time.time()
        full = calibrate_wave_cameras(cams, {}, scene, given if with_intr else {}, **opts)
        secs = time.time() - t0
        cells = []
        for k in (0, 1):  # calibrated on one half, scored on the other (caliscope's rig: on the same cameras)
            rig = calibrate_wave_cameras(halves[k], {}, scene, given if with_intr else {}, **opts).rig
            ours, _ = board_distance_rms(rig, scored[1 - k])
            theirs, _ = board_distance_rms(caliscope.subset(rig.names), scored[1 - k])
            cells.append(f"{ours:.3f} ({theirs:.3f}, {len(rig)} cameras)")
        rows.append([label, f"{full.board_distance_rms_mm:.3f}", *cells, f"{secs:.1f}"])
    ref_all, _ = board_distance_rms(caliscope, group_moments(cams))
    rows.append(["caliscope's own calibration (caliscope_rig.yaml, from all frames)", f"{ref_all:.3f}", "-", "-", "-"])
    note = f"{sum(len(w.views) for w in cams.values())} board views in {len(cams)} cameras; not read: {problems or 'none'}"
    return rows, note


def sim_rows(tmp: Path) -> list:
    base = default_sim_settings(free_running=True)
    late = SimCameraSpec(name="cam3", position_m=(0.3, -1.4, 1.5), phase_s=0.016, timestamp_jitter_s=0.0005)
    cams = [c.model_copy(update={"time_offset_s": 0.008}) if c.name == "cam1" else c for c in base.cameras]
    world = SimWorld(base.model_copy(update={"cameras": [*cams, late], "fps": 10.0}))
    ds = write_wave_dataset(world, tmp / "wave_sim", 60, visible_frames={"cam3": 5}, progress=False)
    scene = read_scene(ds / "scene.json")
    det = TagDetector(DetectorSettings())
    waves, _ = read_wave(ds, scene.cameras, Board(scene.board), scene.fps, progress=False,
                         tags=(det, {t.id for t in scene.world_tags}))
    given = load_intrinsics_dir(ds / "intrinsics", scene.cameras)
    true = read_rig(ds / "rig_true.yaml")
    rows = []
    for label, opts in (("corners interpolated, clock offsets (default)", {}),
                        ("each camera's nearest frame as taken", {"align": "nearest"}),
                        ("interpolated, no clock offsets", {"time_offsets": False})):
        r = calibrate_wave_cameras(waves, {}, scene, given, **opts)
        mm = {c.name: np.linalg.norm(c.center_w - true[c.name].center_w) * 1e3 for c in r.rig}
        deg = {c.name: rotation_angle_deg(c.R, true[c.name].R) for c in r.rig}
        main = ["cam0", "cam1", "cam2"]
        off = r.time_offsets.get("cam1")
        rows.append([label, f"{max(mm[c] for c in main):.2f}", f"{max(deg[c] for c in main):.3f}",
                     f"{mm['cam3']:.2f} (sigma {r.bundle.centre_sigma_mm['cam3']:.2f})",
                     f"{off.time_offset_s * 1e3:.2f}" if off else "-"])
    return rows


def tracked_rows(tmp: Path) -> list:
    """`armtrack sim --wave 180` (three free-running 30 fps cameras, 30 frame sets of the arm),
    calibrated from its wave, tracked through each rig against gt.csv."""
    ds = tmp / "ds"
    subprocess.run([str(BIN), "sim", "--out", ds, "--frames", "30", "--wave", "180"], check=True, capture_output=True)
    intr = tmp / "intr"
    for c in read_rig(ds / "rig_true.yaml"):
        from tracker.io.rig import write_intrinsics

        write_intrinsics(intr / f"{c.name}.yaml", c.intrinsics)
    rows = []
    for label, args in (("true rig", None), ("intrinsics given (true)", ["--intrinsics-dir", intr]),
                        ("videos alone (default: intrinsics from the wave, refined)", []),
                        ("videos alone, --no-refine-intrinsics", ["--no-refine-intrinsics"])):
        rig = ds / "rig_true.yaml"
        if args is not None:
            rig = tmp / f"rig_{len(rows)}.yaml"
            subprocess.run([str(BIN), "calibrate", "--dataset", ds, "--out", rig, "--quiet", *args], check=True,
                           capture_output=True)
        out = subprocess.run([str(BIN), "track", "--dataset", ds, "--rig", rig, "--out", tmp / "p.jsonl", "--quiet"],
                             check=True, capture_output=True, text=True).stdout
        line = next(x for x in out.splitlines() if "error vs truth" in x)
        rows.append([label, line.split("error vs truth: ")[1]])
    return rows


def main() -> None:
    t0 = time.time()
    out = [f"## Board-wave calibration (benchmarks/real_footage.py)\n\nMachine: {machine_info()}\n"]
    if (SHARED / "caliscope-4cam" / "footage").is_dir():
        rows, note = footage_rows()
        out.append("### Real footage: caliscope-4cam's four webcams, 48 frames each at 6 fps, free-running\n\n"
                   "Board-distance RMS (mm): corners of one instant (each camera's frame nearest the instant), plain "
                   "DLT through the rig, against the board. 'held out': calibrated on one half of the wave (frames "
                   f"before / after the middle), scored on the other, with caliscope's rig (calibrated on all frames) on the same cameras and "
                   f"detections in brackets. {note}.\n\n" +
                   md_table(["calibration", "all frames mm", "1st half -> 2nd mm", "2nd half -> 1st mm",
                             "seconds (all)"], rows) + "\n")
    with tempfile.TemporaryDirectory() as tmp:
        rows = sim_rows(Path(tmp))
        out.append("### Simulated wave: three free-running cameras (phases 0 / 11 / 22 ms, 0.5 ms timestamp noise, "
                   "10 fps, 60 frames, board up to ~0.5 m/s; cam1's clock 8 ms late) and cam3 seeing the board in "
                   "5 frames; true intrinsics; the world tags in view fix the world frame\n\n" +
                   md_table(["bringing views to one instant", "worst centre mm (cam0-2)", "worst rotation deg",
                             "cam3 centre mm", "cam1 offset estimate ms"], rows) + "\n")
        rows = tracked_rows(Path(tmp))
        out.append("### End to end on the simulator: `armtrack sim --wave 180` (30 fps, a 6 s wave), calibrated from "
                   "it, the arm tracked through each rig\n\n" + md_table(["rig", "nview error vs truth"], rows) + "\n")
    out.append(f"Total {time.time() - t0:.0f} s.\n")
    body = "\n".join(out)
    print(body)
    write_section("real_footage", body)


if __name__ == "__main__":
    main()

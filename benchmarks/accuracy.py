"""Accuracy benchmark on the simulator: our binocular vs trinocular table (both methods),
the end-to-end calibrated figure, and accuracy against distance, number of cameras, image
noise and blur, detector options and a miscalibrated camera. Writes benchmarks/results.md.

    python benchmarks/accuracy.py [--frames 30] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from itertools import combinations
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.datatypes import FrameSet  # noqa: E402
from tracker.detect.detector import TagDetector  # noqa: E402
from tracker.detect.settings import DetectorSettings  # noqa: E402
from tracker.fuse.settings import FusionSettings  # noqa: E402
from tracker.fuse.stage import fuse_frameset  # noqa: E402
from tracker.geometry.camera import Camera  # noqa: E402
from tracker.geometry.transforms import rotvec_to_matrix  # noqa: E402
from tracker.io.rig import CameraRig  # noqa: E402
from tracker.offline.accuracy import error_stats_mm  # noqa: E402
from tracker.sim.dataset import SimRenderer  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402
from tracker.sim.settings import SimCameraSpec, default_sim_settings  # noqa: E402

TARGET = np.array([0.0, 0.25, 0.2])
PAPER = "paper: three cameras > 96% under 3 mm within 2 m (max 4.9 mm); binocular 89% under 10 mm"


def detect(world: SimWorld, n: int, ds: DetectorSettings = DetectorSettings(), desc: str = "") -> list[FrameSet]:
    r = SimRenderer(world)
    dets = {c: TagDetector(ds) for c in world.rig.names}
    out = []
    for f in tqdm(range(n), desc=desc or "render+detect", unit="frame set", leave=False):
        out.append(FrameSet(f, f / world.sim.fps, {c: dets[c].detect(r.render(c, f), c, f) for c in world.rig.names}))
    for d in dets.values():
        d.close()
    return out


MONO: list[int] = [0, 0]  # (mono estimates, all estimates) of the last errors() call


def errors(world: SimWorld, sets: list[FrameSet], method: str, cams: list[str] | None = None,
           rig: CameraRig | None = None, settings: FusionSettings = FusionSettings()) -> tuple[np.ndarray, float, float]:
    """(errors m, coverage fraction, fusion ms per frame set); MONO holds the mono share."""
    rig = rig or world.rig
    cams = cams or rig.names
    sub = rig.subset(cams)
    scene = world.scene_spec()
    errs, n_meas, n_mono = [], 0, 0
    t0 = time.perf_counter()
    for fs in sets:
        fs2 = FrameSet(fs.frame, fs.timestamp, {c: fs.detections[c] for c in cams})
        truth = world.true_centers(fs.frame)
        for e in fuse_frameset(fs2, sub, scene, method, settings):
            errs.append(np.linalg.norm(e.position_w - truth[e.tag_id]))
            n_meas += 1
            n_mono += e.method == "mono"
    ms = (time.perf_counter() - t0) / max(len(sets), 1) * 1e3
    MONO[:] = [n_mono, n_meas]
    return np.array(errs), n_meas / (len(sets) * len(scene.joints)), ms


def row(label, e, cov, extra=()):
    s = error_stats_mm(e)
    mono = f"{100 * MONO[0] / MONO[1]:.0f}%" if MONO[1] else "-"
    if not s.get("n"):
        return [label, *extra, 0, "-", "-", "-", "-", f"{100 * cov:.0f}%", mono]
    return [label, *extra, s["n"], s["median_mm"], s["p96_mm"], s["max_mm"], f"{s['pct_under_3mm']:.1f}%",
            f"{100 * cov:.0f}%", mono]


HDR = ["median mm", "p96 mm", "max mm", "< 3 mm", "coverage", "mono"]


def cameras_at(distance_m: float, n: int = 3) -> list[SimCameraSpec]:
    """n cameras on an arc in front of the arm at `distance_m` from the target point."""
    az = np.radians(np.linspace(-145, -35, n)) if n > 1 else np.radians([-90.0])
    el = np.radians([35, 45, 30, 40, 50, 32][:n])
    out = []
    for k, (a, e) in enumerate(zip(az, el)):
        d = np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
        out.append(SimCameraSpec(name=f"cam{k}", position_m=tuple(TARGET + distance_m * d), look_at_m=tuple(TARGET)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="fewer conditions")
    a = ap.parse_args()
    n = a.frames
    t_start = time.time()
    sections = [f"## Accuracy (benchmarks/accuracy.py)\n\nMachine: {machine_info()}\n",
                f"Simulated scene: three-joint arm, 0.06 m tags, cameras 1280x720; {n} frame sets per condition "
                f"(holds and swings); errors are Euclidean distances to the exact truth. {PAPER}.\n"]

    # --- 1. the paper's table, ours: methods x camera subsets, true calibration
    world = SimWorld(default_sim_settings(frames=max(n, 60), seed=1))
    sets = detect(world, max(n, 60), desc="nominal")
    rows = []
    for cams in [list(c) for c in combinations(world.rig.names, 2)] + [world.rig.names]:
        for m in ("pairwise_centroid", "nview"):
            e, cov, ms = errors(world, sets, m, cams)
            rows.append(row(m, e, cov, ("+".join(cams), f"{ms:.2f}")))
    sections.append("### Binocular vs trinocular, true camera parameters (nominal scene, 1.6-1.8 m)\n\n" +
                    md_table(["method", "cameras", "fuse ms/set", "n", *HDR], rows) + "\n")

    # --- 2. detector and fusion options
    rows = []
    for label, ds, fset in [
        ("default (refine_edges, square fit)", DetectorSettings(), FusionSettings()),
        ("+ cv2.cornerSubPix on tag corners", DetectorSettings(subpixel_refine=True), FusionSettings()),
        ("centre only (no corners)", DetectorSettings(), FusionSettings(use_corners=False)),
        ("quad_decimate 1.0", DetectorSettings(quad_decimate=1.0), FusionSettings()),
    ]:
        s2 = sets if label.startswith("default") or label.startswith("centre") else detect(world, max(n, 60), ds, label)
        e, cov, _ = errors(world, s2, "nview", settings=fset)
        rows.append(row(label, e, cov))
    sections.append("### Detector and fusion options (nview, three cameras)\n\n" + md_table(["option", "n", *HDR], rows) +
                    "\n\nSub-pixel refinement with cv2.cornerSubPix is kept off by default unless the row above shows it "
                    "lowering the error; AprilTag's own edge refinement (refine_edges) is on.\n")

    # --- 3. one miscalibrated camera: gating vs centroid
    bad = world.rig["cam2"]
    R_bad = rotvec_to_matrix([0, np.radians(0.5), 0]) @ bad.R
    rig_bad = CameraRig({**world.rig.cameras, "cam2": Camera("cam2", bad.intrinsics, R_bad, bad.t)})
    rows = []
    for label, r, gate in [("true rig", world.rig, 3.0), ("true rig", world.rig, 1.0),
                           ("cam2 off by 0.5 deg", rig_bad, 3.0), ("cam2 off by 0.5 deg", rig_bad, 1.0)]:
        for m in ("pairwise_centroid", "nview"):
            e, cov, _ = errors(world, sets, m, rig=r, settings=FusionSettings(gate_px=gate))
            rows.append(row(m, e, cov, (label, f"{gate:g}")))
    sections.append("### One camera miscalibrated by 0.5 degrees (three cameras), and the gate\n\n"
                    "The gate (gate_px) is the largest reprojection residual a view may have and stay in the fit. "
                    "pairwise_centroid has no gate (the rows differ only for nview).\n\n" +
                    md_table(["method", "rig", "gate px", "n", *HDR], rows) + "\n")

    # --- 4. distance
    dist_rows, plot = [], {"pairwise_centroid": [], "nview": []}
    distances = [0.75, 1.5, 2.5] if a.quick else [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    for d in distances:
        w = SimWorld(default_sim_settings(frames=n, seed=2, cameras=cameras_at(d)))
        s = detect(w, n, desc=f"distance {d} m")
        for m in plot:
            e, cov, _ = errors(w, s, m)
            dist_rows.append(row(m, e, cov, (f"{d:.1f}",)))
            st = error_stats_mm(e)
            plot[m].append((d, st.get("median_mm", np.nan), st.get("p96_mm", np.nan)))
    sections.append("### Accuracy against camera distance (three cameras)\n\n"
                    "Beyond about 2 m the 0.06 m tags (under ~25 px) are missed by some cameras; joints seen by one "
                    "camera fall back to mono (depth from tag size, the 'mono' column), which dominates the tail. "
                    "Larger tags or more cameras are needed there.\n\n" +
                    md_table(["method", "distance m", "n", *HDR], dist_rows) + "\n\n![accuracy vs distance](accuracy_vs_distance.png)\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        for m, pts in plot.items():
            p = np.array(pts)
            ax.plot(p[:, 0], p[:, 2], "o-", label=f"{m} p96")
            ax.plot(p[:, 0], p[:, 1], "x--", label=f"{m} median")
        ax.axhline(3.0, color="grey", lw=0.8, ls=":", label="paper: 96% under 3 mm")
        ax.set_xlabel("camera distance (m)")
        ax.set_ylabel("error (mm)")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(Path(__file__).resolve().parent / "accuracy_vs_distance.png", dpi=110)
    except ImportError:
        pass

    # --- 5. number of cameras
    rows = []
    for k in ([2, 3, 6] if a.quick else [2, 3, 4, 6]):
        w = SimWorld(default_sim_settings(frames=n, seed=3, cameras=cameras_at(1.7, k)))
        s = detect(w, n, desc=f"{k} cameras")
        for m in ("pairwise_centroid", "nview"):
            e, cov, ms = errors(w, s, m)
            rows.append(row(m, e, cov, (k, f"{ms:.2f}")))
    sections.append("### Accuracy against the number of cameras (1.7 m)\n\n" +
                    md_table(["method", "cameras", "fuse ms/set", "n", *HDR], rows) + "\n")

    # --- 6. noise and blur
    rows = []
    conds = [(2.0, 0.6), (8.0, 0.6), (2.0, 2.0)] if a.quick else [(1.0, 0.6), (2.0, 0.6), (4.0, 0.6), (8.0, 0.6), (2.0, 1.2), (2.0, 2.0)]
    for noise, blur in conds:
        w = SimWorld(default_sim_settings(frames=n, seed=4, noise_sigma_dn=noise, blur_sigma_px=blur))
        s = detect(w, n, desc=f"noise {noise} blur {blur}")
        for m in ("pairwise_centroid", "nview"):
            e, cov, _ = errors(w, s, m)
            rows.append(row(m, e, cov, (f"{noise:g}", f"{blur:g}")))
    w = SimWorld(default_sim_settings(frames=n, seed=4, noise_sigma_dn=2.0, blur_sigma_px=2.0))
    s = detect(w, n, DetectorSettings(decode_sharpening=1.0), desc="blur 2 sharpened")
    for m in ("pairwise_centroid", "nview"):
        e, cov, _ = errors(w, s, m)
        rows.append(row(m + " (decode_sharpening 1.0)", e, cov, ("2", "2")))
    sections.append("### Image noise and blur (three cameras, ~1.7 m)\n\n" +
                    md_table(["method", "noise DN", "blur px", "n", *HDR], rows) +
                    "\n\nWith a 2 px blur the 0.06 m joint tags (about 4 px per bit cell) are no longer decoded at the "
                    "default decode_sharpening 0.25 (coverage 0%); decode_sharpening 1.0 recovers them. For soft "
                    "optics raise detector.decode_sharpening.\n")

    # --- 6b. the realistic simulator mode beside the ideal one (benchmarks/noise_model.py adds
    # genuine outliers and real cameras)
    from noise_model import scene_rows

    sections.append("### Ideal vs realistic simulator mode (four cameras at 1.7 m, and three of them)\n\n"
                    "Realistic: sim.realism (rig given to the tracker 0.5 px RMS off, tags bowed 0.2-0.5 mm), noise 4 DN, "
                    "blur 0.9 px. 'median z': median error normalised by the reported covariance (honest 1.54).\n\n" +
                    scene_rows(n) + "\n")

    # --- 7. end to end: calibrate from the simulated boards and world tags, then track
    from calibration.dataset import calibrate_dataset
    from tracker.io.poses import read_poses
    from tracker.io.rig import write_rig
    from tracker.offline.accuracy import position_errors, read_gt
    from tracker.offline.track import track_dataset
    from tracker.sim.dataset import write_dataset

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "ds"
        write_dataset(default_sim_settings(frames=max(n, 60), seed=5), ds, progress=False)
        for refine in (False, True):
            res, _ = calibrate_dataset(ds, progress=False, refine=refine)
            rig_path = Path(tmp) / f"rig_{refine}.yaml"
            write_rig(rig_path, res.rig)
            summ, _ = track_dataset(ds, rig_path, Path(tmp) / "p.jsonl", ["pairwise_centroid", "nview"], progress=False)
            gt = read_gt(ds / "gt.csv")
            for m, p in summ.outputs.items():
                frames = list(read_poses(p))
                e = np.concatenate(list(position_errors(frames, gt).values()))
                methods = [j.method for f in frames for j in f.joints]
                MONO[:] = [methods.count("mono"), len(methods)]
                label = "per-camera PnP + refinement" + (" + joint-tag bundle adjustment" if refine else "")
                rows.append(row(m, e, 1.0, (label,)))
    sections.append("### End to end: calibrated from what a user knows (board, tag sizes, world tag id)\n\n"
                    "Intrinsics from 20 simulated board views per camera, extrinsics from the world and anchor tags, "
                    "then tracking of the nominal scene. This is the number that matters.\n\n" +
                    md_table(["method", "calibration", "n", *HDR], rows) + "\n")
    sections.append(f"Total benchmark time {time.time() - t_start:.0f} s.\n")
    body = "\n".join(sections)
    print(body)
    write_section("accuracy", body)


if __name__ == "__main__":
    main()

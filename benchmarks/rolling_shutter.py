"""Rolling-shutter cameras: global vs rolling (shutter ignored) vs rolling corrected, offline
and live, on the same data; the line delays' calibration. Writes benchmarks/results.md
(section rolling_shutter).

    python benchmarks/rolling_shutter.py [--frames 150] [--calib 100x3 240x5] [--seconds 8]

The data: three free-running 30 fps cameras (phases 0 / 11 / 22 ms, 0.5 ms timestamp noise,
cam1 7 ms late) with rolling shutters of 21, 25 and 30 ms readouts at 720 rows (line delays
29, 35, 41 us/row), the arm fast (hold 4 / move 16 frames: wrist up to ~1.1 m/s); the
global-shutter rows are the same scene and clocks with line_delay_s 0. Errors are distances
to the exact truth at each pose's own timestamp; the normalised error is sqrt(e^T C^-1 e)
(chi(3): median 1.54, p96 2.9). Live rows are emulated offline on the same detections (the
frames a live service would not have yet hidden) and measured on served cameras.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.align.offsets import estimate_time_offsets  # noqa: E402
from tracker.align.rolling import rolling_shutter  # noqa: E402
from tracker.align.timeline import EXACT_S, align_frame_set  # noqa: E402
from tracker.fuse.pipeline import Tracker  # noqa: E402
from tracker.sim.settings import default_sim_settings  # noqa: E402
from tracker.io.poses import read_poses  # noqa: E402
from tracker.io.rig import read_rig  # noqa: E402
from tracker.io.scene import read_scene  # noqa: E402
from tracker.offline.track import dataset_sources, dataset_timestamps, detect_timelines, track_dataset  # noqa: E402
from tracker.sim.dataset import write_dataset  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402

LINE_DELAYS_S = {"cam0": 2.9e-5, "cam1": 3.5e-5, "cam2": 4.1e-5}
OFFSET_S = 0.007


def sim_for(rolling: bool, frames: int, **kw):
    base = default_sim_settings(free_running=True)
    cams = [c.model_copy(update=dict(line_delay_s=LINE_DELAYS_S[c.name] if rolling else 0.0,
                                     time_offset_s=OFFSET_S if c.name == "cam1" else 0.0)) for c in base.cameras]
    return default_sim_settings(cameras=cams, frames=frames, **{"hold_frames": 4, "move_frames": 16, **kw})


def rig_with(rig, delays=None, sigmas=None, offsets=None):
    offsets = {"cam1": OFFSET_S} if offsets is None else offsets
    return type(rig).from_cameras([c.with_time_offset(offsets.get(c.name, 0.0))
                                   .with_line_delay((delays or {}).get(c.name, 0.0), (sigmas or {}).get(c.name, 0.0))
                                   for c in rig])


def scores(poses, world) -> list:
    e, ne = [], []
    for p in poses:
        truth = world.true_centers_at(p.timestamp)
        for j in p.joints:
            d = np.array(j.position_m) - truth[j.tag_id]
            e.append(1e3 * np.linalg.norm(d))
            if j.covariance_m2 is not None:
                ne.append(np.sqrt(d @ np.linalg.solve(np.array(j.covariance_m2), d)))
    e, ne = np.array(e), np.array(ne)
    return [float(np.median(e)), float(np.percentile(e, 96)), float(e.max()), f"{100 * np.mean(e < 3):.1f}%",
            float(np.median(ne)), float(np.percentile(ne, 96)), len(poses)]


def emulate_live(timelines, rig, scene, mode: str):
    """The live aligner's view of each reference instant: frames not yet arrived are hidden."""
    tracker = Tracker(rig, scene)
    ref = timelines["cam0"]
    out = []
    for n, t in enumerate(ref.times_s[2:-2]):
        cut = {}
        for c, tl in timelines.items():
            if mode == "interpolate":
                keep = int(np.searchsorted(tl.times_s, t - EXACT_S)) + 1  # up to its first frame at or after t
            else:
                keep = int(np.searchsorted(tl.times_s, t + EXACT_S, side="right"))
            cut[c] = replace(tl, times_s=tl.times_s[:keep], tags=tl.tags[:keep], source_index=[])
        fs = align_frame_set(cut, [j.tag_id for j in scene.joints], n, float(t), mode, max_after=1)
        out.append(tracker.fuse(fs)["nview"])
    tracker.close()
    return out


def offline_section(frames: int, tmp: Path) -> str:
    rows = []
    for rolling in (False, True):
        sim = sim_for(rolling, frames)
        world = SimWorld(sim)
        ds = write_dataset(sim, tmp / ("rolling" if rolling else "global"), with_calib=False, progress=True)
        true = read_rig(ds / "rig_true.yaml")
        scene = read_scene(ds / "scene.json")
        cases = [("global shutter", {})] if not rolling else [("rolling, shutter ignored", {}),
                                                               ("rolling, corrected (true line delays)", LINE_DELAYS_S)]
        src = dataset_sources(ds, scene.cameras)
        raw = detect_timelines(rig_with(true, offsets={}), scene, src, dataset_timestamps(ds, src), sim.fps,
                               progress=False)  # reported times, no line delays
        for label, delays in cases:
            rig = rig_with(true, delays)
            for method in ("nview", "pairwise_centroid"):
                out = tmp / f"{ds.name}.{method}.jsonl"
                track_dataset(ds, None, out, [method], progress=False, rig=rig)
                rows.append([f"{label}, {method}, offline"] + scores(list(read_poses(out)), world))
            tls = {n: replace(tl, times_s=tl.times_s - rig[n].time_offset_s, **rolling_shutter(rig[n]))
                   for n, tl in raw.items()}
            for mode in ("interpolate", "predict"):
                rows.append([f"{label}, nview, live {mode} (emulated)"] + scores(emulate_live(tls, rig, scene, mode),
                                                                                 world))
        if rolling:
            t0 = time.perf_counter()
            est = estimate_time_offsets({n: replace(tl) for n, tl in raw.items()}, true.cameras,
                                        [j.tag_id for j in scene.joints], "cam0", line_delays=True,
                                        tag_sizes_m={j.tag_id: j.size_m for j in scene.joints})
            est_s = time.perf_counter() - t0
            rig = rig_with(true, {n: e.line_delay_s for n, e in est.items()},
                           {n: e.line_delay_sigma_s if e.line_delay_significant else 0.0 for n, e in est.items()},
                           {n: e.time_offset_s for n, e in est.items()})
            out = tmp / "est.jsonl"
            track_dataset(ds, None, out, ["nview"], progress=False, rig=rig)
            lds = ", ".join(f"{n} {1e6 * e.line_delay_s:.1f}+-{1e6 * e.line_delay_sigma_s:.1f}" for n, e in est.items())
            rows.append([f"rolling, clocks calibrated (true geometry; {est_s:.0f} s: us/row {lds}; cam1 "
                         f"{1e3 * est['cam1'].time_offset_s:+.2f} ms, cam2 {1e3 * est['cam2'].time_offset_s:+.2f} ms), "
                         "nview, offline"] + scores(list(read_poses(out)), world))
    head = ["case", "median mm", "p96 mm", "max mm", "< 3 mm", "norm. error median", "norm. error p96", "sets"]
    return (f"### Accuracy: {frames} frames per camera, the same frames for the rolling rows\n\n"
            + md_table(head, rows) + "\n")


def calibration_section(sequences: list[tuple[int, int]], tmp: Path) -> str:
    """`armtrack calibrate --dataset --rolling-shutter` (intrinsics given, extrinsics from the
    world tags): each line delay's error and standard error."""
    from tracker.cli import main
    from tracker.io.rig import write_intrinsics

    rows = []
    for frames, poses in sequences:
        sim = sim_for(True, frames, n_hold_poses=poses)
        d = tmp / f"cal{frames}_{poses}"
        ds = write_dataset(sim, d / "ds", with_calib=False, progress=True)
        true = read_rig(ds / "rig_true.yaml")
        for c in true:
            write_intrinsics(d / "intr" / f"{c.name}.yaml", c.intrinsics)
        t0 = time.perf_counter()
        main(["calibrate", "--dataset", str(ds), "--out", str(d / "rig.yaml"), "--intrinsics-dir", str(d / "intr"),
              "--rolling-shutter", "--quiet"])
        wall = time.perf_counter() - t0
        rig = read_rig(d / "rig.yaml")
        errs = [f"{100 * (rig[n].line_delay_s / ld - 1):+.1f}% (+-{100 * rig[n].line_delay_sigma_s / ld:.1f}%)"
                for n, ld in LINE_DELAYS_S.items()]
        rows.append([f"{frames} frames ({frames / 30:.1f} s), {poses} arm poses", *errs,
                     f"{1e3 * (rig['cam1'].time_offset_s - OFFSET_S):+.2f}", f"{1e3 * rig['cam2'].time_offset_s:+.2f}",
                     f"{wall:.0f}"])
    head = ["calibration sequence", "cam0 line delay error (std err)", "cam1", "cam2", "cam1 offset error ms",
            "cam2 offset error ms", "calibrate s"]
    return ("### Line delays from `armtrack calibrate --dataset --rolling-shutter` (extrinsics calibrated from the "
            "world tags, intrinsics given)\n\n" + md_table(head, rows) + "\n")


def live_section(seconds: float) -> str:
    from throughput import run

    from live_helpers import full_sets
    from tracker.io.config import ArmtrackConfig, SyncConfig
    from tracker.live.service import build_pipeline
    from tracker.sim.live import prerender

    rows = []
    sims = {r: sim_for(r, 40, n_hold_poses=2, hold_frames=5, move_frames=15) for r in (False, True)}
    frames = {r: prerender(SimWorld(s), progress=True) for r, s in sims.items()}
    for rep in range(2):
        for rolling in (False, True):
            label = "rolling, corrected" if rolling else "global shutter"
            r = run(sims[rolling], frames[rolling], seconds, lockstep=False, fps=30.0, sync_mode="interpolate",
                    warmup_s=15.0)  # camera processes take ~11 s to come up on a loaded machine
            pipeline, world = build_pipeline(ArmtrackConfig(sim=sims[rolling], sync=SyncConfig(mode="interpolate")),
                                             progress=False, sim_images=frames[rolling])
            got = full_sets(pipeline, 300, 3)
            tri = sum(len(fs.detections) == 3 and not fs.missing for fs, _ in got) / len(got)
            t0, period = pipeline.sim.trigger.t0, sims[rolling].frames / 30.0
            e = np.array([1e3 * np.linalg.norm(np.array(j.position_m)
                                               - world.true_centers_at((p.timestamp - t0) % period)[j.tag_id])
                          for _, p in got for j in p.joints])
            rows.append([f"{label} (run {rep + 1})", r["sets_per_s"], r["fused_p50_ms"], r["fused_p99_ms"], r["p50_ms"],
                         r["p99_ms"], f"{100 * tri:.1f}%", float(np.median(e)), float(np.percentile(e, 96))])
            print(rows[-1], flush=True)
    head = ["cameras (30 fps, camera processes, interpolate)", "sets/s", "fused p50 ms", "fused p99 ms", "WS p50 ms",
            "WS p99 ms", "trinocular sets", "median mm", "p96 mm"]
    return ("### Live: served simulated cameras, latency capture -> fused and -> WebSocket client (interleaved runs); "
            "trinocular sets and errors over 300 sets from the first with every camera\n\n" + md_table(head, rows) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--calib", nargs="+", default=["100x3", "240x5"], help="calibration sequences: FRAMESxPOSES")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--live-only", action="store_true", help="re-measure the live rows only (the section's others kept)")
    a = ap.parse_args()
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    if a.live_only:
        from _common import RESULTS

        text = RESULTS.read_text()
        begin, end = "<!-- rolling_shutter:begin -->", "<!-- rolling_shutter:end -->"
        body = text[text.index(begin) + len(begin):text.index(end)].strip()
        live = live_section(a.seconds)
        body = body[: body.index("### Live")] + f"Live rows re-measured at commit {commit}; machine: {machine_info()}\n\n" + live
        write_section("rolling_shutter", body)
        return
    with tempfile.TemporaryDirectory() as d:
        off = offline_section(a.frames, Path(d))
        print(off, flush=True)
        cal = calibration_section([tuple(int(v) for v in c.split("x")) for c in a.calib], Path(d))
        print(cal, flush=True)
    live = live_section(a.seconds)
    print(live)
    write_section("rolling_shutter", "## Rolling-shutter cameras (benchmarks/rolling_shutter.py)\n\n"
                  f"Commit {commit}; machine: {machine_info()}\n\n" + off + "\n" + cal + "\n" + live)


if __name__ == "__main__":
    main()

"""Free-running cameras: accuracy of time alignment against frame-index pairing, clock-offset
estimation, and the live latency of interpolating vs predicting. Writes
benchmarks/results.md (section free_running).

    python benchmarks/free_running.py [--frames 120] [--seconds 8]

Offline rows track rendered data sets with the true rig; errors are distances to the exact
truth at each pose's own timestamp. The live modes are also emulated offline, on the same
frames, by hiding from each instant the frames a live service would not have yet
(interpolate: everything after each camera's first frame past the instant; predict:
everything after the instant).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.align.offsets import estimate_time_offsets  # noqa: E402
from tracker.align.timeline import EXACT_S, CameraTimeline, align_frame_set  # noqa: E402
from tracker.fuse.pipeline import Tracker  # noqa: E402
from tracker.sim.settings import default_sim_settings  # noqa: E402
from tracker.io.poses import read_poses  # noqa: E402
from tracker.io.rig import read_rig  # noqa: E402
from tracker.io.scene import read_scene  # noqa: E402
from tracker.offline.accuracy import error_stats_mm  # noqa: E402
from tracker.offline.track import (  # noqa: E402
    dataset_sources,
    dataset_timestamps,
    detect_timelines,
    track_dataset,
)
from tracker.sim.dataset import write_dataset  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402


def sim_for(free: bool, frames: int, offset_cam1: float = 0.0, fps: float = 30.0, **kw):
    base = default_sim_settings()
    period = 1 / fps
    cams = [c.model_copy(update=dict(phase_s=i * period / 3, timestamp_jitter_s=0.0005,
                                     time_offset_s=offset_cam1 if c.name == "cam1" else 0.0) if free else {})
            for i, c in enumerate(base.cameras)]
    return default_sim_settings(cameras=cams, frames=frames, fps=fps, **kw)


def errors_mm(poses, world) -> tuple[np.ndarray, float]:
    e, mono, n = [], 0, 0
    for p in poses:
        truth = world.true_centers_at(p.timestamp)
        for j in p.joints:
            e.append(np.linalg.norm(np.array(j.position_m) - truth[j.tag_id]))
            mono += j.method == "mono"
            n += 1
    return np.array(e), mono / max(n, 1)


def stats_row(label, e, mono, n_sets, n_ref):
    s = error_stats_mm(e)
    return [label, s["median_mm"], s["p96_mm"], s["max_mm"], f"{s['pct_under_3mm']:.1f}%",
            f"{100 * n_sets / n_ref:.0f}%", f"{100 * mono:.0f}%"]


def emulate_live(timelines: dict[str, CameraTimeline], rig, scene, mode: str):
    """The live aligner's view of each reference instant: frames not yet arrived are hidden."""
    tracker = Tracker(rig, scene)
    ref = timelines["cam0"]
    out = []
    for n, t in enumerate(ref.times_s[1:-1]):
        cut = {}
        for c, tl in timelines.items():
            if mode == "interpolate":
                k = int(np.searchsorted(tl.times_s, t - EXACT_S))  # first frame at or after t
                keep = k + 1
            else:
                keep = int(np.searchsorted(tl.times_s, t + EXACT_S, side="right"))
            cut[c] = CameraTimeline(c, tl.times_s[:keep], tl.tags[:keep], jitter_s=tl.jitter_s, period_s=tl.period_s)
        fs = align_frame_set(cut, [j.tag_id for j in scene.joints], n, float(t), mode, max_after=1)
        out.append(tracker.fuse(fs)["nview"])
    tracker.close()
    return out


def accuracy_section(frames: int, tmp: Path) -> str:
    rows = []
    worlds = {}
    for name, free, kw in [("triggered", False, {}), ("free-running", True, {}),
                           ("free-running, fast arm", True, {"hold_frames": 4, "move_frames": 8})]:
        sim = sim_for(free, frames, **kw)
        world = SimWorld(sim)
        worlds[name] = world
        ts = np.arange(0, frames / sim.fps, 0.002)
        wrist = np.array([world.true_centers_at(t)[3] for t in ts])
        v = np.linalg.norm(np.diff(wrist, axis=0), axis=1).max() / 0.002
        ds = write_dataset(sim, tmp / name.replace(" ", "_").replace(",", ""), with_calib=False, progress=True)
        for method in ("nview", "pairwise_centroid"):
            out = tmp / f"{ds.name}.{method}.jsonl"
            track_dataset(ds, ds / "rig_true.yaml", out, [method], progress=False)
            poses = list(read_poses(out))
            e, mono = errors_mm(poses, world)
            rows.append(stats_row(f"{name} (wrist <= {v:.1f} m/s), {method}, "
                                  f"{'offline cubic' if free else 'frame sets as taken'}", e, mono, len(poses), frames))
        if not free:
            continue
        # naive frame-index pairing: the same frames without their timestamps
        for cam in sim.cameras:
            (ds / "frames" / cam.name / "timestamps.csv").rename(ds / f"{cam.name}.timestamps.csv")
        out = tmp / f"{ds.name}.naive.jsonl"
        track_dataset(ds, ds / "rig_true.yaml", out, ["nview"], progress=False)
        for cam in sim.cameras:
            (ds / f"{cam.name}.timestamps.csv").rename(ds / "frames" / cam.name / "timestamps.csv")
        poses = list(read_poses(out))
        e, mono = errors_mm(poses, world)
        rows.append(stats_row(f"{name}, nview, naive frame-index pairing", e, mono, len(poses), frames))
        scene = read_scene(ds / "scene.json")
        rig = read_rig(ds / "rig_true.yaml")
        src = dataset_sources(ds, scene.cameras)
        tl = detect_timelines(rig, scene, src, dataset_timestamps(ds, src), sim.fps, progress=False)
        for mode in ("interpolate", "predict"):
            poses = emulate_live(tl, rig, scene, mode)
            e, mono = errors_mm(poses, world)
            label = "live interpolate (3 frames, waits for 1)" if mode == "interpolate" else "live predict (extrapolated)"
            rows.append(stats_row(f"{name}, nview, {label}", e, mono, len(poses), frames))
    # an unknown clock offset
    sim = sim_for(True, frames, offset_cam1=0.007)
    world = SimWorld(sim)
    ds = write_dataset(sim, tmp / "offset", with_calib=False, progress=True)
    out = tmp / "offset.unknown.jsonl"
    track_dataset(ds, ds / "rig_true.yaml", out, ["nview"], progress=False)
    e, mono = errors_mm(list(read_poses(out)), world)
    rows.append(stats_row("free-running, cam1 +7 ms late, offset unknown", e, mono, len(list(read_poses(out))), frames))
    scene = read_scene(ds / "scene.json")
    rig = read_rig(ds / "rig_true.yaml")
    src = dataset_sources(ds, scene.cameras)
    tl = detect_timelines(rig, scene, src, dataset_timestamps(ds, src), sim.fps, progress=False)
    t0 = time.perf_counter()
    est = estimate_time_offsets(tl, rig.cameras, [j.tag_id for j in scene.joints], "cam0")
    est_s = time.perf_counter() - t0
    rig_est = type(rig).from_cameras([c.with_time_offset(est[c.name].time_offset_s) if c.name in est else c for c in rig])
    out = tmp / "offset.estimated.jsonl"
    track_dataset(ds, None, out, ["nview"], progress=False, rig=rig_est)
    e, mono = errors_mm(list(read_poses(out)), world)
    rows.append(stats_row(f"free-running, cam1 +7 ms late, offset estimated "
                          f"(cam1 {1e3 * est['cam1'].time_offset_s:+.2f} ms, cam2 {1e3 * est['cam2'].time_offset_s:+.2f} "
                          f"ms; {est_s:.1f} s)", e, mono, len(list(read_poses(out))), frames))
    head = ["case (true rig)", "median mm", "p96 mm", "max mm", "< 3 mm", "coverage of ref frames", "mono"]
    return (f"### Accuracy: {frames} frames at 30 fps per camera; free-running = phases 0, 1/3, 2/3 of the period, "
            "0.5 ms timestamp noise\n\n" + md_table(head, rows) + "\n")


def latency_section(seconds: float) -> str:
    from throughput import run

    from tracker.sim.live import prerender

    rows = []
    for fps in (30.0, 60.0):
        sim = sim_for(True, 60, fps=fps)
        frames = prerender(SimWorld(sim), progress=True)
        for rep in range(2):
            for mode in ("interpolate", "predict"):
                r = run(sim, frames, seconds, lockstep=False, fps=fps, sync_mode=mode)
                print(fps, mode, r)
                rows.append([f"{fps:.0f} fps free-running, {mode} (run {rep + 1})", r["sets_per_s"], r["fused_p50_ms"],
                             r["fused_p99_ms"], r["p50_ms"], r["p99_ms"], r["dropped"]])
    head = ["mode", "sets/s", "fused p50 ms", "fused p99 ms", "WS p50 ms", "WS p99 ms", "dropped frames"]
    return ("### Live latency: three free-running cameras (phases 0, 1/3, 2/3), camera processes, capture -> "
            "fused and -> WebSocket client, interleaved runs\n\n" + md_table(head, rows) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seconds", type=float, default=8.0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        acc = accuracy_section(a.frames, Path(d))
    print(acc)
    lat = latency_section(a.seconds)
    print(lat)
    write_section("free_running", "## Free-running cameras (benchmarks/free_running.py)\n\n"
                  f"Machine: {machine_info()}\n\n" + acc + "\n" + lat)


if __name__ == "__main__":
    main()

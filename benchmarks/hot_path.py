"""The tracking loop's own cost per frame set: assembly (time alignment), fusion and the
server's share (what the tracking thread does to hand a set to the server), measured on
real detections of simulated free-running cameras, one set at a time as the live loop
runs them, without cameras or sockets. Costs are the tracking thread's CPU time
(time.thread_time), so that other load on the machine does not count in them.

    python benchmarks/hot_path.py [--sets 600] [--profile] [--json OUT]
    python benchmarks/hot_path.py --compare REV      # REV's own hot_path.py, same data, interleaved

Detections are computed once (real AprilTag detection on rendered frames) and kept in a
pickle under the system temp folder, so that a comparison with an older revision feeds both
the very same detections. --compare checks REV out into a temporary git worktree and runs
its benchmarks/hot_path.py in a subprocess (its own tracker/ and server/ first on the path).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pickle
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

CONFIGS = {"3x3": (3, 3), "6x6": (6, 6)}
DETECT_LATENCY_S = 0.005  # a frame's detections reach the loop this long after its capture


# ---------------------------------------------------------------------------- data
def sim_for(n_cams: int, n_joints: int, frames: int):
    """Free-running cameras (evenly spread phases, 0.5 ms timestamp noise), as in the demo."""
    from tracker.io.scene import JointSpec
    from tracker.sim.settings import SimArmSpec, default_sim_settings

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from accuracy import cameras_at

    base = default_sim_settings(frames=frames, seed=6)
    cams = cameras_at(1.7, n_cams) if n_cams != 3 else base.cameras
    cams = [c.model_copy(update={"phase_s": i / (n_cams * base.fps), "timestamp_jitter_s": 0.0005})
            for i, c in enumerate(cams)]
    joints = [JointSpec(name=f"joint{k + 1}", tag_id=k + 1, size_m=0.06) for k in range(n_joints)]
    arm = SimArmSpec(link_lengths_m=[0.13] * max(n_joints - 1, 1)) if n_joints > 4 else SimArmSpec()
    return default_sim_settings(frames=frames, seed=6, cameras=cams, joints=joints, arm=arm)


def detections_file(n_cams: int, n_joints: int, frames: int) -> Path:
    """Rendered and detected once; (sim settings json, [(camera, capture time, [(tag, corners,
    centre, margin)])] in capture order)."""
    path = Path(tempfile.gettempdir()) / f"armtrack-hotpath-{n_cams}x{n_joints}-{frames}.pkl"
    if path.exists():
        return path
    from tracker.fuse.pipeline import Tracker
    from tracker.sim.live import prerender
    from tracker.sim.scene import SimWorld

    sim = sim_for(n_cams, n_joints, frames)
    world = SimWorld(sim)
    images = prerender(world, progress=True)
    tracker = Tracker(world.rig, world.scene_spec())
    rows = []
    for k in range(frames):
        for cam in world.rig.names:
            dets = tracker.detect(cam, images[cam][k], k)
            rows.append((cam, world.reported_time(cam, k),
                         [(d.tag_id, d.corners_px, d.center_px, d.decision_margin) for d in dets]))
    tracker.close()
    rows.sort(key=lambda r: r[1])
    path.write_bytes(pickle.dumps((sim.model_dump_json(), rows)))
    return path


# ---------------------------------------------------------------------------- the loop
def _drain(conn) -> None:
    """The far end of a hand-off pipe: reads and discards (in a process of its own)."""
    try:
        while True:
            conn.recv_bytes()
    except (EOFError, OSError):
        pass


def server_sink(pipeline, rerun: bool = False):
    """What the server asks of the tracking thread per frame set: the server runs in a
    process of its own (server/process.py), so this is encoding the poses and writing them
    down its pipe (to a real reading process here); with rerun, also packing the frame set
    for the Rerun process and writing it down a second pipe (tracker/io/rerun_live.py)."""
    from server.process import ServerProcess
    from tracker.io.config import ServerConfig
    from tracker.io.rerun_live import pack_frame_set
    from tracker.live.handoff import PipeWriter
    from tracker.live.worker import MP_CONTEXT

    srv = ServerProcess(ServerConfig(), pipeline)  # its process is not started: a drain reads its pipe
    MP_CONTEXT.Process(target=_drain, args=(srv._data_r,), daemon=True).start()
    sinks = [lambda fs, poses, images: srv.send_poses(poses, pipeline.stats.last_latency_s)]
    if rerun:
        r, w = MP_CONTEXT.Pipe(duplex=False)
        MP_CONTEXT.Process(target=_drain, args=(r,), daemon=True).start()
        writer = PipeWriter(w)
        sinks.append(lambda fs, poses, images: writer.send(pack_frame_set(fs, poses)))

    def sink(fs, poses, images):
        for s in sinks:
            s(fs, poses, images)

    return sink


def snapshot_cost_us(pipeline, n: int = 200) -> float:
    """The server's status update (5 Hz, a thread of the tracking process: the pipeline's
    ServiceStatus, encoded): CPU per call."""
    from server.process import status_message

    t0 = time.thread_time()
    for _ in range(n):
        status_message(pipeline.status())
    return (time.thread_time() - t0) / n * 1e6


class _Idle:
    """A source that is never opened (the workers are not started)."""

    def __init__(self, name):
        self.name = name


def measure(path: Path, n_sets: int, profile: bool, rerun: bool = False) -> dict:
    from tracker.datatypes import TagDetection
    from tracker.fuse.pipeline import Tracker
    from tracker.io.config import SyncConfig
    from tracker.sim.settings import SimSettings
    from tracker.live.pipeline import LivePipeline
    from tracker.live.worker import CameraFrame
    from tracker.sim.scene import SimWorld

    sim_json, rows = pickle.loads(path.read_bytes())
    world = SimWorld(SimSettings.model_validate_json(sim_json))
    tracker = Tracker(world.rig, world.scene_spec())
    names = world.rig.names
    pipeline = LivePipeline(tracker, [_Idle(n) for n in names], tracker.detector_settings, SyncConfig(),
                            camera_workers="thread")
    pipeline.add_sink(server_sink(pipeline, rerun))
    live = set(names)
    span = rows[-1][1] - rows[0][1] + 1.0 / world.sim.fps
    per_set: list[tuple[float, float, float]] = []  # (assembly, fusion + sinks, total) seconds
    fuse = pipeline._fuse
    timings: dict[str, float] = {}

    def timed_fuse(g):
        t0 = time.thread_time()
        fuse(g)
        timings["fuse"] = timings.get("fuse", 0.0) + time.thread_time() - t0

    prof = cProfile.Profile() if profile else None
    seq = {n: 0 for n in names}
    lap = 0
    while len(per_set) < n_sets:
        for cam, t_cap, dets in rows:
            t = t_cap + lap * span
            f = CameraFrame(cam, t, seq[cam], [TagDetection(cam, seq[cam], tid, c, m, dm) for tid, c, m, dm in dets],
                            ready_time=t + DETECT_LATENCY_S)
            seq[cam] += 1
            timings.clear()
            if prof:
                prof.enable()
            t0 = time.thread_time()
            pipeline.aligner.add(f, t + DETECT_LATENCY_S, live)
            n_before = pipeline.stats.frame_sets
            for g in pipeline.aligner.ready(live, t + DETECT_LATENCY_S):
                timed_fuse(g)
            dt = time.thread_time() - t0
            if prof:
                prof.disable()
            if pipeline.stats.frame_sets > n_before:
                per_set.append((dt - timings["fuse"], timings["fuse"], dt))
            elif per_set:  # frames that completed no set: their assembly counts to the next set
                a, b, c = per_set[-1]
                per_set[-1] = (a + dt, b, c + dt)
        lap += 1
    snapshot_us = snapshot_cost_us(pipeline)
    tracker.close()
    a = np.array(per_set[20:]) * 1e6  # the first sets warm caches up
    out = {"snapshot_us": snapshot_us, "sets": len(a), "cameras": len(names), "joints": len(world.sim.joints),
           "assembly_us": float(np.median(a[:, 0])), "fusion_serving_us": float(np.median(a[:, 1])),
           "total_us": float(np.median(a[:, 2])), "total_p99_us": float(np.percentile(a[:, 2], 99))}
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
        out["profile"] = s.getvalue()
    return out


def run_revision(rev: str, args: list[str]) -> dict:
    """This benchmark as revision rev has it, on the same detections."""
    wt = Path(tempfile.mkdtemp(prefix="armtrack-rev-"))
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), rev], check=True,
                   capture_output=True)
    try:
        with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
            env = {"PYTHONPATH": f"{wt}:{wt / 'tests'}", "PATH": "/usr/bin:/bin"}
            subprocess.run([sys.executable, str(wt / "benchmarks" / "hot_path.py"), *args, "--json", tmp.name],
                           check=True, env=env, cwd=wt)
            return json.loads(Path(tmp.name).read_text())
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], capture_output=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=600, help="frame sets measured per configuration")
    ap.add_argument("--frames", type=int, default=40, help="rendered frame sets per configuration (replayed)")
    ap.add_argument("--profile", action="store_true", help="cProfile the 3x3 loop and print the top functions")
    ap.add_argument("--json", help="write the figures here (for --compare)")
    ap.add_argument("--compare", metavar="REV", help="also run REV's hot_path.py on the same data, interleaved")
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/results.md")
    a = ap.parse_args()
    files = {k: detections_file(c, j, a.frames) for k, (c, j) in CONFIGS.items()}
    results = {}
    runs = [(k, p, False) for k, p in files.items()] + [("3x3 + Rerun hand-off", files["3x3"], True)]

    def measure_all(profile: bool) -> dict:
        out = {}
        for k, p, rerun in runs:
            out[k] = measure(p, a.sets, profile=profile and k == "3x3", rerun=rerun)
            print(k, {x: round(v, 1) if isinstance(v, float) else v for x, v in out[k].items() if x != "profile"},
                  flush=True)
        return out

    results = measure_all(a.profile)
    if a.json:
        Path(a.json).write_text(json.dumps(results))
        return
    before = run_revision(a.compare, ["--sets", str(a.sets), "--frames", str(a.frames)]) if a.compare else None
    if a.compare:  # interleaved: this revision again after the other one
        again = measure_all(False)
        for k in results:
            for x in ("assembly_us", "fusion_serving_us", "total_us", "total_p99_us"):
                results[k][x] = float(np.median([results[k][x], again[k][x]]))
    rows = []
    for k, r in results.items():
        row = [k, r["assembly_us"] / 1e3, r["fusion_serving_us"] / 1e3, r["total_us"] / 1e3, r["total_p99_us"] / 1e3]
        if before:
            b = before.get(k)
            row += [b["total_us"] / 1e3, b["total_us"] / r["total_us"]] if b else ["-", "-"]
        rows.append(row)
    head = ["cameras x joints", "assembly ms/set", "fusion + serving ms/set", "total ms/set (median)",
            "total p99 ms"] + ([f"total before ({a.compare}) ms", "speed-up"] if before else [])
    body = ["## Hot path: the tracking loop's cost per frame set (benchmarks/hot_path.py)", "",
            f"Machine: {machine_info()}", "",
            "Real detections of simulated free-running cameras (phases spread over a period, 0.5 ms timestamp noise) "
            f"fed one camera frame at a time to the live loop's own code (TimeAligner, Tracker.fuse, the server's sink), "
            f"{a.sets} frame sets per row; the tracking thread's CPU time per set. Medians of the runs.", "",
            md_table(head, rows), "",
            f"The server's status snapshot (a thread of the tracking process, 5 times a second): "
            f"{results['3x3']['snapshot_us']:.0f} us per snapshot.", ""]
    if "profile" in results["3x3"]:
        body += ["cProfile of the 3x3 loop (top functions by own time):", "", "```",
                 results["3x3"]["profile"].strip(), "```", ""]
    text = "\n".join(body)
    print(text)
    if not a.no_write:
        write_section("hot_path", text)


if __name__ == "__main__":
    main()

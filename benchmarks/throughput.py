"""Throughput and latency of the live service: simulated cameras at 1280x720 with frames
pre-rendered (rendering is not measured), through detection, fusion, the server and a
WebSocket client on loopback. Writes benchmarks/results.md.

    python benchmarks/throughput.py [--seconds 8] [--quick]

Modes: "lockstep" releases the next frame to every camera as soon as all have taken the
previous one (the maximum sustainable rate); "paced 60 fps" triggers the cameras at 60 Hz
and measures latency at that rate. Latency is from the frame set's capture time to the
detections, to fusion, and to the WebSocket client's receipt (same monotonic clock, same
machine). Camera workers in processes (the default) and in threads are compared.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine_info, md_table, write_section  # noqa: E402
from accuracy import cameras_at  # noqa: E402
from live_helpers import ServerThread, free_port  # noqa: E402

from server.app import create_app  # noqa: E402
from tracker.io.config import ArmtrackConfig, ServerConfig  # noqa: E402
from tracker.io.scene import JointSpec  # noqa: E402
from tracker.live.service import build_pipeline  # noqa: E402
from tracker.sim.live import prerender  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402
from tracker.sim.settings import SimArmSpec, default_sim_settings  # noqa: E402


def ws_client(port: int, stop, out) -> None:
    """In a process of its own, as a real client is (CLOCK_MONOTONIC is system-wide, so the
    frame set's capture time can be compared with the receipt time)."""
    from websockets.sync.client import connect

    lat = []
    with connect(f"ws://127.0.0.1:{port}/v1/stream") as ws:
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=1)
            except TimeoutError:
                continue
            now = time.monotonic()
            lat.append((now, now - json.loads(msg)["timestamp"]))
    out.put(lat)


def run(sim, frames, seconds: float, lockstep: bool, fps: float | None = None, rerun: bool = False,
        warmup_s: float = 3.0, camera_workers: str = "process", sync_mode: str = "interpolate",
        server: str = "process") -> dict:
    """server: "process" (the REST/WebSocket server in a process of its own, what `serve`
    runs) or "thread" (uvicorn in the tracking process)."""
    cfg = ArmtrackConfig(sim=sim, live={"camera_workers": camera_workers}, sync={"mode": sync_mode})
    pipeline, world = build_pipeline(cfg, fps=fps, lockstep=lockstep, sim_images=frames, progress=False)
    logger = None
    tmp = None
    if rerun:
        from tracker.io.rerun_live import LiveRerun

        tmp = tempfile.TemporaryDirectory()
        logger = LiveRerun(pipeline.tracker.rig, pipeline.tracker.scene, "save", str(Path(tmp.name) / "b.rrd"),
                           camera_every=4)  # as `serve --rerun` does
        logger.attach(pipeline)
    port = free_port()
    stop = mp.Event()
    out = mp.Queue()
    if server == "process":
        from server.process import ServerProcess

        srv = ServerProcess(ServerConfig(port=port), pipeline)
        srv.start()
        pipeline.start()
        ctx = contextlib.nullcontext()
    else:
        ctx = ServerThread(create_app(ServerConfig(), pipeline), port)
    with ctx:
        proc = mp.Process(target=ws_client, args=(port, stop, out), daemon=True)
        proc.start()
        time.sleep(warmup_s)
        n0, d0 = pipeline.stats.frame_sets, pipeline.dropped_frames
        t0 = time.monotonic()
        time.sleep(seconds)
        n1, d1 = pipeline.stats.frame_sets, pipeline.dropped_frames
        t1 = time.monotonic()
        status = pipeline.camera_status()
        fuse_ms = pipeline.stats.fuse_ms
        stages = np.array([r for r in list(pipeline.stats.recent) if t0 <= r[0] <= t1]) * 1e3
        stop.set()
        samples = out.get(timeout=10)
        proc.join(5)
    if server == "process":
        srv.stop()
        pipeline.stop()
    if logger is not None:
        logger.close()
        tmp.cleanup()
    L = np.array([x for t, x in samples if t0 <= t <= t1]) * 1e3
    return {
        "sets_per_s": (n1 - n0) / (t1 - t0),
        "ws_msgs_per_s": len(L) / (t1 - t0),
        "detected_p50_ms": float(np.percentile(stages[:, 2], 50)) if stages.size else float("nan"),
        "detected_p99_ms": float(np.percentile(stages[:, 2], 99)) if stages.size else float("nan"),
        "fused_p50_ms": float(np.percentile(stages[:, 1], 50)) if stages.size else float("nan"),
        "fused_p99_ms": float(np.percentile(stages[:, 1], 99)) if stages.size else float("nan"),
        "p50_ms": float(np.percentile(L, 50)) if L.size else float("nan"),
        "p99_ms": float(np.percentile(L, 99)) if L.size else float("nan"),
        "detect_ms": float(np.mean([s.detect_ms for s in status.values()])),
        "fuse_ms": fuse_ms,
        "dropped": d1 - d0,
    }


def ping_pong(frames: dict[str, list]) -> dict[str, list]:
    """Each camera's frames forwards then backwards (0..N-1..1), so that the looped playback
    has no jump: the simulated trajectory ends ~90 mm from where it starts, and that jump,
    once a loop, made every camera lose its tags and run full-frame searches together, a
    latency tail that no arm makes (it dominated the p99 at 60 fps once ROI boxes were one
    per tag)."""
    return {c: list(f) + list(f)[-2:0:-1] for c, f in frames.items()}


def sim_with(n_cams: int = 3, n_joints: int = 3, frames: int = 60):
    joints = [JointSpec(name=f"joint{k + 1}", tag_id=k + 1, size_m=0.06) for k in range(n_joints)]
    arm = SimArmSpec(link_lengths_m=[0.13] * max(n_joints - 1, 1)) if n_joints > 4 else SimArmSpec()
    cams = cameras_at(1.7, n_cams) if n_cams != 3 else default_sim_settings().cameras
    return default_sim_settings(frames=frames, seed=6, cameras=cams, joints=joints, arm=arm)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--frames", type=int, default=60, help="pre-rendered frame sets per camera (looped)")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    rows = []
    cache = {}

    def frames_for(n_cams, n_joints):
        key = (n_cams, n_joints)
        if key not in cache:
            sim = sim_with(n_cams, n_joints, a.frames)
            cache[key] = (sim, ping_pong(prerender(SimWorld(sim), progress=True)))
        return cache[key]

    def measure(label, n_cams=3, n_joints=3, workers="process", **kw):
        sim, fr = frames_for(n_cams, n_joints)
        r = run(sim, fr, a.seconds, camera_workers=workers, **kw)
        print(label, {k: round(v, 2) for k, v in r.items()}, flush=True)
        rows.append([label, workers, n_cams, n_joints, r["sets_per_s"], r["ws_msgs_per_s"], r["detected_p50_ms"],
                     r["detected_p99_ms"], r["fused_p50_ms"], r["fused_p99_ms"], r["p50_ms"], r["p99_ms"],
                     r["detect_ms"], r["fuse_ms"], r["dropped"]])
        return r

    # Every comparison is interleaved and quoted as medians: single runs on this machine
    # differ by ~10% between themselves, the size of some effects measured
    n = 2 if a.quick else 3
    paced = {"process": [], "thread": []}
    for k in range(n):
        for w in ("process", "thread"):
            paced[w].append(measure(f"paced 60 fps, run {k + 1}", workers=w, lockstep=False, fps=60.0))
    paced_rr = measure("paced 60 fps + Rerun save", lockstep=False, fps=60.0, rerun=True)
    offs, ons, thr = [], [], []
    for k in range(n):
        offs.append(measure(f"lockstep (max rate), run {k + 1}", lockstep=True)["sets_per_s"])
        ons.append(measure(f"lockstep + Rerun save, run {k + 1}", lockstep=True, rerun=True)["sets_per_s"])
        thr.append(measure(f"lockstep (max rate), run {k + 1}", workers="thread", lockstep=True)["sets_per_s"])
    for c in ([2, 6] if a.quick else [2, 4, 6]):
        measure(f"lockstep, {c} cameras", n_cams=c, lockstep=True)
    measure("lockstep, 6 tags", n_joints=6, lockstep=True)
    measure("paced 60 fps, 6 tags", n_joints=6, lockstep=False, fps=60.0)

    def med(rs, key):
        return float(np.median([r[key] for r in rs]))

    ref, with_rr, thread_max = float(np.median(offs)), float(np.median(ons)), float(np.median(thr))
    cost = 100 * (1 - with_rr / ref)
    body = [
        "## Throughput and latency (benchmarks/throughput.py)", "",
        f"Machine: {machine_info()}", "",
        "Three simulated cameras 1280x720 (pre-rendered, played forwards then backwards in a loop), detection with ROI tracking, fusion (nview), the "
        "FastAPI server on uvicorn and one WebSocket client in a process of its own. Camera workers: `process` (each "
        "camera's source and detector in a process of its own, the service's default) or `thread` (all in the server's "
        f"process). {a.seconds:.0f} s measured per row after 3 s of warm-up.", "",
        "Latencies from the frame set's capture time (same monotonic clock across processes): *detected* = the last "
        "camera's detections ready; *fused* = fusion done (what /v1/stats reports); *WS* = received by the WebSocket "
        "client. *Lockstep* releases the next frame to every camera as soon as all have taken the previous one, so the "
        "cameras outrun the fusion loop: its dropped frames are the cameras' surplus (latest wins), and its latencies are "
        "those of a saturated machine, not figures to quote.", "",
        md_table(["run", "workers", "cameras", "tags", "frame sets/s", "WS msgs/s", "detected p50 ms", "detected p99 ms",
                  "fused p50 ms", "fused p99 ms", "WS p50 ms", "WS p99 ms", "detect ms/frame", "fuse ms/set",
                  "dropped frames"], rows), "",
        "Targets (issue 4): >= 60 frame sets/s sustained, p99 latency < 30 ms (the paper: 16 fps).", "",
        f"- At 60 fps paced, medians of {n} interleaved runs each: camera processes {med(paced['process'], 'sets_per_s'):.1f} "
        f"sets/s, WS latency p50 {med(paced['process'], 'p50_ms'):.1f} ms, p99 {med(paced['process'], 'p99_ms'):.1f} ms "
        f"(worst run {max(r['p99_ms'] for r in paced['process']):.1f} ms); camera threads "
        f"{med(paced['thread'], 'sets_per_s'):.1f} sets/s, p50 {med(paced['thread'], 'p50_ms'):.1f} ms, p99 "
        f"{med(paced['thread'], 'p99_ms'):.1f} ms (worst {max(r['p99_ms'] for r in paced['thread']):.1f} ms). "
        f"With Rerun saving: p99 {paced_rr['p99_ms']:.1f} ms.",
        f"- Maximum rate (lockstep), medians of {n} interleaved runs: camera processes {ref:.1f} sets/s "
        f"({ref / 16:.1f}x the paper's 16 fps), camera threads {thread_max:.1f} sets/s "
        f"({100 * (ref / thread_max - 1):+.0f}% for processes).",
        f"- Rerun logging cost (images off, live overlays every 4th set as `serve --rerun` does): median {with_rr:.1f} "
        f"sets/s with vs {ref:.1f} without, runs interleaved = {cost:.1f}% (target < 10%).", "",
    ]
    text = "\n".join(body)
    print(text)
    write_section("throughput", text)


if __name__ == "__main__":
    main()

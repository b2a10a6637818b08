"""Throughput and latency of the live service: simulated cameras at 1280x720 with frames
pre-rendered (rendering is not measured), through detection, fusion, the server and a
WebSocket client on loopback. Writes benchmarks/results.md.

    python benchmarks/throughput.py [--seconds 8] [--quick]

Modes: "lockstep" releases the next frame to every camera as soon as all have taken the
previous one (the maximum sustainable rate); "paced 60 fps" triggers the cameras at 60 Hz
and measures latency at that rate. Latency is from the frame set's capture time to the
WebSocket client's receipt (same monotonic clock, same machine).
"""

from __future__ import annotations

import argparse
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
from tracker.config import ArmtrackConfig, JointSpec, ServerConfig, SimArmSpec, default_sim_settings  # noqa: E402
from tracker.service import build_pipeline  # noqa: E402
from tracker.sim.live import prerender  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402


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
        warmup_s: float = 3.0, camera_workers: str = "process") -> dict:
    cfg = ArmtrackConfig(sim=sim, live={"camera_workers": camera_workers})
    pipeline, world = build_pipeline(cfg, fps=fps, lockstep=lockstep, sim_images=frames, progress=False)
    logger = None
    tmp = None
    if rerun:
        from tracker.rerun_log import RerunLogger

        tmp = tempfile.TemporaryDirectory()
        logger = RerunLogger(pipeline.tracker.rig, pipeline.tracker.scene, "save", str(Path(tmp.name) / "b.rrd"),
                             camera_every=4)  # as `serve --rerun` does
        logger.attach(pipeline)
    app = create_app(ServerConfig(), pipeline)
    port = free_port()
    stop = mp.Event()
    out = mp.Queue()
    with ServerThread(app, port):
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
            cache[key] = (sim, prerender(SimWorld(sim), progress=True))
        return cache[key]

    def measure(label, n_cams=3, n_joints=3, **kw):
        sim, fr = frames_for(n_cams, n_joints)
        r = run(sim, fr, a.seconds, **kw)
        print(label, {k: round(v, 2) for k, v in r.items()})
        rows.append([label, n_cams, n_joints, r["sets_per_s"], r["ws_msgs_per_s"], r["p50_ms"], r["p99_ms"],
                     r["fused_p99_ms"], r["detect_ms"], r["fuse_ms"], r["dropped"]])
        return r

    # Rerun on and off interleaved, medians of each: single runs here differ by ~10% between
    # themselves, the size of the effect to measure
    offs, ons = [], []
    for k in range(2 if a.quick else 3):
        offs.append(measure(f"lockstep (max rate), run {k + 1}", lockstep=True)["sets_per_s"])
        ons.append(measure(f"lockstep + Rerun save, run {k + 1}", lockstep=True, rerun=True)["sets_per_s"])
    paced = measure("paced 60 fps", lockstep=False, fps=60.0)
    for k in ([2, 6] if a.quick else [2, 4, 6]):
        measure(f"lockstep, {k} cameras", n_cams=k, lockstep=True)
    measure("lockstep, 6 tags", n_joints=6, lockstep=True)
    ref = float(np.median(offs))
    with_rr = {"sets_per_s": float(np.median(ons))}
    cost = 100 * (1 - with_rr["sets_per_s"] / ref)
    body = [
        "## Throughput and latency (benchmarks/throughput.py)", "",
        f"Machine: {machine_info()}", "",
        f"Three simulated cameras 1280x720 (pre-rendered, looped), detection with ROI tracking, fusion (nview), "
        f"the FastAPI server and one WebSocket client, all in one process; {a.seconds:.0f} s measured after "
        "2 s of warm-up per row. WS latency: capture time of the frame set -> receipt by a WebSocket client in "
        "another process; fused latency: capture -> fusion done, as the server's /v1/stats reports it (its "
        "window of the last 2000 frame sets starts in the warm-up).", "",
        md_table(["run", "cameras", "tags", "frame sets/s", "WS msgs/s", "WS latency p50 ms", "WS latency p99 ms",
                  "fused latency p99 ms (last 2000 sets, warm-up included)", "detect ms/frame", "fuse ms/set", "dropped frames"], rows), "",
        f"Targets (issue 4): >= 60 frame sets/s sustained, p99 latency < 30 ms (the paper: 16 fps). "
        f"Max rate here {ref:.1f} sets/s ({ref / 16:.1f}x the paper's 16 fps); at 60 fps paced: "
        f"{paced['sets_per_s']:.1f} sets/s, p99 {paced['p99_ms']:.1f} ms.", "",
        f"Rerun logging cost (images off): median {with_rr['sets_per_s']:.1f} sets/s with vs {ref:.1f} without, "
        f"runs interleaved = {cost:.1f}% (target < 10%).", "",
    ]
    text = "\n".join(body)
    print(text)
    write_section("throughput", text)


if __name__ == "__main__":
    main()

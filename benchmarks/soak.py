"""Bounded soak: the simulated rig at 60 fps (or at full rate, lockstep) for a few minutes
with WebSocket clients attached (some never read) and a recording on disk. Reports the
memory slope after warm-up (the service's process and its camera processes), the latency
distribution over the whole run (rare stalls, such as a long garbage collection, show in
its tail and in dropped frames, not in an 8 s benchmark), and checks that no frame set was
lost between the tracker and the recording.

    python benchmarks/soak.py [--minutes 3] [--fps 60 | --fps 0 for lockstep]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine_info, write_section  # noqa: E402
from live_helpers import ServerThread, free_port  # noqa: E402

from server.app import create_app  # noqa: E402
from tracker.io.config import ArmtrackConfig, ServerConfig  # noqa: E402
from tracker.sim.settings import default_sim_settings  # noqa: E402
from tracker.io.recorder import Recorder  # noqa: E402
from tracker.live.service import build_pipeline  # noqa: E402
from tracker.sim.live import prerender  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402


def client(port: int, i: int, stop, received) -> None:
    from websockets.sync.client import connect

    # no client-side keepalive: a client that never reads would otherwise close itself
    with connect(f"ws://127.0.0.1:{port}/v1/stream", ping_interval=None) as ws:
        while not stop.is_set():
            if i % 3 == 2:  # every third client never reads
                time.sleep(0.2)
                continue
            try:
                ws.recv(timeout=1)
                received[i] += 1
            except TimeoutError:
                pass
            except Exception:  # noqa: BLE001 - dropped by the server: that is allowed for it
                return


def rss_mib(pid: int | str = "self") -> float:
    try:
        return int(re.search(r"VmRSS:\s+(\d+)", Path(f"/proc/{pid}/status").read_text()).group(1)) / 1024
    except (OSError, AttributeError):
        return 0.0  # a camera process between restarts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--clients", type=int, default=6)
    ap.add_argument("--fps", type=float, default=60.0, help="simulated camera rate; 0 = lockstep (as fast as it goes)")
    a = ap.parse_args()
    sim = default_sim_settings(frames=60, seed=7)
    frames = prerender(SimWorld(sim))
    pipeline, _ = build_pipeline(ArmtrackConfig(sim=sim), fps=a.fps or None, lockstep=not a.fps, sim_images=frames,
                                 progress=False)
    # (fused at, capture -> fused s), preallocated so that the benchmark's own memory stays flat
    latencies = np.full((int(a.minutes * 60 * (a.fps or 200) * 1.5) + 1000, 2), np.nan)
    n_lat = [0]

    def record_latency(fs, poses, images):
        if n_lat[0] < len(latencies):
            latencies[n_lat[0]] = (time.monotonic(), pipeline.stats.last_latency_s)
            n_lat[0] += 1

    pipeline.add_sink(record_latency)
    tmp = tempfile.TemporaryDirectory()
    rec = Recorder(Path(tmp.name) / "rec", pipeline.tracker.rig, pipeline.tracker.scene)
    pipeline.add_sink(rec)
    app = create_app(ServerConfig(), pipeline)
    port = free_port()
    stop = mp.Event()
    received = mp.Array("l", a.clients)

    samples = []
    with ServerThread(app, port):
        # the clients run in another process, so that this process's memory is the service's alone
        procs = [mp.Process(target=client, args=(port, i, stop, received), daemon=True) for i in range(a.clients)]
        for p in procs:
            p.start()
        t0 = time.monotonic()
        dropped0 = pipeline.dropped_frames
        duration = a.minutes * 60
        # warm-up: the per-joint history ring buffers fill for ServerConfig.history_s (60 s)
        warm = min(ServerConfig().history_s + 15.0, duration / 2)
        while time.monotonic() - t0 < duration:
            time.sleep(5)
            el = time.monotonic() - t0
            cams = sum(rss_mib(w.pid) for w in pipeline.workers.values() if getattr(w, "pid", None))
            samples.append((el, rss_mib() + cams, pipeline.stats.frame_sets, rss_mib(), cams))
            print(f"\r{el:6.0f} s  {samples[-1][2]} frame sets  {pipeline.stats.fps():5.1f} sets/s  RSS {samples[-1][1]:7.1f} MiB",
                  end="", flush=True)
        stop.set()
        dropped = pipeline.dropped_frames - dropped0
        for p in procs:
            p.join(5)
    fused = pipeline.stats.frame_sets
    rec.close()
    lines = sum(1 for _ in open(Path(tmp.name) / "rec" / "poses.jsonl"))
    s = np.array([x for x in samples if x[0] >= warm])
    slopes = [np.polyfit(s[:, 0] / 60, s[:, k], 1)[0] if len(s) >= 2 else float("nan") for k in (1, 3, 4)]
    rate = (samples[-1][2] - samples[0][2]) / (samples[-1][0] - samples[0][0])
    lat = latencies[: n_lat[0]]
    L = lat[lat[:, 0] - t0 >= 5.0, 1] * 1e3  # after the cameras' start-up
    over = int(np.sum(L > 30.0))
    body = "\n".join([
        "## Soak (benchmarks/soak.py)", "",
        f"Machine: {machine_info()}", "",
        f"{a.minutes:g} min, three simulated cameras {'at %g fps' % a.fps if a.fps else 'at full rate (lockstep)'}, "
        f"camera workers: {pipeline.camera_workers}; {a.clients} WebSocket clients (every third never reads), "
        "recording on disk.", "",
        f"- frame sets fused: {fused} ({rate:.1f}/s); lines in the recording: {lines}; lost: {fused - lines}",
        f"- capture -> fused latency over the run (after 5 s of start-up), {L.size} frame sets: p50 "
        f"{np.percentile(L, 50):.1f} ms, p99 {np.percentile(L, 99):.1f} ms, p99.9 {np.percentile(L, 99.9):.1f} ms, "
        f"max {L.max():.1f} ms; {over} sets ({100 * over / max(L.size, 1):.2f}%) over 30 ms; frames dropped: {dropped}",
        f"- memory (the service's process + its camera processes) after {warm:.0f} s warm-up: {s[0, 1]:.1f} -> "
        f"{s[-1, 1]:.1f} MiB RSS, slope {slopes[0]:+.2f} MiB/min (service {slopes[1]:+.2f}, cameras {slopes[2]:+.2f})",
        f"- messages received by the reading clients: {[r for i, r in enumerate(received[:]) if i % 3 != 2]}",
        f"- clients dropped by the server (no progress for 2 s): {app.state.hub.dropped_clients}", "",
    ])
    print("\n" + body)
    write_section("soak", body)
    tmp.cleanup()
    if fused != lines:
        sys.exit(f"{fused - lines} frame sets lost between the tracker and the recording")


if __name__ == "__main__":
    main()

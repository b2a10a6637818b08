"""Bounded soak: the simulated rig at full rate (lockstep) for a few minutes with WebSocket
clients attached (some never read) and a recording on disk. Reports the memory slope after
warm-up and checks that no frame set was lost between the tracker and the recording.

    python benchmarks/soak.py [--minutes 3]
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine_info, write_section  # noqa: E402
from live_helpers import ServerThread, free_port  # noqa: E402

from server.app import create_app  # noqa: E402
from tracker.config import ArmtrackConfig, ServerConfig, default_sim_settings  # noqa: E402
from tracker.recorder import Recorder  # noqa: E402
from tracker.service import build_pipeline  # noqa: E402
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


def rss_mib() -> float:
    return int(re.search(r"VmRSS:\s+(\d+)", Path("/proc/self/status").read_text()).group(1)) / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--clients", type=int, default=6)
    a = ap.parse_args()
    sim = default_sim_settings(frames=60, seed=7)
    frames = prerender(SimWorld(sim))
    pipeline, _ = build_pipeline(ArmtrackConfig(sim=sim), lockstep=True, sim_images=frames, progress=False)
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
        duration = a.minutes * 60
        # warm-up: the per-joint history ring buffers fill for ServerConfig.history_s (60 s)
        warm = min(ServerConfig().history_s + 15.0, duration / 2)
        while time.monotonic() - t0 < duration:
            time.sleep(5)
            el = time.monotonic() - t0
            samples.append((el, rss_mib(), pipeline.stats.frame_sets))
            print(f"\r{el:6.0f} s  {samples[-1][2]} frame sets  {pipeline.stats.fps():5.1f} sets/s  RSS {samples[-1][1]:7.1f} MiB",
                  end="", flush=True)
        stop.set()
        for p in procs:
            p.join(5)
    fused = pipeline.stats.frame_sets
    rec.close()
    lines = sum(1 for _ in open(Path(tmp.name) / "rec" / "poses.jsonl"))
    s = np.array([x for x in samples if x[0] >= warm])
    slope = np.polyfit(s[:, 0] / 60, s[:, 1], 1)[0] if len(s) >= 2 else float("nan")
    rate = fused / (samples[-1][0]) if samples else 0
    body = "\n".join([
        "## Soak (benchmarks/soak.py)", "",
        f"Machine: {machine_info()}", "",
        f"{a.minutes:g} min at full rate (lockstep, three simulated cameras), {a.clients} WebSocket clients "
        f"(every third never reads), recording on disk.", "",
        f"- frame sets fused: {fused} ({rate:.1f}/s); lines in the recording: {lines}; lost: {fused - lines}",
        f"- memory after {warm:.0f} s warm-up: {s[0, 1]:.1f} -> {s[-1, 1]:.1f} MiB RSS, slope {slope:+.2f} MiB/min",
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

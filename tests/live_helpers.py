"""Helpers for tests that run the live service on loopback."""

from __future__ import annotations

import socket
import threading
import time

import httpx

from tracker.sim.settings import default_sim_settings

# the simulated rig of the in-process live-service tests (test_server, test_web_page,
# test_security, test_robustness, test_handoff, test_view_hints), its frames rendered once
# per session (conftest.py's live_sim_frames)
LIVE_SIM = default_sim_settings(frames=30, seed=4)


def serve_cache_args() -> list[str]:
    """`--cache-dir` for the `armtrack serve`/`demo` subprocesses of the tests: a folder of
    their own in the render cache, holding only their two sim configs (configs/sim.yaml at 10
    frame sets, and test_rerun_live.py's triggered 20). In the shared default folder, with
    test_recall.py's entries and the demo's, they evicted each other (the cache keeps 3
    entries) and were rendered again on every run."""
    from tracker.sim.cache import cache_root

    return ["--cache-dir", str(cache_root() / "tests-serve")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerThread:
    """A real uvicorn serving the app on a loopback port, in a thread of this process."""

    def __init__(self, app, port: int, token: str | None = None):
        import uvicorn

        self.port = port
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        self.thread.start()
        wait_until(lambda: httpx.get(self.base + "/v1/health", timeout=1, headers=self.headers).json()["status"]
                   in ("ok", "degraded"), 90)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(15)


class ServerProcess:
    """The server as `serve` runs it: in a process of its own (server/process.py), fed by a
    pipeline of this process; started and stopped with it."""

    def __init__(self, settings, pipeline):
        from server.process import ServerProcess as _ServerProcess

        self.port = settings.port
        self.pipeline = pipeline
        self.headers = {"Authorization": f"Bearer {settings.token}"} if settings.token else {}
        self.proc = _ServerProcess(settings, pipeline)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        self.proc.start()
        self.pipeline.start()
        wait_until(lambda: httpx.get(self.base + "/v1/health", timeout=1, headers=self.headers).json()["status"]
                   in ("ok", "degraded"), 60)
        return self

    def __exit__(self, *exc):
        self.proc.stop()
        self.pipeline.stop()


def wait_until(pred, timeout_s: float, interval_s: float = 0.1):
    t0 = time.monotonic()
    last = None
    while time.monotonic() - t0 < timeout_s:
        try:
            v = pred()
            if v:
                return v
        except Exception as exc:  # noqa: BLE001 - server not up yet
            last = exc
        time.sleep(interval_s)
    raise AssertionError(f"condition not met within {timeout_s} s (last error: {last})")


class FaultySource:
    """Wraps a live source and injects one fault at a time (mode):
    raise | empty | wrong_size | stall | out_of_order | None (healthy)."""

    def __init__(self, inner, stall_s: float = 2.0):
        self.inner = inner
        self.name = inner.name
        self.mode: str | None = None
        self.stall_s = stall_s

    @property
    def last_index(self):
        return getattr(self.inner, "last_index", None)

    def open(self) -> None:
        if self.mode == "raise":
            raise RuntimeError("device not found")
        self.inner.open()

    def read(self):
        import numpy as np

        if self.mode == "raise":
            raise RuntimeError("decode error")
        img, t = self.inner.read()
        if self.mode == "empty":
            return np.zeros((0, 0), np.uint8), t
        if self.mode == "wrong_size":
            return np.ascontiguousarray(img[::2, ::2]), t
        if self.mode == "stall":
            time.sleep(self.stall_s)
        if self.mode == "out_of_order":
            return img, t - 5.0
        return img, t

    def close(self) -> None:
        self.inner.close()


def sim_pipeline(sim, frames, fps: float = 30.0, wrap=None):
    """A LivePipeline over simulated cameras, each source optionally wrapped."""
    from tracker.detect.settings import DetectorSettings
    from tracker.fuse.pipeline import Tracker
    from tracker.live.pipeline import LivePipeline
    from tracker.sim.live import sim_sources
    from tracker.sim.scene import SimWorld

    world = SimWorld(sim)
    sources, _ = sim_sources(world, fps, frames=frames, progress=False)
    if wrap:
        sources = [wrap(s) for s in sources]
    tracker = Tracker(world.rig, world.scene_spec())
    return LivePipeline(tracker, sources, DetectorSettings()), world, sources


class BusyCores:
    """n processes that spin on the CPU until the block ends: a busy machine (the other
    job a user's computer, or CI's, is running)."""

    def __init__(self, n: int = 2):
        self.n = n
        self.procs = []

    def __enter__(self):
        import subprocess
        import sys

        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.n)]
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def full_sets(pipeline, n: int, n_cameras: int, timeout_s: float = 120) -> list:
    """Run the pipeline until it has fused n frame sets counted from the first one with every
    camera (the camera processes start one by one), stop it, and return those n (frame set,
    poses) pairs."""
    got: list = []
    pipeline.add_sink(lambda fs, poses, images: (got or len(fs.detections) == n_cameras) and got.append((fs, poses)))
    pipeline.start()
    try:
        wait_until(lambda: len(got) >= n, timeout_s)
    finally:
        pipeline.stop()
    return got[:n]

"""Shared by the camera-host tests: configs, host processes, a frame-set collector."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
CAMS = ["cam0", "cam1", "cam2"]
FPS = 10.0


def write_configs(ds: Path, out: Path, port: int, host_ip: str = "127.0.0.1", fusion_ip: str = "127.0.0.1",
                  remote=CAMS) -> tuple[Path, Path]:
    common = {"rig": str(ds / "rig_true.yaml"), "scene_file": str(ds / "scene.json"), "fps": FPS}
    host = {**common, "cameras": {c: {"source": str(ds / "frames" / c)} for c in CAMS},
            "live": {"camera_workers": "thread"},
            "zenoh": {"rig": "cell", "connect": [f"tcp/{fusion_ip}:{port}"], "lease_s": 2.0, "preview_max_hz": 1.0}}
    fusion = {**common, "cameras": {c: {"source": f"zenoh://cell/{c}" if c in remote else str(ds / "frames" / c)}
                                    for c in CAMS},
              "live": {"camera_workers": "thread"},
              "zenoh": {"rig": "cell", "listen": [f"tcp/{fusion_ip}:{port}"], "clock": "host", "lease_s": 2.0}}
    (out / "host.yaml").write_text(yaml.safe_dump(host))
    (out / "fusion.yaml").write_text(yaml.safe_dump(fusion))
    return out / "host.yaml", out / "fusion.yaml"


def start_host(cfg: Path, camera: str, epoch: float, netns: str | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tracker.cli", "camera", "--config", str(cfg), "--camera", camera,
           "--epoch", repr(epoch), "--no-roi"]
    if netns:
        cmd = ["ip", "netns", "exec", netns] + cmd
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


class Collector:
    """A sink keeping every frame set, and those in which every camera's frame of one
    recorded frame came in (by its recorded frame number)."""

    def __init__(self):
        self.sets: list = []
        self.fs: dict = {}

    def __call__(self, fs, poses, images) -> None:
        self.sets.append((fs, poses))
        src = poses.source_frame
        if src is None or fs.missing or set(fs.detections) != set(CAMS):
            return
        if any(abs(t - fs.timestamp) > 1e-6 for t in fs.capture_times.values()):
            return  # a camera's frame of that instant did not arrive: it was interpolated
        self.fs.setdefault(src, fs)

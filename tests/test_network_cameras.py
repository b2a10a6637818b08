"""Network cameras for real: a GStreamer RTSP server on loopback (H.264, two cameras) and an
MJPEG-over-HTTP stream (one camera) serve the simulator's rendered frames; `armtrack serve`
reads them through OpenCV exactly as it reads IP cameras (the config's source is the URL),
free-running, each frame stamped on arrival. The joints are checked against the
simulator's truth; then one stream stalls for 3 s and one camera is unplugged for 3 s, and
both are seen so in /v1/cameras and /v1/health, and back, while the others measure.

Needs GStreamer's RTSP server for a system Python (Debian: python3-gi
gir1.2-gst-rtsp-server-1.0 gstreamer1.0-plugins-{base,good,ugly}, see .ci/run); skipped
with a message where it is absent.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import yaml
from live_helpers import free_port, wait_until

from tracker.sim.settings import default_sim_settings
from tracker.sim.dataset import write_dataset
from tracker.sim.scene import SimWorld

HERE = Path(__file__).resolve().parent
GI_PYTHON = os.environ.get("ARMTRACK_GI_PYTHON", "/usr/bin/python3")
BIN = Path(sys.executable).parent / "armtrack"
FPS = 10.0
# two holds of 1.6 s and two swings of 0.8 s, looped every 4.8 s; triggered render (the
# streams make them free-running: each server sends on its own clock)
SIM = default_sim_settings(frames=48, seed=5, fps=FPS, n_hold_poses=2, hold_frames=16, move_frames=8)
LATENCY_MAX_S = 0.5  # a frame arrives at most this long after it went on view (measured ~0.3 s RTSP, ~0 MJPEG)
P96_BOUND_MM = 0.5  # measured 0.13 mm (x264 quantizer 18, JPEG quality 90)


def _rtsp_server_missing() -> str | None:
    probe = ("import gi; gi.require_version('Gst', '1.0'); gi.require_version('GstRtspServer', '1.0');"
             "from gi.repository import Gst, GstRtspServer; Gst.init(None);"
             "missing = [e for e in ('appsrc', 'videoconvert', 'x264enc', 'rtph264pay') if not Gst.ElementFactory.find(e)];"
             "print(' '.join(missing))")
    try:
        r = subprocess.run([GI_PYTHON, "-c", probe], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{GI_PYTHON}: {exc}"
    if r.returncode != 0:
        return r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit code {r.returncode}"
    return f"GStreamer elements missing: {r.stdout.strip()}" if r.stdout.strip() else None


_missing = _rtsp_server_missing()
pytestmark = pytest.mark.skipif(
    _missing is not None,
    reason=f"no GStreamer RTSP server for {GI_PYTHON} ({_missing}); install: apt-get install -y python3-gi "
           "gir1.2-gst-rtsp-server-1.0 gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(SIM, tmp_path_factory.mktemp("netcam") / "ds", with_calib=False, progress=False)


def _frames(ds: Path, cam: str) -> list[np.ndarray]:
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((ds / "frames" / cam).glob("*.png"))]


class RtspServer:
    """tests/rtsp_server.py in the system Python, one mount per camera."""

    def __init__(self, ds: Path, cams: list[str], folder: Path):
        self.port = free_port()
        mounts = []
        for c in cams:
            raw = folder / f"{c}.raw"
            np.stack(_frames(ds, c)).tofile(raw)
            mounts += ["--mount", f"{c}={raw}"]
        w, h = SIM.image_size
        self.proc = subprocess.Popen([GI_PYTHON, str(HERE / "rtsp_server.py"), "--port", str(self.port), "--fps", str(FPS),
                                      "--size", f"{w}x{h}", *mounts], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"RTSP server did not start: {self.proc.stderr.read()}")
        self.t0 = json.loads(line)["t0"]

    def url(self, cam: str) -> str:
        return f"rtsp://127.0.0.1:{self.port}/{cam}"

    def pause(self, cam: str, seconds: float) -> None:
        self.proc.stdin.write(f"pause {cam} {seconds}\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait(5)


def _get(base: str, path: str):
    return httpx.get(base + path, timeout=5).json()


def _in_one_hold(world: SimWorld, capture_times: dict[str, float], t0s: dict[str, float]) -> int | None:
    """The first frame of the hold in which every camera's frame was, whatever its arrival
    latency (0 to LATENCY_MAX_S), or None when that is not certain."""
    n = SIM.frames
    first_frames = set()
    for cam, t in capture_times.items():
        ks = {int((t - t0s[cam] - d) * FPS) % n for d in np.linspace(0.0, LATENCY_MAX_S, 11)}
        holds = {first for _, first, last in world.holds if all(first <= k <= last for k in ks)}
        if len(holds) != 1:
            return None
        first_frames |= holds
    return first_frames.pop() if len(first_frames) == 1 else None


def _read_poses(path) -> list[dict]:
    """The recording's frame sets so far (a line being written is left for the next read)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


def _sets_in_holds(world: SimWorld, poses: list[dict], t0s: dict[str, float]) -> list[tuple[dict, int]]:
    """The frame sets of all three cameras whose every frame was certainly inside one hold,
    each with that hold's first frame."""
    out = []
    for p in poses:
        ct = p.get("capture_times", {})
        if set(ct) == {"cam0", "cam1", "cam2"} and (first := _in_one_hold(world, ct, t0s)) is not None:
            out.append((p, first))
    return out


@pytest.mark.slow
def test_rtsp_and_mjpeg_cameras_measure_stall_and_come_back(dataset, tmp_path):
    from mjpeg_server import MjpegCamera

    world = SimWorld(SIM)
    rtsp = RtspServer(dataset, ["cam0", "cam1"], tmp_path)
    port = free_port()
    # the MJPEG camera ticks on its own timer, 37 ms out of phase with the RTSP ones (and
    # those arrive ~0.3 s late, their encoding and decoding): free-running cameras
    with MjpegCamera(_frames(dataset, "cam2"), FPS, quality=90, t0=rtsp.t0 + 0.037) as mjpeg:
        cfg = {"rig": str(dataset / "rig_true.yaml"), "scene_file": str(dataset / "scene.json"),
               "cameras": {"cam0": {"source": rtsp.url("cam0")}, "cam1": {"source": rtsp.url("cam1")},
                           "cam2": {"source": mjpeg.url}},
               "live": {"camera_workers": "process"}}
        (tmp_path / "netcams.yaml").write_text(yaml.safe_dump(cfg))
        out, err = open(tmp_path / "serve.out", "w+"), open(tmp_path / "serve.err", "w+")
        proc = subprocess.Popen([str(BIN), "serve", "--config", str(tmp_path / "netcams.yaml"), "--port", str(port),
                                 "--record", str(tmp_path / "rec")], stdout=out, stderr=err)
        base = f"http://127.0.0.1:{port}"
        try:
            wait_until(lambda: all(c["state"] == "running" for c in _get(base, "/v1/cameras")), 90)
            wait_until(lambda: _get(base, "/v1/stats")["frame_sets"] >= 100, 90)
            # measured until 20 sets certainly inside holds are recorded (under load the
            # cameras' arrival jitter leaves fewer of the first 100 certain: once 1)
            t0s = {"cam0": rtsp.t0, "cam1": rtsp.t0, "cam2": mjpeg.t0}
            rec = tmp_path / "rec" / "poses.jsonl"
            measured_until = wait_until(lambda: (lambda p: len(p) if len(_sets_in_holds(world, p, t0s)) >= 20 else None)(
                _read_poses(rec)), 120)

            # a stream that stalls (connection open, no frames): stalled, the others measure, then back
            rtsp.pause("cam1", 3.0)
            states = wait_until(lambda: (lambda c: c if c["cam1"]["state"] == "stalled" else None)(
                {c["name"]: c for c in _get(base, "/v1/cameras")}), 10)
            assert states["cam0"]["state"] == "running" and states["cam2"]["state"] == "running"
            health = _get(base, "/v1/health")
            assert health["status"] == "degraded" and health["cameras_running"] == 2
            n0 = _get(base, "/v1/stats")["frame_sets"]
            during = wait_until(lambda: (lambda j: j if j["frame"] > n0 + 5 else None)(_get(base, "/v1/joints")), 10)
            assert "cam1" in during["missing_cameras"] and len(during["joints"]) == 3
            assert all(set(j["views"]) == {"cam0", "cam2"} for j in during["joints"] if j["method"] == "nview")
            wait_until(lambda: {c["name"]: c["state"] for c in _get(base, "/v1/cameras")}["cam1"] == "running", 30)
            wait_until(lambda: _get(base, "/v1/health")["status"] == "ok", 30)

            # a camera unplugged (connections closed, refused): retrying, then back by itself
            mjpeg.down(3.0)
            wait_until(lambda: {c["name"]: c["state"] for c in _get(base, "/v1/cameras")}["cam2"]
                       in ("stalled", "retrying"), 10)
            assert _get(base, "/v1/health")["status"] == "degraded"
            cams = wait_until(lambda: (lambda c: c if c["cam2"]["state"] == "running" else None)(
                {c["name"]: c for c in _get(base, "/v1/cameras")}), 40)
            assert cams["cam2"]["failures"] >= 1
            wait_until(lambda: "cam2" not in _get(base, "/v1/joints").get("missing_cameras", []), 30)
            wait_until(lambda: _get(base, "/v1/health")["status"] == "ok", 30)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            finally:
                if proc.poll() is None:
                    proc.kill()
                rtsp.close()
        out.seek(0), err.seek(0)
        stdout, stderr = out.read(), err.read()
    assert proc.returncode == 0, stdout + stderr
    assert "Traceback" not in stderr and "Warning" not in stderr, stderr

    # accuracy: frame sets before the stall whose every frame was certainly inside one hold
    errors_mm, used = [], 0
    for p, first in _sets_in_holds(world, _read_poses(rec)[:measured_until], t0s):
        used += 1
        truth = world.true_centers(first)
        errors_mm += [1e3 * np.linalg.norm(np.array(j["position_m"]) - truth[j["tag_id"]])
                      for j in p["joints"] if j["method"] == "nview"]
    errors_mm = np.array(errors_mm)
    assert used >= 20 and errors_mm.size >= 3 * used * 0.9, (used, errors_mm.size)
    p96 = float(np.percentile(errors_mm, 96))
    print(f"network cameras: {used} frame sets in holds, joint error p50 {np.median(errors_mm):.3f} mm, "
          f"p96 {p96:.3f} mm, max {errors_mm.max():.3f} mm")
    assert p96 < P96_BOUND_MM, f"p96 {p96:.3f} mm (bound {P96_BOUND_MM} mm)"

"""The Rerun sinks of the live service against real Rerun counterparts, read back with
Rerun's own tooling: `serve --rerun web` (ArmTrack serves Rerun's gRPC stream and web
viewer; the `rerun` CLI pulls the stream into an .rrd), and `serve --rerun connect URL`
to a headless Rerun server process (`rerun --save`, which writes what it receives)."""

import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from live_helpers import free_port, serve_cache_args, wait_until
from rerun.chunk import RrdReader
from stream_log import StreamLog

from tracker.sim.scene import SimWorld

REPO = Path(__file__).resolve().parents[1]
ARMTRACK = Path(sys.executable).parent / "armtrack"
JOINTS = ("joint1", "joint2", "joint3")


def rerun_exe() -> Path:
    """The Rerun CLI binary itself (the `rerun` script is a Python wrapper that does not pass
    signals on)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def sim_config(tmp_path: Path, frames: int = 20) -> tuple[Path, SimWorld]:
    from tracker.io.config import load_config

    d = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    d["sim"]["frames"] = frames
    for cam in d["sim"]["cameras"]:  # triggered together: each pose's truth is that of its source_frame
        cam.update(phase_s=0.0, timestamp_jitter_s=0.0, line_delay_s=0.0)  # and global shutters
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(d))
    return cfg, SimWorld(load_config(cfg).sim)


def joints_by_frame(rrd: Path) -> dict[str, dict[int, np.ndarray]]:
    """joint -> frame -> position logged at /world/joints/<joint> (Rerun's reader)."""
    out: dict[str, dict[int, np.ndarray]] = {j: {} for j in JOINTS}
    for ch in RrdReader(rrd).stream():
        name = ch.entity_path.removeprefix("/world/joints/")
        if name not in out:
            continue
        rb = ch.to_record_batch()
        if "Points3D:positions" not in rb.schema.names or "frame" not in rb.schema.names:
            continue
        for f, pts in zip(rb.column("frame").to_pylist(), rb.column("Points3D:positions").to_pylist()):
            if pts:
                out[name][f] = np.array(pts[0])
    return out


def compare(logged: dict[str, dict[int, np.ndarray]], served: dict[int, dict], world: SimWorld) -> int:
    """Every served pose that Rerun holds equals it (float32 storage: 1e-6 m); at least 90 % of
    the served frame sets are there (the Rerun sink skips sets only when it falls behind);
    the logged multi-view positions are within 0.25 mm of the truth, mono ones (one camera left in
    a set) within 4 sigma of their own covariance. Returns the number compared."""
    n, worst_m, worst_truth_m, errors_m = 0, 0.0, 0.0, []
    for frame, p in served.items():
        truth = world.true_centers(p["source_frame"])
        for j in p["joints"]:
            got = logged[j["name"]].get(frame)
            if got is None:
                continue
            assert np.allclose(got, j["position_m"], atol=1e-6), (frame, j["name"], got, j["position_m"])
            error = float(np.linalg.norm(got - truth[j["tag_id"]]))
            n += 1
            if j["method"] == "mono":  # one camera left in the set (a busy machine): its own, honest bound
                sigma = float(np.sqrt(np.linalg.eigvalsh(np.array(j["covariance_m2"])).max()))
                assert error < max(0.003, 4 * sigma), (frame, j["name"], error, sigma)
                continue
            # measured: median 0.050 mm, max 0.085 mm idle (354 and 477 estimates), 0.116-0.126 mm with
            # two busy loops (354 and 606); was < 3 mm
            assert error < 0.00025, (frame, j["name"], j["method"], j["views"], error)
            errors_m.append(error)
            worst_m = max(worst_m, float(np.abs(got - j["position_m"]).max()))
            worst_truth_m = max(worst_truth_m, error)
    assert np.median(errors_m) < 0.0001
    expected = sum(len(p["joints"]) for p in served.values())
    assert n >= 0.9 * expected, (n, expected)
    print(f"largest difference {worst_m:.2e} m; errors against the truth: median {1e3 * np.median(errors_m):.3f} mm, "
          f"max {1000 * worst_truth_m:.3f} mm over {len(errors_m)}; mono {n - len(errors_m)}")
    return n, expected


def stop(proc: subprocess.Popen, timeout_s: float = 40) -> str:
    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return out


def test_serve_rerun_web_stream_read_back_with_the_rerun_cli(tmp_path):
    cfg, world = sim_config(tmp_path)
    port, grpc_port, web_port = free_port(), free_port(), free_port()
    proc = subprocess.Popen([str(ARMTRACK), "serve", "--config", str(cfg), "--port", str(port),
                             "--rerun", "web", f"{grpc_port}:{web_port}", *serve_cache_args()],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"
    puller = None
    try:
        info = wait_until(lambda: httpx.get(base + "/v1/info", timeout=2).json(), 90)["rerun"]
        assert info["mode"] == "web" and info["grpc_url"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        assert info["viewer_url"].startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
        viewer = httpx.get(info["viewer_url"], timeout=10)  # Rerun's own web viewer, served by the SDK
        assert viewer.status_code == 200 and "Rerun" in viewer.text
        with StreamLog(port, {}) as served:
            wait_until(lambda: len(served.by_frame) >= 60, 60)
            # Rerun's CLI, as a viewer would: connect to the gRPC stream, write it to a file.
            # The server keeps what was logged, so it gets the whole session from the start.
            rrd = tmp_path / "pulled.rrd"
            puller = subprocess.Popen([str(rerun_exe()), "--save", str(rrd), "--bind", "127.0.0.1",
                                       "--port", str(free_port()), info["grpc_url"]],
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            wait_until(lambda: len(served.by_frame) >= 120, 60)
        out = stop(proc)
        assert proc.returncode == 0, out
        # the stream ends when the service stops; the CLI then closes the file by itself
        pulled_log, _ = puller.communicate(timeout=60)
        assert puller.returncode == 0 and "File saved" in pulled_log, pulled_log
        n, of = compare(joints_by_frame(rrd), served.by_frame, world)
        print(f"{n} of {of} served joint positions read back from Rerun's gRPC stream, all equal")
    finally:
        for p in (proc, puller):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()


# the receiving server never closes its file (it keeps listening): Rerun's reader notes that
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_serve_rerun_connect_to_a_headless_rerun_server(tmp_path):
    cfg, world = sim_config(tmp_path)
    port, grpc_port = free_port(), free_port()
    received = tmp_path / "received.rrd"
    # a Rerun server with no viewer: it listens for SDKs and writes what it receives
    server = subprocess.Popen([str(rerun_exe()), "--save", str(received), "--bind", "127.0.0.1",
                               "--port", str(grpc_port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc = None
    try:
        wait_until(lambda: socket.create_connection(("127.0.0.1", grpc_port), timeout=1).close() is None, 30)
        url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        proc = subprocess.Popen([str(ARMTRACK), "serve", "--config", str(cfg), "--port", str(port),
                                 "--rerun", "connect", url, "--record", str(tmp_path / "rec"), *serve_cache_args()],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        base = f"http://127.0.0.1:{port}"
        info = wait_until(lambda: httpx.get(base + "/v1/info", timeout=2).json(), 90)["rerun"]
        assert info == {"mode": "connect", "grpc_url": url, "viewer_url": None}
        wait_until(lambda: httpx.get(base + "/v1/stats", timeout=2).json()["frame_sets"] >= 90, 60)
        out = stop(proc)
        assert proc.returncode == 0, out
        recorded = [json.loads(x) for x in (tmp_path / "rec" / "poses.jsonl").read_text().splitlines()]
        served = {p["frame"]: p for p in recorded}
        # the server writes as it receives: wait for the last recorded frame set to be in the file
        last = max(served)
        wait_until(lambda: last in joints_by_frame(received)["joint1"], 30)
        n, of = compare(joints_by_frame(received), served, world)
        print(f"{n} of {of} recorded joint positions received by a separate Rerun server, all equal")
    finally:
        for p in (proc, server):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.communicate()


def test_rerun_web_ports_in_use_are_a_clear_error(tmp_path):
    cfg, _ = sim_config(tmp_path)
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        r = subprocess.run([str(ARMTRACK), "serve", "--config", str(cfg), "--port", str(free_port()),
                            "--rerun", "web", f"{taken}:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"the gRPC port {taken} is in use" in r.stderr, r.stderr
    r = subprocess.run([str(ARMTRACK), "serve", "--config", str(cfg), "--rerun", "web", "9876"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "expected GRPC_PORT:WEB_PORT" in r.stderr, r.stderr

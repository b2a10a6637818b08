"""The live service on a real uvicorn (loopback) with the simulated rig."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from live_helpers import LIVE_SIM, ServerProcess, ServerThread, free_port, serve_cache_args, wait_until
from websockets.sync.client import connect

from server.app import create_app
from tracker.io.config import ArmtrackConfig, ServerConfig
from tracker.live.service import build_pipeline
from tracker.sim.scene import SimWorld

SIM = LIVE_SIM


@pytest.fixture()
def live(live_sim_frames, request):
    """The service on loopback: uvicorn in a thread of this process, or (param "process")
    in a process of its own as `serve` runs it."""
    cfg = ArmtrackConfig(sim=SIM)
    pipeline, world = build_pipeline(cfg, fps=30.0, sim_images=live_sim_frames, progress=False)
    settings = ServerConfig(history_s=30.0, port=free_port())
    if getattr(request, "param", "thread") == "process":
        server = ServerProcess(settings, pipeline)
    else:
        server = ServerThread(create_app(settings, pipeline), settings.port)
    with server as srv:
        srv.pipeline, srv.world = pipeline, world
        yield srv


both_servers = pytest.mark.parametrize("live", ["thread", "process"], indirect=True)


@both_servers
def test_rest_matches_truth(live):
    fused = {}  # frame -> timestamp of the frame sets with joint1, as the pipeline fused them
    live.pipeline.add_sink(lambda fs, p, im: fused.update({p.frame: p.timestamp})
                           if any(j.name == "joint1" for j in p.joints) else None)
    wait_until(lambda: len(fused) > 20, 60)
    n_views, errors_m, frame = [], [], None
    for _ in range(5):
        r = wait_until(lambda: (lambda r: r if r.json()["frame"] != frame else None)(
            httpx.get(live.base + "/v1/joints")), 10)  # a newer frame set than the last one read
        assert r.status_code == 200
        p = r.json()
        frame = p["frame"]
        assert {"frame", "timestamp", "joints"} <= set(p)
        truth = live.world.true_centers(p["source_frame"])
        assert [j["name"] for j in p["joints"]] == ["joint1", "joint2", "joint3"]
        for j in p["joints"]:
            errors_m.append(float(np.linalg.norm(np.array(j["position_m"]) - truth[j["tag_id"]])))
            assert j["method"] == "nview" and set(j["views"]) <= {"cam0", "cam1", "cam2"} and len(j["views"]) >= 2
            assert not set(j["views"]) & set(p.get("missing_cameras", []))  # a missing camera is not a view
            n_views.append(len(j["views"]))
    assert sum(n == 3 for n in n_views) >= 0.8 * len(n_views)  # nearly always all three cameras
    print(f"errors against the truth: median {1e3 * np.median(errors_m):.3f} mm, max {1e3 * max(errors_m):.3f} mm")
    # measured median 0.046-0.063 mm, max 0.063-0.095 mm (16 runs, 2 of them with two busy loops); was < 3 mm each
    assert np.median(errors_m) < 0.00012 and max(errors_m) < 0.0002
    one = httpx.get(live.base + "/v1/joints/joint2").json()
    assert one["joint"]["name"] == "joint2" and "frame" in one
    r = httpx.get(live.base + "/v1/joints/elbow")
    assert r.status_code == 404 and "unknown joint 'elbow'" in r.json()["detail"]
    h = httpx.get(live.base + "/v1/joints/joint1/history", params={"window_s": 0.5}).json()
    ts = [s["timestamp"] for s in h["samples"]]
    # the window holds every frame set fused in the 0.5 s before its newest one, however many
    # a busy machine fused (it held 10-17 at 30 fps, a count that failed under load)
    wait_until(lambda: ts[-1] in fused.values(), 10)
    assert ts == sorted(t for t in fused.values() if ts[-1] - 0.5 <= t <= ts[-1]) and len(ts) >= 2
    assert httpx.get(live.base + "/v1/joints/joint1/history", params={"window_s": -1}).status_code == 422
    assert httpx.get(live.base + "/v1/joints/joint1/history", params={"window_s": "abc"}).status_code == 422
    cams = httpx.get(live.base + "/v1/cameras").json()
    assert [c["name"] for c in cams] == ["cam0", "cam1", "cam2"] and all(c["state"] == "running" for c in cams)
    # a camera's fps is its frames' arrival rate (wall clock: 30.4 after a catch-up, below 25 on
    # a busy machine); that every camera delivers is what holds
    assert all(c["fps"] > 0 and c["frames"] > 20 for c in cams), cams
    # the true rig: every camera agrees with the others to noise level, nothing is suspect
    assert all(not c["calibration_suspect"] and c["pair_agreement_px"] < 0.15 for c in cams), cams
    assert all(0 < c["residual_scale_px"] < 0.6 for c in cams), cams  # the noise model, prior or learnt
    assert httpx.get(live.base + "/v1/health").json()["warnings"] == []
    s = httpx.get(live.base + "/v1/stats").json()
    # sets per second of capture time: at most the cameras' 30 (a set is never counted twice),
    # fewer when a busy machine skips some (24.9 once, which the old 25 < fps failed)
    assert 0 < s["fps"] <= 30.0 + 1e-6 and s["latency_ms"]["p50_ms"] > 0
    m = httpx.get(live.base + "/metrics").text
    assert "armtrack_frame_sets_total" in m and 'armtrack_camera_up{camera="cam1"} 1.0' in m
    assert "armtrack_latency_seconds_bucket" in m
    assert "armtrack_arm_fit_rms_px" not in m  # no arm: no fit figure (it read 0.0, a perfect fit)
    # a pose's UTC time: its timestamp plus /v1/info's offset lies between the capture and now
    before = time.time()
    p = httpx.get(live.base + "/v1/joints").json()
    utc = p["timestamp"] + httpx.get(live.base + "/v1/info").json()["utc_offset_s"]
    assert utc <= time.time() and utc > before - 5.0, (utc, before)  # 5 s: a set's age on a busy machine at most


@both_servers
def test_websocket_consecutive_frame_sets_and_filter(live):
    with connect(f"ws://127.0.0.1:{live.port}/v1/stream") as ws:
        frames = [json.loads(ws.recv(timeout=5)) for _ in range(20)]
    nums = [f["frame"] for f in frames]
    assert nums == sorted(nums) and len(set(nums)) == 20
    assert sum(b - a == 1 for a, b in zip(nums, nums[1:])) >= 17  # consecutive, a rare skip allowed
    with connect(f"ws://127.0.0.1:{live.port}/v1/stream?joints=joint3&max_rate_hz=10") as ws:
        t0 = time.monotonic()
        got = [json.loads(ws.recv(timeout=5)) for _ in range(8)]
        dt = time.monotonic() - t0
    assert all([j["name"] for j in g["joints"]] == ["joint3"] for g in got)
    # 8 messages at <= 10 Hz take at least 0.7 s of the server's clock (max_rate_hz is a
    # wall-clock limit); a lower bound, which a busy machine only makes easier to meet
    assert dt > 0.6


def test_stalled_client_does_not_slow_another(live):
    hub = live.server.config.app.state.hub
    with connect(f"ws://127.0.0.1:{live.port}/v1/stream"):  # this client never reads
        stalled = wait_until(lambda: next(iter(hub.clients), None), 10)
        wait_until(lambda: stalled.sent + stalled.skipped >= 30, 30)  # 30 sets it has not read
        with connect(f"ws://127.0.0.1:{live.port}/v1/stream") as ws:
            frames = [json.loads(ws.recv(timeout=5))["frame"] for _ in range(60)]
        # the reader gets the sets as they come, not at the stalled one's pace: frame numbers
        # consecutive, as test_websocket_consecutive_frame_sets_and_filter holds for one client
        # (it compared the rate over a 3 s wall-clock window with /v1/stats' fps)
        assert frames == sorted(frames) and len(set(frames)) == 60
        steps = [b - a for a, b in zip(frames, frames[1:])]
        print(f"consecutive {sum(d == 1 for d in steps)}/59, largest gap {max(steps)}")
        assert sum(d == 1 for d in steps) >= 50, steps
        assert stalled in hub.clients  # still connected: it was not dropped to make room
        assert httpx.get(live.base + "/v1/health").json()["status"] == "ok"


@both_servers
def test_camera_stopped_mid_run_degrades_to_two_views(live):
    assert live.pipeline.camera_workers == "process"  # the service's default: cameras in processes
    trigger = live.pipeline.sim.trigger
    wait_until(lambda: httpx.get(live.base + "/v1/stats").json()["frame_sets"] > 10, 60)
    trigger.unplug("cam2")  # the simulated cable: the camera process's source fails from now on
    try:
        cams = wait_until(lambda: {c["name"]: c for c in httpx.get(live.base + "/v1/cameras").json()
                                   if c["name"] == "cam2" and c["state"] == "retrying"}, 20)
        assert "unplugged" in cams["cam2"]["last_error"]
        assert httpx.get(live.base + "/v1/health").json()["status"] == "degraded"
        # the sets that were waiting for cam2 when it went are out
        wait_until(lambda: httpx.get(live.base + "/v1/joints").json().get("missing_cameras") == ["cam2"], 20)
        with connect(f"ws://127.0.0.1:{live.port}/v1/stream") as ws:
            frames = [json.loads(ws.recv(timeout=5)) for _ in range(10)]
        # on a busy machine another camera may miss a set now and then (a frame late beyond
        # sync.max_gap_s): cam2 is missing from every set, and the others are nearly always in
        assert sum(f["missing_cameras"] == ["cam2"] for f in frames) >= 8, [f["missing_cameras"] for f in frames]
        for f in frames:
            assert "cam2" in f["missing_cameras"]
            for j in f["joints"]:
                assert "cam2" not in j["views"] and not set(j["views"]) & set(f["missing_cameras"])
                truth = live.world.true_centers(f["source_frame"])[j["tag_id"]]
                assert np.linalg.norm(np.array(j["position_m"]) - truth) < 0.005
        s = httpx.get(live.base + "/v1/stats").json()
        assert s["fps"] > 20  # no waiting for the dead camera
    finally:
        trigger.replug("cam2")
    wait_until(lambda: all(c["state"] == "running" for c in httpx.get(live.base + "/v1/cameras").json()), 60)


def test_killed_camera_process_is_restarted_while_the_others_measure(live):
    """A camera process that dies (a crash in a native library, the OOM killer) is restarted
    with back-off; meanwhile the frame sets come from the two other cameras."""
    wait_until(lambda: httpx.get(live.base + "/v1/stats").json()["frame_sets"] > 10, 60)
    worker = live.pipeline.workers["cam1"]
    pid = worker.pid
    os.kill(pid, signal.SIGKILL)
    cam = wait_until(lambda: next(c for c in httpx.get(live.base + "/v1/cameras").json()
                                  if c["name"] == "cam1" and c["state"] == "retrying"), 20)
    assert "camera process exited with code -9" in cam["last_error"]
    with connect(f"ws://127.0.0.1:{live.port}/v1/stream") as ws:
        f = json.loads(ws.recv(timeout=5))
    assert f["joints"] and all("cam1" not in j["views"] for j in f["joints"])
    wait_until(lambda: next(c for c in httpx.get(live.base + "/v1/cameras").json() if c["name"] == "cam1")["state"]
               == "running", 60)
    assert worker.pid != pid and worker.restarts == 1
    before = next(c for c in httpx.get(live.base + "/v1/cameras").json() if c["name"] == "cam1")["frames"]
    after = wait_until(lambda: (lambda c: c if c["frames"] > before else None)(
        next(c for c in httpx.get(live.base + "/v1/cameras").json() if c["name"] == "cam1")), 20)
    assert after["failures"] >= 1  # counters carry on across the restart


def test_token_is_required_when_set(live_sim_frames, capsys):
    cfg = ArmtrackConfig(sim=SIM)
    pipeline, _ = build_pipeline(cfg, fps=30.0, sim_images=live_sim_frames, progress=False)
    app = create_app(ServerConfig(token="s3cret-token"), pipeline)
    with ServerThread(app, free_port(), token="s3cret-token") as srv:
        assert httpx.get(srv.base + "/v1/joints").status_code == 401
        assert httpx.get(srv.base + "/v1/joints", headers={"Authorization": "Bearer nope"}).status_code == 401
        ok = wait_until(lambda: httpx.get(srv.base + "/v1/joints", headers={"Authorization": "Bearer s3cret-token"}), 10)
        assert ok.status_code == 200
        assert httpx.get(srv.base + "/v1/health").status_code == 401  # every endpoint
        from websockets.exceptions import InvalidStatus

        def refusal(query: str, headers=None) -> tuple[int, str]:
            with pytest.raises(InvalidStatus) as e:
                with connect(f"ws://127.0.0.1:{srv.port}/v1/stream{query}", additional_headers=headers) as ws:
                    ws.recv(timeout=3)
            return e.value.response.status_code, json.loads(e.value.response.body)["detail"]

        # a refused handshake says why (it was a bare 403 for all of them: a typo looked like a wrong token)
        auth = {"Authorization": "Bearer s3cret-token"}
        assert refusal("") == (401, "missing or wrong bearer token")
        assert refusal("?joints=joint1,nosuch", auth) == (400, "joints: no joint nosuch in the scene; it has joint1, "
                                                                 "joint2, joint3")
        assert refusal("?max_rate_hz=0", auth) == (400, "max_rate_hz: expected 0 < rate <= 1000, got 0")
        assert refusal("?max_rate_hz=abc", auth)[1] == "max_rate_hz: expected a number of frame sets per second, got 'abc'"
        with connect(f"ws://127.0.0.1:{srv.port}/v1/stream?max_rate_hz=15", additional_headers=auth) as ws:
            assert "joints" in json.loads(ws.recv(timeout=5))
        # and `armtrack watch` prints it: one line, exit 2
        from tracker.cli import main

        assert main(["watch", f"ws://127.0.0.1:{srv.port}/v1/stream?joints=nosuch", "--token", "s3cret-token"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].endswith("refused, HTTP 400: joints: no joint nosuch in the scene; it has "
                                                 "joint1, joint2, joint3"), err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_shuts_down_cleanly_on_signal(tmp_path, sig):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("sim:\n  frames: 10\n" + "\n".join("  " + line for line in _sim_block().splitlines()) + "\n")
    port = free_port()
    exe = Path(sys.executable).parent / "armtrack"
    proc = subprocess.Popen([str(exe), "serve", "--config", str(cfg), "--port", str(port), "--record", str(tmp_path / "rec"),
                             *serve_cache_args()], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: httpx.get(f"http://127.0.0.1:{port}/v1/stats", timeout=2).json()["frame_sets"] > 10, 180)
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "stopped cleanly" in out
    lines = (tmp_path / "rec" / "poses.jsonl").read_text().splitlines()
    assert len(lines) > 10 and all(json.loads(x)["joints"] is not None for x in lines)


def _sim_block() -> str:
    # the cameras, tags and joints of configs/sim.yaml
    import yaml

    d = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "sim.yaml").read_text())["sim"]
    keep = {k: d[k] for k in ("cameras", "world_tags", "joints")}
    return yaml.safe_dump(keep, default_flow_style=None)


def test_watch_prints_a_live_table(live):
    exe = Path(sys.executable).parent / "armtrack"
    r = subprocess.run([str(exe), "watch", f"ws://127.0.0.1:{live.port}/v1/stream", "--count", "3"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("x mm") == 3 and "joint1" in r.stdout and "nview" in r.stdout


def test_watch_reports_an_unreachable_server():
    exe = Path(sys.executable).parent / "armtrack"
    r = subprocess.run([str(exe), "watch", f"ws://127.0.0.1:{free_port()}/v1/stream"], capture_output=True, text=True,
                       timeout=30, env={**os.environ})
    assert r.returncode == 2 and "cannot connect" in r.stderr


def test_a_bumped_camera_is_reported_by_the_api(live_sim_frames, tmp_path):
    """The service measuring with a rig file in which cam2 is 0.5 degrees off (as if it had
    been knocked after calibration): /v1/cameras names it, /v1/health is degraded and says why."""
    from tracker.geometry.camera import Camera
    from tracker.geometry.transforms import rotvec_to_matrix
    from tracker.io.rig import CameraRig, write_rig

    rig = SimWorld(SIM).rig
    c2 = rig["cam2"]
    write_rig(tmp_path / "rig.yaml", CameraRig({**rig.cameras, "cam2": Camera(
        "cam2", c2.intrinsics, rotvec_to_matrix([0, np.radians(0.5), 0]) @ c2.R, c2.t)}))
    cfg = ArmtrackConfig(sim=SIM, rig=str(tmp_path / "rig.yaml"))
    pipeline, _ = build_pipeline(cfg, fps=30.0, sim_images=live_sim_frames, progress=False)
    with ServerThread(create_app(ServerConfig(), pipeline), free_port()) as srv:
        cams = wait_until(lambda: (c := {x["name"]: x for x in httpx.get(srv.base + "/v1/cameras").json()})["cam2"][
            "calibration_suspect"] and c, 20)
        assert not cams["cam0"]["calibration_suspect"] and not cams["cam1"]["calibration_suspect"]
        assert cams["cam2"]["pair_agreement_px"] > 0.15 > cams["cam0"]["pair_agreement_px"]
        h = httpx.get(srv.base + "/v1/health").json()
        assert h["status"] == "degraded" and h["cameras_running"] == 3
        assert len(h["warnings"]) == 1 and h["warnings"][0].startswith("cam2: disagrees with every other camera")


def test_loop_stats_read_while_the_tracking_thread_appends():
    """The status snapshot reads the latency windows in another thread than the one fusing
    sets (server/process.py): a read must never see the deque change under it, and returns
    the sets of the last window_s seconds only."""
    import sys
    import threading

    from tracker.live.pipeline import LoopStats

    stats = LoopStats()
    stop = threading.Event()

    def fuse_sets() -> None:
        while not stop.is_set():
            stats.add(time.monotonic(), 0.012, 0.006)

    writer = threading.Thread(target=fuse_sets, daemon=True)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # the threads take turns as often as they can
    writer.start()
    try:
        wait_until(lambda: stats.frame_sets > 0, 30)
        for _ in range(300):
            lat = stats.latency_ms()
            assert lat["p50_ms"] == pytest.approx(12.0) and stats.detect_latency_ms()["max_ms"] == pytest.approx(6.0)
    finally:
        stop.set()
        writer.join(5)
        sys.setswitchinterval(switch)
    assert stats.frame_sets > 4000  # the deque wrapped round while it was read
    # the window: sets fused 20 s ago down to now, one a second; those of the last 9.5 s counted
    old = LoopStats(window_s=9.5)
    now = time.monotonic()
    for k in range(21):
        old.add(now - 20 + k, 0.001 * k, 0.0)
    assert old._window(1).tolist() == pytest.approx([float(k) for k in range(11, 21)])


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_health_is_503_while_not_measuring(live_sim_frames, mode):
    """Docker's HEALTHCHECK (curl -f /v1/health) fails while the service measures nothing:
    503 while starting (no frame set yet) and when down (no frame set for 5 s), with the
    Health body; 200 once the frame sets come. Both servers: `serve` runs the process one."""
    cfg = ArmtrackConfig(sim=SIM)
    pipeline, _ = build_pipeline(cfg, fps=30.0, sim_images=live_sim_frames, progress=False)
    cams = [s.name for s in SIM.cameras]
    for c in cams:  # every cable out before the start: the service starts and measures nothing
        pipeline.sim.trigger.unplug(c)
    settings = ServerConfig(port=free_port())
    srv = ServerProcess(settings, pipeline) if mode == "process" else ServerThread(create_app(settings, pipeline),
                                                                                    settings.port)

    def health():
        r = httpx.get(srv.base + "/v1/health", timeout=2)
        return r.status_code, r.json()["status"]

    def warned():  # the cameras the health body names as not running
        return {w.split(":")[0].removeprefix("camera ") for w in httpx.get(srv.base + "/v1/health", timeout=2).json()[
            "warnings"] if w.startswith("camera ")}

    if mode == "process":
        srv.proc.start()
        pipeline.start()
    else:
        srv.thread.start()
    try:
        # the process server says "down" until the tracking process's first status reaches it
        assert wait_until(lambda: health() == (503, "starting"), 60)
        wait_until(lambda: warned() == set(cams), 30)  # and says why: no camera running, each named
        for c in cams:
            pipeline.sim.trigger.replug(c)
        wait_until(lambda: health() == (200, "ok"), 60)
        assert warned() == set()
        for c in cams:
            pipeline.sim.trigger.unplug(c)
        wait_until(lambda: health() == (503, "down"), 30)
        wait_until(lambda: warned() == set(cams), 30)
        assert "503" in json.dumps(httpx.get(srv.base + "/openapi.json").json()["paths"]["/v1/health"]["get"]["responses"])
    finally:
        for c in cams:
            pipeline.sim.trigger.replug(c)
        srv.__exit__(None, None, None)

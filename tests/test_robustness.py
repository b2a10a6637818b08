"""Faults injected one by one: the service keeps measuring with the other cameras, says
what happened, recovers, never crashes; bad files and clients get clear answers."""

import asyncio
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from live_helpers import (
    LIVE_SIM,
    BusyCores,
    FaultySource,
    ServerThread,
    free_port,
    serve_cache_args,
    sim_pipeline,
    wait_until,
)

from server.app import create_app
from tracker.io.config import ServerConfig

SIM = LIVE_SIM


@pytest.fixture(scope="module")
def frames(live_sim_frames):
    """SIM's frames, rendered once per session (conftest.py)."""
    return live_sim_frames


def collect(pipeline, n, timeout_s=60.0, until=None):
    """The next n frame sets' poses (or fewer, once until(poses) holds), waiting up to timeout_s."""
    got = []
    pipeline.add_sink(lambda fs, p, im: got.append(p) if len(got) < n else None)
    wait_until(lambda: len(got) >= n or (until is not None and got and until(got[-1])), timeout_s)
    return got


@pytest.mark.parametrize("mode,state", [("raise", "retrying"), ("empty", "retrying"), ("wrong_size", "retrying"),
                                        ("stall", "stalled"), ("out_of_order", "stalled")])
def test_camera_fault_is_survived_reported_and_recovered(frames, mode, state):
    pipeline, world, sources = sim_pipeline(SIM, frames, wrap=FaultySource)
    bad = next(s for s in sources if s.name == "cam2")
    pipeline.start()
    try:
        wait_until(lambda: pipeline.stats.frame_sets > 15, 60)
        bad.mode = mode
        wait_until(lambda: pipeline.camera_status()["cam2"].state == state and
                   (mode != "out_of_order" or "not after" in (pipeline.camera_status()["cam2"].last_error or "")), 30)
        waited = pipeline.aligner.cameras["cam2"].waited_for
        got = collect(pipeline, 40)
        # once cam2 is reported, no instant waits for it (each would wait sync.timeout_s); the
        # first one or two may still have been pending when its state changed
        waited = pipeline.aligner.cameras["cam2"].waited_for - waited
        assert waited <= 2, f"{waited} of 40 instants waited for cam2 ({mode})"
        recent = got[-20:]
        errors_m = []
        for p in recent:
            assert all("cam2" not in j.views for j in p.joints)
            assert len(p.joints) == 3
            truth = world.true_centers(p.source_frame)
            errors_m += [float(np.linalg.norm(np.array(j.position_m) - truth[j.tag_id])) for j in p.joints]
        print(f"cam2 {mode}: two-view errors median {1e3 * np.median(errors_m):.3f} mm, max {1e3 * max(errors_m):.3f} mm")
        # measured (every fault mode, idle and with two busy loops): median 0.041-0.061 mm, max 0.135-0.136 mm; was < 5 mm
        assert np.median(errors_m) < 0.00012 and max(errors_m) < 0.0003
        assert pipeline.running
        bad.mode = None
        wait_until(lambda: pipeline.camera_status()["cam2"].state == "running", 30)
        got = collect(pipeline, 300, until=lambda p: any("cam2" in j.views for j in p.joints))
        assert any("cam2" in j.views for j in got[-1].joints)
    finally:
        bad.mode = None
        pipeline.stop()


def test_truncated_video_and_mismatched_rig(tmp_path, nominal_dataset):
    import cv2

    from tracker.errors import DataError
    from tracker.io.rig import read_rig, write_rig
    from tracker.io.scene import read_scene
    from tracker.live.sources import VideoSource
    from tracker.offline.track import run_tracking

    for name, fourcc in (("cam0.mp4", "mp4v"), ("cam0.avi", "MJPG")):
        vid = tmp_path / name
        wr = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*fourcc), 30, (1280, 720), False)
        for p in sorted((nominal_dataset / "frames" / "cam0").glob("*.png"))[:20]:
            wr.write(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        wr.release()
        data = vid.read_bytes()
        vid.write_bytes(data[: len(data) * 2 // 3])  # cut the file
    # an MP4 cut short loses its index: a clear error naming the file
    with pytest.raises(DataError, match=r"cam0.mp4: OpenCV cannot open this video \(truncated"):
        VideoSource(tmp_path / "cam0.mp4")
    # an AVI cut short plays until the cut, then ends with a warning, never a crash
    src = VideoSource(tmp_path / "cam0.avi")
    n = 0
    while src.read(n) is not None:
        n += 1
    assert 0 < n < 20 and src.ended
    # a rig calibrated at another resolution: a clear error, not a wrong answer
    rig = read_rig(nominal_dataset / "rig_true.yaml")
    from tracker.geometry.camera import Camera, Intrinsics

    c = rig["cam0"]
    half = Intrinsics(c.K * np.array([[0.5], [0.5], [1]]), c.intrinsics.dist, (640, 360))
    rig2 = rig.subset(rig.names)
    rig2.cameras["cam0"] = Camera("cam0", half, c.R, c.t)
    write_rig(tmp_path / "rig.yaml", rig2)
    from tracker.live.sources import FolderSource

    with pytest.raises(DataError, match=r"camera 'cam0' frames are 1280x720 px but the rig calibration is for 640x360 px"):
        run_tracking(read_rig(tmp_path / "rig.yaml"), read_scene(nominal_dataset / "scene.json"),
                     {"cam0": FolderSource(nominal_dataset / "frames" / "cam0")}, 30.0, tmp_path / "p.jsonl",
                     ["nview"], progress=False)


@pytest.fixture()
def server(frames):
    pipeline, world, _ = sim_pipeline(SIM, frames)
    app = create_app(ServerConfig(), pipeline)
    with ServerThread(app, free_port()) as srv:
        srv.pipeline = pipeline
        yield srv


def test_many_clients_and_misbehaving_ones(server):
    url = f"ws://127.0.0.1:{server.port}/v1/stream"
    wait_until(lambda: server.pipeline.stats.frame_sets > 60, 30)  # the rate over 60 sets (was: 30, then 1 s)
    one_client_fps = server.pipeline.stats.fps()

    # the 100 clients live in another process, as real clients do (not on the server's GIL)
    import multiprocessing as mp

    q = mp.Queue()
    proc = mp.Process(target=_swarm, args=(url, 60, q))
    proc.start()
    before = server.pipeline.stats.frame_sets
    counts = q.get(timeout=120)
    proc.join(10)
    many_fps = server.pipeline.stats.fps()
    print(f"{min(counts)}-{max(counts)} messages per reader; fps {one_client_fps:.1f} alone, {many_fps:.1f} with "
          f"100 clients ({server.pipeline.stats.frame_sets - before} sets meanwhile)")
    assert min(counts) == 60  # every reader got its 60 sets (it read for 4 s of wall clock)
    # sets per second of capture time (frames the pipeline fused, not wall clock), same run;
    # measured 28.2-28.5 with 100 clients against 25.1-30.0 alone (idle and busy)
    assert many_fps >= 0.9 * one_client_fps, (many_fps, one_client_fps)
    # a client that vanishes mid-handshake or mid-message
    s = socket.create_connection(("127.0.0.1", server.port))
    s.sendall(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n")
    s.close()
    from websockets.sync.client import connect

    with connect(url) as ws:
        ws.recv(timeout=5)
        ws.socket.shutdown(socket.SHUT_RDWR)  # gone without a close frame
    # malformed queries and oversized requests: 4xx with a message
    b = server.base
    r = httpx.get(b + "/v1/joints/joint1/history", params={"window_s": "abc"})
    assert r.status_code == 422 and "window_s" in r.text
    r = httpx.get(b + "/v1/joints/" + "x" * 5000)
    assert r.status_code == 404 and "unknown joint" in r.json()["detail"]
    r = httpx.post(b + "/v1/joints", content=b"x" * (1 << 20))
    assert r.status_code == 413 and "larger than" in r.json()["detail"]
    with pytest.raises(Exception):
        with connect(url + "?max_rate_hz=-3") as w2:
            w2.recv(timeout=3)
    with pytest.raises(Exception):
        with connect(url + "?joints=nose") as w3:
            w3.recv(timeout=3)
    # a client that floods the server with messages is closed; the server stays up
    with connect(url) as w4:
        for _ in range(50):
            try:
                w4.send("x")
            except Exception:  # noqa: BLE001 - closed by the server, as it should
                break
        with pytest.raises(Exception):
            for _ in range(200):
                w4.recv(timeout=3)
    assert httpx.get(b + "/v1/health").json()["status"] == "ok"
    assert server.pipeline.running


def _swarm(url: str, messages: int, q) -> None:
    async def main():
        import websockets

        readers, idle = [], []
        for k in range(100):
            # close_timeout: an idle client's close handshake waits behind the frames it never read
            ws = await websockets.connect(url, max_queue=4, close_timeout=1)
            (readers if k % 2 == 0 else idle).append(ws)  # half never read
        counts = [0] * len(readers)

        async def read(i, ws):
            while counts[i] < messages:
                await asyncio.wait_for(ws.recv(), 10)
                counts[i] += 1

        await asyncio.gather(*(read(i, ws) for i, ws in enumerate(readers)))
        await asyncio.gather(*(ws.close() for ws in readers + idle))
        return counts

    q.put(asyncio.run(main()))


def test_recording_survives_sigkill(tmp_path):
    import yaml

    d = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "sim.yaml").read_text())
    d["sim"]["frames"] = 10
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(d))
    port = free_port()
    exe = Path(sys.executable).parent / "armtrack"
    rec = tmp_path / "rec"
    proc = subprocess.Popen([str(exe), "serve", "--config", str(cfg), "--port", str(port), "--record", str(rec),
                             *serve_cache_args()], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: httpx.get(f"http://127.0.0.1:{port}/v1/stats", timeout=2).json()["frame_sets"] > 40, 180)
        n_before = httpx.get(f"http://127.0.0.1:{port}/v1/stats").json()["frame_sets"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    from tracker.io.poses import read_poses
    from tracker.io.recorder import read_detections

    poses = list(read_poses(rec / "poses.jsonl"))
    dets = list(read_detections(rec / "detections.jsonl"))
    assert len(poses) >= n_before - 1  # every set fused before the stats call was on disk
    assert [p.frame for p in poses] == list(range(len(poses)))
    assert len(dets) >= len(poses) - 1
    # and the recording replays
    r = subprocess.run([str(exe), "track", "--replay", str(rec), "--out", str(tmp_path / "again.jsonl"), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    again = [json.loads(x) for x in (tmp_path / "again.jsonl").read_text().splitlines()]
    assert len(again) == len(dets)


# ---------------------------------------------------------------------------- geometry properties
from tracker.datatypes import TagDetection  # noqa: E402
from tracker.fuse.fusion import fuse_joint  # noqa: E402
from tracker.fuse.settings import FusionSettings  # noqa: E402
from tracker.geometry.camera import Camera, Intrinsics, look_at  # noqa: E402
from tracker.geometry.transforms import (  # noqa: E402
    make_transform,
    quad_center,
    rotvec_to_matrix,
    tag_corners_local,
    transform_points,
)

K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])


def _cams(centres, target):
    return {f"c{i}": Camera(f"c{i}", Intrinsics(K, [], (1280, 720)), *look_at(c, target)) for i, c in enumerate(centres)}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(2, 5), seed=st.integers(0, 10_000), baseline=st.sampled_from([1e-4, 1e-3, 0.3, 1.0]),
       noise=st.sampled_from([0.0, 0.1, 0.3]), method=st.sampled_from(["nview", "pairwise_centroid"]),
       gate=st.sampled_from(["chi2", "threshold"]))
def test_fusion_never_returns_nan_or_a_confident_wrong_point(n, seed, baseline, noise, method, gate):
    rng = np.random.default_rng(seed)
    target = rng.uniform(-0.2, 0.2, 3)
    base = np.array([0.0, -1.5, 1.0])
    centres = [base + baseline * rng.normal(size=3) for _ in range(n)]
    cams = _cams(centres, target)
    T = make_transform(rotvec_to_matrix(rng.normal(0, 0.3, 3)) @ rotvec_to_matrix([np.pi / 2, 0, 0]), target)
    corners_w = transform_points(T, tag_corners_local(0.06))
    dets = {}
    for name, c in cams.items():
        px = c.project(corners_w)
        if not np.all(np.isfinite(px)):
            continue
        noisy = px + rng.normal(0, noise + 1e-9, px.shape)
        dets[name] = TagDetection(name, 0, 1, noisy, quad_center(noisy))
    est = fuse_joint("j", 1, 0.06, dets, cams, method, FusionSettings(gate=gate))
    if est is None:
        return
    assert np.all(np.isfinite(est.position_w)) and np.all(np.isfinite(est.covariance_m2))
    err = np.linalg.norm(est.position_w - target)
    sigma = np.sqrt(np.linalg.eigvalsh(est.covariance_m2).max())
    # confident means: the reported uncertainty covers the actual error (6 sigma, 1 mm floor),
    # for pixel noise up to the 0.3 px the covariances assume (FusionSettings.pixel_sigma_px)
    assert err <= max(6 * sigma, 0.001), (err, sigma, est.method)


def test_a_tag_seen_edge_on_is_not_a_confident_point():
    """Found by the property test's sweep (seed 3): two cameras 0.1 mm apart see a tag nearly
    edge-on (its image 6 px high); 0.3 px of corner noise moves the centre, where the
    diagonals cross, by 60 px in one camera, so the two centres' rays meet at 4 degrees near
    the cameras: pairwise_centroid reported a point 1.65 m off at a sigma of 1.2 mm. The
    centre's noise now follows the diagonals (quad_center_jacobian)."""
    rng = np.random.default_rng(3)
    target = rng.uniform(-0.2, 0.2, 3)
    cams = _cams([np.array([0.0, -1.5, 1.0]) + 1e-4 * rng.normal(size=3) for _ in range(2)], target)
    T = make_transform(rotvec_to_matrix(rng.normal(0, 0.3, 3)) @ rotvec_to_matrix([np.pi / 2, 0, 0]), target)
    corners_w = transform_points(T, tag_corners_local(0.06))
    dets = {}
    for name, c in cams.items():
        noisy = c.project(corners_w) + rng.normal(0, 0.3, (4, 2))
        rng.normal(0, 0.3, 2)
        dets[name] = TagDetection(name, 0, 1, noisy, quad_center(noisy))
    assert np.ptp(dets["c1"].corners_px[:, 1]) < 8 and np.linalg.norm(dets["c1"].center_px - [640, 360]) > 50
    for method in ("pairwise_centroid", "nview"):
        for gate in ("chi2", "threshold"):
            est = fuse_joint("j", 1, 0.06, dets, cams, method, FusionSettings(gate=gate))
            if est is not None:
                err = np.linalg.norm(est.position_w - target)
                assert err <= max(6 * np.sqrt(np.linalg.eigvalsh(est.covariance_m2).max()), 0.001), (method, gate, err)


@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=8, max_size=8))
@settings(max_examples=100, deadline=None)
def test_fusion_of_garbage_pixels_is_none_or_finite(vals):
    cams = _cams([np.array([0.5, -1.5, 1.0]), np.array([-0.5, -1.5, 1.0])], np.zeros(3))
    a = np.array(vals[:4] * 2).reshape(4, 2)
    b = np.array(vals[4:] * 2).reshape(4, 2)
    dets = {"c0": TagDetection("c0", 0, 1, a, a.mean(0)), "c1": TagDetection("c1", 0, 1, b, b.mean(0))}
    for method in ("nview", "pairwise_centroid"):
        est = fuse_joint("j", 1, 0.06, dets, cams, method)
        assert est is None or (np.all(np.isfinite(est.position_w)) and np.all(np.isfinite(est.covariance_m2)))



def test_recorded_folders_replayed_through_camera_processes(nominal_dataset, tmp_path):
    """configs/replay.yaml's kind of set-up: image folders played as live cameras, each in a
    camera process; the poses match the data set's truth frame by frame, while two busy
    loops keep both cores busy (load may delay a measurement, never mix instants)."""
    import yaml

    from tracker.io.config import load_config
    from tracker.live.service import build_pipeline
    from tracker.offline.accuracy import read_gt

    ds = nominal_dataset
    cfg_path = tmp_path / "replay.yaml"
    cfg_path.write_text(yaml.safe_dump({
        "rig": str(ds / "rig_true.yaml"), "scene_file": str(ds / "scene.json"), "fps": 30.0,
        "cameras": {c: {"source": str(ds / "frames" / c)} for c in ("cam0", "cam1", "cam2")},
    }))
    cfg = load_config(cfg_path)
    assert cfg.live.camera_workers == "process"
    pipeline, _ = build_pipeline(cfg, progress=False)
    gt = read_gt(ds / "gt.csv")
    busy = BusyCores(2).__enter__()
    pipeline.start()
    try:
        wait_until(lambda: pipeline.stats.frame_sets > 45, 90)
        errors, multi = [], []
        worst = (0.0,)
        version = 0
        for _ in range(20):
            (fs, poses, _), version = pipeline.latest.get(version, timeout=2)
            assert poses.source_frame is not None
            for j in poses.joints:
                e = np.linalg.norm(np.array(j.position_m) - gt[(poses.source_frame, j.name)])
                errors.append(e)
                if len(j.views) >= 2:
                    multi.append(e)
                    worst = max(worst, (e, poses.source_frame, j.name, j.views, j.rejected_views, fs.capture_times))
                else:
                    # a camera that load delayed past the aligner's timeout leaves the set: one view
                    # left is a mono estimate, held to its own covariance (an instant mixed with
                    # another would be off by the arm's motion between frames, centimetres)
                    sigma = np.sqrt(np.linalg.eigvalsh(np.array(j.covariance_m2)).max())
                    assert e <= 4 * sigma + 0.001, (poses.source_frame, j.name, j.method, e, sigma)
        print(f"replayed: median {1e3 * np.median(errors):.3f} mm over {len(errors)}, multi-view max "
              f"{1e3 * max(multi):.3f} mm over {len(multi)}; worst {worst}")
        # measured at load ~20 (other suites on the machine besides the two busy loops): median
        # 0.109 mm, multi-view max 1.43 mm (a view two frames off its instant); the median was < 1 mm
        assert len(errors) >= 50 and np.median(errors) < 0.00025, (len(errors), np.median(errors))
        assert len(multi) >= 0.8 * len(errors) and max(multi) < 0.003, (len(multi), len(errors), worst)
        assert all(w.pid is not None and w.pid != os.getpid() for w in pipeline.workers.values())
    finally:
        busy.__exit__()
        pipeline.stop()
    assert all(st.state == "stopped" for st in pipeline.camera_status().values())


def test_a_source_that_cannot_go_to_a_process_fails_that_camera_only(frames):
    """A source holding something a process cannot receive (an open handle, a lambda): that
    camera is "failed" with an error that says what to do; the other cameras measure on."""
    import threading

    from tracker.detect.settings import DetectorSettings
    from tracker.fuse.pipeline import Tracker
    from tracker.live.pipeline import LivePipeline
    from tracker.sim.live import SimCameras
    from tracker.sim.scene import SimWorld

    world = SimWorld(SIM)
    sim = SimCameras(world, 30.0, frames=frames, progress=False, for_processes=True)
    sim.sources[2].handle = threading.Lock()  # not picklable
    pipeline = LivePipeline(Tracker(world.rig, world.scene_spec()), sim.sources, DetectorSettings(),
                            camera_workers="process", camera_nice=3)
    pipeline.sim = sim
    pipeline.start()
    try:
        st = wait_until(lambda: (s := pipeline.camera_status())["cam2"].state == "failed" and s, 20)
        assert "cannot be sent to a camera process" in st["cam2"].last_error
        assert "camera_workers: thread" in st["cam2"].last_error
        wait_until(lambda: pipeline.stats.frame_sets > 20, 20)
        # live.camera_nice: the camera processes that run are 3 steps below this one
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert [os.getpriority(os.PRIO_PROCESS, pipeline.workers[c].pid) for c in ("cam0", "cam1")] == [min(mine + 3, 19)] * 2
        (fs, poses, _), _ = pipeline.latest.get(0, timeout=2)
        assert "cam2" in fs.missing and poses.joints and all(set(j.views) <= {"cam0", "cam1"} for j in poses.joints)
    finally:
        pipeline.stop()


def test_recorded_cameras_share_an_epoch_and_videos_loop(tmp_path):
    """Files played as live cameras: frame k of every camera has the same capture time
    whenever each camera started, and a video loops (rewound) without a camera fault."""
    import cv2

    from tracker.live.service import FileLiveSource

    path = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48), isColor=False)
    for k in range(5):
        vw.write(np.full((48, 64), 40 * k, np.uint8))
    vw.release()
    epoch = time.monotonic()
    a = FileLiveSource("a", path, fps=50.0, epoch=epoch)
    a.open()
    seen = []
    for _ in range(12):
        img, t = a.read()
        seen.append((a.last_index, round((t - epoch) * 50), int(img.mean() + 0.5)))
    assert [s[0] for s in seen] == [s[1] % 5 for s in seen]  # frame k is recorded frame k mod 5
    assert all(abs(m - 40 * i) <= 3 for i, _, m in seen)  # and its content is that frame's
    assert len({s[0] for s in seen}) == 5  # it went round
    # b starts later (a has played 12 frames): it joins at the current frame, and so does a on
    # its next read; held against the clock read around them (it slept 0.1 s and took the two
    # reads to be within 20 ms, which a busy machine broke)
    t_open = time.monotonic()
    b = FileLiveSource("b", path, fps=50.0, epoch=epoch)
    b.open()
    _, tb = b.read()
    _, ta = a.read()
    t_after = time.monotonic()
    kb = (tb - epoch) * 50
    assert abs(kb - round(kb)) < 1e-6  # on the shared frame grid
    assert round(kb) >= int((t_open - epoch) * 50) >= 11  # the frame current when it opened, not frame 0
    assert tb - 1e-9 <= ta <= t_after + 1e-9  # a skipped to the current frame too (not its next one)


def test_a_corrupt_frame_of_a_live_folder_is_skipped_and_said_once(tmp_path, caplog, capfd):
    """A folder played as a live camera with one corrupt file: the frame is skipped on every
    pass (as a camera drops a frame), never a camera fault; one warning names the file, and
    OpenCV's own '[ERROR:0@...] ... IHDR' line is not printed. (Before: three lines on every
    loop, for ever, and the camera flipped to 'retrying'.)"""
    import cv2

    from tracker.live.service import FileLiveSource

    folder = tmp_path / "cam0"
    folder.mkdir()
    for k in range(5):
        cv2.imwrite(str(folder / f"{k:06d}.png"), np.full((24, 32), 40 * k, np.uint8))
    (folder / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not an image" * 10)
    src = FileLiveSource("cam0", folder, fps=10.0)  # 0.1 s a frame: a busy machine may still skip some
    src.open()
    with caplog.at_level(logging.WARNING):
        got = [src.read() for _ in range(12)]  # about three passes of the four good frames
    frames = [int(img[0, 0]) // 40 for img, _ in got]  # each image says which file it is
    assert 2 not in frames and set(frames) <= {0, 1, 3, 4} and 2 in src._unreadable, frames
    passes = sum(b <= a for a, b in zip(frames, frames[1:]))  # a new pass starts where the index falls
    assert passes >= 2, frames
    times = [t for _, t in got]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert [r.getMessage() for r in caplog.records if "000002.png" in r.getMessage()] == [
        f"{folder / '000002.png'}: unreadable image, skipped"]
    assert "[ERROR" not in capfd.readouterr().err

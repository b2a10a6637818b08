"""Camera hosts as real processes (`armtrack camera`), publishing over real Zenoh sessions
to a fusion node (the LivePipeline of this process): same numbers as local cameras, a host
killed and restarted, and (in a network namespace, where permitted) 10% packet loss."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from tests.live_helpers import free_port, wait_until
from tracker.fuse.pipeline import fuse_frameset
from tracker.io.config import load_config
from tracker.io.poses import to_json_bytes
from tracker.live.service import build_pipeline
from tracker.live.sources import open_file_source
from tracker.live.worker import make_live_detector
from tracker.offline.accuracy import read_gt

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
        src = getattr(poses, "source_frame", None)
        if src is None or fs.missing or set(fs.detections) != set(CAMS):
            return
        if any(abs(t - fs.timestamp) > 1e-6 for t in fs.capture_times.values()):
            return  # a camera's frame of that instant did not arrive: it was interpolated
        self.fs.setdefault(src, fs)


@pytest.fixture(scope="module")
def zenoh_rig(nominal_dataset):
    ds = nominal_dataset
    out = ds.parent / "zenoh_cfg"
    out.mkdir(exist_ok=True)
    port = free_port()
    host_cfg, fusion_cfg = write_configs(ds, out, port)
    pipe, _ = build_pipeline(load_config(fusion_cfg), progress=False)
    col = Collector()
    pipe.add_sink(col)
    pipe.start()
    epoch = time.monotonic() + 1.0
    hosts = {c: start_host(host_cfg, c, epoch) for c in CAMS}
    try:
        yield {"ds": ds, "pipe": pipe, "col": col, "hosts": hosts, "host_cfg": host_cfg, "epoch": epoch}
    finally:
        for p in hosts.values():
            stop(p)
        pipe.stop()


def as_taken(dets):
    """Detections with no alignment uncertainty: as a frame taken at the instant is used."""
    return [replace(d, alignment_sigma_px=0.0) for d in dets]


def test_remote_cameras_fuse_the_same_numbers_as_local_ones(zenoh_rig):
    """For recorded frames fused with all three cameras in: each camera's detections that
    arrived over Zenoh from its host process are bit-identical to those a local camera
    worker's detector finds in the same frame, and the positions fused from them (and their
    errors against the simulator's truth) equal the local ones to 1e-9 m.

    Both sides are fused with the views as taken (alignment_sigma_px 0): the live aligner's
    extra uncertainty of a view depends on which neighbouring frames a camera delivered on
    a busy machine (two local runs differ there too), not on how the detections travelled."""
    col, ds = zenoh_rig["col"], zenoh_rig["ds"]
    wait_until(lambda: len(col.fs) >= 8, 120)
    pipe = zenoh_rig["pipe"]
    tracker = pipe.tracker
    detector = make_live_detector(tracker.detector_settings, set(), 0)  # a local worker's, no ROI
    files = {c: open_file_source(ds / "frames" / c) for c in CAMS}
    gt = read_gt(ds / "gt.csv")
    worst = worst_err_diff = 0.0
    compared = 0
    joint_tags = {j.tag_id for j in tracker.scene.joints}  # frame sets carry the joints' tags
    for k, fs in list(col.fs.items())[:8]:
        local = {c: as_taken([d for d in detector.detect(files[c].read(k), c, 0) if d.tag_id in joint_tags])
                 for c in CAMS}
        remote = {c: as_taken(fs.detections[c]) for c in CAMS}
        for c in CAMS:
            a, b = sorted(local[c], key=lambda d: d.tag_id), sorted(remote[c], key=lambda d: d.tag_id)
            assert [d.tag_id for d in a] == [d.tag_id for d in b], (k, c)
            assert all(np.array_equal(x.corners_px, y.corners_px) and np.array_equal(x.center_px, y.center_px)
                       for x, y in zip(a, b)), (k, c)
        est_local = {e.name: e for e in fuse_frameset(replace(fs, detections=local), tracker.rig, tracker.scene,
                                                        "nview", tracker.fusion)}
        for e in fuse_frameset(replace(fs, detections=remote), tracker.rig, tracker.scene, "nview", tracker.fusion):
            p, q = est_local[e.name].position_w, e.position_w
            assert est_local[e.name].views == e.views
            worst = max(worst, float(np.abs(p - q).max()))
            truth = gt[(k, e.name)]
            worst_err_diff = max(worst_err_diff, abs(np.linalg.norm(p - truth) - np.linalg.norm(q - truth)))
            compared += 1
    detector.close()
    assert compared >= 16 and worst <= 1e-9 and worst_err_diff <= 1e-9, (compared, worst, worst_err_diff)
    # the poses on armtrack/cell/poses are the WebSocket's bytes (to_json_bytes) of the same frame sets
    session = pipe.workers["cam1"].session
    on_zenoh: dict[int, bytes] = {}
    sub = session.declare_subscriber("armtrack/cell/poses",
                                     lambda smp: on_zenoh.setdefault(json.loads(smp.payload.to_bytes())["frame"],
                                                                     smp.payload.to_bytes()))
    wait_until(lambda: len(on_zenoh) >= 5, 30)
    sub.undeclare()
    # the Zenoh sink runs before the test's: wait for the newest sets to reach it too
    wait_until(lambda: set(on_zenoh) <= {p.frame for _, p in list(col.sets)}, 10)
    by_frame = {p.frame: to_json_bytes(p) for _, p in list(col.sets)}
    assert all(by_frame[f] == b for f, b in on_zenoh.items())
    # the info query answers the host's intrinsics; previews are downscaled and rate-limited
    info = [json.loads(r.ok.payload.to_bytes()) for r in session.get("armtrack/cell/camera/cam1/info", timeout=10)]
    assert info and np.allclose(info[0]["camera_matrix"], tracker.rig["cam1"].intrinsics.K)
    assert (info[0]["width_px"], info[0]["height_px"]) == tracker.rig["cam1"].image_size

    def preview():
        return [r for r in session.get("armtrack/cell/camera/cam1/preview", timeout=10)]
    first = wait_until(lambda: [r for r in preview() if r.ok is not None], 10)
    img = cv2.imdecode(np.frombuffer(first[0].ok.payload.to_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape[1] == 320 and abs(img.shape[0] - 320 * 720 / 1280) <= 1
    again = preview()
    assert again and again[0].ok is None and b"rate-limited" in again[0].err.payload.to_bytes()
    # the clock round trips ran (one machine: a bound well under 5 ms)
    for st in pipe.camera_status().values():
        assert st.host and st.host.endswith("/detections") and st.clock_uncertainty_s is not None
        assert st.clock_uncertainty_s < 0.005


def test_killed_host_others_keep_measuring_restarted_host_back_within_2s(zenoh_rig):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from tracker.io.config import ServerConfig

    pipe, col, hosts = zenoh_rig["pipe"], zenoh_rig["col"], zenoh_rig["hosts"]
    client = TestClient(create_app(ServerConfig(), pipe))  # no lifespan: the endpoints read the running pipeline
    wait_until(lambda: all(s.state == "running" for s in pipe.camera_status().values()), 60)
    hosts["cam2"].kill()
    hosts["cam2"].wait(5)
    cam2 = pipe.workers["cam2"]
    wait_until(lambda: cam2.status.state in ("stalled", "down"), 10)
    n0 = len(col.sets)
    wait_until(lambda: len(col.sets) >= n0 + 20, 30)  # 2 s of frame sets at 10 fps without it
    later = [fs for fs, _ in col.sets[n0 + 5:]]
    assert all("cam2" in fs.missing and set(fs.detections) == {"cam0", "cam1"} for fs in later)
    assert all(len(p.joints) == 3 for _, p in col.sets[n0 + 5:])  # every joint still measured
    wait_until(lambda: cam2.status.state == "down", 15)  # the host's liveliness token dropped (lease 2 s)
    cams = {c["name"]: c for c in client.get("/v1/cameras").json()}
    assert cams["cam2"]["state"] == "down" and cams["cam0"]["state"] == "running"
    assert cams["cam2"]["host"] == "armtrack/cell/camera/cam2/detections"
    assert client.get("/v1/health").json()["status"] == "degraded"
    # restart: back as soon as it publishes again, with no restart of the fusion node
    t_start = time.monotonic()
    hosts["cam2"] = start_host(zenoh_rig["host_cfg"], "cam2", zenoh_rig["epoch"])
    wait_until(lambda: cam2.alive_at is not None and cam2.alive_at > t_start, 60)
    wait_until(lambda: cam2.status.state == "running", 10)
    back_s = time.monotonic() - cam2.alive_at
    print(f"cam2 back {back_s:.2f} s after its host's token, {time.monotonic() - t_start:.2f} s after its process start")
    assert back_s <= 2.0
    n1 = len(col.sets)
    wait_until(lambda: any(set(fs.detections) == set(CAMS) for fs, _ in col.sets[n1:]), 10)
    assert client.get("/v1/health").json()["status"] == "ok"


class NetNamespace:
    """A network namespace joined to this one by a veth pair (10.213.<n>.1 here, .2 there)."""

    def __init__(self):
        n = os.getpid() % 200 + 20
        self.name, self.here, self.there = f"atz{n}", f"atz{n}a", f"atz{n}b"
        self.ip_here, self.ip_there = f"10.213.{n}.1", f"10.213.{n}.2"

    def run(self, *cmd: str, ns: bool = False) -> None:
        full = (["ip", "netns", "exec", self.name] if ns else []) + list(cmd)
        r = subprocess.run(full, capture_output=True, text=True)
        if r.returncode:
            raise OSError(f"{' '.join(full)}: {r.stderr.strip()}")

    def __enter__(self):
        try:
            self.run("ip", "netns", "add", self.name)
        except (OSError, FileNotFoundError) as exc:
            pytest.skip(f"network namespaces not permitted here: {exc}")
        try:
            self.run("ip", "link", "add", self.here, "type", "veth", "peer", "name", self.there)
            self.run("ip", "link", "set", self.there, "netns", self.name)
            self.run("ip", "addr", "add", f"{self.ip_here}/24", "dev", self.here)
            self.run("ip", "link", "set", self.here, "up")
            self.run("ip", "addr", "add", f"{self.ip_there}/24", "dev", self.there, ns=True)
            self.run("ip", "link", "set", self.there, "up", ns=True)
            self.run("ip", "link", "set", "lo", "up", ns=True)
        except OSError as exc:
            self.__exit__()
            pytest.skip(f"veth pair not permitted here: {exc}")
        return self

    def loss(self, percent: float | None) -> None:
        """netem packet loss on both ends of the pair (None: removed)."""
        for dev, ns in ((self.here, False), (self.there, True)):
            if percent is None:
                self.run("tc", "qdisc", "del", "dev", dev, "root", ns=ns)
            else:
                self.run("tc", "qdisc", "add", "dev", dev, "root", "netem", "loss", f"{percent}%", ns=ns)

    def __exit__(self, *exc):
        subprocess.run(["ip", "link", "del", self.here], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)


def netem_available(ns: NetNamespace) -> str | None:
    """None when tc netem works on the pair, else why not."""
    try:
        ns.loss(0)
        ns.loss(None)
    except OSError as exc:
        return str(exc)
    return None


@contextmanager
def far_rig(ds: Path, tmp_path: Path, ns: NetNamespace):
    """cam0 local (a camera of the fusion node), cam1 from a host in the namespace (over
    the veth pair), cam2 from a host on loopback; yields once every camera is running."""
    port_far, port_lo = free_port(), free_port()
    host_far, fusion_cfg = write_configs(ds, tmp_path, port_far, fusion_ip=ns.ip_here, remote=["cam1", "cam2"])
    lo_dir = tmp_path / "lo"
    lo_dir.mkdir()
    host_lo, _ = write_configs(ds, lo_dir, port_lo)
    cfg = load_config(fusion_cfg)
    cfg.zenoh.listen = [f"tcp/{ns.ip_here}:{port_far}", f"tcp/127.0.0.1:{port_lo}"]
    cfg.zenoh.clock = "estimate"
    pipe, _ = build_pipeline(cfg, progress=False)
    col = Collector()
    pipe.add_sink(col)
    pipe.start()
    epoch = time.monotonic() + 1.0
    hosts = {"cam1": start_host(host_far, "cam1", epoch, netns=ns.name), "cam2": start_host(host_lo, "cam2", epoch)}
    try:
        wait_until(lambda: all(s.state == "running" for s in pipe.camera_status().values()), 90)
        yield pipe, col, hosts
    finally:
        for p in hosts.values():
            stop(p)
        pipe.stop()


def check_no_mixed_instants(sets) -> None:
    """Set times strictly increase, and each set's views were captured within the aligner's
    gap of its instant: 1.5 of that camera's frame intervals (its median interval over the
    run, which a starved camera on a busy machine stretches beyond the nominal 1 / fps)."""
    stamps = [fs.timestamp for fs, _ in sets]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    for c in CAMS:
        times = np.unique([fs.capture_times[c] for fs, _ in sets if c in fs.capture_times])
        period = max(float(np.median(np.diff(times))), 1.0 / FPS) if times.size > 1 else 1.0 / FPS
        for fs, _ in sets:
            if c in fs.detections:
                assert abs(fs.capture_times[c] - fs.timestamp) <= 1.5 * period + 1e-6, (fs.frame, c, period)


def test_host_in_a_network_namespace_partitioned_and_back(nominal_dataset, tmp_path):
    """A local camera, a host in another network namespace and a host on loopback in one
    rig; the veth link down for 3 s (longer than the 2 s lease): the far camera goes
    stalled then down, the others keep measuring, and it is back, with no restart of
    anything, once the link is up."""
    with NetNamespace() as ns, far_rig(nominal_dataset, tmp_path, ns) as (pipe, col, hosts):
        far = pipe.workers["cam1"]
        assert abs(far.status.clock_offset_s) < 0.005 and far.status.clock_uncertainty_s < 0.005  # one machine
        ns.run("ip", "link", "set", ns.here, "down")
        t_down = time.monotonic()
        wait_until(lambda: far.status.state == "down", 15)
        t_lease = time.monotonic() - t_down
        n0 = len(col.sets)
        wait_until(lambda: time.monotonic() - t_down >= 3.0, 10)
        ns.run("ip", "link", "set", ns.here, "up")
        during = col.sets[n0:]
        assert len(during) >= 5 and all("cam1" not in fs.detections and fs.detections for fs, _ in during)
        t_up = time.monotonic()
        wait_until(lambda: far.status.state == "running", 30)
        print(f"partition: cam1 down {t_lease:.2f} s after the link went down; back {time.monotonic() - t_up:.2f} s "
              f"after it came up; {len(during)} sets without it; lost {far.status.lost_frames} frames")
        n1 = len(col.sets)
        wait_until(lambda: any(set(fs.detections) == set(CAMS) for fs, _ in col.sets[n1:]), 10)
        assert pipe.running and all(p.poll() is None for p in hosts.values())
        check_no_mixed_instants(col.sets)


def test_host_in_a_network_namespace_survives_10_percent_loss(nominal_dataset, tmp_path):
    """10% packet loss both ways on the far host's link for 5 s: nothing crashes, frame sets
    keep coming, no set mixes instants, and every frame the far host sent is accounted for
    (received, lost, or dropped and counted)."""
    with NetNamespace() as ns:
        why = netem_available(ns)
        if why is not None:
            pytest.skip(f"tc netem not available here: {why}")
        with far_rig(nominal_dataset, tmp_path, ns) as (pipe, col, hosts):
            far = pipe.workers["cam1"]
            ns.loss(10)
            n0, t0 = len(col.sets), time.monotonic()
            wait_until(lambda: time.monotonic() - t0 >= 5.0 and len(col.sets) >= n0 + 20, 30)
            ns.loss(None)
            during = len(col.sets) - n0
            wait_until(lambda: far.status.state == "running", 30)
            assert pipe.running and all(p.poll() is None for p in hosts.values())
            assert during >= 20  # ~5 s at 10 fps: kept measuring through the loss
            check_no_mixed_instants(col.sets)

            def accounted() -> bool:
                sent = far.host_state.get("sent_frames", 0)
                got = far.status.frames + far.status.lost_frames + far.out_of_order + far.frames_without_clock
                return 0 <= sent - got <= 3
            wait_until(accounted, 10)
            print(f"10% loss for 5 s: {during} frame sets; cam1 lost {far.status.lost_frames}, late "
                  f"{pipe.camera_status()['cam1'].late_frames}")

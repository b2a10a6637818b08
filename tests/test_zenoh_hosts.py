"""Camera hosts as real processes (`armtrack camera`), publishing over real Zenoh sessions
to a fusion node (the LivePipeline of this process): same numbers as local cameras, a host
killed and restarted."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest

from tests.live_helpers import free_port, wait_until
from tests.zenoh_helpers import CAMS, Collector, start_host, stop, write_configs
from tracker.fuse.stage import fuse_frameset
from tracker.io.config import load_config
from tracker.io.poses import to_json_bytes
from tracker.live.service import build_pipeline
from tracker.live.sources import open_file_source
from tracker.live.worker import make_live_detector
from tracker.offline.accuracy import read_gt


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
    encodings: set[str] = set()
    sub = session.declare_subscriber("armtrack/cell/poses",
                                     lambda smp: (encodings.add(str(smp.encoding)),
                                                  on_zenoh.setdefault(json.loads(smp.payload.to_bytes())["frame"],
                                                                      smp.payload.to_bytes())))
    wait_until(lambda: len(on_zenoh) >= 5, 30)
    sub.undeclare()
    # the Zenoh sink runs before the test's: wait for the newest sets to reach it too
    wait_until(lambda: set(on_zenoh) <= {p.frame for _, p in list(col.sets)}, 10)
    by_frame = {p.frame: to_json_bytes(p) for _, p in list(col.sets)}
    assert all(by_frame[f] == b for f, b in on_zenoh.items())
    assert encodings == {"application/json"}  # was zenoh/bytes (issue 27 item 13)
    # the info query answers the host's intrinsics; previews are downscaled and rate-limited
    info = [json.loads(r.ok.payload.to_bytes()) for r in session.get("armtrack/cell/camera/cam1/info", timeout=10)]
    assert info and np.allclose(info[0]["camera_matrix"], tracker.rig["cam1"].intrinsics.K)
    assert (info[0]["width_px"], info[0]["height_px"]) == tracker.rig["cam1"].image_size
    assert info[0]["line_delay_s"] == tracker.rig["cam1"].line_delay_s  # its rolling shutter (0: global)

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
    # what load must not change: cam2 is in no set, the others keep measuring; what it may: a
    # set whose other camera's frame missed the instant's timeout (busy machine: a few)
    assert all("cam2" in fs.missing and fs.detections and set(fs.detections) <= {"cam0", "cam1"} for fs in later)
    assert sum(set(fs.detections) == {"cam0", "cam1"} for fs in later) >= 0.8 * len(later)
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

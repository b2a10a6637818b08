"""Zenoh parts that need no camera: the wire encoding, the clock estimate, the config and
its security settings (a real Zenoh session with an allow-list)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tracker.datatypes import TagDetection
from tracker.errors import ConfigError, DataError
from tracker.io.config import ArmtrackConfig, ZenohConfig
from tracker.net.clock import ClockFilter, ClockSample, best_estimate
from tracker.net.encoding import decode_frame, encode_frame
from tracker.net.session import open_session, zenoh_config, zenoh_settings
from tracker.sim.settings import default_sim_settings
from tests.live_helpers import free_port, wait_until


def _dets(n: int, rng) -> list[TagDetection]:
    return [TagDetection("cam0", 7, i + 1, rng.uniform(0, 1280, (4, 2)), rng.uniform(0, 720, 2),
                         float(np.float32(rng.uniform(20, 200))), i % 2) for i in range(n)]


def test_encoding_round_trip_is_exact_and_compact():
    rng = np.random.default_rng(3)
    dets = _dets(3, rng)
    data = encode_frame("cam0", 7, 1234.5678901234, 1234.5801, 42, (1280, 720), dets)
    w = decode_frame(data, "far_cam")
    assert (w.camera, w.seq, w.capture_time_s, w.ready_time_s, w.source_index, w.image_size) == \
        ("cam0", 7, 1234.5678901234, 1234.5801, 42, (1280, 720))
    for a, b in zip(dets, w.detections):
        assert b.camera == "far_cam" and b.tag_id == a.tag_id and b.hamming == a.hamming
        assert np.array_equal(a.corners_px, b.corners_px) and np.array_equal(a.center_px, b.center_px)  # bit-exact
        assert b.decision_margin == a.decision_margin
    assert len(data) == 34 + 4 + 3 * 87  # header + name + 87 bytes a tag
    none = decode_frame(encode_frame("c", 0, 1.0, None, None, (0, 0), []))
    assert none.ready_time_s is None and none.source_index is None and none.detections == []


@pytest.mark.parametrize("bad", [b"", b"XX" + bytes(40), "cut"])
def test_decoding_refuses_what_is_not_a_frame(bad):
    if bad == "cut":
        bad = encode_frame("cam0", 1, 1.0, 1.0, 1, (10, 10), _dets(1, np.random.default_rng(0)))[:-5]
    with pytest.raises(DataError, match="detections message"):
        decode_frame(bad)


def test_clock_offset_min_rtt_sample_and_its_bound():
    true_offset = 12.345  # host clock ahead of the fusion node's by this (s)
    rng = np.random.default_rng(1)
    f = ClockFilter(window=20)
    for k in range(40):
        t0 = 100.0 + k * 0.5
        up, down = rng.uniform(0.0002, 0.02), rng.uniform(0.0002, 0.02)  # asymmetric, queueing
        est = f.add(ClockSample(t0, t0 + up + true_offset, t0 + up + down))
        assert abs(est.offset_s - true_offset) <= est.uncertainty_s + 1e-12  # the bound holds every time
    kept = min(f.samples, key=lambda s: s.rtt_s)
    assert est.rtt_s == kept.rtt_s and est.samples == 20 and est.uncertainty_s < 0.005
    assert best_estimate([]) is None


def test_zenoh_defaults_are_localhost_only():
    fusion = zenoh_settings(ZenohConfig(), "fusion")
    camera = zenoh_settings(ZenohConfig(), "camera")
    assert fusion["listen/endpoints"] == ["tcp/127.0.0.1:7447"] and fusion["connect/endpoints"] == []
    assert camera["connect/endpoints"] == ["tcp/127.0.0.1:7447"] and camera["listen/endpoints"] == []
    assert fusion["scouting/multicast/enabled"] is False and camera["scouting/multicast/enabled"] is False
    zc = zenoh_config(ZenohConfig(), "fusion")  # Zenoh takes every value
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_zenoh_config_errors_name_the_field():
    with pytest.raises(ValueError, match=r"source: expected zenoh://<rig>/<camera>"):
        ArmtrackConfig(sim=default_sim_settings(), cameras={"cam0": {"source": "zenoh://only-rig"}})
    with pytest.raises(ConfigError, match=r"zenoh: Zenoh does not accept transport/bogus = 1: .*unknown key"):
        zenoh_config(ZenohConfig(json5={"transport/bogus": 1}), "fusion")
    tls = ZenohConfig(tls={"root_ca_certificate": "/etc/armtrack/ca.pem", "enable_mtls": True})
    s = zenoh_settings(tls, "fusion")
    assert s["transport/link/tls/root_ca_certificate"] == "/etc/armtrack/ca.pem" and s["transport/link/tls/enable_mtls"]
    zc = zenoh_config(tls, "fusion")
    assert json.loads(zc.get_json("transport/link/tls/root_ca_certificate")) == "/etc/armtrack/ca.pem"


def test_access_control_allow_list_passes_one_camera_and_not_the_other():
    """A fusion node whose ACL allows only cam0's keys: cam1's detections, published as
    often, never arrive (a real Zenoh session pair on loopback)."""
    port = free_port()
    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "cam0 only", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                                   "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                      "key_exprs": ["armtrack/cell/camera/cam0/**"]}],
           "subjects": [{"id": "tcp peers", "link_protocols": ["tcp"]}],
           "policies": [{"rules": ["cam0 only"], "subjects": ["tcp peers"]}]}
    fusion = open_session(ZenohConfig(rig="cell", listen=[f"tcp/127.0.0.1:{port}"], access_control=acl), "fusion")
    host = open_session(ZenohConfig(rig="cell", connect=[f"tcp/127.0.0.1:{port}"]), "camera")
    got = {"cam0": 0, "cam1": 0}
    try:
        subs = [fusion.declare_subscriber(f"armtrack/cell/camera/{c}/detections",
                                          lambda s, c=c: got.__setitem__(c, got[c] + 1)) for c in got]
        pubs = {c: host.declare_publisher(f"armtrack/cell/camera/{c}/detections") for c in got}

        def sent_both() -> bool:
            for c in ("cam1", "cam0"):  # cam1 first: by the time cam0's arrives, cam1's would have too
                pubs[c].put(b"x")
            time.sleep(0.02)
            return got["cam0"] >= 20

        wait_until(sent_both, 30, interval_s=0)
        assert got["cam1"] == 0
        for s in subs:
            s.undeclare()
    finally:
        host.close()
        fusion.close()


def test_remote_camera_places_frames_on_this_clock_and_counts_gaps():
    """A host whose clock is 100 s ahead: its capture times come out 100 s earlier on this
    node's clock; a gap in its frame counter is counted as lost, a repeated time dropped."""
    from tracker.live.handoff import DropOldestQueue
    from tracker.net.remote import RemoteCamera

    out = DropOldestQueue(10)
    cam = RemoteCamera(None, "cam0", "cell", "cam0", out, expected_size=(1280, 720))
    cam.clock.add(ClockSample(10.0, 110.0005, 10.001))  # offset 100.0 +- 0.0005 s
    dets = _dets(2, np.random.default_rng(5))
    f = cam.add_message(encode_frame("cam0", 0, 150.0, 150.02, 3, (1280, 720), dets), 50.03)
    assert f.capture_time == pytest.approx(50.0, abs=1e-9) and f.ready_time == pytest.approx(50.02, abs=1e-9)
    assert f.camera == "cam0" and f.source_index == 3 and cam.status.state == "running"
    cam.add_message(encode_frame("cam0", 4, 150.1, None, None, (1280, 720), dets), 50.2)
    assert cam.status.lost_frames == 3 and cam.status.frames == 2
    assert cam.add_message(encode_frame("cam0", 5, 150.1, None, None, (1280, 720), dets), 50.3) is None
    assert cam.out_of_order == 1
    assert cam.add_message(encode_frame("cam0", 6, 150.2, None, None, (640, 480), dets), 50.4) is None
    assert "640x480 px" in cam.status.last_error
    assert [out.get(0.1).seq for _ in range(2)] == [0, 4]


def test_estimated_clocks_of_triggered_cameras_do_not_wait_a_frame():
    """Triggered cameras on hosts with estimated clocks: their capture times differ by the
    offset estimates' noise (tens of microseconds). A frame within its clock's uncertainty of
    the instant is the camera's view at it: the instant is fused as soon as every camera's
    frame of it has arrived (no wait for the next frame), with the image motion over the
    difference in its alignment sigma; with exact clocks such frames would wait."""
    from tracker.align.aligner import MIN_PERIOD_FRAMES, TimeAligner
    from tracker.live.worker import CameraFrame

    speed = 900.0  # px/s, along x
    move = lambda t: np.array([speed * t, 0.0])  # noqa: E731
    det = lambda cam, k, t: [TagDetection(cam, k, 1, np.array([[0, 0], [20, 0], [20, -20], [0, -20]]) + move(t),  # noqa: E731
                                          np.full(2, 10.0) + move(t))]
    clock_error_s = {"a": 0.0, "b": -40e-6, "c": 25e-6}  # each host's offset estimate's error

    def run(uncertainty_s):
        al = TimeAligner(["a", "b", "c"], [1], timeout_s=10.0)
        sets = []
        for k in range(12):
            for c in ("a", "b", "c"):
                t = k / 30 + clock_error_s[c]
                al.add(CameraFrame(c, t, k, det(c, k, k / 30), clock_uncertainty_s=uncertainty_s), now=k / 30,
                       live={"a", "b", "c"})
            sets.append(al.ready({"a", "b", "c"}, now=k / 30))
        return sets

    sets = run(uncertainty_s=0.2e-3)
    assert [len(s) for s in sets] == [1] * 12  # each instant out with its own frames
    for k, (s,) in enumerate(sets):
        fs = s.frame_set
        assert fs.timestamp == pytest.approx(k / 30, abs=1e-12) and fs.missing == ()
        for c in ("b", "c"):
            d = fs.detections[c][0]
            assert d.frame == k  # the frame of that trigger, as taken
            if k >= MIN_PERIOD_FRAMES - 1:  # the tag's speed is known once the camera's period is
                assert d.alignment_sigma_px == pytest.approx(speed * abs(clock_error_s[c]), rel=1e-3)
            else:  # before, no neighbouring frame is used (aligner.py MIN_PERIOD_FRAMES): 0.036 px unsaid
                assert d.alignment_sigma_px == 0.0
    exact = run(uncertainty_s=0.0)
    assert [len(s) for s in exact[:4]] == [0, 1, 1, 1]  # each instant waits for b's next frame


def test_late_frame_is_counted_and_joins_no_emitted_instant():
    from tracker.align.aligner import TimeAligner
    from tracker.live.worker import CameraFrame

    al = TimeAligner(["a", "b"], [1], timeout_s=0.05)
    det = lambda cam, k: [TagDetection(cam, k, 1, np.full((4, 2), 10.0 + k), np.full(2, 10.0 + k))]  # noqa: E731
    emitted = []
    for k in range(10):
        for c in ("a", "b"):
            if c == "b" and k in (3, 4, 5, 6):
                continue  # b's frames 3..6 are held up in the network
            al.add(CameraFrame(c, k * 0.1, k, det(c, k)), now=k * 0.1, live={"a", "b"})
        emitted += al.ready({"a", "b"}, now=k * 0.1 + 0.2)
    al.add(CameraFrame("b", 0.35, 99, det("b", 99)), now=1.0, live={"a", "b"})  # arrives long after its instants
    emitted += al.ready({"a", "b"}, now=1.5)
    assert al.cameras["b"].late == 0  # 0.35 s is not after b's newest (0.9 s): refused as out of order
    al2 = TimeAligner(["a", "b"], [1], timeout_s=0.05)
    for k in range(10):
        al2.add(CameraFrame("a", k * 0.1, k, det("a", k)), now=k * 0.1, live={"a", "b"})
        al2.ready({"a", "b"}, now=k * 0.1 + 0.2)
    al2.add(CameraFrame("b", 0.2, 0, det("b", 0)), now=1.2, live={"a", "b"})  # b's first frame, far too late
    assert al2.cameras["b"].late == 1 and al2.late_frames == 1
    late = al2.ready({"a", "b"}, now=1.3)
    assert all(abs(s.frame_set.timestamp - 0.2) > 1e-9 for s in late)  # instant 0.2 s was emitted without it
    assert all(all(d.frame != 99 for dets in s.frame_set.detections.values() for d in dets) for s in emitted)


def test_hints_reach_a_host_cameras_roi_detector():
    """The fusion node's cross-camera hints for a remote camera (tracker/live/hints.py) go
    to its host over Zenoh (camera/<name>/hints) and into that camera's ROI detector, the
    numbers as sent; a malformed message is refused without harm (real session pair)."""
    from tracker.detect.settings import DetectorSettings
    from tracker.live.handoff import DropOldestQueue
    from tracker.live.worker import CameraWorker, make_live_detector
    from tracker.net.encoding import decode_hints, encode_hints
    from tracker.net.host import HostedCamera
    from tracker.net.remote import RemoteCamera

    with pytest.raises(DataError, match="edge px"):
        decode_hints(b'{"2": [1.0]}')
    assert decode_hints(encode_hints({2: (np.array([1.5, 2.25]), 30.0)}))[2][1] == 30.0
    port = free_port()
    fusion = open_session(ZenohConfig(rig="cell", listen=[f"tcp/127.0.0.1:{port}"]), "fusion")
    host = open_session(ZenohConfig(rig="cell", connect=[f"tcp/127.0.0.1:{port}"]), "camera")
    roi = make_live_detector(DetectorSettings(), {1, 2, 3}, 0)

    class Source:  # never opened: the worker's loop is not run, only its hint() is reached
        name = "cam0"

    cfg = ArmtrackConfig(sim=default_sim_settings(frames=2))
    hosted = HostedCamera(host, "cell", Source(), lambda out: CameraWorker(Source(), roi, out), cfg, {})
    remote = RemoteCamera(fusion, "cam0", "cell", "cam0", DropOldestQueue(4))
    remote.start()
    try:
        host.declare_publisher("armtrack/cell/camera/cam0/hints").put(b"not json")

        def delivered() -> bool:
            remote.hint({2: (np.array([640.25, 360.5]), 34.0)})
            time.sleep(0.05)
            return 2 in roi._hints

        wait_until(delivered, 30, interval_s=0)
        box = roi._hints[2]
        assert np.allclose(box.center_px, [640.25, 360.5], atol=0) and hosted.hints_received >= 1
        assert np.ptp(box.corners_px[:, 0]) == pytest.approx(34.0 * 1.4)  # the box of a 34 px tag at any rotation
    finally:
        remote.stop()
        remote.join(2)
        hosted.close()
        roi.close()
        host.close()
        fusion.close()

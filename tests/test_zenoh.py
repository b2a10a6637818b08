"""Zenoh parts that need no camera: the wire encoding, the clock estimate, the config and
its security settings (a real Zenoh session with an allow-list)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tracker.datatypes import TagDetection
from tracker.errors import ConfigError, DataError
from tracker.io.config import ArmtrackConfig, ZenohConfig, default_sim_settings
from tracker.net.clock import ClockFilter, ClockSample, best_estimate
from tracker.net.encoding import decode_frame, encode_frame
from tracker.net.session import open_session, zenoh_config, zenoh_settings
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

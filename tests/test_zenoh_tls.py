"""Zenoh over TLS for real: a CA and a certificate for localhost made with openssl, a fusion
node listening on a tls/ endpoint, a camera host that checks it against the CA. A host that
trusts another CA never gets a byte through (skipped where openssl is absent)."""

from __future__ import annotations

import shutil
import subprocess
import time

import pytest

from tests.live_helpers import free_port, wait_until
from tracker.io.config import ZenohConfig
from tracker.net.session import open_session

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not found: cannot make certificates")


def _ca(d, name: str):
    key, crt = d / f"{name}.key", d / f"{name}.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(crt),
                    "-days", "2", "-subj", f"/CN={name}"], check=True, capture_output=True)
    return key, crt


def _server_cert(d, ca_key, ca_crt):
    key, csr, crt, ext = d / "server.key", d / "server.csr", d / "server.pem", d / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost\n")
    subprocess.run(["openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr),
                    "-subj", "/CN=localhost"], check=True, capture_output=True)
    subprocess.run(["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key),
                    "-CAcreateserial", "-out", str(crt), "-days", "2", "-extfile", str(ext)], check=True,
                   capture_output=True)
    return key, crt


def _puts_received(fusion, host, key: str, seconds: float) -> int:
    """Messages the fusion node got of those the host put on key, 50 a second, until 10
    arrived or `seconds` passed."""
    got = []
    sub = fusion.declare_subscriber(key, lambda s: got.append(bytes(s.payload)))
    pub = host.declare_publisher(key)

    def arrived() -> bool:
        pub.put(b"frame")
        time.sleep(0.02)
        return len(got) >= 10

    try:
        wait_until(arrived, seconds, interval_s=0)
    except AssertionError:
        pass  # the count says what arrived
    sub.undeclare()
    return len(got)


def test_camera_host_reaches_the_fusion_node_over_tls_and_a_stranger_does_not(tmp_path):
    ca_key, ca_crt = _ca(tmp_path, "armtrack-ca")
    srv_key, srv_crt = _server_cert(tmp_path, ca_key, ca_crt)
    _, other_ca = _ca(tmp_path, "other-ca")
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    fusion = open_session(ZenohConfig(rig="cell", listen=[endpoint],
                                      tls={"listen_certificate": str(srv_crt), "listen_private_key": str(srv_key)}),
                          "fusion")
    try:
        host = open_session(ZenohConfig(rig="cell", connect=[endpoint], tls={"root_ca_certificate": str(ca_crt)}),
                            "camera")
        try:
            assert _puts_received(fusion, host, "armtrack/cell/camera/cam0/detections", 30) >= 10
        finally:
            host.close()
        stranger = open_session(ZenohConfig(rig="cell", connect=[endpoint],
                                            tls={"root_ca_certificate": str(other_ca)}), "camera")
        try:
            assert _puts_received(fusion, stranger, "armtrack/cell/camera/cam1/detections", 5) == 0
        finally:
            stranger.close()
    finally:
        fusion.close()

"""Security: loopback by default, tokens, CORS, no file paths, and schemathesis against the
app's own OpenAPI schema on a real uvicorn."""

import base64
import json
import logging
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import settings
from live_helpers import LIVE_SIM, ServerThread, free_port, serve_cache_args, sim_pipeline, wait_until

from server.app import create_app
from tracker.io.config import ArmtrackConfig, ServerConfig

SIM = LIVE_SIM  # its frames rendered once per session (conftest.py live_sim_frames)


@pytest.fixture(scope="module")
def api(live_sim_frames):
    pipeline, _, _ = sim_pipeline(SIM, live_sim_frames)
    app = create_app(ServerConfig(cors_origins=["http://cell-dashboard.local"]), pipeline)
    with ServerThread(app, free_port()) as srv:
        wait_until(lambda: httpx.get(srv.base + "/v1/joints").status_code == 200, 20)
        yield srv


def test_defaults_bind_loopback_and_warn_when_exposed(caplog):
    from server.cli import _settings_from

    assert ServerConfig().host == "127.0.0.1" and ServerConfig().cors_origins == []

    class A:
        host = "0.0.0.0"
        port = None

    with caplog.at_level(logging.WARNING, logger="armtrack.server"):
        s = _settings_from(A(), ArmtrackConfig(sim=SIM))
    assert s.host == "0.0.0.0" and "without a token" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="armtrack.server"):
        A.host = "127.0.0.1"
        _settings_from(A(), ArmtrackConfig(sim=SIM))
    assert "without a token" not in caplog.text


def test_cors_only_for_configured_origins(api):
    ok = httpx.get(api.base + "/v1/health", headers={"Origin": "http://cell-dashboard.local"})
    assert ok.headers.get("access-control-allow-origin") == "http://cell-dashboard.local"
    other = httpx.get(api.base + "/v1/health", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def test_no_endpoint_takes_a_path_or_writes(api):
    spec = httpx.get(api.base + "/openapi.json").json()
    for path, ops in spec["paths"].items():
        assert set(ops) == {"get"}, f"{path} accepts {set(ops)}"
        for op in ops.values():
            for p in op.get("parameters", []):
                assert not any(w in p["name"].lower() for w in ("path", "file", "dir")), (path, p["name"])


def test_token_is_never_logged(tmp_path):
    import yaml

    token = "tok-8f3e1c-never-log-me"
    d = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "sim.yaml").read_text())
    d["sim"]["frames"] = 10  # the other serve tests' sim config: its frames come from the cache (serve_cache_args)
    d["server"]["token"] = token
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    port = free_port()
    exe = Path(sys.executable).parent / "armtrack"
    # stopped by Ctrl-C once every check has run (a fixed --duration raced them on a busy machine);
    # the log goes to a file (a pipe nobody reads fills up and blocks the server's logging)
    log = open(tmp_path / "serve.log", "w+")
    proc = subprocess.Popen([str(exe), "-v", "serve", "--config", str(cfg), "--port", str(port), *serve_cache_args()],
                            stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        h = {"Authorization": f"Bearer {token}"}
        wait_until(lambda: httpx.get(f"http://127.0.0.1:{port}/v1/joints", headers=h, timeout=2).status_code == 200, 180)
        httpx.get(f"http://127.0.0.1:{port}/v1/joints", headers={"Authorization": "Bearer wrong"}, timeout=10)
        # the browser's way (the live page): the token in a WebSocket subprotocol, right and wrong
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        def b64url(text):
            return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")

        url = f"ws://127.0.0.1:{port}/v1/stream"
        with connect(url, subprotocols=["armtrack", "bearer." + b64url(token)]) as ws:
            assert "joints" in json.loads(ws.recv(timeout=10))
        with pytest.raises(InvalidStatus):
            with connect(url, subprotocols=["armtrack", "bearer." + b64url(token[::-1])]) as ws:
                ws.recv(timeout=5)
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    log.seek(0)
    out = log.read()
    assert proc.returncode == 0, out
    assert token not in out and token[::-1] not in out
    assert b64url(token) not in out and b64url(token[::-1]) not in out


def test_api_fuzzed_against_its_own_schema(api):
    """Every operation of /openapi.json, with generated (valid and invalid) inputs, under every
    check schemathesis has (status codes, content types, headers and bodies as documented,
    invalid input rejected, valid input accepted, no 5xx): nothing undocumented."""
    from hypothesis import HealthCheck, given
    from hypothesis import strategies as st
    from schemathesis.checks import CHECKS, load_all_checks
    from schemathesis.generation import GenerationMode

    load_all_checks()
    checks = CHECKS.get_all()
    assert len(checks) >= 14  # schemathesis 4.32: not_a_server_error ... object_level_authorization
    schema = schemathesis.openapi.from_url(api.base + "/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) == 9  # info, joints, joint, history, arm, cameras, health, stats, metrics (not the page)
    for op in ops:
        @given(case=st.one_of(op.as_strategy(GenerationMode.POSITIVE), op.as_strategy(GenerationMode.NEGATIVE)))
        @settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def check(case):
            case.call_and_validate(checks=checks)

        check()

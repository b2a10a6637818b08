"""The live page at `/`, in a real headless Chromium (CDP), against a real uvicorn with the
simulated rig. What the page shows is checked against what the server streamed for the
same frame set (a WebSocket client of the test's own), the REST history and the truth.

The screenshots are kept in tests/artifacts/ (gitignored)."""

import base64
import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from live_helpers import LIVE_SIM, ServerThread, free_port, wait_until
from stream_log import StreamLog
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from server.app import create_app
from tracker.io.config import ArmtrackConfig, ServerConfig
from tracker.live.service import build_pipeline

from cdp import Browser

CHROMIUM = Browser.find()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium not found: the page is tested in a real browser "
                                "(Debian: apt-get install -y chromium)")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
SIM = LIVE_SIM
TOKEN = "tok-web-5d1e/with+odd=chars"  # '/', '+', '=' are not allowed in a subprotocol: base64url carries them

# what the page shows, read from its DOM
READ_JS = """(() => {
  const cells = (sel, key) => Object.fromEntries([...document.querySelectorAll(sel)].map(
      r => [r.dataset[key], [...r.cells].map(c => c.textContent)]));
  return {
    frame: document.getElementById('frame').textContent,
    timestamp: document.getElementById('timestamp').textContent,
    joints: cells('#joints tbody tr', 'joint'),
    cameras: cells('#cameras tbody tr', 'camera'),
    calib: cells('#calib tbody tr', 'camera'),
    stats: cells('#stats tbody tr', 'stat'),
    warnings: [...document.querySelectorAll('#warnings li')].map(li => li.textContent),
    health: document.getElementById('health-status').textContent,
    conn: document.getElementById('conn').textContent,
    points: Object.fromEntries([...document.querySelectorAll('#plots canvas')].map(
      c => [c.dataset.joint, +(c.dataset.points || 0)])),
    auth_shown: !document.getElementById('auth').hidden,
    main_shown: !document.getElementById('main').hidden,
    auth_msg: document.getElementById('auth-msg').textContent,
    rerun_link_shown: !document.getElementById('rerun-link').hidden,
    links: [...document.querySelectorAll('header a')].map(a => a.getAttribute('href')),
  };
})()"""


@pytest.fixture(scope="module")
def browser():
    with Browser(CHROMIUM) as b:
        yield b


def serve(live_sim_frames, token=None):
    pipeline, world = build_pipeline(ArmtrackConfig(sim=SIM), fps=30.0, sim_images=live_sim_frames, progress=False)
    srv = ServerThread(create_app(ServerConfig(history_s=30.0, token=token), pipeline), free_port(), token=token)
    srv.world = world
    return srv


def read_page(page) -> dict:
    return page.eval(READ_JS)


def shown_frame(page) -> int:
    v = page.eval("document.getElementById('frame').textContent")
    return int(v) if v.isdigit() else -1


def true_mm(log: StreamLog, shown: dict, world) -> dict[str, np.ndarray] | None:
    """The simulator's truth (mm) for the frame set the page shows, by joint."""
    msg = log.by_frame.get(int(shown["frame"])) if shown["frame"].isdigit() else None
    if msg is None:
        return None
    truth = world.true_centers(msg["source_frame"])
    return {j["name"]: 1000 * np.asarray(truth[j["tag_id"]]) for j in msg["joints"]}


def check_joints_as_streamed(shown: dict, log: StreamLog, world) -> dict[str, np.ndarray]:
    """Every number in the joints table is that of the frame set it says it shows, rounded as
    shown (positions 0.01 mm, sigmas 0.001 mm, reprojection 0.001 px); positions within
    0.2 mm of the truth. Returns joint -> shown position (mm)."""
    frame = int(shown["frame"])
    msg = wait_until(lambda: log.by_frame.get(frame), 5)
    assert shown["timestamp"] == f"{msg['timestamp']:.3f}"
    truth = world.true_centers(msg["source_frame"])
    out = {}
    assert set(shown["joints"]) == {j["name"] for j in msg["joints"]} == {"joint1", "joint2", "joint3"}
    for j in msg["joints"]:
        name, tag, x, y, z, sig, views, method, err = shown["joints"][j["name"]]
        pos_mm = np.array([float(x), float(y), float(z)])
        assert np.all(np.abs(pos_mm - 1000 * np.array(j["position_m"])) <= 0.005 + 1e-9), (pos_mm, j)
        # the live service of tests/test_server.py (the same LIVE_SIM, pipeline and frames) measures
        # max 0.095 mm, two-view sets 0.136 mm; shown rounded to 0.01 mm; was < 3 mm
        assert np.linalg.norm(pos_mm / 1000 - truth[j["tag_id"]]) < 0.0002
        sig_mm = np.array([float(v) for v in sig.split()])
        assert np.allclose(sig_mm, 1000 * np.sqrt(np.diag(j["covariance_m2"])), atol=0.0005 + 1e-9)
        assert np.all((sig_mm > 0.001) & (sig_mm < 5.0))  # 1-sigma of a triangulated tag: fractions of a mm
        assert (int(tag), views.split(", "), method) == (j["tag_id"], j["views"], j["method"])
        assert abs(float(err) - j["reprojection_error_px"]) <= 0.0005 + 1e-9
        out[name] = pos_mm
    return out


def test_page_shows_the_live_joints_cameras_and_stats(live_sim_frames, browser):
    page = browser.page
    with serve(live_sim_frames) as srv:
        log = StreamLog(srv.port, {})
        try:
            assert httpx.get(srv.base + "/").headers["content-type"].startswith("text/html")
            page.navigate(srv.base + "/")
            wait_until(lambda: shown_frame(page) >= 0 and len(read_page(page)["joints"]) == 3, 30)
            first = read_page(page)
            rest_now = httpx.get(srv.base + "/v1/joints").json()  # fetched right after the read
            pos1 = check_joints_as_streamed(first, log, srv.world)
            # the REST record of the frame the page shows holds the same numbers
            for name, p in pos1.items():
                h = httpx.get(srv.base + f"/v1/joints/{name}/history", params={"window_s": 10}).json()
                sample = next(s for s in h["samples"] if s["frame"] == int(first["frame"]))
                assert np.all(np.abs(p - 1000 * np.array(sample["position_m"])) <= 0.005 + 1e-9)
            # the page is at most a few frame sets behind the newest (15 Hz stream of 30 Hz sets)
            assert 0 <= rest_now["frame"] - int(first["frame"]) < 30
            assert rest_now["timestamp"] - float(first["timestamp"]) < 1.0

            # later, once the arm has truly moved by > 20 mm (the simulator's truth), the page has moved with it
            truth1 = true_mm(log, first, srv.world)

            def moved():
                shown_now = read_page(page)
                t = true_mm(log, shown_now, srv.world)
                return t is not None and max(np.linalg.norm(t[n] - truth1[n]) for n in t) > 20 and shown_now

            second = wait_until(moved, 20)
            pos2 = check_joints_as_streamed(second, log, srv.world)
            truth2 = true_mm(log, second, srv.world)
            for n in pos1:  # the shown change is the true change, to the measurement's few mm
                assert np.linalg.norm((pos2[n] - pos1[n]) - (truth2[n] - truth1[n])) < 6.0

            # cameras (polled every second): all running, none suspect, health ok, rates plausible
            # (the calibration check needs 30 sightings per pair before it says anything)
            shown = wait_until(lambda: (r := read_page(page))["cameras"] and len(r["cameras"]) == 3 and all(
                c[1] == "running" for c in r["cameras"].values()) and r["health"].startswith("ok")
                and len(r["calib"]) == 3 and all(c[2] != "-" for c in r["calib"].values()) and r, 20)
            assert sorted(shown["cameras"]) == ["cam0", "cam1", "cam2"]
            assert all(c[3] == "no" and 0 < float(c[2]) < 0.15 for c in shown["calib"].values()), shown["calib"]
            assert shown["warnings"] == ["no calibration warnings"]
            assert 15 < float(shown["stats"]["frame sets per second"][1]) < 35
            lat = next(v[1] for k, v in shown["stats"].items() if k.startswith("latency capture → fused (ms"))
            assert lat.startswith("p50 ") and float(lat.split(",")[0].split()[1]) > 0
            assert shown["conn"] == "live"
            # the plots hold the last seconds: one canvas per joint, filling up (15 messages/s)
            points = wait_until(lambda: (n := read_page(page)["points"]) and len(n) == 3 and all(
                v >= 30 for v in n.values()) and n, 20)
            assert sorted(points) == ["joint1", "joint2", "joint3"]
            assert "/docs" in shown["links"] and "/metrics" in shown["links"] and not shown["rerun_link_shown"]
            assert page.console_errors() == []
            footer = page.eval("document.querySelector('footer').textContent")
            assert "world frame" in footer and "Error" not in footer, footer  # it read "Error:" always
            shot = page.screenshot(ARTIFACTS / "web_page.png")
            print(f"screenshot: {shot}")
            import cv2

            img = cv2.imread(str(shot))
            assert img is not None and img.shape[1] == 1400 and img.shape[0] > 800
        finally:
            log.close()


def b64url(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def test_page_asks_for_the_token_and_streams_with_it(live_sim_frames, browser):
    page = browser.page
    with serve(live_sim_frames, token=TOKEN) as srv:
        # the page is served to anyone; the data only with the token
        assert httpx.get(srv.base + "/").status_code == 200
        assert httpx.get(srv.base + "/static/app.js").status_code == 200
        assert httpx.get(srv.base + "/v1/info").status_code == 401
        # the browser's way: subprotocols "armtrack" + "bearer.<base64url>"; the server selects "armtrack"
        with connect(f"ws://127.0.0.1:{srv.port}/v1/stream",
                     subprotocols=["armtrack", "bearer." + b64url(TOKEN)]) as ws:
            assert ws.subprotocol == "armtrack" and "joints" in json.loads(ws.recv(timeout=10))
        for bad in ("bearer." + b64url("wrong"), "bearer.!!not-base64", "bearer."):
            with pytest.raises(InvalidStatus):
                with connect(f"ws://127.0.0.1:{srv.port}/v1/stream", subprotocols=["armtrack", bad]) as ws:
                    ws.recv(timeout=5)

        page.navigate(srv.base + "/")
        shown = wait_until(lambda: (r := read_page(page))["auth_shown"] and r, 20)
        assert not shown["main_shown"] and shown["frame"] == "-" and shown["conn"] == "token required"
        submit = ("document.getElementById('token').value = {};"
                  "document.getElementById('auth-form').requestSubmit(); true")
        page.eval(submit.format(json.dumps("wrong")))
        wait_until(lambda: read_page(page)["auth_msg"] == "the token was refused", 20)
        assert shown_frame(page) == -1
        page.eval(submit.format(json.dumps(TOKEN)))
        log = StreamLog(srv.port, srv.headers)
        try:
            wait_until(lambda: shown_frame(page) >= 0 and len(read_page(page)["joints"]) == 3, 30)
            first = read_page(page)
            assert first["main_shown"] and not first["auth_shown"]
            check_joints_as_streamed(first, log, srv.world)
            wait_until(lambda: shown_frame(page) >= int(first["frame"]) + 10, 20)
            check_joints_as_streamed(read_page(page), log, srv.world)
            wait_until(lambda: all(c[1] == "running" for c in read_page(page)["cameras"].values()), 20)
            # a reload keeps the token for the tab's session: straight to the data
            page.navigate(srv.base + "/")
            wait_until(lambda: shown_frame(page) >= 0 and not read_page(page)["auth_shown"], 30)
            wait_until(lambda: (n := read_page(page)["points"]) and len(n) == 3 and min(n.values()) >= 10, 20)
            assert page.console_errors() == []
            print(f"screenshot: {page.screenshot(ARTIFACTS / 'web_page_token.png')}")
        finally:
            log.close()

"""The arm in the live service (real uvicorn on loopback, simulated cameras): the poses carry
the `arm` key, GET /v1/arm the newest fit, /metrics the angles; 404 without an arm."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from live_helpers import ServerProcess, ServerThread, free_port, wait_until

from server.app import create_app
from tests.arm_data import arm_sim, cached_dataset
from tracker.io.config import ArmtrackConfig, LiveConfig, ServerConfig
from tracker.live.service import build_pipeline
from tracker.sim.urdf import sim_arm_spec, write_sim_urdf

pytestmark = pytest.mark.slow
SIM = arm_sim()


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """SIM's frames, read from the arm tests' nominal data set (rendered once per session, the
    same renderer as the live simulator's)."""
    import cv2

    ds = cached_dataset(tmp_path_factory, "nominal", SIM)
    return {c.name: [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((ds / "frames" / c.name).glob("*.png"))]
            for c in SIM.cameras}


def _serve(cfg, frames, process: bool = False):
    pipeline, world = build_pipeline(cfg, fps=30.0, sim_images=frames, progress=False)
    if process:  # as `serve` runs it: the server in a process of its own, fed the poses as JSON
        return ServerProcess(ServerConfig(port=free_port()), pipeline), world
    return ServerThread(create_app(ServerConfig(), pipeline), free_port()), world


@pytest.mark.parametrize("process", [False, True], ids=["server_thread", "server_process"])
def test_arm_over_rest_and_metrics(frames, tmp_path, process):
    write_sim_urdf(SIM, tmp_path / "arm.urdf")
    scene = SIM.scene_spec().model_copy(update={"arm": sim_arm_spec(SIM, "arm.urdf")})
    cfg = ArmtrackConfig(sim=SIM, scene=scene, live=LiveConfig(camera_workers="thread"))
    cfg._base_dir = tmp_path  # the urdf is relative to the config's folder
    srv, world = _serve(cfg, frames, process)
    with srv:
        wait_until(lambda: httpx.get(srv.base + "/v1/arm").status_code == 200, 30)
        for _ in range(3):
            p = httpx.get(srv.base + "/v1/joints").json()
            q_true = world.truth(p["source_frame"]).q_rad
            q = [p["arm"]["joint_angles_rad"][j] for j in ("base_yaw", "pitch1", "pitch2", "pitch3")]
            assert np.abs(np.degrees(np.array(q) - q_true)).max() < 0.5
        a = httpx.get(srv.base + "/v1/arm").json()
        assert {"frame", "timestamp", "joint_angles_rad", "joint_std_rad", "rms_px", "end_effector"} <= set(a)
        m = httpx.get(srv.base + "/metrics").text
        assert 'armtrack_joint_angle_rad{joint="pitch2"}' in m and "armtrack_arm_fit_rms_px" in m


def test_no_arm_is_404(frames):
    cfg = ArmtrackConfig(sim=SIM, live=LiveConfig(camera_workers="thread"))
    srv, _ = _serve(cfg, frames)
    with srv:
        r = httpx.get(srv.base + "/v1/arm")
        assert r.status_code == 404 and "no arm configured" in r.json()["detail"]

"""Shared fixtures. Simulated data sets are rendered once per session (they are the camera)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIFT_DIR = Path(__file__).resolve().parent / "shift_fused"  # tests only: see its sitecustomize.py


def pytest_configure(config):
    """Two switches for measuring the suite, off unless set: ARMTRACK_TEST_CPU (CPU seconds per
    test, tests/cpu_times.py) and ARMTRACK_TEST_SHIFT_MM (every fused position shifted, here
    and in every Python process the tests start: shows which accuracy tests catch it; never a
    normal run)."""
    if os.environ.get("ARMTRACK_TEST_CPU"):
        import cpu_times

        config.pluginmanager.register(cpu_times, "armtrack_cpu_times")
    if os.environ.get("ARMTRACK_TEST_SHIFT_MM"):
        import importlib.util

        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(SHIFT_DIR), os.environ.get("PYTHONPATH")) if p)
        spec = importlib.util.spec_from_file_location("shift_fused", SHIFT_DIR / "sitecustomize.py")
        spec.loader.exec_module(importlib.util.module_from_spec(spec))


def pytest_report_header(config):
    if os.environ.get("ARMTRACK_TEST_SHIFT_MM"):
        return f"ARMTRACK_TEST_SHIFT_MM={os.environ['ARMTRACK_TEST_SHIFT_MM']}: fused positions shifted (tests only)"


def shared_data_dir() -> Path:
    return Path(os.environ.get("ARMTRACK_SHARED", REPO.parent / "shared")) / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        pytest.skip(f"real photographs not found at {d} (set ARMTRACK_SHARED to the shared/ folder)")
    return d


@pytest.fixture(scope="session")
def nominal_dataset(tmp_path_factory) -> Path:
    """60 frame sets of the default three-camera rig (holds and swings, no occlusion) and 20
    board views per camera in calib/."""
    from tracker.sim.settings import default_sim_settings
    from tracker.sim.dataset import write_dataset

    out = tmp_path_factory.mktemp("nominal")
    write_dataset(default_sim_settings(frames=60, seed=1), out, with_calib=True, progress=False)
    return out


@pytest.fixture(scope="session")
def live_sim_frames() -> dict:
    """live_helpers.LIVE_SIM's frames, pre-rendered (the simulated cameras of the live-service tests)."""
    from live_helpers import LIVE_SIM

    from tracker.sim.live import prerender
    from tracker.sim.scene import SimWorld

    return prerender(SimWorld(LIVE_SIM), progress=False)


FOUR_CAMERA_SETS = 24  # frame sets of tracker.sim.evaluate.four_camera_scene in the fixtures below


@pytest.fixture(scope="session")
def four_camera_realistic():
    """(world, rig given to the tracker, detections per frame set) of the realistic four-camera
    scene, detected once for test_nview_kernel.py and test_covariance_honesty.py (read-only)."""
    from tracker.sim.evaluate import four_camera_scene

    return four_camera_scene(FOUR_CAMERA_SETS, realistic=True)


@pytest.fixture(scope="session")
def four_camera_ideal():
    """The same scene rendered ideally, with the true rig."""
    from tracker.sim.evaluate import four_camera_scene

    return four_camera_scene(FOUR_CAMERA_SETS, realistic=False)


@pytest.fixture(scope="session")
def footage_calibration(shared_data):
    """(folder, RigCalibration) of caliscope-4cam's real footage calibrated from its board wave
    with caliscope's intrinsics given, once for the session (~20 s): test_wave_footage.py and
    test_real_footage_fusion.py read it."""
    from calibration.dataset import calibrate_dataset, load_intrinsics_dir
    from tracker.io.scene import read_scene

    d = shared_data / "caliscope-4cam" / "footage"
    if not (d / "wave").is_dir():
        pytest.skip(f"caliscope-4cam footage not found at {d}")
    scene = read_scene(d / "scene.json")
    result, _ = calibrate_dataset(d, load_intrinsics_dir(d / "intrinsics", scene.cameras), progress=False)
    return d, result

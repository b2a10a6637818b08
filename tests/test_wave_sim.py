"""A simulated board wave with known truth: three free-running cameras (phases 0 / 11 / 22 ms,
0.5 ms timestamp noise, 10 fps: a six-second wave at up to ~0.5 m/s) and a fourth that sees
the board in only 5 of its 60 frames; cam1's capture times are 8 ms late. Calibrated by
`calibrate --dataset` (the world tags in view fix the world frame; the clock offsets
estimated from the moving board) and compared with the truth."""

import numpy as np
import pytest

from calibration.dataset import calibrate_dataset, load_intrinsics_dir
from tracker.sim.settings import SimCameraSpec, default_sim_settings
from tracker.io.rig import read_rig
from tracker.io.scene import read_scene
from tracker.geometry.transforms import rotation_angle_deg
from tracker.sim.scene import SimWorld
from tracker.sim.wave import write_wave_dataset

FRAMES = 60
OFFSET_S = 0.008


@pytest.fixture(scope="module")
def wave_dataset(tmp_path_factory):
    base = default_sim_settings(free_running=True)
    late = SimCameraSpec(name="cam3", position_m=(0.3, -1.4, 1.5), phase_s=0.016, timestamp_jitter_s=0.0005)
    cams = [c.model_copy(update={"time_offset_s": OFFSET_S}) if c.name == "cam1" else c for c in base.cameras]
    world = SimWorld(base.model_copy(update={"cameras": [*cams, late], "fps": 10.0}))
    out = tmp_path_factory.mktemp("wave_sim")
    return write_wave_dataset(world, out, FRAMES, visible_frames={"cam3": 5}, progress=False)


@pytest.fixture(scope="module")
def calibrated(wave_dataset):
    scene = read_scene(wave_dataset / "scene.json")
    result, _ = calibrate_dataset(wave_dataset, load_intrinsics_dir(wave_dataset / "intrinsics", scene.cameras),
                                  progress=False)
    return result, read_rig(wave_dataset / "rig_true.yaml")


def _errors(rig, true):
    return {c.name: (float(np.linalg.norm(c.center_w - true[c.name].center_w)) * 1e3,
                     rotation_angle_deg(c.R, true[c.name].R)) for c in rig}


def test_free_running_wave_recovers_the_true_rig(calibrated):
    result, true = calibrated
    wave = result.wave
    assert wave.world_frame.startswith("the world tags'")
    err = _errors(result.rig, true)
    print({c: (f"{e[0]:.3f} mm", f"{e[1]:.4f} deg", f"sigma {wave.bundle.centre_sigma_mm[c]:.3f} mm") for c, e in err.items()})
    for c in ("cam0", "cam1", "cam2"):
        assert err[c][0] < 1.0  # measured 0.43-0.83 mm (the bound; triggered cameras: 0.14-0.24 mm)
        assert err[c][1] < 0.05  # measured 0.015-0.031 deg
        assert wave.board_views[c] >= 50  # measured 53-60 of 60
    for c, (mm, _) in err.items():  # the pose uncertainty is honest: each error within 3 sigma
        assert mm < 3 * wave.bundle.centre_sigma_mm[c]


def test_clock_offset_from_the_moving_board(calibrated):
    result, _ = calibrated
    offsets = result.wave.time_offsets
    print({c: f"{e.time_offset_s * 1e3:.3f} ms" for c, e in offsets.items()})
    assert abs(offsets["cam1"].time_offset_s - OFFSET_S) < 0.5e-3  # measured 8.11 ms
    assert abs(offsets["cam2"].time_offset_s) < 0.5e-3  # measured 0.06 ms
    assert offsets["cam1"].cost_px < 0.5 * offsets["cam1"].cost_at_zero_px  # measured 0.557 -> 0.120 px
    assert result.rig["cam1"].time_offset_s == offsets["cam1"].time_offset_s


def test_camera_seeing_the_board_five_times_is_calibrated_with_a_larger_uncertainty(calibrated):
    result, true = calibrated
    wave = result.wave
    assert "cam3" in result.rig.names and wave.board_views["cam3"] <= 5
    others = max(wave.bundle.centre_sigma_mm[c] for c in ("cam0", "cam1", "cam2"))
    assert wave.bundle.centre_sigma_mm["cam3"] > 1.5 * others  # measured 1.17 mm vs 0.54-0.71 mm
    mm, deg = _errors(result.rig, true)["cam3"]  # measured 2.29 mm, 0.066 deg
    assert mm < 3 * wave.bundle.centre_sigma_mm["cam3"] and deg < 3 * wave.bundle.rotation_sigma_deg["cam3"]

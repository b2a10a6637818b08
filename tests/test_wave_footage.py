"""A real rig calibrated from real footage: caliscope-4cam's four webcams' videos of a ChArUco
board (printed inverted, one video mirrored) waved through their volume, calibrated by
`armtrack calibrate --dataset` and scored by the board's geometry against caliscope's own
calibration on the same detections; and bad input, one camera at a time."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.dataset import calibrate_dataset, write_calibration
from calibration.wave_calibration import board_distance_rms
from tracker.io.rig import read_rig
from tracker.io.scene import read_scene, write_scene

BIN = Path(sys.executable).parent / "armtrack"


@pytest.fixture(scope="module")
def footage(footage_calibration):
    return footage_calibration[0]


@pytest.fixture(scope="module")
def with_intrinsics(footage_calibration):
    return footage_calibration[1]


def test_footage_with_given_intrinsics_beats_caliscope_on_the_same_detections(footage, with_intrinsics, tmp_path):
    wave = with_intrinsics.wave
    assert sorted(with_intrinsics.rig.names) == ["cam0", "cam1", "cam2", "cam3"] and not wave.left_out
    assert any("cam1" in w and "mirrored" in w for w in with_intrinsics.warnings)
    caliscope = read_rig(footage / "caliscope_rig.yaml")
    ref_mm, ref_pairs = board_distance_rms(caliscope, wave.moments)
    print(f"board-distance RMS over {wave.board_distance_pairs} pairs: ours {wave.board_distance_rms_mm:.3f} mm, "
          f"caliscope's rig {ref_mm:.3f} mm")
    assert wave.board_distance_pairs == ref_pairs > 3000  # measured 3119 (the data README: 3157 with its detector)
    assert ref_mm == pytest.approx(0.49, abs=0.03)  # the data README's reference figure (measured 0.476)
    assert wave.board_distance_rms_mm <= ref_mm  # measured 0.384 vs 0.476 mm
    no_cam1 = ["cam0", "cam2", "cam3"]
    only = [{c: v for c, v in m.items() if c in no_cam1} for m in wave.moments]
    ours3, _ = board_distance_rms(with_intrinsics.rig.subset(no_cam1), only)
    ref3, _ = board_distance_rms(caliscope.subset(no_cam1), only)
    assert ours3 <= ref3 and ref3 == pytest.approx(0.62, abs=0.03)  # measured 0.523 vs 0.605 mm
    # the poses' uncertainty in the world frame, itself one board pose seen from 1.5 m: measured
    # 5.1-8.6 mm and 0.49-0.65 degrees (cluster-robust: a view's corners move together)
    for c in with_intrinsics.rig.names:
        assert 2.0 < wave.bundle.centre_sigma_mm[c] < 14.0 and 0.2 < wave.bundle.rotation_sigma_deg[c] < 1.1
    # the clock offsets from the moving board lower each camera's disagreement (measured 0.439 -> 0.406 px for cam1)
    for c in ("cam1", "cam2", "cam3"):
        e = wave.time_offsets[c]
        assert e.cost_px <= e.cost_at_zero_px and abs(e.time_offset_s) < 0.05
    written = write_calibration(with_intrinsics, tmp_path / "rig.yaml")
    text = (tmp_path / "rig.yaml").read_text()
    assert text.startswith("# ArmTrack calibration. World frame: the board's own frame")
    assert read_rig(tmp_path / "rig.yaml").names == with_intrinsics.rig.names
    report = written[-1].read_text()
    assert f"| cam3 | {wave.board_views['cam3']} |" in report and 20 <= wave.board_views["cam3"] <= 23
    assert "board-distance RMS of the wave through this rig" in report


def test_footage_alone_intrinsics_too(footage):
    result, _ = calibrate_dataset(footage, progress=False)
    caliscope_mm, _ = board_distance_rms(read_rig(footage / "caliscope_rig.yaml"), result.wave.moments)
    print(f"from the videos alone: {result.wave.board_distance_rms_mm:.3f} mm; caliscope {caliscope_mm:.3f} mm")
    assert result.wave.board_distance_rms_mm <= 1.5 * caliscope_mm  # measured 0.338 vs 0.476 mm
    assert result.wave.refined_intrinsics == result.rig.names  # from the wave, so fitted with the rig too
    for c in result.rig.names:
        r = result.wave.intrinsics[c]
        assert r is not None and r.rms_px < 1.0  # measured 0.33-0.62 px
    # the board covered only part of each image: each camera is warned, with where
    assert sum("never covered the image's" in w for w in result.warnings) == 4


def _spoilt_wave(footage: Path, tmp: Path) -> Path:
    """The footage with three more cameras: cam4's video does not open, cam5 never sees the
    board (a blank video), cam6 sees it but at instants no other camera shares."""
    ds = tmp / "ds"
    (ds / "wave").mkdir(parents=True)
    (ds / "intrinsics").mkdir()
    for k in range(4):
        for suffix in (".mp4", ".timestamps.csv"):
            (ds / "wave" / f"cam{k}{suffix}").symlink_to(footage / "wave" / f"cam{k}{suffix}")
    for k in range(7):
        shutil.copy(footage / "intrinsics" / f"cam{min(k, 2)}.yaml", ds / "intrinsics" / f"cam{k}.yaml")
    (ds / "wave" / "cam4.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 not a video")
    w = cv2.VideoWriter(str(ds / "wave" / "cam5.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 6.0, (1280, 720))
    for _ in range(5):
        w.write(np.full((720, 1280, 3), 128, np.uint8))
    w.release()
    shutil.copy(footage / "wave" / "cam2.mp4", ds / "wave" / "cam6.mp4")
    rows = (footage / "wave" / "cam2.timestamps.csv").read_text().splitlines()
    shifted = [rows[0]] + [f"{r.split(',')[0]},{float(r.split(',')[1]) + 1000.0}" for r in rows[1:]]
    (ds / "wave" / "cam6.timestamps.csv").write_text("\n".join(shifted) + "\n")
    scene = read_scene(footage / "scene.json")
    write_scene(ds / "scene.json", scene.model_copy(update={"cameras": [f"cam{k}" for k in range(7)]}))
    return ds


def test_bad_cameras_are_left_out_with_their_reason_and_the_rest_calibrated(footage, tmp_path):
    ds = _spoilt_wave(footage, tmp_path)
    r = subprocess.run([str(BIN), "calibrate", "--dataset", ds, "--intrinsics-dir", ds / "intrinsics", "--out",
                        tmp_path / "rig.yaml", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert sorted(read_rig(tmp_path / "rig.yaml").names) == ["cam0", "cam1", "cam2", "cam3"]
    left = {line.split(":")[0].split()[-1]: line for line in r.stdout.splitlines() if line.startswith("LEFT OUT")}
    assert sorted(left) == ["cam4", "cam5", "cam6"]
    assert "cam4.mp4" in left["cam4"] and "cannot open" in left["cam4"]
    assert "cam5.mp4" in left["cam5"] and "never found" in left["cam5"]
    assert "cam6.mp4" in left["cam6"] and "linked to no other camera" in left["cam6"]
    assert "Traceback" not in r.stderr


def test_a_board_spec_that_finds_nothing_is_one_line_naming_each_camera(footage, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(footage, ds, symlinks=True)
    scene = read_scene(ds / "scene.json")
    board = scene.board.model_copy(update={"dictionary": "DICT_6X6_250"})
    write_scene(ds / "scene.json", scene.model_copy(update={"board": board}))
    r = subprocess.run([str(BIN), "calibrate", "--dataset", ds, "--intrinsics-dir", ds / "intrinsics", "--out",
                        tmp_path / "rig.yaml", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    err = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(err) == 1 and "Traceback" not in r.stderr, r.stderr
    assert all(f"cam{k}.mp4" in err[0] for k in range(4)) and "never found" in err[0]

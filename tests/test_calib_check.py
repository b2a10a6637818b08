"""The calibration check while measuring: a camera 0.5 degrees off (inside the view gate,
~1.2 mm of bias) is named, on real detections of rendered frames; a true rig is not."""

import numpy as np
import pytest

from tracker.datatypes import JointEstimate
from tracker.fuse.calib_check import CalibrationCheck
from tracker.geometry.camera import Camera
from tracker.geometry.transforms import rotvec_to_matrix
from tracker.io.rig import CameraRig, write_rig
from tracker.offline.track import track_dataset


def bumped(rig: CameraRig, name: str, deg: float) -> CameraRig:
    cam = rig[name]
    R = rotvec_to_matrix([0, np.radians(deg), 0]) @ cam.R
    return CameraRig({**rig.cameras, name: Camera(name, cam.intrinsics, R, cam.t)})


@pytest.mark.parametrize("deg, flagged", [(0.0, []), (0.5, ["cam2"])])
def test_a_bumped_camera_is_named_while_tracking(nominal_dataset, tmp_path, deg, flagged):
    from tracker.io.rig import read_rig

    rig_path = tmp_path / "rig.yaml"
    write_rig(rig_path, bumped(read_rig(nominal_dataset / "rig_true.yaml"), "cam2", deg))
    summary, _ = track_dataset(nominal_dataset, rig_path, tmp_path / "p.jsonl", ["nview"], progress=False)
    assert summary.frame_sets == 60
    warnings = summary.calibration_warnings
    assert [w.split(":")[0] for w in warnings] == flagged, warnings
    if flagged:
        assert "recalibrate its extrinsics" in warnings[0] and "px" in warnings[0]
        assert any(w.startswith("warning: cam2:") for w in summary.lines(["joint1", "joint2", "joint3"]))


def _estimate(pairs: dict) -> JointEstimate:
    return JointEstimate("j", 1, np.zeros(3), ("a", "b", "c"), 0.1, "nview", pair_residuals_px=pairs)


def test_the_rule_on_pairs():
    check = CalibrationCheck(floor_px=0.15, ratio=4.0, rig_px=1.0, min_samples=5)
    for t in range(10):  # c disagrees with a and b, which agree
        check.add(t * 0.1, [_estimate({("a", "b"): 0.1, ("a", "c"): 0.9, ("b", "c"): 0.8})])
    assert check.suspects() == (["c"], False)
    assert check.camera_medians() == pytest.approx({"a": 0.1, "b": 0.1, "c": 0.8})
    relative = CalibrationCheck(floor_px=0.15, ratio=4.0, min_samples=5)
    for t in range(10):  # every pair near noise: 4x the best pair is the limit, nobody is singled out
        relative.add(t * 0.1, [_estimate({("a", "b"): 0.1, ("a", "c"): 0.3, ("b", "c"): 0.35})])
    assert relative.suspects() == ([], False) and relative.warnings() == []
    whole = CalibrationCheck(rig_px=1.0, min_samples=5)
    for t in range(10):
        whole.add(t * 0.1, [_estimate({("a", "b"): 2.0, ("a", "c"): 2.5, ("b", "c"): 3.0})])
    assert whole.suspects() == ([], True) and "the rig's calibration is suspect" in whole.warnings()[0]
    few = CalibrationCheck(min_samples=30)
    few.add(0.0, [_estimate({("a", "b"): 0.1, ("a", "c"): 0.9, ("b", "c"): 0.8})])
    assert few.suspects() == ([], False)  # one sighting is not evidence
    old = CalibrationCheck(window_s=1.0, min_samples=5)
    for t in range(10):
        old.add(t * 0.1, [_estimate({("a", "b"): 0.1, ("a", "c"): 0.9, ("b", "c"): 0.8})])
    for t in range(10):  # c was re-calibrated: 10 s later it agrees again
        old.add(10 + t * 0.1, [_estimate({("a", "b"): 0.1, ("a", "c"): 0.1, ("b", "c"): 0.1})])
    assert old.suspects() == ([], False)

"""Tests only, never installed: with ARMTRACK_TEST_SHIFT_MM set, every fused position written
into a poses object (tracker.io.poses._joint_dict, which poses_frame and joint_pose call) is
moved that far along the world's x axis, in this interpreter and, as this folder is put on the
PYTHONPATH (tests/conftest.py does), in every Python process the tests start (`armtrack`
subprocesses, camera and server processes). What it shows: which accuracy tests catch a
0.3 mm error (issue 25):

    ARMTRACK_TEST_SHIFT_MM=0.3 pytest tests/test_sim_accuracy.py ...
"""

import os

ENV = "ARMTRACK_TEST_SHIFT_MM"


def install() -> float:
    """Patch tracker.io.poses once; the shift in mm (0: nothing done)."""
    mm = float(os.environ.get(ENV) or 0.0)
    if not mm:
        return 0.0
    try:
        import tracker.io.poses as poses
    except ImportError:  # an interpreter without ArmTrack on its path (e.g. the system Python's RTSP server)
        return 0.0
    if getattr(poses._joint_dict, "shifted_mm", None) is None:
        original = poses._joint_dict

        def shifted(e):
            d = original(e)
            x, y, z = d["position_m"]
            d["position_m"] = [round(x + mm / 1000.0, 7), y, z]
            return d

        shifted.shifted_mm = mm
        poses._joint_dict = shifted
    return mm


install()

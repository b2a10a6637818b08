"""ArmTrack's public API: what a user needs to track an arm from Python.

    import tracker
    rig, scene = tracker.read_rig("rig.yaml"), tracker.read_scene("scene.json")
    with tracker.Tracker(rig, scene) as t:
        poses = t.track(images)                  # camera name -> image: a PosesFrame
    points_w = rig.triangulate(points_by_camera)  # camera name -> (N, 2) pixels: (N, 3) metres

The names are imported on first use (PEP 562), so `import tracker.x` stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Camera": "tracker.geometry.camera",
    "Intrinsics": "tracker.geometry.camera",
    "CameraRig": "tracker.io.rig",
    "read_rig": "tracker.io.rig",
    "write_rig": "tracker.io.rig",
    "SceneSpec": "tracker.io.scene",
    "read_scene": "tracker.io.scene",
    "ArmtrackConfig": "tracker.io.config",
    "load_config": "tracker.io.config",
    "TagDetection": "tracker.datatypes",
    "FrameSet": "tracker.datatypes",
    "JointEstimate": "tracker.datatypes",
    "PosesFrame": "tracker.io.poses",
    "read_poses": "tracker.io.poses",
    "Tracker": "tracker.fuse.pipeline",
    "fuse_frameset": "tracker.fuse.stage",
    "FusionSettings": "tracker.fuse.settings",
    "DetectorSettings": "tracker.detect.settings",
    "triangulate_pixels": "tracker.fuse.observations",
    "ConfigError": "tracker.errors",
    "DataError": "tracker.errors",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'tracker' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""The tracking step shared by `track`, `serve` and `demo`, as three stages: images ->
detections (tracker/detect/frameset.py) -> FrameSet -> fused joints (tracker/fuse/stage.py)
-> the arm's joint angles (tracker/arm/stage.py, scenes with an arm) -> the poses object."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tracker.arm.stage import ArmStage
from tracker.datatypes import FrameSet, TagDetection
from tracker.detect.frameset import FrameSetDetector
from tracker.detect.settings import DetectorSettings
from tracker.fuse.calib_check import CalibrationCheck
from tracker.fuse.noise import RunningNoise
from tracker.fuse.settings import FusionSettings
from tracker.fuse.stage import FusionStage
from tracker.fuse.track_prior import JointTracks
from tracker.io.poses import PosesFrame, poses_frame
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec


@dataclass
class StageTimes:
    """Seconds spent per stage, accumulated (for stats and benchmarks)."""

    detect_s: float = 0.0
    fuse_s: float = 0.0
    frames: int = 0


class Tracker:
    """Detection, fusion and the arm fit for a rig and a scene. Thread-safe per camera: each
    camera has its own detector, and detect() for different cameras may run concurrently.
    methods: the fusion methods to report (default the settings' method); the first is the
    primary one, whose estimates the priors, noise, calibration check and arm fit use."""

    def __init__(self, rig: CameraRig, scene: SceneSpec, detector: DetectorSettings = DetectorSettings(),
                 fusion: FusionSettings = FusionSettings(), methods: list[str] | None = None):
        self.rig = rig
        self.scene = scene
        self.methods = methods or [fusion.method]
        self.fusion = fusion
        if detector.family != scene.tag_family:  # the scene's tag family wins over the detector config's
            detector = detector.model_copy(update={"family": scene.tag_family})
        self.detection = FrameSetDetector(rig.cameras, detector, {j.tag_id: j.size_m for j in scene.joints})
        self.joints = FusionStage(rig, scene, fusion)
        self.arm = ArmStage.for_scene(scene, rig, fusion)  # None: the scene has no arm
        self.times = StageTimes()

    @property
    def detector_settings(self) -> DetectorSettings:
        return self.detection.settings

    @property
    def noise(self) -> RunningNoise:
        return self.joints.noise

    @property
    def tracks(self) -> JointTracks:
        return self.joints.tracks

    @property
    def calibration_check(self) -> CalibrationCheck:
        return self.joints.calibration_check

    def close(self) -> None:
        self.detection.close()

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def detect(self, camera: str, image: np.ndarray, frame: int) -> list[TagDetection]:
        return self.detection.detect(camera, image, frame)

    def detect_all(self, frame: int, images: dict[str, np.ndarray | None]) -> dict[str, list[TagDetection]]:
        """Detect in every camera's image concurrently; None images are left out."""
        t0 = time.perf_counter()
        out = self.detection.detect_all(frame, images)
        self.times.detect_s += time.perf_counter() - t0
        return out

    def second_look(self, frame: int, timestamp: float, images: dict[str, np.ndarray | None],
                    dets: dict[str, list[TagDetection]]) -> dict[str, list[TagDetection]]:
        """Joint tags some camera missed: each such camera searches again where this frame's
        estimate from the cameras that saw the tag puts it (else the joint's track), before
        fusion. Only for missing tags: a frame set with every tag found costs nothing more."""
        missed = self.detection.missed(dets)
        if not missed:
            return dets
        where = self.joints.positions_now(FrameSet(frame, timestamp, dets), self.methods[0], missed)
        return self.detection.second_look(frame, images, dets, where) if where else dets

    def fuse(self, fs: FrameSet) -> dict[str, PosesFrame]:
        t0 = time.perf_counter()
        out = {}
        predicted = self.joints.predicted(fs.timestamp)
        for m in self.methods:
            est = self.joints.estimate(fs, m, predicted)
            arm = None
            if m == self.methods[0]:
                self.joints.learn(fs.timestamp, est)
                arm = self.arm.fit(fs, est) if self.arm is not None else None
            out[m] = poses_frame(fs.frame, fs.timestamp, est + list(arm.filled if arm else ()), fs.missing,
                                 arm.block if arm is not None else None)
        self.times.fuse_s += time.perf_counter() - t0
        self.times.frames += 1
        return out

    def process(self, frame: int, timestamp: float, images: dict[str, np.ndarray | None]) -> tuple[FrameSet, dict[str, PosesFrame]]:
        dets = self.detect_all(frame, images)
        if self.detector_settings.research:
            dets = self.second_look(frame, timestamp, images, dets)
        missing = tuple(c for c in self.rig.names if c not in dets)
        fs = FrameSet(frame, timestamp, dets, missing)
        return fs, self.fuse(fs)

    def track(self, images: dict[str, np.ndarray | None], timestamp: float = 0.0, frame: int = 0) -> PosesFrame:
        """One frame set: camera name -> image (taken together at timestamp, s) -> the poses of
        the first method (the user's five-line path; process() gives every method and the
        FrameSet)."""
        return self.process(frame, timestamp, images)[1][self.methods[0]]

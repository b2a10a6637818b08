"""The tracking step shared by `track`, `serve` and `demo`: images -> detections (one
detector per camera) -> FrameSet -> fused joints -> the poses object."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from tracker.datatypes import FrameSet, JointEstimate, TagDetection
from tracker.detect.detector import DetectorSettings, TagDetector
from tracker.detect.roi import RoiDetector
from tracker.fuse.calib_check import CalibrationCheck
from tracker.fuse.fusion import FusionSettings, fuse_joints
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.track_prior import JointTracks, predicted_pixels, with_link_prior, with_track_prior
from tracker.io.config import DetectorConfig, FusionConfig
from tracker.io.poses import PosesFrame, poses_frame
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec

log = logging.getLogger("armtrack.pipeline")


def detector_settings(cfg: DetectorConfig) -> DetectorSettings:
    return DetectorSettings(**cfg.model_dump())


def fusion_settings(cfg: FusionConfig) -> FusionSettings:
    return FusionSettings(
        gate_px=cfg.gate_px, min_ray_angle_deg=cfg.min_ray_angle_deg, max_position_sigma_m=cfg.max_position_sigma_m,
        use_corners=cfg.use_corners, allow_mono=cfg.allow_mono, pixel_sigma_px=cfg.pixel_sigma_px,
        gate=cfg.gate, false_rejection_rate=cfg.false_rejection_rate, compiled=cfg.compiled,
        track_tiebreak=cfg.track_tiebreak,
    )


def fuse_frameset(fs: FrameSet, rig: CameraRig, scene: SceneSpec, method: str, settings: FusionSettings,
                  noise: NoiseModel | None = None, priors: Mapping[str, tuple] | None = None) -> list[JointEstimate]:
    """Every joint of the scene that at least one camera saw, in scene order (noise: the rig's
    noise model, default from its calibration figures; priors: joint name -> its track's
    predicted (position (3,) m, covariance (3, 3) m^2) at fs.timestamp, for the gate's tie-break)."""
    by_tag: dict[int, dict[str, TagDetection]] = {}
    for cam, dets in fs.detections.items():
        if cam not in rig.cameras:
            continue
        ids = [d.tag_id for d in dets]
        for d in dets:
            # a tag seen twice in one image (a reflection, a duplicate print) is ambiguous: drop it
            if ids.count(d.tag_id) == 1:
                by_tag.setdefault(d.tag_id, {})[cam] = d
    seen = [(j.name, j.tag_id, j.size_m, by_tag[j.tag_id]) for j in scene.joints if by_tag.get(j.tag_id)]
    p = [priors.get(s[0]) for s in seen] if priors else None
    return [est for est in fuse_joints(seen, rig.cameras, method, settings, noise, p) if est is not None]


@dataclass
class StageTimes:
    """Seconds spent per stage, accumulated (for stats and benchmarks)."""

    detect_s: float = 0.0
    fuse_s: float = 0.0
    frames: int = 0


class Tracker:
    """Detection + fusion for a rig and a scene. Thread-safe per camera: each camera has its
    own detector, and detect() for different cameras may run concurrently."""

    def __init__(self, rig: CameraRig, scene: SceneSpec, detector: DetectorConfig = DetectorConfig(),
                 fusion: FusionConfig = FusionConfig(), methods: list[str] | None = None):
        self.rig = rig
        self.scene = scene
        self.methods = methods or [fusion.method]
        self.fusion = fusion_settings(fusion)
        ds = detector_settings(detector)
        if detector.family != scene.tag_family:
            ds = DetectorSettings(**{**ds.__dict__, "family": scene.tag_family})
        self.detector_settings = ds  # the scene's tag family wins over the detector config's
        wanted = {j.tag_id for j in scene.joints}
        # offline frames come in order, so the joint tags are searched near their last positions;
        # any frame with a tag missing gets a full-resolution full-frame search (nothing is lost)
        self.detectors = {name: RoiDetector(ds, wanted, retry_interval_s=0.0, discover_async=False) if wanted
                          else TagDetector(ds) for name in rig.names}
        self.times = StageTimes()
        self.tracks = JointTracks()  # each joint's recent multi-view estimates (track_prior.py)
        self.mono_prior = fusion.mono_prior
        # each camera's residual scale, from the rig file, then learnt from accepted views
        self.noise = RunningNoise(NoiseModel.from_cameras(rig.cameras, self.fusion.pixel_sigma_px), cameras=tuple(rig.names))
        self.calibration_check = CalibrationCheck(floor_px=fusion.calibration_check_px, noise=self.noise)
        self._pool = ThreadPoolExecutor(max_workers=max(len(rig), 1), thread_name_prefix="detect")
        self.arm_fitter = None  # the arm's joint angles (tracker/arm/), when the scene has an `arm` block
        if getattr(scene, "arm", None) is not None:
            from tracker.arm.fit import arm_fitter_for

            self.arm_fitter = arm_fitter_for(scene, rig.cameras, self.fusion.pixel_sigma_px,
                                             self.fusion.max_position_sigma_m)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        for d in self.detectors.values():
            d.close()

    def detect(self, camera: str, image: np.ndarray, frame: int) -> list[TagDetection]:
        return self.detectors[camera].detect(image, camera, frame)

    def detect_all(self, frame: int, images: dict[str, np.ndarray | None]) -> dict[str, list[TagDetection]]:
        """Detect in every camera's image concurrently; None images are left out."""
        t0 = time.perf_counter()
        futures = {cam: self._pool.submit(self.detect, cam, img, frame)
                   for cam, img in images.items() if img is not None and cam in self.detectors}
        out = {}
        for cam, fut in futures.items():
            try:
                out[cam] = fut.result()
            except Exception as exc:  # one camera's bad image must not stop the frame set
                log.warning("camera %s frame %d: detection failed (%s); camera left out", cam, frame, exc)
        self.times.detect_s += time.perf_counter() - t0
        return out

    def second_look(self, frame: int, timestamp: float, images: dict[str, np.ndarray | None],
                    dets: dict[str, list[TagDetection]]) -> dict[str, list[TagDetection]]:
        """Joint tags some camera missed: each such camera searches again where the joint's
        multi-view track predicts it (tracker/detect/research.py), before fusion. Only for
        missing tags: a frame set with every tag found costs nothing more."""
        sizes = {j.tag_id: j.size_m for j in self.scene.joints}
        names = {j.tag_id: j.name for j in self.scene.joints}
        seen = {c: {d.tag_id for d in ds} for c, ds in dets.items()}
        wanted = {tid for tid in sizes if any(tid not in seen[c] for c in seen)}
        if not wanted:
            return dets
        # where the tag is: this frame's estimate from the cameras that saw it (with the
        # track and link priors), else the joint's track
        fs = FrameSet(frame, timestamp, dets)
        now = {e.tag_id: e for e in self._with_priors(fuse_frameset(fs, self.rig, self.scene, self.methods[0],
                                                                     self.fusion, self.noise.model(),
                                                                     self._predicted(timestamp)), timestamp)}
        preds = {}
        for tid in wanted:
            p = self.tracks.predict(names[tid], timestamp)
            if tid in now:
                preds[tid] = now[tid].position_w
            elif p is not None:
                preds[tid] = p[0]
        if not preds:
            return dets
        out = {c: list(ds) for c, ds in dets.items()}
        cams = {c: self.rig[c] for c in dets if hasattr(self.detectors[c], "search_near")}
        for cam, tags in predicted_pixels(cams, preds, sizes).items():
            for tid, (uv, size_px) in tags.items():
                if tid in seen[cam]:
                    continue
                d = self.detectors[cam].search_near(images[cam], tid, uv, size_px, cam, frame)
                if d is not None:
                    out[cam].append(d)
        return out

    def _predicted(self, timestamp: float) -> dict | None:
        """The joints' track predictions for the gate's tie-break (fusion.track_tiebreak)."""
        return self.tracks.predict_all(timestamp) if self.fusion.track_tiebreak else None

    def _with_priors(self, est: list[JointEstimate], timestamp: float) -> list[JointEstimate]:
        """Mono estimates combined with the joint's track and its rigid links to neighbours
        that several cameras measured (tracker/fuse/track_prior.py)."""
        if not self.mono_prior or not any(e.method == "mono" for e in est):
            return est
        multi = {e.name: e for e in est if e.method != "mono" and len(e.views) >= 2 and e.covariance_m2 is not None}
        out = []
        for e in est:
            if e.method == "mono":
                e = with_track_prior(e, self.tracks.predict(e.name, timestamp))
                links = []
                for ln in self.scene.link_distances:
                    if e.name in ln.joints:
                        other = ln.joints[1] if ln.joints[0] == e.name else ln.joints[0]
                        if other in multi:
                            links.append((multi[other].position_w, multi[other].covariance_m2, ln.distance_m,
                                          ln.sigma_m))
                e = with_link_prior(e, self.rig[e.views[0]].center_w, links)
            out.append(e)
        return out

    def fuse(self, fs: FrameSet) -> dict[str, PosesFrame]:
        t0 = time.perf_counter()
        out = {}
        predicted = self._predicted(fs.timestamp)
        for m in self.methods:
            est = fuse_frameset(fs, self.rig, self.scene, m, self.fusion, self.noise.model(), predicted)
            est = self._with_priors(est, fs.timestamp)
            if m == self.methods[0]:
                self.tracks.update(fs.timestamp, est)
            arm, filled = None, []
            if self.arm_fitter is not None and m == self.methods[0]:
                arm, filled = self.arm_fitter.fit(fs, est)
            out[m] = poses_frame(fs.frame, fs.timestamp, est + filled, fs.missing, arm)
            if m == self.methods[0]:
                self.calibration_check.add(fs.timestamp, est)
                self.noise.add_estimates(est)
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

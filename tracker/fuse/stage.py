"""The fusion stage: a FrameSet's detections -> the scene's joint estimates, with what fusion
keeps from one frame set to the next: each joint's multi-view track (priors for mono
estimates and the gate's tie-break, tracker/fuse/track_prior.py), each camera's residual
scale learnt from accepted views (noise.py) and the calibration check (calib_check.py)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from tracker.datatypes import FrameSet, JointEstimate, TagDetection
from tracker.fuse.calib_check import CalibrationCheck
from tracker.fuse.fusion import fuse_joints
from tracker.fuse.noise import NoiseModel, RunningNoise
from tracker.fuse.settings import FusionSettings
from tracker.fuse.track_prior import JointTracks, with_link_prior, with_track_prior
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec


def fuse_frameset(fs: FrameSet, rig: CameraRig, scene: SceneSpec, method: str = "nview",
                  settings: FusionSettings = FusionSettings(), noise: NoiseModel | None = None,
                  priors: Mapping[str, tuple] | None = None) -> list[JointEstimate]:
    """Every joint of the scene that at least one camera saw, in scene order: one frame set
    fused on its own (a Tracker also learns each camera's noise and the joints' tracks from
    set to set). noise: the rig's noise model, default from its calibration figures; priors: joint name -> its track's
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


class FusionStage:
    """Fusion for a rig and a scene, frame set after frame set: estimate() each method's
    joints, then learn() from the primary method's."""

    def __init__(self, rig: CameraRig, scene: SceneSpec, settings: FusionSettings = FusionSettings()):
        self.rig = rig
        self.scene = scene
        self.settings = settings
        self.tracks = JointTracks()  # each joint's recent multi-view estimates (track_prior.py)
        # each camera's residual scale, from the rig file, then learnt from accepted views
        self.noise = RunningNoise(NoiseModel.from_cameras(rig.cameras, settings.pixel_sigma_px), cameras=tuple(rig.names))
        self.calibration_check = CalibrationCheck(floor_px=settings.calibration_check_px, noise=self.noise)

    def predicted(self, timestamp: float) -> dict | None:
        """The joints' track predictions for the gate's tie-break (fusion.track_tiebreak)."""
        return self.tracks.predict_all(timestamp) if self.settings.track_tiebreak else None

    def estimate(self, fs: FrameSet, method: str, predicted: dict | None) -> list[JointEstimate]:
        """fs's joint estimates by one method, mono ones with their priors (predicted: from
        predicted(fs.timestamp), taken before any learn() of this frame set)."""
        est = fuse_frameset(fs, self.rig, self.scene, method, self.settings, self.noise.model(), predicted)
        return self.with_priors(est, fs.timestamp)

    def learn(self, timestamp: float, estimates: list[JointEstimate]) -> None:
        """One frame set's estimates (the primary method's) into the tracks, the calibration
        check and the cameras' noise."""
        self.tracks.update(timestamp, estimates)
        self.calibration_check.add(timestamp, estimates)
        self.noise.add_estimates(estimates)

    def positions_now(self, fs: FrameSet, method: str, tag_ids: set[int]) -> dict[int, np.ndarray]:
        """tag id -> where each of these joint tags is at fs.timestamp (3,) world m: this
        frame set's estimate from the cameras that saw it (with the priors), else the joint's
        track; a tag neither gives is left out."""
        now = {e.tag_id: e.position_w for e in self.estimate(fs, method, self.predicted(fs.timestamp))}
        names = {j.tag_id: j.name for j in self.scene.joints}
        out = {}
        for tid in tag_ids:
            p = self.tracks.predict(names[tid], fs.timestamp)
            if tid in now:
                out[tid] = now[tid]
            elif p is not None:
                out[tid] = p[0]
        return out

    def with_priors(self, est: list[JointEstimate], timestamp: float) -> list[JointEstimate]:
        """Mono estimates combined with the joint's track and its rigid links to neighbours
        that several cameras measured (tracker/fuse/track_prior.py)."""
        if not self.settings.mono_prior or not any(e.method == "mono" for e in est):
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

"""The detection stage: one instant's images from a rig's cameras -> each camera's tag
detections (the detections of a FrameSet). One detector per camera (ROI tracking of the
scene's joint tags, tracker/detect/roi.py), the cameras run concurrently on a thread pool,
and a second look (tracker/detect/research.py) for joint tags some camera missed, where
the caller says they are."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from tracker.datatypes import TagDetection
from tracker.detect.detector import TagDetector
from tracker.detect.predicted import predicted_pixels
from tracker.detect.roi import RoiDetector
from tracker.detect.settings import DetectorSettings
from tracker.geometry.camera import Camera

log = logging.getLogger("armtrack.pipeline")


class FrameSetDetector:
    """Thread-safe per camera: each camera has its own detector, and detect() for different
    cameras may run concurrently. joint_sizes_m: the scene's joint tags, tag id -> side (m)."""

    def __init__(self, cameras: Mapping[str, Camera], settings: DetectorSettings, joint_sizes_m: Mapping[int, float]):
        self.cameras = dict(cameras)
        self.settings = settings
        self.joint_sizes_m = dict(joint_sizes_m)
        wanted = set(self.joint_sizes_m)
        # offline frames come in order, so the joint tags are searched near their last positions;
        # any frame with a tag missing gets a full-resolution full-frame search (nothing is lost)
        self.detectors = {name: RoiDetector(settings, wanted, retry_interval_s=0.0, discover_async=False) if wanted
                          else TagDetector(settings) for name in self.cameras}
        self._pool = ThreadPoolExecutor(max_workers=max(len(self.cameras), 1), thread_name_prefix="detect")

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        for d in self.detectors.values():
            d.close()

    def detect(self, camera: str, image: np.ndarray, frame: int) -> list[TagDetection]:
        return self.detectors[camera].detect(image, camera, frame)

    def detect_all(self, frame: int, images: Mapping[str, np.ndarray | None]) -> dict[str, list[TagDetection]]:
        """Detect in every camera's image concurrently; None images and cameras not in the rig
        are left out, and so is a camera whose detection failed."""
        futures = {cam: self._pool.submit(self.detect, cam, img, frame)
                   for cam, img in images.items() if img is not None and cam in self.detectors}
        out = {}
        for cam, fut in futures.items():
            try:
                out[cam] = fut.result()
            except Exception as exc:  # one camera's bad image must not stop the frame set
                log.warning("camera %s frame %d: detection failed (%s); camera left out", cam, frame, exc)
        return out

    def missed(self, dets: Mapping[str, list[TagDetection]]) -> set[int]:
        """The joint tags that some camera of dets did not find."""
        seen = [{d.tag_id for d in ds} for ds in dets.values()]
        return {tid for tid in self.joint_sizes_m if any(tid not in s for s in seen)}

    def second_look(self, frame: int, images: Mapping[str, np.ndarray | None], dets: Mapping[str, list[TagDetection]],
                    positions_w: Mapping[int, np.ndarray]) -> dict[str, list[TagDetection]]:
        """dets with what each camera finds searching again for the joint tags it missed,
        where positions_w (tag id -> (3,) world m) puts them."""
        out = {c: list(ds) for c, ds in dets.items()}
        if not positions_w:
            return out
        seen = {c: {d.tag_id for d in ds} for c, ds in dets.items()}
        cams = {c: self.cameras[c] for c in dets if hasattr(self.detectors[c], "search_near")}
        for cam, tags in predicted_pixels(cams, dict(positions_w), self.joint_sizes_m).items():
            for tid, (uv, size_px) in tags.items():
                if tid in seen[cam]:
                    continue
                d = self.detectors[cam].search_near(images[cam], tid, uv, size_px, cam, frame)
                if d is not None:
                    out[cam].append(d)
        return out

"""Cross-camera hints for the live cameras: where the fused estimate puts a joint tag that a
camera did not see, so that its ROI detector looks there on its next frame.

A camera whose ROI tracker lost a tag (an occluder, a fast move) finds it again only by a
full-frame search, which backs off to once every few seconds (tracker/detect/roi.py); the
other cameras usually still see the tag. After each fused frame set, every camera that
missed a joint tag estimated from two or more other views is told where that tag projects
in its image (and how large), at most every `interval_sets` sets per camera and tag, so
that a tag that stays hidden costs one crop search per interval.
"""

from __future__ import annotations

import numpy as np

from tracker.detect.predicted import predicted_pixels
from tracker.geometry.camera import Camera

Hints = dict[str, dict[int, tuple[np.ndarray, float]]]  # camera -> tag id -> (centre px, edge px)


class ViewHints:
    """cameras: the rig's cameras that take hints; sizes_m: joint tag id -> tag edge (m)."""

    def __init__(self, cameras: dict[str, Camera], sizes_m: dict[int, float], interval_sets: int = 3):
        self.cameras = cameras
        self.sizes_m = sizes_m
        self.interval_sets = max(int(interval_sets), 1)
        self._last: dict[tuple[str, int], int] = {}  # (camera, tag) -> set count when last hinted
        self._sets = 0
        self.sent = 0

    def after_set(self, joints: list, seen: dict[str, set[int]]) -> Hints:
        """joints: the set's poses (JointPose: tag_id, position_m, views, rejected_views);
        seen: camera -> tag ids it detected in this set (cameras absent from the set are not
        hinted). Returns the hints to send now."""
        self._sets += 1
        positions: dict[int, np.ndarray] = {}
        for j in joints:
            if j.method != "mono" and len(j.views) >= 2 and j.tag_id in self.sizes_m:
                positions[j.tag_id] = np.asarray(j.position_m, dtype=np.float64)
        if not positions:
            return {}
        cams = {c: cam for c, cam in self.cameras.items()
                if c in seen and any(t not in seen[c] for t in positions)}
        out: Hints = {}
        for cam, tags in predicted_pixels(cams, positions, self.sizes_m).items():
            for tid, hint in tags.items():
                key = (cam, tid)
                if tid in seen[cam] or self._sets - self._last.get(key, -self.interval_sets) < self.interval_sets:
                    continue
                self._last[key] = self._sets
                out.setdefault(cam, {})[tid] = hint
                self.sent += 1
        return out

"""Clock offsets of free-running cameras from the moving board: the estimator that follows
the joint tags' centres (tracker/align/offsets.py: the epipolar disagreement regressed on the
image velocity) follows each board corner instead, as a point of its own id."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calibration.wave import WaveCamera
from tracker.align.offsets import OffsetEstimate, estimate_time_offsets
from tracker.align.timeline import CameraTimeline
from tracker.datatypes import TagDetection
from tracker.io.rig import CameraRig


def corner_timeline(cam: WaveCamera) -> CameraTimeline:
    """The camera's frames with the board as a timeline of points: board corner k is the
    'tag' k, its centre and corners all at the corner (distorted px)."""
    views = sorted(cam.views, key=lambda v: v.time_s)
    tags = [{int(cid): TagDetection(cam.name, v.frame, int(cid), np.repeat(px[None], 4, axis=0), px)
             for cid, px in zip(v.corner_ids, v.image_px)} for v in views]
    period = float(np.median(np.diff(cam.frame_times_s))) if len(cam.frame_times_s) > 1 else None
    return CameraTimeline(cam.name, np.array([v.time_s for v in views]), tags, [v.frame for v in views],
                          period_s=period)


def estimate_wave_offsets(cams: dict[str, WaveCamera], rig: CameraRig) -> dict[str, OffsetEstimate]:
    """Each camera's clock offset (s) against the first camera of the rig (only relative
    offsets are observable), from the board corners seen by several cameras."""
    timelines = {c: corner_timeline(cams[c]) for c in rig.names if c in cams}
    ids = sorted({int(i) for cam in cams.values() for v in cam.views for i in v.corner_ids})
    ref = rig.names[0]
    est = estimate_time_offsets(timelines, rig.cameras, ids, ref)
    # an estimate that does not lower the camera's disagreement with the others is not kept
    kept = {c: e if e.cost_px < e.cost_at_zero_px else replace(e, time_offset_s=0.0, cost_px=e.cost_at_zero_px)
            for c, e in est.items()}
    return {ref: OffsetEstimate(ref, 0.0, float("nan"), float("nan"), 0), **kept}


def shift_times(cam: WaveCamera, offset_s: float) -> WaveCamera:
    """The camera with its capture times corrected by its clock offset (reported - offset)."""
    if offset_s == 0.0:
        return cam
    return replace(cam, frame_times_s=tuple(t - offset_s for t in cam.frame_times_s),
                   views=tuple(replace(v, time_s=v.time_s - offset_s) for v in cam.views))

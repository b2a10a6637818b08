"""One camera's frames in time order (CameraTimeline) and what every alignment reads of them:
the tolerances of "the same instant", the frames' tags by id, the timestamps' noise, runs of
consecutive frames. timeline.py (frame sets at instants) and rolling.py (rolling shutters)
both build on it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracker.datatypes import TagDetection

EXACT_S = 1e-6  # a frame this close to the instant is used as taken (triggered cameras)
# A camera whose capture times are only known to within a clock estimate's uncertainty (a
# network camera, tracker/net/clock.py) has its frame used as taken up to that far from the
# instant, at most this far: waiting a frame for the interpolation would not be more exact
# than the clock, the view's alignment sigma carries the image motion over the difference.
MAX_SAME_INSTANT_S = 0.5e-3
MODES = ("interpolate", "predict")


@dataclass
class CameraTimeline:
    """One camera's frames in time order. times_s: (N,) seconds, common clock, strictly
    increasing; tags[k]: tag id -> detection in frame k (tags seen twice in one frame are
    left out: ambiguous); source_index[k]: the data set's or source's frame number."""

    name: str
    times_s: np.ndarray
    tags: list[dict[int, TagDetection]]
    source_index: list[int | None] = field(default_factory=list)
    jitter_s: float | None = None  # timestamp noise (std, s); None: estimated from times_s
    period_s: float | None = None  # median frame interval (s); None: from times_s
    same_instant_s: float = EXACT_S  # a frame this close to an instant is the camera's view at it
    # rolling shutter (tracker/align/rolling.py): times_s are row 0's, row v is v x line_delay_s later
    line_delay_s: float = 0.0
    line_delay_sigma_s: float = 0.0  # its uncertainty (s per row)
    row_center_px: float = 0.0  # the row whose time the line delay's error leaves unchanged (the image's middle)

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64)
        if self.period_s is None:
            self.period_s = float(np.median(np.diff(self.times_s))) if self.times_s.size >= 2 else 0.0
        if self.jitter_s is None:
            self.jitter_s = timestamp_jitter_s(self.times_s) if self.times_s.size >= 5 else 0.0


def tags_by_id(dets: list[TagDetection]) -> dict[int, TagDetection]:
    """One frame's detections by tag id; a tag seen twice (a reflection, a duplicate print)
    is ambiguous and left out."""
    ids = [d.tag_id for d in dets]
    return {d.tag_id: d for d in dets if ids.count(d.tag_id) == 1}


def timestamp_jitter_s(times_s: np.ndarray) -> float:
    """Robust std (s) of the noise on a regular camera's capture times: second differences
    of white timestamp noise have variance 6 sigma^2; the median absolute deviation keeps
    dropped frames and rate changes out of it."""
    d2 = np.diff(np.asarray(times_s, dtype=np.float64), 2)
    if d2.size < 3:
        return 0.0
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / np.sqrt(6.0)


def consecutive_frames(tl: CameraTimeline, tag_id: int | None, start: int, step: int, count: int, max_gap_s: float) -> list[int]:
    """Up to `count` frames from `start` going `step` (+1/-1) in which the tag is seen
    (tag_id None: any frame), consecutive, each within max_gap_s of the previous one taken."""
    out: list[int] = []
    k = start
    while len(out) < count and 0 <= k < len(tl.tags):
        if tag_id is not None and tag_id not in tl.tags[k]:
            break
        if out and abs(tl.times_s[k] - tl.times_s[out[-1]]) > max_gap_s:
            break
        out.append(k)
        k += step
    return out

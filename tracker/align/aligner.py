"""Live time alignment: the cameras' frames, as they arrive, -> one FrameSet per output
instant, every camera's tags brought to that instant (tracker/align/timeline.py).

The instants are the reference camera's frames (the first live camera in rig order unless
one is named), or a fixed rate. An instant is fused when every live camera can be brought
to it: in `interpolate` mode when each has a frame at or after it (up to one frame period
of waiting), in `predict` mode at once (the others extrapolated from their last two
frames), and in either mode after `timeout_s` with the cameras that can. Instants are
emitted in time order, each once; a frame never joins an instant it is not close to.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tracker.align.timeline import (
    EXACT_S,
    MAX_SAME_INSTANT_S,
    MODES,
    CameraTimeline,
    align_frame_set,
    tags_by_id,
    timestamp_jitter_s,
)
from tracker.datatypes import FrameSet
from tracker.errors import ConfigError

if TYPE_CHECKING:
    from tracker.live.worker import CameraFrame

HISTORY = 16  # frames kept per camera: enough for timeout_s at up to ~100 fps
JITTER_WINDOW = 120  # capture times per camera behind the running timestamp-noise estimate
PERIOD_RISE = 1.05  # the most a camera's frame period estimate may grow per refresh (every 30 frames)
# frames before a camera's period is estimated: until then it bridges no gap (only its frames
# at an instant are used). A first interval may already span a dropped frame (camera processes
# start seconds apart, the first renders are slow), and an unknown period bridged any gap: at
# start-up, under load, a camera's frames five periods apart were interpolated as if one
MIN_PERIOD_FRAMES = 5


@dataclass
class AlignedSet:
    """An emitted instant: the FrameSet and, per camera, its frame nearest the instant
    (for images, source frame numbers and the detection latency)."""

    frame_set: FrameSet
    nearest: dict[str, CameraFrame]
    source_frame: int | None = None  # the source's frame number of the frame taken at the instant itself


class _Camera:
    def __init__(self, name: str, time_offset_s: float, rolling: dict[str, float] | None = None):
        self.name = name
        self.offset = time_offset_s
        self.rolling = rolling or {}  # CameraTimeline's rolling-shutter fields (tracker/align/rolling.py)
        self.times: deque[float] = deque(maxlen=HISTORY)  # common clock, increasing
        self.frames: deque = deque(maxlen=HISTORY)
        self.tags: deque[dict] = deque(maxlen=HISTORY)
        self.recent_times: deque[float] = deque(maxlen=JITTER_WINDOW)
        self.recent_index: deque[int | None] = deque(maxlen=JITTER_WINDOW)  # the source's frame numbers
        self.jitter_s = 0.0
        self.period_s = 0.0
        self.late = 0  # its frames that arrived after every instant they could serve
        self.waited_for = 0  # instants that timed out while it, live, had no frame at or after them
        self.same_instant_s = EXACT_S  # its clock's uncertainty, within [EXACT_S, MAX_SAME_INSTANT_S]
        self._n = 0

    def add(self, f: CameraFrame) -> float | None:
        t = f.capture_time - self.offset
        if self.times and t <= self.times[-1]:
            return None  # out of order or repeated: the worker already drops these
        self.times.append(t)
        self.frames.append(f)
        self.tags.append(tags_by_id(f.detections))
        self.recent_times.append(t)
        self.recent_index.append(f.source_index)
        self.same_instant_s = min(max(f.clock_uncertainty_s, EXACT_S), MAX_SAME_INSTANT_S)
        self._n += 1
        # the clock's figures move slowly: refreshed every 30 frames (every frame at first)
        if self._n < 30 or self._n % 30 == 0:
            rt = np.array(self.recent_times)
            # the 10th percentile, not the median: a camera starved of CPU (or a network that
            # drops) delivers every second or third frame for a while, and a median of those
            # intervals would let max_gap_s (1.5 periods) bridge them, interpolating over
            # three frame periods of motion as if it were one
            if rt.size >= MIN_PERIOD_FRAMES:
                p10 = float(np.percentile(self._frame_intervals(rt), 10))
                # and a starvation that lasts (every interval of the window two periods long)
                # must not become the period either: it may rise only PERIOD_RISE per refresh
                # (a rate that really fell is taken within ~15 refreshes, 450 frames)
                self.period_s = min(p10, self.period_s * PERIOD_RISE) if self.period_s > 0 else p10
            if rt.size >= 10:
                self.jitter_s = timestamp_jitter_s(rt)
        return t

    def _frame_intervals(self, rt: np.ndarray) -> np.ndarray:
        """The intervals between the camera's frames, per frame: where the source numbers its
        frames (a recording, the simulator), each interval divided by the frames it spans, so
        that a source skipping frames under load from its start (every interval two periods)
        still shows its period; else the intervals as they came."""
        dt = np.diff(rt)
        idx = list(self.recent_index)
        if all(i is not None for i in idx):
            dk = np.diff(np.array(idx, dtype=np.float64))
            ok = dk >= 1  # a looped source starts its numbers again
            if ok.any():
                return dt[ok] / dk[ok]
        return dt

    def timeline(self) -> CameraTimeline:
        return CameraTimeline(self.name, np.array(self.times), list(self.tags), jitter_s=self.jitter_s,
                              period_s=self.period_s, same_instant_s=self.same_instant_s, **self.rolling)

    def has_frame_at_or_after(self, t: float) -> bool:
        return bool(self.times) and self.times[-1] >= t - self.same_instant_s


class TimeAligner:
    """Frames in (add), aligned frame sets out (ready), oldest instant first."""

    def __init__(self, cameras: list[str], tag_ids: list[int], mode: str = "interpolate",
                 time_offsets_s: dict[str, float] | None = None, reference: str | None = None,
                 rate_hz: float | None = None, max_gap_s: float | None = None, timeout_s: float = 0.1,
                 detector_sigma_px: float = 0.3, rolling: dict[str, dict[str, float]] | None = None):
        """rolling: camera -> its rolling shutter (tracker/align/rolling.py: rolling_shutter);
        a camera not in it has a global shutter."""
        if mode not in MODES:
            raise ConfigError(f"sync.mode: expected one of {MODES}, got {mode!r}")
        if reference is not None and reference not in cameras:
            raise ConfigError(f"sync.reference_camera: expected one of the cameras {cameras}, got {reference!r}")
        offsets = time_offsets_s or {}
        self.cameras = {c: _Camera(c, offsets.get(c, 0.0), (rolling or {}).get(c)) for c in cameras}
        self.order = list(cameras)
        self.tag_ids = list(tag_ids)
        self.mode = mode
        self.reference = reference
        self.rate_hz = rate_hz
        self.max_gap_s = max_gap_s
        self.timeout_s = timeout_s
        self.detector_sigma_px = detector_sigma_px
        self.pending: deque[tuple[float, float]] = deque()  # (instant s, arrival monotonic s)
        self.last_emitted_t = -np.inf
        self.late_frames = 0  # frames that arrived after every instant they could serve
        self.emitted = 0

    def _reference(self, live: set[str]) -> str | None:
        if self.reference is not None and self.reference in live:
            return self.reference
        return next((c for c in self.order if c in live), None)

    def add(self, f: CameraFrame, now: float, live: set[str] | None = None) -> None:
        cam = self.cameras.get(f.camera)
        if cam is None:
            return
        t = cam.add(f)
        if t is None:
            return
        if t < self.last_emitted_t - 2 * (self.max_gap_s or self.timeout_s):
            self.late_frames += 1
            cam.late += 1
        if self.rate_hz is not None:
            # the fixed-rate clock: every instant up to this frame's time becomes pending
            k0 = np.floor(max(self.last_emitted_t, t - 1.0) * self.rate_hz) + 1
            last = self.pending[-1][0] if self.pending else -np.inf
            for k in range(int(k0), int(np.floor(t * self.rate_hz)) + 1):
                tk = k / self.rate_hz
                if tk > max(last, self.last_emitted_t) + EXACT_S:
                    self.pending.append((tk, now))
            return
        ref = self._reference(live if live is not None else set(self.cameras))
        if f.camera == ref and t > self.last_emitted_t + EXACT_S:
            self.pending.append((t, now))

    def _waiting_for(self, t: float, live: set[str]) -> list[str]:
        """The live cameras the instant still waits for: none in predict mode, else those
        without a frame at or after it."""
        if self.mode == "predict":
            return []
        return [c for c in live if c in self.cameras and not self.cameras[c].has_frame_at_or_after(t)]

    def _timeout_s(self, live: set[str]) -> float:
        """How long an instant waits for its cameras: timeout_s, but at least 1.2 periods of
        the slowest live camera, so that a camera whose frame at the instant must be
        interpolated (free-running, or a network camera's clock off by more than its
        tolerance) can deliver its next frame: at 10 fps a 0.1 s timeout expired just before
        it, and such a camera was left out of every set."""
        periods = [self.cameras[c].period_s for c in live if c in self.cameras]
        return max(self.timeout_s, 1.2 * max(periods, default=0.0))

    def ready(self, live: set[str], now: float) -> list[AlignedSet]:
        """Instants to fuse now, oldest first."""
        out: list[AlignedSet] = []
        while self.pending:
            t, arrived = self.pending[0]
            if t <= self.last_emitted_t + EXACT_S:
                self.pending.popleft()
                continue
            waiting = self._waiting_for(t, live)
            if waiting and now - arrived < self._timeout_s(live):
                break
            for c in waiting:  # timed out
                self.cameras[c].waited_for += 1
            self.pending.popleft()
            out.append(self._emit(t))
        return out

    def _emit(self, t: float) -> AlignedSet:
        timelines = {c: cam.timeline() for c, cam in self.cameras.items() if cam.times}
        fs = align_frame_set(timelines, self.tag_ids, self.emitted, t, self.mode, self.max_gap_s,
                             self.detector_sigma_px, max_after=1)
        absent = tuple(c for c in self.order if c not in timelines)
        if absent:
            fs = FrameSet(fs.frame, fs.timestamp, fs.detections, absent + fs.missing, fs.capture_times)
        nearest, at_instant = {}, []
        for c in fs.detections:
            cam = self.cameras[c]
            dt = np.abs(np.array(cam.times) - t)
            k = int(np.argmin(dt))
            nearest[c] = cam.frames[k]
            if dt[k] <= cam.same_instant_s and cam.frames[k].source_index is not None:
                at_instant.append(cam.frames[k].source_index)
        self.last_emitted_t = t
        self.emitted += 1
        # recorded or simulated frames played together: the frame number, when it is one for all
        source = at_instant[0] if at_instant and len(set(at_instant)) == 1 else None
        return AlignedSet(fs, nearest, source)

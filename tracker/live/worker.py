"""One camera's worker: its source (the LiveSource protocol), its detector, and the bounded
hand-offs between threads (DropOldestQueue for frames, LatestValue for slow consumers).

A worker is a thread here (CameraWorker) or a process of its own (CameraProcess in
tracker/live/process.py, what the service uses): OpenCV and the AprilTag C library release
the interpreter lock, but the Python around them does not, and on a small machine the
workers' Python competing with fusion and the server showed in the latency tail.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tracker.datatypes import TagDetection
from tracker.detect.detector import TagDetector
from tracker.detect.roi import RoiDetector
from tracker.detect.settings import DetectorSettings
from tracker.live.handoff import DropOldestQueue

log = logging.getLogger("armtrack.live")

# camera processes (and the simulator's shared trigger) are spawned, never forked: the
# service has threads (uvicorn, sinks) by the time they start
MP_CONTEXT = mp.get_context("spawn")


class LiveSource(Protocol):
    """A camera: open(), read() -> (image, capture time in monotonic seconds), close().
    read() raises on failure (unplugged, stream ended, decode error)."""

    name: str

    def open(self) -> None: ...

    def read(self) -> tuple[np.ndarray, float]: ...

    def close(self) -> None: ...


# ---------------------------------------------------------------------------- camera workers
def make_live_detector(settings: DetectorSettings, wanted: set[int], phase: int) -> TagDetector | RoiDetector:
    """The detector of one live camera: ROI tracking of the wanted tags, when there are any
    (phase spreads the cameras' background searches over time)."""
    return RoiDetector(settings, wanted, phase=phase) if wanted else TagDetector(settings)


@dataclass
class CameraStatus:
    name: str
    state: str = "starting"  # starting | running | stalled | retrying | failed | stopped
    frames: int = 0
    detections: int = 0
    failures: int = 0
    last_frame_time: float | None = None  # monotonic seconds
    last_error: str | None = None
    fps: float = 0.0
    detect_ms: float = 0.0
    # the detector's second looks and per-tag diagnostics (tracker/detect/research.py): size,
    # margin, contrast, blur and why a wanted tag is missed; refreshed every STATUS_EVERY frames
    detection: dict | None = None
    # cameras of `armtrack camera` hosts (tracker/net/remote.py); None / 0 for local cameras
    host: str | None = None  # the Zenoh key expression its detections come from
    clock_offset_s: float | None = None  # the host's clock minus this node's
    clock_uncertainty_s: float | None = None  # the true offset is within this of clock_offset_s
    lost_frames: int = 0  # frames the host sent that never arrived (gaps in its frame counter)
    late_frames: int = 0  # frames that arrived after every instant they could serve (not fused)


STATUS_EVERY = 15


@dataclass(frozen=True)
class CameraFrame:
    camera: str
    capture_time: float
    seq: int
    detections: list[TagDetection]
    image: np.ndarray | None = None  # kept only when a sink wants images
    source_index: int | None = None  # the source's own frame number, where it has one
    ready_time: float | None = None  # monotonic seconds when the detections were done
    image_size: tuple[int, int] | None = None  # (width, height) px of the frame
    clock_uncertainty_s: float = 0.0  # capture_time is on the common clock to within this (a network camera's estimate)


class CameraWorker(threading.Thread):
    """Owns one source and one detector. A failing source is retried with exponential
    back-off (0.2 s doubling to 5 s) while the other cameras keep measuring."""

    def __init__(self, source: LiveSource, detector: TagDetector | RoiDetector, out: DropOldestQueue,
                 expected_size: tuple[int, int] | None = None, keep_images: bool = False,
                 backoff_s: tuple[float, float] = (0.2, 5.0),
                 on_status: Callable[[CameraStatus], None] | None = None):
        super().__init__(name=f"camera-{source.name}", daemon=True)
        self.source = source
        self.detector = detector
        self.out = out
        self.expected_size = expected_size
        self.keep_images = keep_images
        self.status = CameraStatus(source.name)
        self._stop_evt = threading.Event()
        self._backoff = backoff_s
        self._times: deque[float] = deque(maxlen=30)
        self._last_capture = -np.inf
        self._on_status = on_status  # told of state changes that come without a frame

    def hint(self, tags: dict) -> None:
        """Where the other cameras put tags this one lost (tracker/live/hints.py)."""
        take = getattr(self.detector, "hint", None)
        if take is not None:
            take(tags)

    def stop(self) -> None:
        self._stop_evt.set()

    def _status_changed(self) -> None:
        if self._on_status is not None:
            self._on_status(self.status)

    def _fail(self, exc: Exception, delay: float) -> float:
        self.status.failures += 1
        self.status.last_error = f"{type(exc).__name__}: {exc}"
        self.status.state = "retrying"
        log.warning("camera %s: %s; retrying in %.1f s", self.source.name, self.status.last_error, delay)
        self._status_changed()
        try:
            self.source.close()
        except Exception:  # noqa: BLE001 - closing a broken source may fail too
            pass
        self._stop_evt.wait(delay)
        return min(delay * 2, self._backoff[1])

    def run(self) -> None:
        delay = self._backoff[0]
        opened = False
        seq = 0
        while not self._stop_evt.is_set():
            try:
                if not opened:
                    self.source.open()
                    opened = True
                img, t_cap = self.source.read()
                if img is None or img.size == 0:
                    raise ValueError("empty frame")
                if self.expected_size is not None and (img.shape[1], img.shape[0]) != self.expected_size:
                    raise ValueError(f"frame is {img.shape[1]}x{img.shape[0]} px, the rig expects "
                                     f"{self.expected_size[0]}x{self.expected_size[1]} px")
                if t_cap <= self._last_capture:
                    # out-of-order or repeated timestamps would corrupt the assembly: drop the frame
                    self.status.last_error = f"timestamp {t_cap:.6f} s not after {self._last_capture:.6f} s; frame dropped"
                    self._status_changed()
                    continue
                self._last_capture = t_cap
                t0 = time.perf_counter()
                dets = self.detector.detect(img, self.source.name, seq)
                dt = time.perf_counter() - t0
                st = self.status
                st.frames += 1
                st.detections += len(dets)
                st.state = "running"
                st.last_frame_time = t_cap
                st.detect_ms = 0.9 * st.detect_ms + 0.1 * dt * 1e3 if st.frames > 1 else dt * 1e3
                if st.frames % STATUS_EVERY == 1 and hasattr(self.detector, "status"):
                    st.detection = self.detector.status()
                self._times.append(time.monotonic())
                if len(self._times) >= 2:
                    st.fps = (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)
                self.out.put(CameraFrame(self.source.name, t_cap, seq, dets, img if self.keep_images else None,
                                         getattr(self.source, "last_index", None), time.monotonic(),
                                         (img.shape[1], img.shape[0])))
                seq += 1
                delay = self._backoff[0]
            except Exception as exc:  # noqa: BLE001 - any camera fault: report, back off, retry
                opened = False
                delay = self._fail(exc, delay)
        try:
            self.source.close()
        finally:
            self.detector.close()
            self.status.state = "stopped"
            self._status_changed()

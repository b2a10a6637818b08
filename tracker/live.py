"""The live pipeline: one worker per camera (source + detector), the time aligner that
brings every camera's frames to common instants (tracker/aligner.py), and the tracking loop
that fuses each set and hands it to the sinks.

A worker is a thread here (CameraWorker) or a process of its own (CameraProcess in
tracker/camera_process.py, what the service uses): OpenCV and the AprilTag C library
release the interpreter lock, but the Python around them does not, and on a small machine
the workers' Python competing with fusion and the server showed in the latency tail
(benchmarks/throughput.py measures both). Every hand-off is bounded: the workers' output
queue drops its oldest frame when the loop is behind, and the sinks that may be slow
(server, Rerun) get the newest frame set only (LatestValue).
"""

from __future__ import annotations

import gc
import logging
import multiprocessing as mp
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from tracker.aligner import AlignedSet, TimeAligner
from tracker.config import SyncConfig
from tracker.datatypes import FrameSet, TagDetection
from tracker.detection import DetectorSettings, TagDetector
from tracker.pipeline import Tracker
from tracker.poses import PosesFrame
from tracker.roi import RoiDetector

if TYPE_CHECKING:
    from tracker.camera_process import CameraProcess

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


# ---------------------------------------------------------------------------- hand-offs
class LatestValue:
    """A one-slot, latest-wins hand-off between threads: put never blocks, get returns the
    newest value put since the last get (or waits for one)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._value = None
        self._version = 0

    def put(self, value) -> None:
        with self._cond:
            self._value = value
            self._version += 1
            self._cond.notify_all()

    def get(self, after_version: int = 0, timeout: float | None = None):
        """(value, version) of the newest value with version > after_version, or (None, v)."""
        with self._cond:
            self._cond.wait_for(lambda: self._version > after_version, timeout)
            return self._value, self._version


class DropOldestQueue:
    """Bounded queue whose put never blocks: when full, the oldest item is dropped."""

    def __init__(self, maxsize: int):
        self._q: queue.Queue = queue.Queue(maxsize)
        self.dropped = 0

    def put(self, item) -> None:
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float):
        return self._q.get(timeout=timeout)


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


@dataclass(frozen=True)
class CameraFrame:
    camera: str
    capture_time: float
    seq: int
    detections: list[TagDetection]
    image: np.ndarray | None = None  # kept only when a sink wants images
    source_index: int | None = None  # the source's own frame number, where it has one
    ready_time: float | None = None  # monotonic seconds when the detections were done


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
                self._times.append(time.monotonic())
                if len(self._times) >= 2:
                    st.fps = (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)
                self.out.put(CameraFrame(self.source.name, t_cap, seq, dets, img if self.keep_images else None,
                                         getattr(self.source, "last_index", None), time.monotonic()))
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


# ---------------------------------------------------------------------------- the tracking loop
@dataclass
class LoopStats:
    """The tracking loop's figures. Latencies are kept for the last window_s seconds (so
    that start-up does not weigh on them once it is past): per frame set, capture -> fused
    and capture -> the last camera's detections ready (its detection stage)."""

    frame_sets: int = 0
    started: float = field(default_factory=time.monotonic)
    window_s: float = 10.0
    # (fused at, capture -> fused, capture -> detections ready), monotonic seconds; room
    # for window_s at up to 400 sets/s
    recent: deque = field(default_factory=lambda: deque(maxlen=4000))
    set_times: deque = field(default_factory=lambda: deque(maxlen=300))
    sets_with_missing: int = 0
    fuse_ms: float = 0.0
    last_latency_s: float | None = None

    def add(self, fused_at: float, latency_s: float, detect_latency_s: float) -> None:
        self.frame_sets += 1
        self.set_times.append(fused_at)
        self.last_latency_s = latency_s
        self.recent.append((fused_at, latency_s, detect_latency_s))

    def fps(self) -> float:
        if len(self.set_times) < 2:
            return 0.0
        return (len(self.set_times) - 1) / max(self.set_times[-1] - self.set_times[0], 1e-9)

    def _window(self, column: int) -> np.ndarray:
        recent = list(self.recent)
        if not recent:
            return np.empty(0)
        a = np.array(recent)
        return a[a[:, 0] >= max(a[-1, 0], time.monotonic()) - self.window_s, column] * 1e3

    @staticmethod
    def _percentiles(a: np.ndarray) -> dict[str, float]:
        if not a.size:
            return {}
        return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
                "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}

    def latency_ms(self) -> dict[str, float]:
        """Capture -> fused over the last window_s seconds: p50, p90, p99, max (ms)."""
        return self._percentiles(self._window(1))

    def detect_latency_ms(self) -> dict[str, float]:
        """Capture -> the last camera's detections ready, over the last window_s seconds (ms)."""
        return self._percentiles(self._window(2))


Sink = Callable[[FrameSet, PosesFrame, dict], None]  # (frame set, poses, images by camera)


class LivePipeline:
    """Cameras -> time aligner -> fusion -> sinks, until stop()."""

    def __init__(self, tracker: Tracker, sources: list[LiveSource], detector: DetectorSettings,
                 sync: SyncConfig = SyncConfig(), keep_images: bool = False,
                 queue_size: int = 2, roi_tracking: bool = True, stall_after_s: float = 0.5,
                 camera_workers: str = "thread", startup_timeout_s: float = 10.0):
        """camera_workers: "thread" (CameraWorker, sources are used in this process) or
        "process" (CameraProcess: each source is pickled to a camera process of its own).
        sync: how frames are brought to common instants (the rig's time_offset_s applied)."""
        if camera_workers not in ("thread", "process"):
            raise ValueError(f"camera_workers: expected 'thread' or 'process', got {camera_workers!r}")
        self.tracker = tracker
        self.stall_after_s = stall_after_s
        self.startup_timeout_s = startup_timeout_s
        self.camera_workers = camera_workers
        self.queue = DropOldestQueue(queue_size * max(len(sources), 1))
        wanted = {j.tag_id for j in tracker.scene.joints} if roi_tracking else set()
        self.workers: dict[str, CameraWorker | CameraProcess] = {}
        for i, s in enumerate(sources):
            size = tracker.rig[s.name].image_size
            if camera_workers == "process":
                from tracker.camera_process import CameraProcess

                self.workers[s.name] = CameraProcess(s, detector, wanted, i * 3, self.queue, size, keep_images)
            else:
                self.workers[s.name] = CameraWorker(s, make_live_detector(detector, wanted, i * 3), self.queue, size,
                                                    keep_images)
        self.sim = None  # the simulated cameras (trigger, simulated cables) when the sources are simulated
        names = [s.name for s in sources]
        self.aligner = TimeAligner(names, [j.tag_id for j in tracker.scene.joints], sync.mode,
                                   {n: tracker.rig[n].time_offset_s for n in names}, sync.reference_camera,
                                   sync.output_rate_hz, sync.max_gap_s, sync.timeout_s, tracker.fusion.pixel_sigma_px)
        self.sinks: list[Sink] = []
        self.stats = LoopStats()
        self.latest = LatestValue()  # (FrameSet, PosesFrame, images) for slow consumers
        self.method = tracker.methods[0]
        self._stop_evt = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="tracking-loop", daemon=True)

    def add_sink(self, sink: Sink) -> None:
        self.sinks.append(sink)

    def start(self) -> None:
        # What is alive now (modules, the rig, configs, pre-rendered frames) lives as long as
        # the service: freeze it out of the cyclic collector's scans, which otherwise walk
        # ~150k objects (~100 ms on a small machine) in the middle of the tracking loop.
        gc.collect()
        gc.freeze()
        for w in self.workers.values():
            w.start()
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop_evt.set()
        for w in self.workers.values():
            w.stop()
        self._thread.join(timeout)
        for w in self.workers.values():
            w.join(timeout)
        self.tracker.close()
        if self.sim is not None:
            self.sim.close()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def camera_status(self) -> dict[str, CameraStatus]:
        """Each camera's status; a running camera without a frame for stall_after_s is
        reported (and treated) as "stalled" until its next frame."""
        now = time.monotonic()
        for w in self.workers.values():
            st = w.status
            if st.state == "running" and st.last_frame_time is not None and now - st.last_frame_time > self.stall_after_s:
                st.state = "stalled"
        return {n: w.status for n, w in self.workers.items()}

    @property
    def dropped_frames(self) -> int:
        return self.queue.dropped + self.aligner.late_frames

    def _live_cameras(self) -> set[str]:
        """Cameras a frame set waits for: not failed, retrying or stalled."""
        self.camera_status()
        return {n for n, w in self.workers.items() if w.status.state in ("running", "starting") and w.is_alive()}

    def _all_started(self, since: float) -> bool:
        """Every camera has delivered a frame or reported a fault (or startup_timeout_s is up)."""
        if time.monotonic() - since >= self.startup_timeout_s:
            return True
        return all(st.state != "starting" for st in self.camera_status().values())

    def _loop(self) -> None:
        # Until every camera is up, frames are not fused: camera processes start seconds apart
        # on a small machine, and the first camera's frames would otherwise come out as a burst
        # of one-camera (mono) frame sets that say nothing about the rig.
        since, starting = time.monotonic(), True
        while not self._stop_evt.is_set():
            try:
                f = self.queue.get(timeout=0.01)
                if starting and self._all_started(since):
                    starting = False
                    log.info("all cameras up after %.1f s", time.monotonic() - since)
                if not starting:
                    self.aligner.add(f, time.monotonic(), self._live_cameras())
            except queue.Empty:
                pass
            for g in self.aligner.ready(self._live_cameras(), time.monotonic()):
                self._fuse(g)

    def _fuse(self, g: AlignedSet) -> None:
        t0 = time.perf_counter()
        frames = g.nearest
        # frame sets count from 0: this one's number is the count of those fused before it
        fs = g.frame_set
        fs = FrameSet(self.stats.frame_sets, fs.timestamp, fs.detections, fs.missing, fs.capture_times)
        poses = self.tracker.fuse(fs)[self.method]
        if fs.capture_times:
            poses.capture_times = {c: round(t, 6) for c, t in fs.capture_times.items()}
        if g.source_frame is not None:
            poses.source_frame = g.source_frame  # extra key: which recorded/simulated frame this was
        now = time.monotonic()
        st = self.stats
        ready = max((f.ready_time for f in frames.values() if f.ready_time is not None), default=now)
        st.add(now, now - fs.timestamp, ready - fs.timestamp)
        st.sets_with_missing += bool(fs.missing)
        st.fuse_ms = 0.9 * st.fuse_ms + 0.1 * (time.perf_counter() - t0) * 1e3
        images = {c: f.image for c, f in frames.items() if f.image is not None}
        self.latest.put((fs, poses, images))
        for sink in self.sinks:
            try:
                sink(fs, poses, images)
            except Exception:  # noqa: BLE001 - a broken sink must not stop tracking
                log.exception("sink %r failed", sink)

"""The live pipeline: one worker per camera (tracker/live/worker.py, or a camera process:
tracker/live/process.py), the time aligner that brings every camera's frames to common
instants (tracker/align/aligner.py), and the tracking loop that fuses each set and hands it
to the sinks.

Every hand-off is bounded: the workers' output queue drops its oldest frame when the loop is
behind, and the sinks that may be slow (server, Rerun) get the newest frame set only
(LatestValue).
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from bisect import bisect_left
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from operator import itemgetter

import numpy as np

from tracker.align.aligner import AlignedSet, TimeAligner
from tracker.align.rolling import rolling_shutter
from tracker.datatypes import FrameSet
from tracker.detect.settings import DetectorSettings
from tracker.errors import ConfigError
from tracker.fuse.pipeline import Tracker
from tracker.io.config import SyncConfig
from tracker.io.poses import PosesFrame
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec
from tracker.live.handoff import DropOldestQueue, LatestValue
from tracker.live.hints import ViewHints
from tracker.live.process import CameraProcess
from tracker.live.status import PoseSink, ServiceStatus
from tracker.live.worker import CameraStatus, CameraWorker, LiveSource, make_live_detector

log = logging.getLogger("armtrack.live")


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
        self.set_times.append(fused_at - latency_s)  # the set's capture time
        self.last_latency_s = latency_s
        self.recent.append((fused_at, latency_s, detect_latency_s))

    def fps(self) -> float:
        """Frame sets per second of capture time over the last 300 sets: the cameras' rate as
        measured, so that a backlog fused quickly after a stall does not read as a rate above it."""
        if len(self.set_times) < 2:
            return 0.0
        return (len(self.set_times) - 1) / max(max(self.set_times) - min(self.set_times), 1e-9)

    def _window(self, column: int) -> np.ndarray:
        """One column of the sets fused in the last window_s seconds, ms. Only the window is
        converted (the deque holds up to 4000 sets, a window ~600 at 60 fps): the status
        snapshot reads it in the tracking process, where every millisecond holding the
        interpreter lock delays a frame set. list() copies the deque in one step (the
        tracking thread appends to it meanwhile); the sets are in the order they were fused."""
        recent = list(self.recent)
        if not recent:
            return np.empty(0)
        cut = max(recent[-1][0], time.monotonic()) - self.window_s
        first = bisect_left(recent, cut, key=itemgetter(0))
        return np.array([r[column] for r in recent[first:]], dtype=np.float64) * 1e3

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
    """Cameras -> time aligner -> fusion -> sinks, until stop(). A TrackingService
    (tracker/live/status.py): what the server reads of it is status()."""

    def __init__(self, tracker: Tracker, sources: list[LiveSource], detector: DetectorSettings,
                 sync: SyncConfig = SyncConfig(), keep_images: bool = False,
                 queue_size: int = 2, roi_tracking: bool = True, stall_after_s: float = 0.5,
                 camera_workers: str = "thread", startup_timeout_s: float = 10.0, camera_nice: int = 0):
        """camera_workers: "thread" (CameraWorker, sources are used in this process) or
        "process" (CameraProcess: each source is pickled to a camera process of its own).
        sync: how frames are brought to common instants (the rig's time_offset_s applied).
        camera_nice: camera processes run this many steps below this process's priority."""
        if camera_workers not in ("thread", "process"):
            raise ConfigError(f"live.camera_workers: expected 'thread' or 'process', got {camera_workers!r}")
        self.tracker = tracker
        self.stall_after_s = stall_after_s
        self.startup_timeout_s = startup_timeout_s
        self.camera_workers = camera_workers
        self.queue = DropOldestQueue(queue_size * max(len(sources), 1))
        wanted = {j.tag_id for j in tracker.scene.joints} if roi_tracking else set()
        self.workers: dict[str, CameraWorker | CameraProcess] = {}
        for i, s in enumerate(sources):
            size = tracker.rig[s.name].image_size
            make_worker = getattr(s, "make_worker", None)  # a camera of another computer (tracker/net/remote.py)
            if make_worker is not None:
                self.workers[s.name] = make_worker(self.queue, size)
            elif camera_workers == "process":
                self.workers[s.name] = CameraProcess(s, detector, wanted, i * 3, self.queue, size, keep_images,
                                                     nice=camera_nice)
            else:
                self.workers[s.name] = CameraWorker(s, make_live_detector(detector, wanted, i * 3), self.queue, size,
                                                    keep_images)
        # cross-camera hints to the cameras' ROI detectors (a remote camera's go to its host)
        takes = [n for n, w in self.workers.items() if hasattr(w, "hint")] if roi_tracking else []
        self.hints = ViewHints({n: tracker.rig[n] for n in takes}, {j.tag_id: j.size_m for j in tracker.scene.joints})
        self.sim = None  # the simulated cameras (trigger, simulated cables) when the sources are simulated
        self.closers: list[Callable[[], None]] = []  # called by stop(), after the cameras (e.g. a Zenoh session)
        names = [s.name for s in sources]
        self.aligner = TimeAligner(names, [j.tag_id for j in tracker.scene.joints], sync.mode,
                                   {n: tracker.rig[n].time_offset_s for n in names}, sync.reference_camera,
                                   sync.output_rate_hz, sync.max_gap_s, sync.timeout_s, tracker.fusion.pixel_sigma_px,
                                   {n: rolling_shutter(tracker.rig[n]) for n in names})
        self.sinks: list[Sink] = []
        self.stats = LoopStats()
        self.latest = LatestValue()  # (FrameSet, PosesFrame, images) for slow consumers
        self.method = tracker.methods[0]
        self._stop_evt = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="tracking-loop", daemon=True)

    def add_sink(self, sink: Sink) -> None:
        self.sinks.append(sink)

    def add_pose_sink(self, sink: PoseSink) -> None:
        self.sinks.append(lambda fs, poses, images: sink(poses, self.stats.last_latency_s))

    @property
    def scene(self) -> SceneSpec:
        return self.tracker.scene

    @property
    def rig(self) -> CameraRig:
        return self.tracker.rig

    def status(self) -> ServiceStatus:
        check, s = self.tracker.calibration_check, self.stats
        bad, whole_rig = check.suspects()
        return ServiceStatus(
            running=self.running, cameras=tuple(replace(c) for c in self.camera_status().values()),
            dropped_frames=self.dropped_frames, frame_sets=s.frame_sets, fps=s.fps(), latency_ms=s.latency_ms(),
            detect_latency_ms=s.detect_latency_ms(), latency_window_s=s.window_s,
            last_set_time=s.set_times[-1] if s.set_times else None, sets_with_missing_cameras=s.sets_with_missing,
            fuse_ms=s.fuse_ms, pair_agreement_px=check.camera_medians(), suspect_cameras=tuple(bad),
            whole_rig_suspect=whole_rig, warnings=tuple(check.warnings()), residual_scales_px=check.residual_scales())

    def start(self) -> None:
        if self._thread.ident is not None:  # started already (by whoever built it, or a server's lifespan)
            return
        # What is alive now (modules, the rig, configs, pre-rendered frames) lives as long as
        # the service: freeze it out of the cyclic collector's scans, which otherwise walk
        # ~150k objects (~100 ms on a small machine) in the middle of the tracking loop.
        gc.collect()
        gc.freeze()
        for w in self.workers.values():
            w.start()
        self._thread.start()
        log.info("tracking started: %d cameras", len(self.workers))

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
        for close in self.closers:
            try:
                close()
            except Exception:  # noqa: BLE001 - one failing close must not leave the others open
                log.exception("closing %r failed", close)
        log.info("tracking stopped")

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
            st.late_frames = self.aligner.cameras[st.name].late if st.name in self.aligner.cameras else 0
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
        poses = self.tracker.fuse(fs)[self.method].model_copy(update={
            "capture_times": {c: round(t, 6) for c, t in fs.capture_times.items()} or None,
            "source_frame": g.source_frame})
        now = time.monotonic()
        st = self.stats
        ready = max((f.ready_time for f in frames.values() if f.ready_time is not None), default=now)
        st.add(now, now - fs.timestamp, ready - fs.timestamp)
        st.sets_with_missing += bool(fs.missing)
        st.fuse_ms = 0.9 * st.fuse_ms + 0.1 * (time.perf_counter() - t0) * 1e3
        images = {c: f.image for c, f in frames.items() if f.image is not None}
        self.latest.put((fs, poses, images))
        if self.hints.cameras:
            seen = {c: {d.tag_id for d in ds} for c, ds in fs.detections.items()}
            for cam, tags in self.hints.after_set(poses.joints, seen).items():
                self.workers[cam].hint(tags)
        for sink in self.sinks:
            try:
                sink(fs, poses, images)
            except Exception:  # noqa: BLE001 - a broken sink must not stop tracking
                log.exception("sink %r failed", sink)

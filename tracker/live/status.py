"""The seam between tracking and serving: what a tracking service offers (TrackingService)
and everything the server shows of it (ServiceStatus). The server (server/app.py) reads
nothing else, whether tracking runs in its process (LivePipeline) or in another one
(server/process.py's RemoteService, which keeps the newest ServiceStatus it was sent)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from tracker.io.poses import PosesFrame
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec
from tracker.live.worker import CameraStatus

# (poses, capture -> fused latency of the set, seconds): called for every frame set fused
PoseSink = Callable[[PosesFrame, float | None], None]


@dataclass(frozen=True)
class ServiceStatus:
    """One reading of the service. Times are monotonic seconds (one clock for every process
    of the machine); the defaults are a service that has told nothing yet."""

    running: bool = False  # the tracking loop is alive
    cameras: tuple[CameraStatus, ...] = ()  # copies, in the rig's order
    dropped_frames: int = 0  # camera frames dropped: the loop behind, or too late for any instant
    # the tracking loop (tracker/live/pipeline.py: LoopStats)
    frame_sets: int = 0
    fps: float = 0.0
    latency_ms: dict[str, float] = field(default_factory=dict)  # p50_ms, p90_ms, p99_ms, max_ms
    detect_latency_ms: dict[str, float] = field(default_factory=dict)
    latency_window_s: float = 10.0
    last_set_time: float | None = None  # capture time of the newest frame set
    sets_with_missing_cameras: int = 0
    fuse_ms: float = 0.0
    # the calibration check (tracker/fuse/calib_check.py)
    pair_agreement_px: dict[str, float] = field(default_factory=dict)  # camera -> its best pair's median RMS
    suspect_cameras: tuple[str, ...] = ()
    whole_rig_suspect: bool = False
    warnings: tuple[str, ...] = ()
    residual_scales_px: dict[str, float] = field(default_factory=dict)


class TrackingService(Protocol):
    """What the server needs of tracking: the scene and rig it measures, its status, every
    fused frame set, and starting and stopping it."""

    @property
    def scene(self) -> SceneSpec: ...

    @property
    def rig(self) -> CameraRig: ...

    def status(self) -> ServiceStatus: ...

    def add_pose_sink(self, sink: PoseSink) -> None: ...

    def start(self) -> None:
        """Start tracking (or following it); a service that is running already is left so."""

    def stop(self) -> None: ...

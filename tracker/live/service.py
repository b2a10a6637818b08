"""Building the live pipeline from a config: camera sources by kind, rig, tracker."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from tracker.errors import ConfigError, DataError
from tracker.fuse.pipeline import Tracker
from tracker.io.config import ArmtrackConfig, zenoh_source
from tracker.io.rig import CameraRig, read_rig
from tracker.io.timestamps import read_timestamps
from tracker.live.pipeline import LivePipeline
from tracker.live.sources import OpenCVCamera, VideoSource, open_file_source
from tracker.live.worker import LiveSource

log = logging.getLogger("armtrack.service")


class OpenCVLiveSource:
    """USB index or RTSP/HTTP URL: grab (stamped) then retrieve."""

    def __init__(self, name: str, source: str, width: int | None = None, height: int | None = None):
        self.name = name
        self.cam = OpenCVCamera(source, width, height)

    def open(self) -> None:
        self.cam.open()

    def read(self) -> tuple[np.ndarray, float]:
        t = self.cam.grab()
        return self.cam.retrieve(), t

    def close(self) -> None:
        self.cam.close()


class FileLiveSource:
    """An image folder or video file played as a live camera, looping.

    Recorded frame k (the k-th of the folder or video) is played at epoch + its capture
    time since the first frame: from the folder's timestamps.csv (or the video's
    <name>.timestamps.csv) when it has one, else k / fps. Give every camera of a recording
    the same epoch and their frames keep their recorded timing, so triggered cameras' frames
    k share a capture time and free-running cameras keep their phases, even though the
    cameras start (or restart after a fault) at different moments. A camera that is behind
    skips to the current frame, as a live camera would."""

    def __init__(self, name: str, path: Path, fps: float, loop: bool = True, epoch: float | None = None):
        self.name = name
        self.path = path
        self.fps = fps
        self.loop = loop
        self.epoch = time.monotonic() if epoch is None else epoch
        self.src = None
        self.k = -1
        self.last_index: int | None = None
        self._offsets: np.ndarray | None = None  # (n,) s of each frame after the first
        self._span = 0.0  # one pass, s
        self._unreadable: set[int] = set()  # frames skipped on every pass

    def open(self) -> None:
        self.src = open_file_source(self.path)
        idx = self.src.indices
        if not idx:
            raise DataError(f"{self.path}: no frames")
        ts_file = self.path / "timestamps.csv" if self.path.is_dir() else self.path.with_suffix(".timestamps.csv")
        if ts_file.is_file():
            ts = read_timestamps(ts_file, idx)
            t = np.array([ts[i] for i in idx])
        else:
            t = np.arange(len(idx)) / self.fps
        self._offsets = t - t[0]
        step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / self.fps
        self._span = float(self._offsets[-1]) + step

    def _time(self, k: int) -> float:
        n = len(self._offsets)
        return self.epoch + (k // n) * self._span + float(self._offsets[k % n])

    def read(self) -> tuple[np.ndarray, float]:
        """The next frame at its time; an unreadable one is skipped (said once, by read_gray, and
        left out of every later pass) as a live camera drops a frame, not a fault of the camera."""
        idx = self.src.indices
        while True:
            k = self.k + 1
            now = time.monotonic()
            while self._time(k + 1) <= now:  # behind: skip to the current frame
                k += 1
            if k >= len(idx) and not self.loop:
                raise DataError(f"{self.path}: stream ended")
            t = self._time(k)
            d = t - time.monotonic()
            if d > 0:
                time.sleep(d)
            self.k = k
            i = idx[k % len(idx)]
            if i in self._unreadable:
                continue
            if isinstance(self.src, VideoSource) and i < self.src.position:  # looped: rewind the video
                self.src.close()
                self.src = open_file_source(self.path)
            img = self.src.read(i)
            if img is not None:
                self.last_index = i
                return img, t
            self._unreadable.add(i)
            if len(self._unreadable) == len(idx):
                raise DataError(f"{self.path}: no frame is readable")

    def close(self) -> None:
        self.src = None


def load_rig_for(cfg: ArmtrackConfig, sim_world=None) -> CameraRig:
    if cfg.rig is not None:
        return read_rig(cfg.resolve(cfg.rig))
    if sim_world is not None:
        return sim_world.rig
    raise ConfigError("config: 'rig' is required (a rig YAML from `armtrack calibrate`)")


def build_pipeline(cfg: ArmtrackConfig, fps: float | None = None, progress: bool = True, keep_images: bool = False,
                   sim_frames: int | None = None, lockstep: bool = False,
                   sim_images: dict | None = None) -> tuple[LivePipeline, object | None]:
    """The LivePipeline of a config, and the SimWorld when it uses simulated cameras.

    fps: rate of simulated cameras (default the sim block's); lockstep: simulated cameras
    as fast as the pipeline takes frames (throughput runs); sim_images: pre-rendered frames."""
    world = sim = None
    sources: list[LiveSource] = []
    cams = dict(cfg.cameras)
    if cfg.sim is not None and (not cams or any(c.source == "sim" for c in cams.values())):
        from tracker.sim.live import SimCameras
        from tracker.sim.scene import SimWorld

        world = SimWorld(cfg.sim)
        sim_fps = None if lockstep else (fps if fps is not None else cfg.sim.fps)
        sim = SimCameras(world, sim_fps, sim_frames, progress, frames=sim_images,
                         for_processes=cfg.live.camera_workers == "process")
        wanted = [n for n, c in cams.items() if c.source == "sim"] or world.rig.names
        sources += [s for s in sim.sources if s.name in wanted]
        for n in wanted:
            cams.pop(n, None)
    epoch = time.monotonic()  # recorded cameras play their frame k together (FileLiveSource)
    remote = {n: zenoh_source(c.source) for n, c in cams.items() if zenoh_source(c.source)}
    for name, c in cams.items():
        if name not in remote:
            sources.append(local_source(cfg, name, c, epoch))
    if not sources and not remote:
        raise ConfigError("config: no camera sources")
    rig = load_rig_for(cfg, world)
    node = None
    if remote or "zenoh" in cfg.model_fields_set:
        from tracker.net.fusion import ZenohNode  # only where Zenoh is configured

        node = ZenohNode(cfg.zenoh)
        for name, (rig_name, host_camera) in remote.items():
            sources.append(node.remote_source(name, rig_name, host_camera))
    unknown = [s.name for s in sources if s.name not in rig.cameras]
    if unknown:
        raise ConfigError(f"config: cameras {unknown} are not in the rig (it has {rig.names})")
    scene = cfg.scene_spec()
    tracker = Tracker(rig.subset([s.name for s in sources]), scene, cfg.detector, cfg.fusion)
    pipe = LivePipeline(tracker, sources, tracker.detector_settings, cfg.sync,
                        keep_images=keep_images, camera_workers=cfg.live.camera_workers,
                        camera_nice=cfg.live.camera_nice)
    pipe.sim = sim
    if node is not None:
        node.attach(pipe)
    return pipe, world


def local_source(cfg: ArmtrackConfig, name: str, c, epoch: float) -> LiveSource:
    """A camera of this computer: device index or URL (OpenCV), else an image folder or video."""
    if c.source.isdigit() or "://" in c.source:
        return OpenCVLiveSource(name, c.source, c.width, c.height)
    return FileLiveSource(name, cfg.resolve(c.source), cfg.fps or 30.0, epoch=epoch)

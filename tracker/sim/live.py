"""The simulator as live cameras: pre-rendered frames released by a shared clock, the way
a hardware-triggered rig delivers them (every camera's frame k has the same capture time),
or, with the sim cameras' `phase_s` / `fps` / `time_offset_s` / `timestamp_jitter_s`, the
way free-running cameras do (each at its own phase and rate, reported late and noisily).

The trigger's state lives in multiprocessing shared memory, so the same simulated rig
drives camera workers that are threads of this process or processes of their own; frames
kept in .npy files (FramesFile) are memory-mapped by each camera process, not copied.
"""

from __future__ import annotations

import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tracker.errors import DataError
from tracker.live.worker import MP_CONTEXT
from tracker.sim.dataset import SimRenderer
from tracker.sim.scene import SimWorld

_FIRED_RING = 64  # lockstep: how many recent frames' release times are kept


class SimTrigger:
    """Releases frame k to every camera. With fps set, frame k fires at t0 + k / fps and a
    camera that is late skips to the newest frame (as a real camera does). With fps None,
    lockstep: frame k fires once every camera still taking frames has asked for it (or
    after `lockstep_timeout_s`), as fast as the slowest camera; for throughput runs.

    Also the simulated cable: unplug(camera) makes that camera fail until replug(camera).

    Picklable to spawned processes (CLOCK_MONOTONIC, used for t0, is system-wide). A camera
    process may be killed at any moment (tests do), so nothing here waits on a condition
    variable (multiprocessing's notify waits for every sleeper, a dead one never answers):
    each camera sleeps on a semaphore of its own, and the short-held lock is taken with a
    timeout."""

    def __init__(self, cameras: list[str], fps: float | None, lockstep_timeout_s: float = 0.25,
                 clocks: dict[str, tuple[float, float | None, float, float]] | None = None, seed: int = 0):
        """clocks: camera -> (phase_s, fps or None for `fps`, time_offset_s, timestamp_jitter_s):
        free-running cameras (paced mode only): camera c's frame k is exposed at
        t0 + phase_s + k / fps and reported time_offset_s late, with timestamp noise."""
        self.fps = fps
        self.cameras = list(cameras)
        self.clocks = {c: (clocks or {}).get(c, (0.0, None, 0.0, 0.0)) for c in self.cameras}
        self.seed = seed
        self.t0 = time.monotonic()
        self._lockstep_timeout = lockstep_timeout_s
        n = len(self.cameras)
        self._lock = MP_CONTEXT.Lock()
        self._wake = [MP_CONTEXT.Semaphore(0) for _ in range(n)]
        self._sleeping = MP_CONTEXT.RawArray("b", n)  # cameras waiting on their semaphore
        self._asked = MP_CONTEXT.RawArray("q", [-1] * n)  # the newest frame each camera asked for
        self._stopped = MP_CONTEXT.RawArray("b", n)  # cameras not taking frames (not waited for)
        self._unplugged = MP_CONTEXT.RawArray("b", n)
        self._fired_k = MP_CONTEXT.RawArray("q", [-1] * _FIRED_RING)
        self._fired_t = MP_CONTEXT.RawArray("d", _FIRED_RING)
        self._newest = MP_CONTEXT.RawValue("q", -1)  # the newest frame fired

    def _i(self, camera: str) -> int:
        return self.cameras.index(camera)

    @contextmanager
    def _locked(self):
        # a holder killed inside this short section would otherwise block every camera for ever
        got = self._lock.acquire(timeout=1.0)
        try:
            yield
        finally:
            if got:
                self._lock.release()

    def _wake_sleepers(self) -> None:
        for i, sem in enumerate(self._wake):
            if self._sleeping[i]:
                self._sleeping[i] = 0
                sem.release()

    # -------------------------------------------------------------------- the simulated cable
    def unplug(self, camera: str) -> None:
        self._unplugged[self._i(camera)] = 1

    def replug(self, camera: str) -> None:
        self._unplugged[self._i(camera)] = 0

    def unplugged(self, camera: str) -> bool:
        return bool(self._unplugged[self._i(camera)])

    # -------------------------------------------------------------------- membership
    def leave(self, camera: str) -> None:
        """A camera stopped taking frames: do not wait for it."""
        with self._locked():
            self._stopped[self._i(camera)] = 1
            self._wake_sleepers()

    def rejoin(self, camera: str) -> int:
        """A camera (re)starts taking frames; returns the frame it should ask for after."""
        with self._locked():
            self._stopped[self._i(camera)] = 0
            return int(self._newest.value)

    # -------------------------------------------------------------------- frames
    def next_frame(self, camera: str, last_k: int) -> tuple[int, float]:
        """(k, capture time in monotonic seconds) of the next frame for this camera after last_k."""
        if self.fps is not None:
            phase, fps_c, offset, jitter = self.clocks[camera]
            fps_c = fps_c or self.fps
            k = max(last_k + 1, int(max(time.monotonic() - self.t0 - phase, 0.0) * fps_c))
            t_k = self.t0 + phase + k / fps_c
            delay = t_k - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if jitter > 0:
                rng = np.random.default_rng([self.seed, 7919, self._i(camera), k])
                offset += float(np.clip(rng.normal(0.0, jitter), -0.4 / fps_c, 0.4 / fps_c))
            return k, t_k + offset
        k = last_k + 1
        me = self._i(camera)
        slot = k % _FIRED_RING
        deadline = time.monotonic() + self._lockstep_timeout
        while True:
            with self._locked():
                self._asked[me] = max(self._asked[me], k)
                if self._fired_k[slot] == k:
                    return k, float(self._fired_t[slot])
                if self._newest.value >= k + _FIRED_RING:  # fell a whole ring behind: take the newest
                    k = int(self._newest.value)
                    return k, float(self._fired_t[k % _FIRED_RING])
                waiting_for = [i for i in range(len(self.cameras)) if not self._stopped[i] and self._asked[i] < k]
                if not waiting_for or time.monotonic() >= deadline:
                    t = time.monotonic()
                    self._fired_k[slot] = k
                    self._fired_t[slot] = t
                    self._newest.value = max(self._newest.value, k)
                    self._wake_sleepers()
                    return k, t
                self._sleeping[me] = 1
            self._wake[me].acquire(timeout=max(deadline - time.monotonic(), 0.0) + 0.001)


class FramesFile:
    """One camera's pre-rendered frames in an .npy file (N, H, W) uint8, memory-mapped on
    first use. Pickles as its path, so a camera process maps the file instead of copying."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._frames: np.ndarray | None = None

    def _array(self) -> np.ndarray:
        if self._frames is None:
            self._frames = np.load(self.path, mmap_mode="r")
        return self._frames

    def __len__(self) -> int:
        return int(self._array().shape[0])

    def __getitem__(self, i: int) -> np.ndarray:
        return self._array()[i]

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.path = state["path"]
        self._frames = None


def frames_to_files(frames: dict[str, list[np.ndarray]], folder: Path) -> dict[str, FramesFile]:
    """Write every camera's frames to folder/<camera>.npy."""
    out = {}
    for cam, imgs in frames.items():
        p = Path(folder) / f"{cam}.npy"
        np.save(p, np.stack(imgs))
        out[cam] = FramesFile(p)
    return out


class SimLiveSource:
    """One simulated camera of a SimWorld: frames rendered up front, then looped."""

    def __init__(self, name: str, frames, trigger: SimTrigger):
        self.name = name
        self.frames = frames  # a list of (H, W) uint8 images, or a FramesFile
        self.trigger = trigger
        self._k = -1
        self.last_index: int | None = None

    def _check_cable(self) -> None:
        if self.trigger.unplugged(self.name):
            raise DataError(f"camera {self.name}: simulated camera unplugged")

    def open(self) -> None:
        self._check_cable()
        self._k = max(self._k, self.trigger.rejoin(self.name))

    def read(self) -> tuple[np.ndarray, float]:
        if self.trigger.unplugged(self.name):
            self.trigger.leave(self.name)
            self._check_cable()
        k, t = self.trigger.next_frame(self.name, self._k)
        self._k = k
        self.last_index = k % len(self.frames)
        return self.frames[self.last_index], t

    def close(self) -> None:
        self.trigger.leave(self.name)


def prerender(world: SimWorld, n_frames: int | None = None, progress: bool = True) -> dict[str, list[np.ndarray]]:
    """Every camera's first n_frames images (default: the whole trajectory)."""
    n = n_frames or world.sim.frames
    r = SimRenderer(world)
    out: dict[str, list[np.ndarray]] = {c: [] for c in world.rig.names}
    for f in tqdm(range(n), desc="rendering simulated frames", unit="frame set", disable=not progress):
        for c in world.rig.names:
            out[c].append(r.render(c, f))
    return out


class SimCameras:
    """The simulated rig as live sources: the trigger (and its simulated cables), and, for
    camera processes, the folder that holds the frames (removed by close())."""

    def __init__(self, world: SimWorld, fps: float | None, n_frames: int | None = None, progress: bool = True,
                 frames: dict[str, list[np.ndarray] | FramesFile] | None = None, for_processes: bool = False):
        frames = frames or prerender(world, n_frames, progress)
        self._tmp = None
        # frames in files already (the frame cache) are mapped by each camera process as they are
        if for_processes and not all(isinstance(f, FramesFile) for f in frames.values()):
            self._tmp = tempfile.TemporaryDirectory(prefix="armtrack-sim-")
            frames = frames_to_files(frames, Path(self._tmp.name))
        clocks = {c.name: (c.phase_s, c.fps, c.time_offset_s, c.timestamp_jitter_s) for c in world.sim.cameras}
        self.trigger = SimTrigger(world.rig.names, fps, clocks=clocks, seed=world.sim.seed)
        self.sources = [SimLiveSource(c, frames[c], self.trigger) for c in world.rig.names]

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def sim_sources(world: SimWorld, fps: float | None, n_frames: int | None = None, progress: bool = True,
                frames: dict[str, list[np.ndarray]] | None = None) -> tuple[list[SimLiveSource], SimTrigger]:
    """Thread-mode sources (frames in memory) and their trigger."""
    sc = SimCameras(world, fps, n_frames, progress, frames)
    return sc.sources, sc.trigger

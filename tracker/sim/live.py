"""The simulator as live cameras: pre-rendered frames released by a shared trigger, the
way a hardware-triggered rig delivers them (every camera's frame k has the same capture
time)."""

from __future__ import annotations

import threading
import time

import numpy as np
from tqdm import tqdm

from tracker.sim.dataset import SimRenderer
from tracker.sim.scene import SimWorld


class SimTrigger:
    """Releases frame k to every camera. With fps set, frame k fires at t0 + k / fps and a
    camera that is late skips to the newest frame (as a real camera does). With fps None,
    lockstep: frame k fires once every camera still taking frames has asked for it (or
    after `lockstep_timeout_s`), as fast as the slowest camera; for throughput runs."""

    def __init__(self, cameras: list[str], fps: float | None, lockstep_timeout_s: float = 0.25):
        self.fps = fps
        self.cameras = list(cameras)
        self.t0 = time.monotonic()
        self._cond = threading.Condition()
        self._waiting: dict[int, set[str]] = {}
        self._fired: dict[int, float] = {}
        self._lockstep_timeout = lockstep_timeout_s
        self._stopped: set[str] = set()

    def leave(self, camera: str) -> None:
        """A camera stopped taking frames: do not wait for it."""
        with self._cond:
            self._stopped.add(camera)
            self._cond.notify_all()

    def rejoin(self, camera: str) -> None:
        with self._cond:
            self._stopped.discard(camera)

    def next_frame(self, camera: str, last_k: int) -> tuple[int, float]:
        """(k, capture time) of the next frame for this camera after last_k."""
        if self.fps is not None:
            k = max(last_k + 1, int((time.monotonic() - self.t0) * self.fps))
            t_k = self.t0 + k / self.fps
            delay = t_k - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            return k, t_k
        k = last_k + 1
        with self._cond:
            if k not in self._fired:
                self._waiting.setdefault(k, set()).add(camera)
                deadline = time.monotonic() + self._lockstep_timeout
                while k not in self._fired:
                    need = set(self.cameras) - self._stopped
                    if self._waiting[k] >= need or time.monotonic() >= deadline:
                        self._fired[k] = time.monotonic()
                        self._waiting.pop(k, None)
                        self._fired.pop(k - 50, None)
                        self._cond.notify_all()
                        break
                    self._cond.wait(0.01)
            return k, self._fired[k]


class SimLiveSource:
    """One simulated camera of a SimWorld: frames rendered up front, then looped."""

    def __init__(self, name: str, frames: list[np.ndarray], trigger: SimTrigger):
        self.name = name
        self.frames = frames
        self.trigger = trigger
        self._k = -1
        self.last_index: int | None = None
        self.fail_next: Exception | None = None  # tests inject faults here
        self.stalled = threading.Event()

    def open(self) -> None:
        if self.fail_next is not None:
            raise self.fail_next
        self.trigger.rejoin(self.name)

    def read(self) -> tuple[np.ndarray, float]:
        if self.fail_next is not None:
            self.trigger.leave(self.name)
            raise self.fail_next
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


def sim_sources(world: SimWorld, fps: float | None, n_frames: int | None = None, progress: bool = True,
                frames: dict[str, list[np.ndarray]] | None = None) -> tuple[list[SimLiveSource], SimTrigger]:
    frames = frames or prerender(world, n_frames, progress)
    trig = SimTrigger(world.rig.names, fps)
    return [SimLiveSource(c, frames[c], trig) for c in world.rig.names], trig

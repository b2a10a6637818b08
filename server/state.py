"""What the server knows between frame sets: the newest poses, per-joint history, and the
WebSocket hub that fans every frame set out to clients without ever waiting for one."""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from tracker.io.poses import PosesFrame

log = logging.getLogger("armtrack.server")


class PoseHistory:
    """Newest PosesFrame plus a bounded ring buffer per joint (history_s seconds, and at most
    max_samples), written by the tracking thread, read by request handlers.

    A sample is a flat tuple of numbers and strings, not the JointPose model: the garbage
    collector stops tracking such tuples, whereas ten thousand models (each with its lists
    and dict) made every full collection of the server's process ~100 ms long, a stall
    in which the cameras' frames piled up and were dropped."""

    def __init__(self, history_s: float, max_samples: int = 20000):
        self.history_s = history_s
        self._lock = threading.Lock()
        self.latest: PosesFrame | None = None
        self.latest_json: str | None = None
        self._hist: dict[str, deque] = {}
        self._max = max_samples

    def add(self, p: PosesFrame, json_text: str) -> None:
        with self._lock:
            self.latest = p
            self.latest_json = json_text
            for j in p.joints:
                dq = self._hist.setdefault(j.name, deque(maxlen=self._max))
                dq.append((p.frame, p.timestamp, tuple(j.position_m), j.method, tuple(j.views),
                           j.reprojection_error_px))
                while dq and dq[0][1] < p.timestamp - self.history_s:
                    dq.popleft()

    def window(self, joint: str, window_s: float) -> list[tuple]:
        """(frame, timestamp s, position_m, method, views, reprojection_error_px) of the
        joint's samples in the last window_s seconds before its newest one."""
        with self._lock:
            dq = self._hist.get(joint)
            if not dq:
                return []
            t_end = dq[-1][1]
            return [x for x in dq if x[1] >= t_end - window_s]


@dataclass(eq=False)
class _Client:
    ws: object
    joints: set[str] | None
    min_interval_s: float
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=1))
    sent: int = 0
    skipped: int = 0


class StreamHub:
    """Fan-out of frame sets to WebSocket clients. publish() is called from the tracking
    thread and returns at once; each client has a one-slot queue where the newest frame set
    replaces an unsent one, and its own sender task, so a slow or dead client only loses
    its own frames."""

    def __init__(self, send_timeout_s: float = 2.0):
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[_Client] = set()
        self.send_timeout_s = send_timeout_s
        self.dropped_clients = 0

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def publish(self, p: PosesFrame, json_text: str) -> None:
        if self.loop is None or not self.clients:
            return
        try:
            self.loop.call_soon_threadsafe(self._offer, p, json_text)
        except RuntimeError:  # loop closed during shutdown
            pass

    def _offer(self, p: PosesFrame, json_text: str) -> None:
        for c in list(self.clients):
            if c.queue.full():
                c.queue.get_nowait()
                c.skipped += 1
            c.queue.put_nowait((p, json_text))

    @property
    def skipped(self) -> int:
        return sum(c.skipped for c in self.clients)

    async def serve(self, ws, joints: set[str] | None, max_rate_hz: float | None) -> None:
        """Send frame sets to one client until it goes away (or cannot keep up for
        send_timeout_s), honouring its joint filter and maximum rate."""
        c = _Client(ws, joints, 1.0 / max_rate_hz if max_rate_hz else 0.0)
        self.clients.add(c)
        last = 0.0
        try:
            while True:
                p, text = await c.queue.get()
                now = time.monotonic()
                if c.min_interval_s and now - last < c.min_interval_s:
                    await asyncio.sleep(c.min_interval_s - (now - last))
                    if not c.queue.empty():  # something newer came while we waited
                        c.skipped += 1
                        p, text = c.queue.get_nowait()
                if c.joints is not None:
                    d = json.loads(text)
                    d["joints"] = [j for j in d["joints"] if j["name"] in c.joints]
                    text = json.dumps(d, separators=(",", ":"))
                await asyncio.wait_for(ws.send_text(text), self.send_timeout_s)
                c.sent += 1
                last = time.monotonic()
        except asyncio.TimeoutError:
            self.dropped_clients += 1
            log.info("WebSocket client dropped: no progress for %.1f s", self.send_timeout_s)
        finally:
            self.clients.discard(c)

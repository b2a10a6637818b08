"""A camera of an `armtrack camera` host, as the fusion node's pipeline sees it: the same
interface as a local CameraWorker / CameraProcess (name, status, start, stop, join,
is_alive), whose frames come from a Zenoh subscription instead of a detector.

Each message is decoded (encoding.py), its capture and ready times brought from the host's
clock to this node's (minus the offset the clock round trips measure, clock.py), and put
on the pipeline's frame queue, where the time aligner takes it as it takes a local
camera's. The host's liveliness token says whether it is there at all ("down" when it is
gone); a gap in its frame counter is counted as lost frames.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque

from tracker.errors import DataError
from tracker.live.worker import CameraFrame, CameraStatus
from tracker.net.clock import HOST_CLOCK, ClockFilter, ClockSample
from tracker.net.encoding import decode_frame, encode_hints
from tracker.net.keys import camera_key

log = logging.getLogger("armtrack.net")


class RemoteCamera:
    def __init__(self, session, name: str, rig_name: str, host_camera: str, out, expected_size=None,
                 clock_mode: str = "estimate", clock_interval_s: float = 0.5):
        self.session = session
        self.name = name
        self.out = out
        self.expected_size = tuple(expected_size) if expected_size is not None else None
        self.key = lambda what: camera_key(rig_name, host_camera, what)
        self.status = CameraStatus(name, host=self.key("detections"))
        self.clock_mode = clock_mode
        self.clock_interval_s = clock_interval_s
        self.clock = ClockFilter()
        if clock_mode == "host":
            self.status.clock_offset_s = 0.0
        self.host_alive = False
        self.alive_at: float | None = None  # monotonic s when the host's liveliness token last appeared
        self.host_state: dict = {}
        self.frames_without_clock = 0  # arrived before the first clock round trip: not placed in time, dropped
        self.out_of_order = 0  # arrived with a capture time not after the last one's: dropped
        self._last_seq: int | None = None
        self._last_capture = float("-inf")
        self._times: deque[float] = deque(maxlen=30)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._decls: list = []
        self._hints_pub = None
        self._clock_thread = threading.Thread(target=self._clock_loop, name=f"clock-{name}", daemon=True)

    # ------------------------------------------------------------------ worker interface
    def start(self) -> None:
        s = self.session
        self._decls = [
            s.liveliness().declare_subscriber(self.key("alive"), self._on_alive, history=True),
            s.declare_subscriber(self.key("state"), self._on_state),
            s.declare_subscriber(self.key("detections"), self._on_detections),
        ]
        self._hints_pub = s.declare_publisher(self.key("hints"))
        self._decls.append(self._hints_pub)
        self._clock_thread.start()

    def hint(self, tags: dict) -> None:
        """Where the other cameras put tags this one lost (tracker/live/hints.py): to the
        host's ROI detector, over Zenoh (dropped, never waited for, when congested)."""
        pub = self._hints_pub
        if pub is None:
            return
        try:
            pub.put(encode_hints(tags))
        except Exception as exc:  # noqa: BLE001 - a closed session: hints are best effort
            log.debug("camera %s: hint not sent (%s)", self.name, exc)

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        self._clock_thread.join(timeout)
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
        self._decls = []
        self._hints_pub = None
        self.status.state = "stopped"

    def is_alive(self) -> bool:
        return not self._stop.is_set()

    # ------------------------------------------------------------------ clock
    def offset_s(self) -> float | None:
        if self.clock_mode == "host":
            return 0.0
        est = self.clock.estimate
        return None if est is None else est.offset_s

    def measure_clock(self, timeout_s: float = 1.0) -> bool:
        """One round trip to the host's clock queryable; True when it answered."""
        t0 = time.monotonic()
        for reply in self.session.get(self.key("clock"), timeout=timeout_s):
            t2 = time.monotonic()
            if reply.ok is None:
                continue
            host_s = HOST_CLOCK.unpack(reply.ok.payload.to_bytes())[0]
            est = self.clock.add(ClockSample(t0, host_s, t2))
            if self.clock_mode == "estimate":
                self.status.clock_offset_s = round(est.offset_s, 7)
            self.status.clock_uncertainty_s = round(est.uncertainty_s, 7)
            return True
        return False

    def _clock_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.measure_clock()
            except Exception as exc:  # noqa: BLE001 - a closed session, a host gone: try again later
                log.debug("camera %s: clock round trip failed: %s", self.name, exc)
            self._stop.wait(self.clock_interval_s)

    # ------------------------------------------------------------------ subscriptions
    def _on_alive(self, sample) -> None:
        alive = str(sample.kind).endswith("PUT")
        with self._lock:
            self.host_alive = alive
            if not alive:
                self.status.state = "down"
                self.status.last_error = "camera host gone (its Zenoh liveliness token was dropped)"
                self.status.failures += 1
                self._last_seq = None  # a restarted host counts its frames from 0 again
                self.clock = ClockFilter()  # a restarted host is another clock
            else:
                self.alive_at = time.monotonic()
                if self.status.state == "down":
                    self.status.state = "starting"

    def _on_state(self, sample) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        self.host_state = st
        with self._lock:
            self.status.detect_ms = float(st.get("detect_ms", 0.0))
            self.status.detection = st.get("detection")  # the host detector's diagnostics
            if st.get("state") in ("retrying", "failed") and self.status.state != "down":
                self.status.state = st["state"]
                self.status.last_error = st.get("last_error")

    def _on_detections(self, sample) -> None:
        try:
            self.add_message(sample.payload.to_bytes(), time.monotonic())
        except DataError as exc:
            self.status.last_error = str(exc)
            log.warning("camera %s: %s", self.name, exc)

    def add_message(self, data: bytes, now: float) -> CameraFrame | None:
        """One detections message -> a CameraFrame on this node's clock, put on `out`
        (None when it is dropped: no clock yet, wrong image size, not after the last)."""
        w = decode_frame(data, self.name)
        offset = self.offset_s()
        with self._lock:
            st = self.status
            if offset is None:
                self.frames_without_clock += 1
                return None
            if self.expected_size is not None and w.image_size != (0, 0) and w.image_size != self.expected_size:
                st.last_error = (f"host sends {w.image_size[0]}x{w.image_size[1]} px frames, the rig expects "
                                 f"{self.expected_size[0]}x{self.expected_size[1]} px")
                return None
            if self._last_seq is not None and w.seq > self._last_seq + 1:
                st.lost_frames += w.seq - self._last_seq - 1
            if self._last_seq is None or w.seq > self._last_seq:
                self._last_seq = w.seq
            t_cap = w.capture_time_s - offset
            if t_cap <= self._last_capture:
                self.out_of_order += 1
                st.last_error = f"timestamp {t_cap:.6f} s not after {self._last_capture:.6f} s; frame dropped"
                return None
            self._last_capture = t_cap
            ready = None if w.ready_time_s is None else w.ready_time_s - offset
            est = self.clock.estimate if self.clock_mode == "estimate" else None
            f = CameraFrame(self.name, t_cap, w.seq, w.detections, None, w.source_index, ready, w.image_size,
                            clock_uncertainty_s=0.0 if est is None else est.uncertainty_s)
            st.frames += 1
            st.detections += len(w.detections)
            st.state = "running"
            st.last_frame_time = t_cap
            st.last_error = None if st.last_error and st.last_error.startswith("camera host gone") else st.last_error
            self._times.append(now)
            if len(self._times) >= 2:
                st.fps = (len(self._times) - 1) / max(self._times[-1] - self._times[0], 1e-9)
        self.out.put(f)
        return f


class RemoteCameraSource:
    """A config's zenoh://<rig>/<camera> source: the LivePipeline asks it for its worker
    (make_worker) instead of starting a detector for it."""

    remote = True

    def __init__(self, node, name: str, rig_name: str, host_camera: str):
        self.node = node
        self.name = name
        self.rig_name = rig_name
        self.host_camera = host_camera

    def make_worker(self, out, expected_size=None) -> RemoteCamera:
        z = self.node.cfg
        return RemoteCamera(self.node.session, self.name, self.rig_name, self.host_camera, out, expected_size,
                            z.clock, z.clock_interval_s)

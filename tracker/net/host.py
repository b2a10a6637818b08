"""`armtrack camera`: an edge host that runs camera workers (the same CameraWorker or
CameraProcess as the tracking host: source + detector + ROI tracking) and publishes every
frame's detections over Zenoh instead of handing them to a local pipeline (keys.py).

Per camera it also publishes its state (every state_interval_s, JSON of the /v1/cameras
fields), holds a liveliness token while it runs, and answers three queries: `info`
(image size, source, detector settings, intrinsics where the host has a rig), `clock`
(its capture clock now: the fusion node's round trips measure the offset, clock.py) and
`preview` (a downscaled JPEG of the newest frame, at most preview_max_hz per camera).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from dataclasses import asdict

import numpy as np
import zenoh

from tracker.errors import ConfigError, DataError
from tracker.io.config import ArmtrackConfig, zenoh_source
from tracker.live.worker import CameraFrame, CameraWorker, LiveSource, make_live_detector
from tracker.net.clock import HOST_CLOCK
from tracker.net.encoding import decode_hints, encode_frame
from tracker.net.keys import camera_key
from tracker.net.session import open_session

log = logging.getLogger("armtrack.net")


def preview_jpeg(img: np.ndarray, width_px: int, quality: int = 70) -> bytes:
    """The frame scaled to width_px wide (aspect kept), as JPEG bytes."""
    import cv2

    h, w = img.shape[:2]
    scale = min(1.0, width_px / w)
    small = cv2.resize(img, (max(int(w * scale), 1), max(int(h * scale), 1)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


class _Publish:
    """A worker's `out`: each CameraFrame encoded and put on the camera's detections key."""

    def __init__(self, publisher, keep_preview: bool):
        self.publisher = publisher
        self.keep_preview = keep_preview
        self.latest_image: np.ndarray | None = None
        self.sent = 0
        self.bytes_sent = 0

    def put(self, f: CameraFrame) -> None:
        size = f.image_size or ((f.image.shape[1], f.image.shape[0]) if f.image is not None else (0, 0))
        data = encode_frame(f.camera, f.seq, f.capture_time, f.ready_time, f.source_index, size, f.detections)
        self.publisher.put(data)
        self.sent += 1
        self.bytes_sent += len(data)
        if self.keep_preview and f.image is not None:
            self.latest_image = f.image


class HostedCamera:
    """One camera of the host: its worker, publisher, queryables and liveliness token."""

    def __init__(self, session, rig_name: str, source: LiveSource, worker_factory, cfg: ArmtrackConfig,
                 info: dict):
        z = cfg.zenoh
        self.name = source.name
        self.key = lambda what: camera_key(rig_name, source.name, what)
        self.session = session
        self.info = info
        self.preview_min_interval_s = 1.0 / z.preview_max_hz if z.preview_max_hz > 0 else None
        self.preview_width_px = z.preview_width_px
        self._last_preview = -np.inf
        self.out = _Publish(session.declare_publisher(self.key("detections")),
                            keep_preview=self.preview_min_interval_s is not None)
        self.worker = worker_factory(self.out)
        self._state_pub = session.declare_publisher(self.key("state"), encoding=zenoh.Encoding.APPLICATION_JSON)
        self.hints_received = 0
        self._declared = [session.declare_queryable(self.key("clock"), self._on_clock),
                          session.declare_queryable(self.key("info"), self._on_info),
                          session.declare_queryable(self.key("preview"), self._on_preview),
                          session.declare_subscriber(self.key("hints"), self._on_hints)]
        self._token = session.liveliness().declare_token(self.key("alive"))

    @staticmethod
    def _on_clock(query) -> None:
        query.reply(query.key_expr, HOST_CLOCK.pack(time.monotonic()))

    def _on_hints(self, sample) -> None:
        """The fusion node's cross-camera hints -> this camera's ROI detector."""
        try:
            tags = decode_hints(sample.payload.to_bytes())
        except DataError as exc:
            log.warning("camera %s: %s", self.name, exc)
            return
        self.hints_received += 1
        take = getattr(self.worker, "hint", None)
        if take is not None:
            take(tags)

    def _on_info(self, query) -> None:
        query.reply(query.key_expr, json.dumps(self.info).encode())

    def _on_preview(self, query) -> None:
        now = time.monotonic()
        if self.preview_min_interval_s is None:
            query.reply_err(b"previews are off on this host: set zenoh.preview_max_hz > 0")
            return
        if now - self._last_preview < self.preview_min_interval_s:
            query.reply_err(f"rate-limited: at most one preview every {self.preview_min_interval_s:.2f} s".encode())
            return
        img = self.out.latest_image
        if img is None:
            query.reply_err(b"no frame yet")
            return
        self._last_preview = now
        query.reply(query.key_expr, preview_jpeg(img, self.preview_width_px))

    def publish_state(self, hostname: str) -> None:
        st = asdict(self.worker.status)
        st.update(host=hostname, sent_frames=self.out.sent, sent_bytes=self.out.bytes_sent,
                  hints_received=self.hints_received)
        self._state_pub.put(json.dumps(st).encode())

    def close(self) -> None:
        for q in self._declared:
            q.undeclare()
        self._token.undeclare()


def camera_info(cfg: ArmtrackConfig, name: str, rig) -> dict:
    """What the info query answers for one camera (plain JSON values; metres, pixels)."""
    c = cfg.cameras[name]
    out = {"name": name, "source": c.source, "width_px": c.width, "height_px": c.height,
           "detector": cfg.detector.model_dump(), "camera_workers": cfg.live.camera_workers}
    if rig is not None and name in rig.cameras:
        intr = rig[name].intrinsics
        out.update(width_px=intr.image_size[0], height_px=intr.image_size[1], model=intr.model,
                   camera_matrix=np.asarray(intr.K).tolist(),
                   distortion_coefficients=np.asarray(intr.dist).ravel().tolist(),
                   # rolling shutter (s per row, 0: global): a detection's corner at distorted
                   # row y (the corners are sent in full-frame distorted pixels) was captured
                   # y x line_delay_s after the frame's capture time
                   line_delay_s=float(rig[name].line_delay_s))
    return out


class CameraHost:
    """The cameras of one edge host, publishing until stop()."""

    def __init__(self, cfg: ArmtrackConfig, cameras: list[str] | None = None, epoch: float | None = None,
                 roi_tracking: bool = True):
        from tracker.io.rig import read_rig
        from tracker.live.process import CameraProcess
        from tracker.live.service import local_source

        names = cameras or list(cfg.cameras)
        unknown = [n for n in names if n not in cfg.cameras]
        if unknown:
            raise ConfigError(f"--camera: {unknown} not in the config's cameras {list(cfg.cameras)}")
        remote = [n for n in names if zenoh_source(cfg.cameras[n].source)]
        if remote:
            raise ConfigError(f"cameras {remote}: a camera host runs local sources, not zenoh:// ones")
        if not names:
            raise ConfigError("config: 'cameras' names no camera for this host")
        rig = read_rig(cfg.resolve(cfg.rig)) if cfg.rig else None
        scene = cfg.scene_spec()
        settings = cfg.detector
        if settings.family != scene.tag_family:  # the scene's tag family wins, as in the Tracker
            settings = settings.model_copy(update={"family": scene.tag_family})
        wanted = {j.tag_id for j in scene.joints} if roi_tracking else set()
        epoch = time.monotonic() if epoch is None else epoch
        self.hostname = socket.gethostname()
        self.session = open_session(cfg.zenoh, "camera")
        self.cameras: dict[str, HostedCamera] = {}
        keep = cfg.zenoh.preview_max_hz > 0
        for i, name in enumerate(names):
            src = local_source(cfg, name, cfg.cameras[name], epoch)
            size = rig[name].image_size if rig is not None and name in rig.cameras else None
            if cfg.live.camera_workers == "process":
                def factory(out, src=src, i=i, size=size):
                    return CameraProcess(src, settings, wanted, i * 3, out, size, keep, nice=cfg.live.camera_nice)
            else:
                def factory(out, src=src, i=i, size=size):
                    return CameraWorker(src, make_live_detector(settings, wanted, i * 3), out, size, keep)
            self.cameras[name] = HostedCamera(self.session, cfg.zenoh.rig, src, factory, cfg,
                                              camera_info(cfg, name, rig))
        self.state_interval_s = cfg.zenoh.state_interval_s
        self._stop = threading.Event()
        self._state_thread = threading.Thread(target=self._publish_states, name="camera-host-state", daemon=True)

    def start(self) -> None:
        for c in self.cameras.values():
            c.worker.start()
        self._state_thread.start()

    def _publish_states(self) -> None:
        while not self._stop.wait(self.state_interval_s):
            for c in self.cameras.values():
                try:
                    c.publish_state(self.hostname)
                except Exception:  # noqa: BLE001 - a state that cannot be sent must not end the updates
                    log.exception("camera %s: state not published", c.name)

    def stop(self) -> None:
        self._stop.set()
        for c in self.cameras.values():
            c.worker.stop()
        for c in self.cameras.values():
            c.worker.join(5.0)
            c.close()
        self.session.close()

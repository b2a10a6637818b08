"""The REST/WebSocket server in a process of its own, so that uvicorn's request handling and
the WebSocket fan-out never take the tracking loop's interpreter lock.

    tracking process                                   server process
    LivePipeline --sink--> PipeWriter ==one-way pipe==> reader thread --> the app's pose sinks
    status thread (5 Hz) -> status() --^                 RemoteService (the newest ServiceStatus)

Per frame set the tracking process encodes the poses once (orjson) and writes them down the
pipe, never waiting: if the server process falls behind by the whole pipe buffer, a message
is dropped and counted. The pipeline's ServiceStatus (tracker/live/status.py) reaches the
server five times a second; the endpoints read the newest one (`/v1/cameras` is at most
~0.2 s behind the tracking process, ages are computed when asked).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import replace

import orjson
from pydantic import TypeAdapter

from tracker.io.poses import PosesFrame, to_json_bytes
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec
from tracker.live.handoff import PipeWriter
from tracker.live.status import PoseSink, ServiceStatus
from tracker.live.worker import MP_CONTEXT

log = logging.getLogger("armtrack.server")

SNAPSHOT_INTERVAL_S = 0.2
_POSES, _STATUS = b"P", b"S"
_LATENCY = struct.Struct("<d")


# ---------------------------------------------------------------------------- tracking side
def poses_message(poses: PosesFrame, latency_s: float | None) -> bytes:
    return _POSES + _LATENCY.pack(math.nan if latency_s is None else latency_s) + to_json_bytes(poses)


def status_message(status: ServiceStatus) -> bytes:
    # orjson writes the dataclasses (and their nested dicts) in C, where asdict's deep copy
    # cost ~2 ms of the tracking process's interpreter lock 5 times a second
    return _STATUS + orjson.dumps(status)


class ServerProcess:
    """Starts the server process (uvicorn serving create_app over a RemoteService) and feeds
    it the pipeline's frame sets and status. start() returns once the server is listening
    (or raises with the reason it could not); wait() until it has stopped."""

    def __init__(self, settings, pipeline, log_level: int = logging.INFO, rerun=None):
        self.pipeline = pipeline
        self.port = settings.port
        data_r, data_w = MP_CONTEXT.Pipe(duplex=False)
        self._ctrl, ctrl_child = MP_CONTEXT.Pipe()
        info = {"scene": pipeline.scene, "rig": pipeline.rig, "log_level": log_level, "rerun": rerun}
        self.proc = MP_CONTEXT.Process(target=_server_main, name="armtrack-server", daemon=True,
                                       args=(settings, info, data_r, ctrl_child))
        self._data_r, self._ctrl_child = data_r, ctrl_child
        self.writer = PipeWriter(data_w)
        self._stop = threading.Event()
        self._status: threading.Thread | None = None

    def start(self, timeout_s: float = 60.0) -> None:
        self.launch()
        self.wait_ready(timeout_s)

    def launch(self) -> None:
        """Spawn the server process and return at once: its imports and uvicorn's start-up
        (about a second) can overlap the cameras' start. wait_ready() completes start()."""
        self.proc.start()
        self._data_r.close()
        self._ctrl_child.close()

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        if not self._ctrl.poll(timeout_s):
            self.proc.kill()
            raise RuntimeError(f"the server process did not start within {timeout_s:.0f} s")
        try:
            kind, why = self._ctrl.recv()
        except EOFError:
            kind, why = "error", f"the server process exited (code {self.proc.exitcode})"
        if kind != "ready":
            self.proc.join(5)
            raise RuntimeError(f"server: {why}")
        self.pipeline.add_pose_sink(self.send_poses)
        self._status = threading.Thread(target=self._send_status, name="server-status", daemon=True)
        self._status.start()

    def send_poses(self, poses: PosesFrame, latency_s: float | None) -> None:
        self.writer.send(poses_message(poses, latency_s))

    def _send_status(self) -> None:
        while not self._stop.is_set() and not self.writer.closed:
            try:
                self.writer.send(status_message(self.pipeline.status()))
            except Exception:  # noqa: BLE001 - a status that cannot be read must not end the updates
                log.exception("server status update failed")
            self._stop.wait(SNAPSHOT_INTERVAL_S)

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def request_stop(self) -> None:
        try:
            self._ctrl.send("stop")
        except (BrokenPipeError, OSError):
            pass

    def wait(self, timeout_s: float | None = None) -> None:
        self.proc.join(timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the server to shut down (it closes its WebSockets), then end the updates."""
        self.request_stop()
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            log.warning("server process did not stop within %.0f s; stopped", timeout_s)
            self.proc.kill()
            self.proc.join(5)
        self._stop.set()
        self.writer.close()
        self._ctrl.close()


# ---------------------------------------------------------------------------- server side
_STATUS_JSON = TypeAdapter(ServiceStatus)


class RemoteService:
    """The TrackingService of the server process: the scene and rig it was given, the newest
    ServiceStatus the tracking process sent (not running once it is stale_after_s old, or the
    tracking process has gone), and every frame set handed to the pose sinks as it arrives."""

    def __init__(self, scene: SceneSpec, rig: CameraRig, data_conn, stale_after_s: float = 2.0):
        self.scene, self.rig = scene, rig
        self._latest = ServiceStatus()
        self._latest_at = -math.inf
        self._conn = data_conn
        self._sinks: list[PoseSink] = []
        self._stale_after_s = stale_after_s
        self._thread = threading.Thread(target=self._read, name="server-reader", daemon=True)
        self.connected = True
        self.on_disconnect = None  # called once when the tracking process has gone

    def add_pose_sink(self, sink: PoseSink) -> None:
        self._sinks.append(sink)

    def start(self) -> None:
        if not self._thread.is_alive():
            self._thread.start()

    def stop(self) -> None:
        """The tracking process owns the pipeline: nothing to stop here."""

    def status(self) -> ServiceStatus:
        s = self._latest
        fresh = time.monotonic() - self._latest_at < self._stale_after_s
        return s if not s.running or (self.connected and fresh) else replace(s, running=False)

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv_bytes()
            except (EOFError, OSError):
                break
            kind = msg[:1]
            try:
                if kind == _POSES:
                    latency = _LATENCY.unpack_from(msg, 1)[0]
                    poses = PosesFrame.model_validate_json(msg[1 + _LATENCY.size:])
                    for sink in self._sinks:
                        sink(poses, None if math.isnan(latency) else latency)
                elif kind == _STATUS:
                    self._latest = _STATUS_JSON.validate_json(msg[1:])
                    self._latest_at = time.monotonic()
            except Exception:  # noqa: BLE001 - one bad message must not end the server's feed
                log.exception("server: message from the tracking process not understood")
        self.connected = False
        if self.on_disconnect is not None:
            self.on_disconnect()


def _server_main(settings, info: dict, data_conn, ctrl_conn) -> None:
    import uvicorn

    from server.app import create_app
    from server.uvicorn_server import Server

    logging.basicConfig(level=info["log_level"], format="%(levelname)s %(name)s: %(message)s")
    remote = RemoteService(info["scene"], info["rig"], data_conn)
    app = create_app(settings, remote, rerun=info["rerun"])
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
                            timeout_graceful_shutdown=3)
    server = Server(config)

    def stop() -> None:
        server.should_exit = True

    remote.on_disconnect = stop

    def control() -> None:
        while not server.started and not server.should_exit:
            time.sleep(0.01)
        if server.started:
            ctrl_conn.send(("ready", None))
        try:
            while ctrl_conn.recv() != "stop":
                pass
        except (EOFError, OSError):
            pass
        stop()

    threading.Thread(target=control, name="server-control", daemon=True).start()
    try:
        server.run()
    except SystemExit as exc:  # uvicorn exits when it cannot bind
        try:
            ctrl_conn.send(("error", f"could not listen on {settings.host}:{settings.port} (exit {exc.code})"))
        except (BrokenPipeError, OSError):
            pass

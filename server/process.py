"""The REST/WebSocket server in a process of its own, so that uvicorn's request handling and
the WebSocket fan-out never take the tracking loop's interpreter lock.

    tracking process                                   server process
    LivePipeline --sink--> PipeWriter ==one-way pipe==> reader thread --> the app's sink
    status thread (5 Hz) -> snapshot --^                 RemotePipeline (what the endpoints read)

Per frame set the tracking process encodes the poses once (orjson) and writes them down the
pipe, never waiting: if the server process falls behind by the whole pipe buffer, a message
is dropped and counted. The camera states, loop figures and the calibration check reach
the server as a snapshot five times a second; the endpoints read the newest one (`/v1/cameras`
is at most ~0.2 s behind the tracking process, ages are computed when asked).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from types import SimpleNamespace

import orjson

from tracker.io.poses import PosesFrame, to_json_bytes
from tracker.live.handoff import PipeWriter
from tracker.live.worker import MP_CONTEXT, CameraStatus

log = logging.getLogger("armtrack.server")

SNAPSHOT_INTERVAL_S = 0.2
_POSES, _SNAPSHOT = b"P", b"S"
_LATENCY = struct.Struct("<d")


# ---------------------------------------------------------------------------- tracking side
def pipeline_snapshot(pipeline) -> dict:
    """What the endpoints read of the pipeline, for orjson: plain values and dataclasses."""
    check = pipeline.tracker.calibration_check
    s = pipeline.stats
    bad, whole_rig = check.suspects()
    return {
        # the dataclasses themselves: orjson writes them (and their nested dicts) in C, where
        # asdict's deep copy cost ~2 ms of the tracking process's interpreter lock 5 times a second
        "cameras": list(pipeline.camera_status().values()),
        "frame_sets": s.frame_sets, "fps": s.fps(), "latency_ms": s.latency_ms(),
        "detect_latency_ms": s.detect_latency_ms(), "window_s": s.window_s, "sets_with_missing": s.sets_with_missing,
        "fuse_ms": s.fuse_ms, "last_set_time": s.set_times[-1] if s.set_times else None,
        "dropped_frames": pipeline.dropped_frames, "running": pipeline.running,
        "pair_agreement": check.camera_medians(), "suspects": [bad, whole_rig], "warnings": check.warnings(),
        "residual_scales": check.residual_scales(),
    }


class ServerProcess:
    """Starts the server process (uvicorn serving create_app over a RemotePipeline) and feeds
    it the pipeline's frame sets and status. start() returns once the server is listening
    (or raises with the reason it could not); wait() until it has stopped."""

    def __init__(self, settings, pipeline, log_level: int = logging.INFO, rerun=None):
        self.pipeline = pipeline
        self.port = settings.port
        data_r, data_w = MP_CONTEXT.Pipe(duplex=False)
        self._ctrl, ctrl_child = MP_CONTEXT.Pipe()
        info = {"scene": pipeline.tracker.scene, "rig": pipeline.tracker.rig, "cameras": list(pipeline.workers),
                "log_level": log_level, "rerun": rerun}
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
        self.pipeline.add_sink(self.send_poses)
        self._status = threading.Thread(target=self._send_status, name="server-status", daemon=True)
        self._status.start()

    def send_poses(self, fs, poses: PosesFrame, images) -> None:
        latency = self.pipeline.stats.last_latency_s
        self.writer.send(_POSES + _LATENCY.pack(math.nan if latency is None else latency) + to_json_bytes(poses))

    def _send_status(self) -> None:
        while not self._stop.is_set() and not self.writer.closed:
            try:
                self.writer.send(_SNAPSHOT + orjson.dumps(pipeline_snapshot(self.pipeline)))
            except Exception:  # noqa: BLE001 - a status that cannot be read must not end the updates
                log.exception("server status snapshot failed")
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
class _RemoteStats:
    def __init__(self, remote: RemotePipeline):
        self._r = remote
        self.last_latency_s: float | None = None

    def _get(self, key, default=None):
        return self._r.snapshot.get(key, default)

    frame_sets = property(lambda self: self._get("frame_sets", 0))
    window_s = property(lambda self: self._get("window_s", 10.0))
    sets_with_missing = property(lambda self: self._get("sets_with_missing", 0))
    fuse_ms = property(lambda self: self._get("fuse_ms", 0.0))

    @property
    def set_times(self) -> list[float]:
        t = self._get("last_set_time")
        return [] if t is None else [t]

    def fps(self) -> float:
        return self._get("fps", 0.0)

    def latency_ms(self) -> dict[str, float]:
        return self._get("latency_ms", {})

    def detect_latency_ms(self) -> dict[str, float]:
        return self._get("detect_latency_ms", {})


class _RemoteCheck:
    def __init__(self, remote: RemotePipeline):
        self._r = remote

    def camera_medians(self) -> dict[str, float]:
        return self._r.snapshot.get("pair_agreement", {})

    def suspects(self) -> tuple[list[str], bool]:
        bad, whole_rig = self._r.snapshot.get("suspects", [[], False])
        return list(bad), bool(whole_rig)

    def warnings(self) -> list[str]:
        return self._r.snapshot.get("warnings", [])

    def residual_scales(self) -> dict[str, float]:
        return self._r.snapshot.get("residual_scales", {})


class RemotePipeline:
    """The pipeline as the server process sees it: what create_app reads (camera states,
    loop figures, the calibration check, the scene and rig), from the newest snapshot, and
    every frame set handed to the app's sinks as it arrives."""

    remote = True

    def __init__(self, info: dict, data_conn, stale_after_s: float = 2.0):
        self.tracker = SimpleNamespace(scene=info["scene"], rig=info["rig"], calibration_check=_RemoteCheck(self))
        self.workers = {n: None for n in info["cameras"]}
        self.snapshot: dict = {}
        self.stats = _RemoteStats(self)
        self._conn = data_conn
        self._sinks: list = []
        self._snapshot_at = -math.inf
        self._stale_after_s = stale_after_s
        self._thread = threading.Thread(target=self._read, name="server-reader", daemon=True)
        self.connected = True
        self.on_disconnect = None  # called once when the tracking process has gone

    def add_sink(self, sink) -> None:
        self._sinks.append(sink)

    def start(self) -> None:
        if not self._thread.is_alive():
            self._thread.start()

    def stop(self) -> None:
        """The tracking process owns the pipeline: nothing to stop here."""

    @property
    def running(self) -> bool:
        fresh = time.monotonic() - self._snapshot_at < self._stale_after_s
        return self.connected and fresh and bool(self.snapshot.get("running"))

    @property
    def dropped_frames(self) -> int:
        return self.snapshot.get("dropped_frames", 0)

    def camera_status(self) -> dict[str, CameraStatus]:
        return {c["name"]: CameraStatus(**c) for c in self.snapshot.get("cameras", [])}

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
                    self.stats.last_latency_s = None if math.isnan(latency) else latency
                    poses = PosesFrame.model_validate_json(msg[1 + _LATENCY.size:])
                    for sink in self._sinks:
                        sink(None, poses, {})
                elif kind == _SNAPSHOT:
                    self.snapshot = orjson.loads(msg[1:])
                    self._snapshot_at = time.monotonic()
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
    remote = RemotePipeline(info, data_conn)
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

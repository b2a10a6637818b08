"""The FastAPI app: `create_app(settings, pipeline)`. The lifespan starts the camera
pipeline and stops it; nothing happens at import time."""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import logging
import os
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from fastapi import (
    Depends,
    FastAPI,
    HTTPException,
    Query,
    Request,
    Response,
    WebSocket,
    WebSocketDisconnect,
    status,
)
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from server.metrics import Metrics
from server.state import PoseHistory, StreamHub
from tracker.io.config import ServerConfig
from tracker.io.poses import JointPose, PosesFrame, to_json_line

if TYPE_CHECKING:  # a LivePipeline, or server/process.py's RemotePipeline
    from tracker.live.pipeline import LivePipeline

log = logging.getLogger("armtrack.server")

MAX_REQUEST_BYTES = 64 * 1024
MAX_CLIENT_MESSAGES_PER_S = 20
STATIC_DIR = Path(__file__).resolve().parent / "static"
# Browsers cannot set headers on a WebSocket: the page offers the subprotocols
# "armtrack" (the one the server selects, so the token is never echoed) and
# "bearer.<token, base64url without padding>" (a subprotocol must be an HTTP token).
WS_SUBPROTOCOL = "armtrack"
WS_BEARER_PREFIX = "bearer."


def token_from_subprotocols(header: str) -> str:
    """The token a browser offers in Sec-WebSocket-Protocol ("" when none or malformed)."""
    for item in header.split(","):
        item = item.strip()
        if item.startswith(WS_BEARER_PREFIX):
            b64 = item[len(WS_BEARER_PREFIX):]
            try:
                return base64.urlsafe_b64decode(b64 + "=" * (-len(b64) % 4)).decode()
            except (binascii.Error, UnicodeDecodeError, ValueError):
                return ""
    return ""


# ---------------------------------------------------------------------------- settings
def server_settings(cfg: ServerConfig | None = None) -> ServerConfig:
    """Config values, overridden by ARMTRACK_HOST, ARMTRACK_PORT and ARMTRACK_TOKEN."""
    cfg = cfg or ServerConfig()
    upd = {}
    if os.environ.get("ARMTRACK_HOST"):
        upd["host"] = os.environ["ARMTRACK_HOST"]
    if os.environ.get("ARMTRACK_PORT"):
        upd["port"] = int(os.environ["ARMTRACK_PORT"])
    if os.environ.get("ARMTRACK_TOKEN"):
        upd["token"] = os.environ["ARMTRACK_TOKEN"]
    return cfg.model_copy(update=upd)


# ---------------------------------------------------------------------------- response schemas
class JointReading(BaseModel):
    frame: int
    timestamp: float = Field(description="capture time, seconds")
    joint: JointPose


class HistorySample(BaseModel):
    frame: int
    timestamp: float
    position_m: tuple[float, float, float]
    method: str
    views: list[str]
    reprojection_error_px: float


class JointHistory(BaseModel):
    joint: str
    window_s: float
    samples: list[HistorySample]


class CameraInfo(BaseModel):
    name: str
    state: str = Field(description="starting | running | stalled | retrying | failed | down (camera host gone) | "
                       "stopped")
    fps: float = Field(description="frames per second delivered")
    last_frame_time: float | None = Field(description="capture time of the newest frame, monotonic seconds")
    last_frame_age_s: float | None
    frames: int
    failures: int
    last_error: str | None
    detect_ms: float = Field(description="mean detection time per frame, milliseconds")
    reprojection_error_px: float | None = Field(description="of the camera's extrinsic calibration")
    pair_agreement_px: float | None = Field(
        default=None, description="while measuring, last 10 s: the lowest, over the camera's pairs, of the median "
        "RMS residual of tag centres triangulated from that pair alone, pixels (tenths of a pixel: it agrees)")
    calibration_suspect: bool = Field(default=False, description="it disagrees with every other camera while other "
                                      "cameras agree: moved, or its calibration is wrong")
    residual_scale_px: float | None = Field(
        default=None, description="the noise model's residual scale of this camera, pixels per image axis: from the "
        "rig file (residual_scale_px, else reprojection_error_px / sqrt 2), then learnt from its accepted views")
    detection: dict | None = Field(default=None, description="second looks for missed tags (searches, recovered, "
                                   "far_rejections) and, per wanted tag, size_px, margin, contrast_dn, blur_px and "
                                   "reason: ok | too small | too dark | too blurred | not found")
    host: str | None = Field(default=None, description="a camera of an `armtrack camera` host: the Zenoh key its "
                             "detections come from (state 'down': the host is gone)")
    clock_offset_s: float | None = Field(default=None, description="the host's clock minus this node's, seconds, from "
                                         "query round trips (min-RTT filter); taken off its capture times")
    clock_uncertainty_s: float | None = Field(default=None, description="the true offset is within this of "
                                              "clock_offset_s (half the kept round trip), seconds")
    lost_frames: int = Field(default=0, description="frames the host sent that never arrived")
    late_frames: int = Field(default=0, description="frames that arrived after every instant they could serve, "
                             "counted and not fused")


class Health(BaseModel):
    status: str = Field(description="ok | degraded (a camera down, or the calibration suspect): HTTP 200; "
                        "starting | down (no frame set for 5 s, or tracking stopped): HTTP 503")
    cameras_running: int
    cameras_total: int
    frame_sets: int
    last_frame_set_age_s: float | None
    warnings: list[str] = Field(default_factory=list, description="calibration findings, one line each")


class Stats(BaseModel):
    fps: float = Field(description="frame sets per second of capture time, over the last 300 sets")
    frame_sets: int
    latency_ms: dict[str, float] = Field(description="capture -> fused, percentiles over the last "
                                         "latency_window_s seconds, milliseconds")
    detect_latency_ms: dict[str, float] = Field(description="capture -> the last camera's detections ready, "
                                                "percentiles over the last latency_window_s seconds, milliseconds")
    latency_window_s: float
    dropped_frames: int
    sets_with_missing_cameras: int
    fuse_ms: float
    ws_clients: int
    ws_skipped_messages: int
    ws_dropped_clients: int
    uptime_s: float


class RerunInfo(BaseModel):
    mode: str = Field(description="off | spawn | connect | save | web (the --rerun option)")
    grpc_url: str | None = Field(default=None, description="web: Rerun's gRPC stream served by ArmTrack; connect: the "
                                 "Rerun server the stream is sent to")
    viewer_url: str | None = Field(default=None, description="web: the Rerun web viewer, connected to grpc_url")


class Info(BaseModel):
    service: str = "armtrack"
    version: str
    cameras: list[str]
    joints: list[str]
    history_s: float = Field(description="seconds of per-joint history kept")
    token_required: bool
    rerun: RerunInfo


# ---------------------------------------------------------------------------- the app
def create_app(settings: ServerConfig, pipeline: LivePipeline, rerun: RerunInfo | None = None) -> FastAPI:
    """rerun: where the --rerun sink sends or serves its stream (shown by /v1/info and the page)."""
    history = PoseHistory(settings.history_s)
    hub = StreamHub()
    metrics = Metrics(pipeline)
    joint_names = [j.name for j in pipeline.tracker.scene.joints]
    started = time.monotonic()

    newest_arm: dict = {}  # the newest frame set's `arm` block, with its frame and timestamp

    def on_frame_set(fs, poses: PosesFrame, images) -> None:
        text = to_json_line(poses)
        history.add(poses, text)
        if poses.arm is not None:
            newest_arm["value"] = {"frame": poses.frame, "timestamp": poses.timestamp, **poses.arm.model_dump()}
        metrics.observe(fs, poses)
        hub.publish(poses, text)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.bind(asyncio.get_running_loop())
        pipeline.add_sink(on_frame_set)
        remote = getattr(pipeline, "remote", False)  # tracking in another process (server/process.py)
        if not pipeline.running:
            pipeline.start()
        if not remote:
            log.info("tracking started: %d cameras", len(pipeline.workers))
        try:
            yield
        finally:
            await asyncio.get_running_loop().run_in_executor(None, pipeline.stop)
            if not remote:
                log.info("tracking stopped")

    app = FastAPI(title="ArmTrack", version="1", lifespan=lifespan,
                  description="Joint positions of a robot arm from multi-camera AprilTag tracking. "
                              "Units: metres, seconds, pixels as the field names say.")
    app.state.pipeline = pipeline
    app.state.history = history
    app.state.hub = hub

    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET"],
                           allow_headers=["Authorization"])

    @app.middleware("http")
    async def limit_size(request: Request, call_next):
        cl = request.headers.get("content-length")
        if cl is not None and (not cl.isdigit() or int(cl) > MAX_REQUEST_BYTES):
            return JSONResponse({"detail": f"request body larger than {MAX_REQUEST_BYTES} bytes"}, status_code=413)
        return await call_next(request)

    def token_ok(given: str) -> bool:
        return hmac.compare_digest(given.encode(), settings.token.encode())

    def check_token(request: Request) -> None:
        if settings.token is None:
            return
        auth = request.headers.get("authorization", "")
        given = auth[7:] if auth.lower().startswith("bearer ") else ""
        if not token_ok(given):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    auth = [Depends(check_token)]

    def latest() -> PosesFrame:
        if history.latest is None:
            raise HTTPException(503, "no frame set fused yet: the cameras are starting")
        return history.latest

    def known_joint(name: str) -> str:
        if name not in joint_names:
            raise HTTPException(404, f"unknown joint {name!r}; joints are {joint_names}")
        return name

    # the page itself carries no data: served without a token; everything it shows needs one
    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/v1/info", response_model=Info, dependencies=auth)
    def get_info() -> Info:
        """What this service tracks, and where its Rerun stream and viewer are."""
        return Info(version=app.version, cameras=list(pipeline.tracker.rig.names), joints=joint_names,
                    history_s=settings.history_s, token_required=settings.token is not None,
                    rerun=rerun or RerunInfo(mode="off"))

    @app.get("/v1/joints", response_model=PosesFrame, dependencies=auth, response_model_exclude_none=True)
    def get_joints() -> PosesFrame:
        """The newest frame set: the poses object of the conventions."""
        return latest()

    @app.get("/v1/joints/{name}", response_model=JointReading, dependencies=auth, response_model_exclude_none=True)
    def get_joint(name: str) -> JointReading:
        known_joint(name)
        p = latest()
        for j in p.joints:
            if j.name == name:
                return JointReading(frame=p.frame, timestamp=p.timestamp, joint=j)
        raise HTTPException(404, f"joint {name!r} was not measured in the newest frame set ({p.frame}): "
                                 "no camera saw its tag")

    @app.get("/v1/joints/{name}/history", response_model=JointHistory, dependencies=auth)
    def get_history(name: str,
                    window_s: Annotated[float, Query(gt=0, description="seconds back from the newest sample")] = 10.0
                    ) -> JointHistory:
        known_joint(name)
        if window_s > settings.history_s:
            raise HTTPException(422, f"window_s: at most the kept history, {settings.history_s} s")
        rows = history.window(name, window_s)
        return JointHistory(joint=name, window_s=window_s, samples=[
            HistorySample(frame=f, timestamp=t, position_m=pos, method=method, views=list(views),
                          reprojection_error_px=err) for f, t, pos, method, views, err in rows])

    @app.get("/v1/arm", dependencies=auth)
    def get_arm() -> dict:
        """The arm's newest fit: joint angles (rad) and their standard deviations, RMS (px),
        end-effector pose (tracker/arm/fit.py: arm_block), with its frame and timestamp."""
        if getattr(pipeline.tracker.scene, "arm", None) is None:  # the scene travels to a server process too
            raise HTTPException(404, "no arm configured: the scene has no 'arm' block (URDF, base_link, tip_link, "
                                     "tag mounts)")
        if "value" not in newest_arm:
            raise HTTPException(503, "no arm fit yet: no camera has seen the arm's joint tags")
        return newest_arm["value"]

    @app.get("/v1/cameras", response_model=list[CameraInfo], dependencies=auth)
    def get_cameras() -> list[CameraInfo]:
        now = time.monotonic()
        check = pipeline.tracker.calibration_check
        agreement = check.camera_medians()
        suspects = set(check.suspects()[0])
        scales = check.residual_scales()
        out = []
        for name, st in pipeline.camera_status().items():
            cam = pipeline.tracker.rig[name]
            out.append(CameraInfo(
                name=name, state=st.state, fps=round(st.fps, 2), last_frame_time=st.last_frame_time,
                last_frame_age_s=None if st.last_frame_time is None else round(now - st.last_frame_time, 4),
                frames=st.frames, failures=st.failures, last_error=st.last_error, detect_ms=round(st.detect_ms, 3),
                reprojection_error_px=cam.reprojection_error_px,
                pair_agreement_px=round(agreement[name], 4) if name in agreement else None,
                calibration_suspect=name in suspects, residual_scale_px=scales.get(name), detection=st.detection, host=st.host,
                clock_offset_s=st.clock_offset_s, clock_uncertainty_s=st.clock_uncertainty_s,
                lost_frames=st.lost_frames, late_frames=st.late_frames))
        return out

    @app.get("/v1/health", response_model=Health, dependencies=auth,
             responses={503: {"model": Health, "description": "not measuring: starting (no frame set yet) or down"}})
    def get_health(response: Response) -> Health:
        sts = pipeline.camera_status().values()
        warnings = pipeline.tracker.calibration_check.warnings()
        running = sum(s.state == "running" for s in sts)
        last = pipeline.stats.set_times[-1] if pipeline.stats.set_times else None
        age = None if last is None else time.monotonic() - last
        if not pipeline.running or (age is not None and age > 5.0):
            state = "down"
        elif last is None:
            state = "starting"
        elif running < len(sts) or warnings:
            state = "degraded"
        else:
            state = "ok"
        if state in ("starting", "down"):  # a health check (Docker's, a load balancer's) sees it fail
            response.status_code = 503
        return Health(status=state, cameras_running=running, cameras_total=len(sts), frame_sets=pipeline.stats.frame_sets,
                      last_frame_set_age_s=None if age is None else round(age, 4), warnings=warnings)

    @app.get("/v1/stats", response_model=Stats, dependencies=auth)
    def get_stats() -> Stats:
        s = pipeline.stats
        return Stats(fps=round(s.fps(), 2), frame_sets=s.frame_sets, latency_ms=s.latency_ms(),
                     detect_latency_ms=s.detect_latency_ms(), latency_window_s=s.window_s,
                     dropped_frames=pipeline.dropped_frames, sets_with_missing_cameras=s.sets_with_missing,
                     fuse_ms=round(s.fuse_ms, 3), ws_clients=len(hub.clients), ws_skipped_messages=hub.skipped,
                     ws_dropped_clients=hub.dropped_clients, uptime_s=round(time.monotonic() - started, 2))

    @app.get("/metrics", response_class=PlainTextResponse, dependencies=auth)
    def get_metrics() -> PlainTextResponse:
        body, ctype = metrics.render()
        return PlainTextResponse(body, media_type=ctype)

    @app.websocket("/v1/stream")
    async def stream(ws: WebSocket, joints: str | None = None, max_rate_hz: float | None = None):
        """Every frame set as it is fused. ?joints=a,b filters joints; ?max_rate_hz caps the rate.
        The token: an Authorization header, or (browsers) the subprotocols "armtrack" and
        "bearer.<token as base64url>"."""
        protocols = ws.headers.get("sec-websocket-protocol", "")
        if settings.token is not None:
            auth = ws.headers.get("authorization", "")
            given = auth[7:] if auth.lower().startswith("bearer ") else token_from_subprotocols(protocols)
            if not token_ok(given):
                await ws.close(code=1008, reason="missing or wrong bearer token")
                return
        sel = None
        if joints:
            sel = {j for j in joints.split(",") if j}
            unknown = sel - set(joint_names)
            if unknown:
                await ws.close(code=1008, reason=f"unknown joints {sorted(unknown)}")
                return
        if max_rate_hz is not None and not (0 < max_rate_hz <= 1000):
            await ws.close(code=1008, reason="max_rate_hz: expected 0 < rate <= 1000")
            return
        offered = {p.strip() for p in protocols.split(",")}
        await ws.accept(subprotocol=WS_SUBPROTOCOL if WS_SUBPROTOCOL in offered else None)

        async def reader():
            # clients have nothing to say; one that floods is closed
            stamps: list[float] = []
            while True:
                await ws.receive_text()
                now = time.monotonic()
                stamps = [t for t in stamps if now - t < 1.0] + [now]
                if len(stamps) > MAX_CLIENT_MESSAGES_PER_S:
                    await ws.close(code=1008, reason="too many messages")
                    return

        tasks = [asyncio.create_task(hub.serve(ws, sel, max_rate_hz)), asyncio.create_task(reader())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        except WebSocketDisconnect:
            pass
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                try:
                    await t
                except (asyncio.CancelledError, WebSocketDisconnect, Exception):  # noqa: BLE001 - client gone
                    pass

    return app

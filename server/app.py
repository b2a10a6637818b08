"""The FastAPI app: `create_app(settings, service)` assembles the routers (server/routes/)
over one TrackingService (tracker/live/status.py): a LivePipeline in this process, or
server/process.py's RemoteService. The lifespan starts the service and stops it; nothing
happens at import time."""

from __future__ import annotations

import asyncio
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from server.context import AppContext
from server.metrics import Metrics
from server.routes import poses, stream
from server.routes import status as status_routes
from server.schemas import RerunInfo
from server.state import PoseHistory, StreamHub
from tracker.io.config import ServerConfig
from tracker.io.poses import PosesFrame, to_json_line
from tracker.live.status import TrackingService

MAX_REQUEST_BYTES = 64 * 1024
STATIC_DIR = Path(__file__).resolve().parent / "static"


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


# ---------------------------------------------------------------------------- the app
def create_app(settings: ServerConfig, service: TrackingService, rerun: RerunInfo | None = None) -> FastAPI:
    """rerun: where the --rerun sink sends or serves its stream (shown by /v1/info and the page)."""
    ctx = AppContext(settings=settings, service=service, history=PoseHistory(settings.history_s), hub=StreamHub(),
                     metrics=Metrics(service), rerun=rerun or RerunInfo(mode="off"),
                     joint_names=[j.name for j in service.scene.joints])

    def on_frame_set(p: PosesFrame, latency_s: float | None) -> None:
        text = to_json_line(p)
        ctx.history.add(p, text)
        if p.arm is not None:
            ctx.newest_arm = p
        ctx.metrics.observe(p, latency_s)
        ctx.hub.publish(p, text)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        ctx.hub.bind(asyncio.get_running_loop())
        service.add_pose_sink(on_frame_set)
        service.start()
        try:
            yield
        finally:
            await asyncio.get_running_loop().run_in_executor(None, service.stop)

    app = FastAPI(title="ArmTrack", version="1", lifespan=lifespan,
                  description="Joint positions of a robot arm from multi-camera AprilTag tracking. "
                              "Units: metres, seconds, pixels as the field names say.")
    app.state.ctx = ctx
    app.state.hub = ctx.hub

    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET"],
                           allow_headers=["Authorization"])

    @app.middleware("http")
    async def limit_size(request: Request, call_next):
        cl = request.headers.get("content-length")
        if cl is not None and (not cl.isdigit() or int(cl) > MAX_REQUEST_BYTES):
            return JSONResponse({"detail": f"request body larger than {MAX_REQUEST_BYTES} bytes"}, status_code=413)
        return await call_next(request)

    # the page itself carries no data: served without a token; everything it shows needs one
    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    for r in (status_routes.router, poses.router, stream.router):
        app.include_router(r)
    app.openapi = lambda: _openapi_of_this_service(app, ctx.joint_names, settings.history_s)
    return app


def _openapi_of_this_service(app: FastAPI, joint_names: list[str], history_s: float) -> dict:
    """The OpenAPI schema with what this service's settings fix: a joint path parameter is one
    of the scene's joints (an enum), window_s at most the kept history."""
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        for path, ops in schema["paths"].items():
            for op in ops.values():
                for p in op.get("parameters", []):
                    if p["in"] == "path" and p["name"] == "name" and path.startswith("/v1/joints/"):
                        p["schema"] = {**p["schema"], "enum": joint_names}
                    elif p["in"] == "query" and p["name"] == "window_s":
                        p["schema"] = {**p["schema"], "maximum": history_s}
        app.openapi_schema = schema
    return app.openapi_schema

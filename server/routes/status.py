"""How the service is: what it tracks, its cameras, health, loop figures and metrics: all
from one ServiceStatus (tracker/live/status.py) per request."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import PlainTextResponse

from server.context import AppContext, check_token, context
from server.routes.poses import UNAUTHORIZED
from server.schemas import CameraInfo, Health, Info, Stats
from tracker.live.status import ServiceStatus

DOWN_AFTER_S = 5.0  # no frame set for this long: the service is down

router = APIRouter(dependencies=[Depends(check_token)], responses=UNAUTHORIZED)
Ctx = Annotated[AppContext, Depends(context)]


@router.get("/v1/info", response_model=Info)
def get_info(ctx: Ctx, request: Request) -> Info:
    """What this service tracks, and where its Rerun stream and viewer are."""
    return Info(version=request.app.version, cameras=list(ctx.service.rig.names), joints=ctx.joint_names,
                history_s=ctx.settings.history_s, token_required=ctx.settings.token is not None, rerun=ctx.rerun,
                utc_offset_s=time.time() - time.monotonic())


@router.get("/v1/cameras", response_model=list[CameraInfo])
def get_cameras(ctx: Ctx) -> list[CameraInfo]:
    s = ctx.service.status()
    now = time.monotonic()
    out = []
    for st in s.cameras:
        agreement = s.pair_agreement_px.get(st.name)
        out.append(CameraInfo(
            name=st.name, state=st.state, fps=round(st.fps, 2), last_frame_time=st.last_frame_time,
            last_frame_age_s=None if st.last_frame_time is None else round(now - st.last_frame_time, 4),
            frames=st.frames, failures=st.failures, last_error=st.last_error, detect_ms=round(st.detect_ms, 3),
            reprojection_error_px=ctx.service.rig[st.name].reprojection_error_px,
            pair_agreement_px=None if agreement is None else round(agreement, 4),
            calibration_suspect=st.name in s.suspect_cameras, residual_scale_px=s.residual_scales_px.get(st.name),
            detection=st.detection, host=st.host, clock_offset_s=st.clock_offset_s,
            clock_uncertainty_s=st.clock_uncertainty_s, lost_frames=st.lost_frames, late_frames=st.late_frames))
    return out


def health(s: ServiceStatus, now: float) -> Health:
    running = sum(c.state == "running" for c in s.cameras)
    age = None if s.last_set_time is None else now - s.last_set_time
    if not s.running or (age is not None and age > DOWN_AFTER_S):
        state = "down"
    elif age is None:
        state = "starting"
    elif running < len(s.cameras) or s.warnings:
        state = "degraded"
    else:
        state = "ok"
    # why, in words: each camera not running (0 of 3 running read "degraded" with no warning),
    # then the calibration's findings
    cameras = [f"camera {c.name}: {c.state}" + (f" ({c.last_error})" if c.last_error else "")
               for c in s.cameras if c.state != "running"]
    return Health(status=state, cameras_running=running, cameras_total=len(s.cameras), frame_sets=s.frame_sets,
                  last_frame_set_age_s=None if age is None else round(age, 4), warnings=cameras + list(s.warnings))


@router.get("/v1/health", response_model=Health,
            responses={503: {"model": Health, "description": "not measuring: starting (no frame set yet) or down"}})
def get_health(ctx: Ctx, response: Response) -> Health:
    h = health(ctx.service.status(), time.monotonic())
    if h.status in ("starting", "down"):  # a health check (Docker's, a load balancer's) sees it fail
        response.status_code = 503
    return h


@router.get("/v1/stats", response_model=Stats)
def get_stats(ctx: Ctx) -> Stats:
    s, hub = ctx.service.status(), ctx.hub
    return Stats(fps=round(s.fps, 2), frame_sets=s.frame_sets, latency_ms=s.latency_ms,
                 detect_latency_ms=s.detect_latency_ms, latency_window_s=s.latency_window_s,
                 dropped_frames=s.dropped_frames, sets_with_missing_cameras=s.sets_with_missing_cameras,
                 fuse_ms=round(s.fuse_ms, 3), ws_clients=len(hub.clients), ws_skipped_messages=hub.skipped,
                 ws_dropped_clients=hub.dropped_clients, uptime_s=round(time.monotonic() - ctx.started, 2))


@router.get("/metrics", response_class=PlainTextResponse)
def get_metrics(ctx: Ctx) -> PlainTextResponse:
    body, ctype = ctx.metrics.render()
    return PlainTextResponse(body, media_type=ctype)

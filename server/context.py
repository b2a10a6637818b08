"""What the routes share (AppContext, one per app, in app.state.ctx) and the dependencies
they take it through: the token check, the newest frame set, a known joint."""

from __future__ import annotations

import hmac
import time
from dataclasses import dataclass, field

from fastapi import HTTPException, Request, status
from starlette.requests import HTTPConnection

from server.metrics import Metrics
from server.schemas import RerunInfo
from server.state import PoseHistory, StreamHub
from tracker.io.config import ServerConfig
from tracker.io.poses import PosesFrame
from tracker.live.status import TrackingService


@dataclass
class AppContext:
    settings: ServerConfig
    service: TrackingService
    history: PoseHistory
    hub: StreamHub
    metrics: Metrics
    rerun: RerunInfo
    joint_names: list[str]
    started: float = field(default_factory=time.monotonic)
    newest_arm: PosesFrame | None = None  # the newest frame set with an arm fit

    def token_ok(self, given: str) -> bool:
        return self.settings.token is None or hmac.compare_digest(given.encode(), self.settings.token.encode())


def context(conn: HTTPConnection) -> AppContext:
    return conn.app.state.ctx


def check_token(request: Request) -> None:
    auth = request.headers.get("authorization", "")
    given = auth[7:] if auth.lower().startswith("bearer ") else ""
    if not context(request).token_ok(given):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


def latest(request: Request) -> PosesFrame:
    p = context(request).history.latest
    if p is None:
        raise HTTPException(503, "no frame set fused yet: the cameras are starting")
    return p


def known_joint(request: Request, name: str) -> str:
    names = context(request).joint_names
    if name not in names:
        raise HTTPException(404, f"unknown joint {name!r}; joints are {names}")
    return name

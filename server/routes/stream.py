"""/v1/stream: every frame set as it is fused, over a WebSocket."""

from __future__ import annotations

import asyncio
import base64
import binascii
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from server.context import context

MAX_CLIENT_MESSAGES_PER_S = 20
# Browsers cannot set headers on a WebSocket: the page offers the subprotocols
# "armtrack" (the one the server selects, so the token is never echoed) and
# "bearer.<token, base64url without padding>" (a subprotocol must be an HTTP token).
WS_SUBPROTOCOL = "armtrack"
WS_BEARER_PREFIX = "bearer."

router = APIRouter()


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


async def _refuse(ws: WebSocket, status: int, detail: str) -> None:
    """The handshake answered with an HTTP status and a JSON body saying why (a bare 403, as a
    close before accept gives, made a typo in a joint name look like a wrong token)."""
    await ws.send_denial_response(JSONResponse({"detail": detail}, status_code=status))


def _rate(text: str | None) -> float | None | str:
    """?max_rate_hz as a number, or the error's text (a str)."""
    if text is None:
        return None
    try:
        rate = float(text)
    except ValueError:
        return f"max_rate_hz: expected a number of frame sets per second, got {text!r}"
    return rate if 0 < rate <= 1000 else f"max_rate_hz: expected 0 < rate <= 1000, got {text}"


@router.websocket("/v1/stream")
async def stream(ws: WebSocket, joints: str | None = None, max_rate_hz: str | None = None):
    """Every frame set as it is fused. ?joints=a,b filters joints; ?max_rate_hz caps the rate.
    The token: an Authorization header, or (browsers) the subprotocols "armtrack" and
    "bearer.<token as base64url>". Refused handshakes answer 401 (token) or 400 (a query
    parameter) with {"detail": why}."""
    ctx = context(ws)
    protocols = ws.headers.get("sec-websocket-protocol", "")
    if ctx.settings.token is not None:
        auth = ws.headers.get("authorization", "")
        given = auth[7:] if auth.lower().startswith("bearer ") else token_from_subprotocols(protocols)
        if not ctx.token_ok(given):
            await _refuse(ws, 401, "missing or wrong bearer token")
            return
    sel = None
    if joints:
        sel = {j for j in joints.split(",") if j}
        unknown = sel - set(ctx.joint_names)
        if unknown:
            await _refuse(ws, 400, f"joints: no joint {', '.join(sorted(unknown))} in the scene; it has "
                                   f"{', '.join(ctx.joint_names)}")
            return
    rate = _rate(max_rate_hz)
    if isinstance(rate, str):
        await _refuse(ws, 400, rate)
        return
    max_rate_hz = rate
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

    tasks = [asyncio.create_task(ctx.hub.serve(ws, sel, max_rate_hz)), asyncio.create_task(reader())]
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

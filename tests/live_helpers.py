"""Helpers for tests that run the live service on loopback."""

from __future__ import annotations

import socket
import threading
import time

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerThread:
    """A real uvicorn serving the app on a loopback port, in a thread of this process."""

    def __init__(self, app, port: int):
        import uvicorn

        self.port = port
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        self.thread.start()
        wait_until(lambda: httpx.get(self.base + "/v1/health", timeout=1).json()["status"] in ("ok", "degraded"), 30)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(15)


def wait_until(pred, timeout_s: float, interval_s: float = 0.1):
    t0 = time.monotonic()
    last = None
    while time.monotonic() - t0 < timeout_s:
        try:
            v = pred()
            if v:
                return v
        except Exception as exc:  # noqa: BLE001 - server not up yet
            last = exc
        time.sleep(interval_s)
    raise AssertionError(f"condition not met within {timeout_s} s (last error: {last})")

"""A WebSocket client of the tests' own that keeps every frame set a server streams."""

from __future__ import annotations

import contextlib
import json
import threading

from websockets.sync.client import connect


class StreamLog:
    """Every frame set the server streams (no rate cap), by frame number, from a thread."""

    def __init__(self, port: int, headers: dict):
        self.by_frame: dict[int, dict] = {}
        self._stop = threading.Event()
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(connect(f"ws://127.0.0.1:{port}/v1/stream", additional_headers=headers,
                                                     open_timeout=10))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                p = json.loads(self._ws.recv(timeout=1))
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed at the end
                return
            self.by_frame[p["frame"]] = p

    def close(self):
        self._stop.set()
        self._stack.close()
        self._thread.join(5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

"""An MJPEG-over-HTTP camera on loopback (multipart/x-mixed-replace, as many IP cameras
and ESP32/webcam servers stream), serving pre-rendered frames as JPEG. Test helper.

Frame k is on view from t0 + k / fps (time.monotonic() seconds) and looped; every client
gets the frame on view at each tick. down(seconds) closes every connection and refuses new
ones for that long: an unplugged network camera.
"""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

BOUNDARY = "armtrackframe"


class MjpegCamera:
    def __init__(self, frames: list[np.ndarray], fps: float, quality: int = 90, path: str = "/stream.mjpg",
                 t0: float | None = None):
        """frames: (H, W) uint8 images, JPEG-encoded once here (quality 0-100); t0: when frame 0
        goes on view (monotonic seconds; default now)."""
        self.jpegs = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes() for f in frames]
        self.fps = fps
        self.path = path
        self.t0 = time.monotonic() if t0 is None else t0
        self.frames_sent = 0
        self._down_until = 0.0
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}{self.path}"

    def _handler(self):
        cam = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def log_message(self, *args):  # quiet: the test reads the armtrack side
                pass

            def do_GET(self):
                if self.path != cam.path:
                    self.send_error(404)
                    return
                if cam.is_down():
                    self.send_error(503, "camera unplugged")
                    return
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                k = int((time.monotonic() - cam.t0) * cam.fps)
                try:
                    while not cam.is_down():
                        k += 1
                        delay = cam.t0 + k / cam.fps - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        else:
                            k = int((time.monotonic() - cam.t0) * cam.fps)
                        jpg = cam.jpegs[k % len(cam.jpegs)]
                        self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                         f"Content-Length: {len(jpg)}\r\n\r\n".encode() + jpg + b"\r\n")
                        self.wfile.flush()
                        cam.frames_sent += 1
                except (BrokenPipeError, ConnectionResetError):
                    return
                self.connection.shutdown(socket.SHUT_RDWR)  # unplugged: the client sees the stream end

        return Handler

    def is_down(self) -> bool:
        return time.monotonic() < self._down_until

    def down(self, seconds: float) -> None:
        self._down_until = time.monotonic() + seconds

    def __enter__(self):
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._server.shutdown()
        self._server.server_close()

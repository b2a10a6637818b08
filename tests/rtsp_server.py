"""A real RTSP server on loopback (GStreamer's gst-rtsp-server), one H.264 stream per camera,
fed with pre-rendered grey frames: what an IP camera serves. Test helper, not product code.

Run with the system Python that has GStreamer's introspection bindings (Debian:
python3-gi, gir1.2-gst-rtsp-server-1.0, gstreamer1.0-plugins-{base,good,ugly}):

    /usr/bin/python3 tests/rtsp_server.py --port 8554 --fps 10 --size 1280x720 \
        --mount cam0=/tmp/cam0.raw --mount cam1=/tmp/cam1.raw

Each .raw file holds N frames of W*H bytes (GRAY8), played in a loop. Frame k of every
stream is on view from t0 + k / fps (t0: CLOCK_MONOTONIC seconds, the clock of Python's
time.monotonic() in every process), so a client can tell which frame it was sent from its
arrival time. The streams are free-running: each client's media pushes frames on its own
timer from the moment it connects.

Prints one JSON line {"port": ..., "t0": ..., "mounts": [...]} once serving. Standard input
takes commands, one a line: `pause NAME SECONDS` (that stream sends nothing for that long,
the connection stays open: a stalled camera), `quit`.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402


class Stream:
    """One camera's frames and its pause state."""

    def __init__(self, name: str, path: str, width: int, height: int):
        data = open(path, "rb").read()
        size = width * height
        if len(data) % size or not data:
            raise SystemExit(f"{path}: {len(data)} bytes is not a whole number of {width}x{height} GRAY8 frames")
        self.name = name
        self.frames = [data[i:i + size] for i in range(0, len(data), size)]
        self.paused_until = 0.0


def pusher(appsrc, stream: Stream, fps: float, t0: float) -> None:
    """Push the frame on view at each tick until the media goes away."""
    k = int((time.monotonic() - t0) * fps)
    while True:
        k += 1
        delay = t0 + k / fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            k = int((time.monotonic() - t0) * fps)  # behind: the current frame, as a camera would
        if time.monotonic() < stream.paused_until:
            continue
        buf = Gst.Buffer.new_wrapped(stream.frames[k % len(stream.frames)])
        if appsrc.emit("push-buffer", buf) != Gst.FlowReturn.OK:
            return  # the client went away (flushing) or the pipeline stopped


class Factory(GstRtspServer.RTSPMediaFactory):
    def __init__(self, stream: Stream, width: int, height: int, fps: float, t0: float, quantizer: int):
        super().__init__()
        self.stream, self.fps, self.t0 = stream, fps, t0
        self.launch = (
            f"( appsrc name=src is-live=true do-timestamp=true format=time block=false min-latency={int(1e9 / fps)} "
            f"caps=video/x-raw,format=GRAY8,width={width},height={height},framerate={round(fps)}/1 "
            f"! videoconvert ! video/x-raw,format=I420 "
            f"! x264enc tune=zerolatency speed-preset=ultrafast pass=quant quantizer={quantizer} threads=1 sliced-threads=false "
            f"key-int-max={max(round(fps), 1)} "
            f"! rtph264pay name=pay0 pt=96 config-interval=-1 mtu=60000 )")
        self.set_shared(True)
        self.set_latency(0)
        self.connect("media-configure", self._configure)

    def do_create_element(self, url):
        return Gst.parse_launch(self.launch)

    def _configure(self, factory, media):
        src = media.get_element().get_by_name("src")
        threading.Thread(target=pusher, args=(src, self.stream, self.fps, self.t0), daemon=True).start()


def commands(streams: dict[str, Stream], loop: GLib.MainLoop) -> None:
    for line in sys.stdin:
        parts = line.split()
        if parts[:1] == ["pause"] and len(parts) == 3 and parts[1] in streams:
            streams[parts[1]].paused_until = time.monotonic() + float(parts[2])
            print(json.dumps({"paused": parts[1], "seconds": float(parts[2])}), flush=True)
        elif parts[:1] == ["quit"]:
            break
    loop.quit()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--size", default="1280x720", help="WxH of the frames")
    ap.add_argument("--quantizer", type=int, default=18, help="x264 quality (lower: better, larger)")
    ap.add_argument("--mount", action="append", required=True, help="NAME=FILE.raw, served at /NAME")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    Gst.init(None)
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(str(a.port))
    t0 = time.monotonic()
    streams = {}
    for m in a.mount:
        name, path = m.split("=", 1)
        streams[name] = Stream(name, path, w, h)
        server.get_mount_points().add_factory(f"/{name}", Factory(streams[name], w, h, a.fps, t0, a.quantizer))
    if server.attach(None) == 0:
        raise SystemExit(f"RTSP server: cannot listen on 127.0.0.1:{a.port}")
    loop = GLib.MainLoop()
    threading.Thread(target=commands, args=(streams, loop), daemon=True).start()
    print(json.dumps({"port": a.port, "t0": t0, "mounts": sorted(streams)}), flush=True)
    loop.run()


if __name__ == "__main__":
    main()

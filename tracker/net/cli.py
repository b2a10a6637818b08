"""`armtrack camera`: run this computer's cameras as a camera host publishing over Zenoh."""

from __future__ import annotations

import argparse
import logging
import threading
import time

from tracker.live.signals import stop_on_signals

log = logging.getLogger("armtrack.net")


def run_camera_host(cfg, cameras: list[str] | None, duration_s: float | None = None,
                    epoch: float | None = None, roi_tracking: bool = True) -> int:
    from tracker.net.host import CameraHost

    host = CameraHost(cfg, cameras, epoch=epoch, roi_tracking=roi_tracking)
    with stop_on_signals() as done:
        _publish_until_stopped(cfg, host, done, duration_s)
    print("camera host stopped", flush=True)
    return 0


def _publish_until_stopped(cfg, host, done: threading.Event, duration_s: float | None) -> None:
    try:
        host.start()
        for name in host.cameras:
            print(f"camera {name}: publishing on armtrack/{cfg.zenoh.rig}/camera/{name}/detections", flush=True)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not done.is_set() and (t_end is None or time.monotonic() < t_end):
            done.wait(0.2)
    finally:
        host.stop()


def cmd_camera(a: argparse.Namespace) -> int:
    from tracker.io.config import load_config

    cfg = load_config(a.config)
    return run_camera_host(cfg, a.camera or None, a.duration, a.epoch, roi_tracking=not a.no_roi)


def register(sub) -> None:
    c = sub.add_parser("camera", help="run this computer's cameras (capture + detection) and publish their "
                                      "detections over Zenoh to a fusion node (`armtrack serve`)")
    c.add_argument("--config", required=True, help="config YAML: cameras (local sources), scene, detector, zenoh")
    c.add_argument("--camera", action="append", metavar="NAME", help="run only this camera of the config (repeat)")
    c.add_argument("--duration", type=float, help="stop after this many seconds")
    c.add_argument("--epoch", type=float, metavar="MONOTONIC_S",
                   help="recorded (file) sources play their frame 0 at this CLOCK_MONOTONIC time, seconds: give "
                        "the hosts of one machine the same value to play one recording together (default: now)")
    c.add_argument("--no-roi", action="store_true", help="detect tags in whole frames (no ROI tracking)")
    c.set_defaults(func=cmd_camera)

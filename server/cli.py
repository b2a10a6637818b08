"""`armtrack serve`, `armtrack demo` and `armtrack watch` (registered through the
armtrack.commands entry point)."""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import socket
import sys
import time
from pathlib import Path

from server.run import run_service
from tracker.errors import ConfigError

log = logging.getLogger("armtrack.server")


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _bindable(host: str, port: int) -> int | None:
    """The port bound (port 0: one the system chose) as uvicorn binds it, or None when taken."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: a port in TIME_WAIT is free
        try:
            s.bind((host, port))
            return s.getsockname()[1]
        except OSError:
            return None


def _free_port(host: str, preferred: int) -> int:
    port = _bindable(host, preferred) or _bindable(host, 0)
    if port is None:
        raise ConfigError(f"no free port on {host}")
    return port


def _check_port(a, host: str, port: int) -> None:
    """A port the user asked for (--port, or server.port of the config) that is taken: one line."""
    if _bindable(host, port) is None:
        where = f"--port {port}" if a.port is not None else f"{a.config}: server.port {port}"
        raise ConfigError(f"{where}: already in use on {host} (another armtrack serving?); give another port")


def _settings_from(a, cfg):
    from server.app import server_settings

    s = server_settings(cfg.server)
    upd = {}
    if a.host:
        upd["host"] = a.host
    if a.port is not None:
        upd["port"] = a.port
    s = s.model_copy(update=upd)
    if not _is_loopback(s.host) and not s.token:
        log.warning("serving on %s without a token: anyone on the network can read the arm's positions; "
                    "set server.token or ARMTRACK_TOKEN", s.host)
    return s


def cmd_serve(a: argparse.Namespace) -> int:
    from tracker.io.config import load_config

    cfg = load_config(a.config)
    settings = _settings_from(a, cfg)
    _check_port(a, settings.host, settings.port)

    def banner(s):
        print(f"ArmTrack serving on http://{s.host}:{s.port}  (live page /, REST /v1/joints, WebSocket /v1/stream, "
              f"docs /docs, metrics /metrics)")

    return run_service(cfg, settings, record=a.record, record_frames=a.record_frames, rerun_mode=a.rerun[0],
                       rerun_target=a.rerun[1], duration_s=a.duration, banner=banner, rerun_images=a.rerun_images,
                       sim_cache=not a.no_cache, cache_dir=a.cache_dir, frame_sets=a.frame_sets,
                       rerun_max_bytes=_max_bytes(a))


def cmd_demo(a: argparse.Namespace) -> int:
    from tracker.io.config import ArmtrackConfig, load_config
    from tracker.sim.settings import default_sim_settings

    cfg_path = Path(a.config) if a.config else Path("configs/sim.yaml")
    cfg = load_config(cfg_path) if cfg_path.is_file() else ArmtrackConfig(sim=default_sim_settings())
    if cfg.sim is None:
        raise ConfigError(f"{cfg_path}: the demo needs a 'sim' block")
    settings = _settings_from(a, cfg)
    if a.port is not None:  # asked for: that port or a clear error
        _check_port(a, settings.host, settings.port)
    else:  # the default one taken (another demo): any free one, printed in the banner
        settings = settings.model_copy(update={"port": _free_port(settings.host, settings.port)})
    rrd = Path(a.rerun[1] or "out/demo.rrd") if a.rerun[0] == "save" else None
    if rrd is not None:
        rrd.parent.mkdir(parents=True, exist_ok=True)

    def banner(s):
        base = f"http://{s.host}:{s.port}"
        print("ArmTrack demo: three simulated cameras, live.")
        print(f"  live page:    {base}/")
        print(f"  joints now:   {base}/v1/joints        (curl {base}/v1/joints)")
        print(f"  live stream:  armtrack watch ws://{s.host}:{s.port}/v1/stream")
        print(f"  API docs:     {base}/docs     cameras: {base}/v1/cameras     stats: {base}/v1/stats")
        if rrd is not None:
            print(f"  3D recording: {rrd} (open it with: rerun {rrd})")
        print("  Ctrl-C stops.")

    return run_service(cfg, settings, record=a.record, rerun_mode=a.rerun[0],
                       rerun_target=str(rrd) if rrd is not None else a.rerun[1], duration_s=a.duration, banner=banner,
                       rerun_images=a.rerun_images, sim_cache=not a.no_cache, cache_dir=a.cache_dir,
                       frame_sets=a.frame_sets, rerun_max_bytes=_max_bytes(a))


def _max_bytes(a) -> int | None:
    if a.rerun_max_mb is None or a.rerun[0] != "save":
        return None
    if not a.rerun_max_mb > 0:
        raise ConfigError(f"--rerun-max-mb: expected a positive size in MB, got {a.rerun_max_mb}")
    return int(a.rerun_max_mb * 1e6)


def cmd_watch(a: argparse.Namespace) -> int:
    from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
    from websockets.sync.client import connect

    headers = {"Authorization": f"Bearer {a.token}"} if a.token else None
    url = a.url
    try:
        ws = connect(url, additional_headers=headers, open_timeout=5)
    except InvalidStatus as exc:  # refused: the server's reason, from its body
        r = exc.response
        try:
            why = json.loads(r.body)["detail"]
        except (ValueError, KeyError, TypeError):
            why = (r.body or b"").decode(errors="replace").strip() or r.reason_phrase
        raise ConfigError(f"{url}: refused, HTTP {r.status_code}: {why}") from None
    except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
        raise ConfigError(f"cannot connect to {url}: {exc}") from None
    tty = sys.stdout.isatty()
    n = 0
    t0 = time.monotonic()
    try:
        with ws:
            while a.count is None or n < a.count:
                p = json.loads(ws.recv(timeout=10))
                n += 1
                rate = n / max(time.monotonic() - t0, 1e-9)
                lines = [f"frame {p['frame']}  t={p['timestamp']:.3f} s  ({rate:.1f} msg/s)",
                         f"{'joint':<10} {'x mm':>9} {'y mm':>9} {'z mm':>9}  {'method':<17} {'err px':>6}  views"]
                for j in p["joints"]:
                    x, y, z = (1000 * v for v in j["position_m"])
                    lines.append(f"{j['name']:<10} {x:9.2f} {y:9.2f} {z:9.2f}  {j['method']:<17} "
                                 f"{j['reprojection_error_px']:6.3f}  {','.join(j['views'])}")
                if p.get("missing_cameras"):
                    lines.append(f"missing cameras: {', '.join(p['missing_cameras'])}")
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
                else:
                    sys.stdout.write("\n".join(lines) + "\n")
                sys.stdout.flush()
    except ConnectionClosed as exc:
        print(f"stream closed: {exc}", file=sys.stderr)
        return 1
    except TimeoutError:
        print("no frame set for 10 s", file=sys.stderr)
        return 1
    return 0


def _rerun_arg(values: list[str]) -> tuple[str, str | None]:
    return values[0], (values[1] if len(values) > 1 else None)


def register(sub: argparse._SubParsersAction) -> None:
    def add_common(p, default_rerun):
        p.add_argument("--host", help="bind address (default 127.0.0.1, or server.host / ARMTRACK_HOST)")
        p.add_argument("--port", type=int, help="port (default 8000, or server.port / ARMTRACK_PORT)")
        p.add_argument("--record", help="record detections and poses to this folder (replayable)")
        p.add_argument("--duration", type=float, help="stop after this many seconds")
        p.add_argument("--frame-sets", type=int, metavar="N", help="stop after N frame sets have been fused")
        p.add_argument("--rerun", nargs="+", default=default_rerun, metavar="MODE",
                       help="off | spawn | connect URL | save FILE.rrd | web [GRPC_PORT:WEB_PORT] (default 9876:9090)")
        p.add_argument("--rerun-images", action="store_true",
                       help="also log the camera images to Rerun (downscaled JPEG; off by default for speed)")
        p.add_argument("--rerun-max-mb", type=float, default=200.0 if default_rerun[0] == "save" else None,
                       metavar="MB", help="--rerun save: once the file is this large, rename it FILE.1.rrd and "
                       "start FILE again (disk use under ~2x; default " +
                       ("200 MB for the demo" if default_rerun[0] == "save" else "none: it grows") + ")")
        p.add_argument("--cache-dir", help="where simulated cameras' rendered frames are kept between runs (default "
                                            "$ARMTRACK_CACHE_DIR, else $XDG_CACHE_HOME/armtrack or ~/.cache/armtrack)")
        p.add_argument("--no-cache", action="store_true", help="render simulated cameras' frames afresh, keep nothing")

    s = sub.add_parser("serve", help="run cameras -> tracking -> REST/WebSocket server")
    s.add_argument("--config", required=True, help="config YAML (cameras, rig, scene, server)")
    s.add_argument("--record-frames", action="store_true", help="also record the camera images (large)")
    add_common(s, ["off"])
    s.set_defaults(func=lambda a: cmd_serve(_fix_rerun(a)))

    d = sub.add_parser("demo", help="the simulated three-camera rig, live: server + Rerun recording")
    d.add_argument("--config", help="config with a sim block (default configs/sim.yaml)")
    add_common(d, ["save", "out/demo.rrd"])
    d.set_defaults(func=lambda a: cmd_demo(_fix_rerun(a)))

    w = sub.add_parser("watch", help="print the live joints table of a server's WebSocket stream")
    w.add_argument("url", help="e.g. ws://127.0.0.1:8000/v1/stream")
    w.add_argument("--token", help="bearer token, when the server requires one")
    w.add_argument("--count", type=int, help="exit after this many frame sets")
    w.set_defaults(func=cmd_watch)


def _fix_rerun(a):
    modes = ("off", "spawn", "connect", "save", "web")
    if a.rerun[0] not in modes:
        raise ConfigError(f"--rerun: expected one of {', '.join(modes)}, got {a.rerun[0]!r}")
    if a.rerun[0] == "save" and len(a.rerun) < 2:
        raise ConfigError("--rerun save: give the file, e.g. --rerun save out/session.rrd")
    a.rerun = _rerun_arg(a.rerun)
    return a

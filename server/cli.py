"""`armtrack serve`, `armtrack demo` and `armtrack watch` (registered through the
armtrack.commands entry point)."""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from tracker.errors import ConfigError

log = logging.getLogger("armtrack.server")


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _free_port(host: str, preferred: int) -> int:
    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
                return s.getsockname()[1]
            except OSError:
                continue
    raise ConfigError(f"no free port on {host}")


def status_line(pipeline) -> str:
    s = pipeline.stats
    lat = s.latency_ms()
    cams = pipeline.camera_status()
    running = sum(c.state == "running" for c in cams.values())
    latest = pipeline.latest.get(0, timeout=0)[0]
    n_joints = len(latest[1].joints) if latest else 0
    total = len(pipeline.tracker.scene.joints)
    bad, whole_rig = pipeline.tracker.calibration_check.suspects()
    calib = " | calibration suspect: " + ("the whole rig" if whole_rig else ", ".join(bad)) if bad or whole_rig else ""
    return (f"{s.frame_sets} frame sets | {s.fps():5.1f} sets/s | latency p50 {lat.get('p50_ms', 0):5.1f} ms "
            f"p99 {lat.get('p99_ms', 0):5.1f} ms | joints {n_joints}/{total} | cameras {running}/{len(cams)} running"
            f"{calib}")


def _status_thread(pipeline, stop: threading.Event, interval_s: float = 1.0) -> threading.Thread:
    tty = sys.stdout.isatty()

    def run():
        while not stop.wait(interval_s):
            line = status_line(pipeline)
            if tty:
                sys.stdout.write("\r" + line + " " * 4)
            else:
                sys.stdout.write(line + "\n")
            sys.stdout.flush()

    t = threading.Thread(target=run, name="status", daemon=True)
    t.start()
    return t


def _make_server_class():
    import contextlib
    import signal

    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn re-raises SIGINT/SIGTERM after its shutdown, so the process would end by
        the signal; we want the sinks closed and exit code 0: our handlers ask it to exit."""

        @contextlib.contextmanager
        def capture_signals(self):
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

            def stop(signum, frame):
                self.should_exit = True

            for s in old:
                signal.signal(s, stop)
            try:
                yield
            finally:
                for s, h in old.items():
                    signal.signal(s, h)

    return Server


def _Server(config):
    return _make_server_class()(config)


@contextlib.contextmanager
def _signals_interrupt():
    """SIGTERM raises KeyboardInterrupt, as SIGINT does, until the server takes the signals
    over: a service stopped while it sets up closes what it opened (the default action would
    end the process there, leaving the simulated trigger's semaphores to the resource
    tracker, which then warns of them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_service(cfg, settings, *, record: str | None = None, record_frames: bool = False, rerun_mode: str = "off",
                rerun_target: str | None = None, duration_s: float | None = None, progress: bool = True,
                banner=None, rerun_images: bool = False, sim_cache: bool = True, cache_dir: str | None = None,
                frame_sets: int | None = None) -> int:
    """Cameras -> tracking -> server (+ recorder, + Rerun) until SIGINT/SIGTERM, duration_s
    or frame_sets fused. Simulated cameras' frames come from the frame cache
    (tracker/sim/cache.py) unless sim_cache is False."""
    from tracker.live.service import build_pipeline

    keep_images = record_frames or (rerun_mode != "off" and rerun_images)
    if rerun_mode != "off":
        from tracker.io.rerun_log import check_target

        check_target(rerun_mode, rerun_target)  # before minutes of set-up, not after
    pipeline = rr_logger = rec = None
    started = interrupted = False
    stop = threading.Event()
    try:
        with _signals_interrupt():  # until the server (or the loop below it) takes SIGINT/SIGTERM over
            sim_images = None
            if sim_cache and cfg.sim is not None and (not cfg.cameras or any(c.source == "sim" for c in cfg.cameras.values())):
                from tracker.sim.cache import cached_sim_frames

                sim_images = cached_sim_frames(cfg.sim, cache_dir=cache_dir, progress=progress)
            pipeline, world = build_pipeline(cfg, progress=progress, keep_images=keep_images, sim_images=sim_images)
            if record:
                from tracker.io.recorder import Recorder

                rec = Recorder(record, pipeline.tracker.rig, pipeline.tracker.scene, frames=record_frames)
                pipeline.add_sink(rec)
            if rerun_mode != "off":
                from tracker.io.rerun_live import LiveRerun

                # live: per-camera 2D overlays, trajectories and triads at every 4th frame set keep Rerun cheap
                rr_logger = LiveRerun(pipeline.tracker.rig, pipeline.tracker.scene, rerun_mode, rerun_target,
                                      sim_settings=world.sim if world is not None else None, camera_every=4,
                                      images=rerun_images)
                rr_logger.attach(pipeline)
            from server.app import RerunInfo

            rerun_info = RerunInfo(**rr_logger.endpoints) if rr_logger is not None else RerunInfo(mode="off")

            def full_banner(settings):
                if banner:
                    banner(settings)
                if rerun_info.viewer_url:
                    print(f"  Rerun web viewer: {rerun_info.viewer_url}")

            started = True
            if settings.process:
                _serve_from_process(settings, pipeline, stop, full_banner, duration_s, rerun_info, frame_sets)
            else:
                _serve_in_process(settings, pipeline, stop, full_banner, duration_s, rerun_info, frame_sets)
    except KeyboardInterrupt:
        interrupted = True  # stopped (Ctrl-C, SIGTERM) before the server took the signals over
    finally:
        stop.set()
        # what was opened is closed in every case (a started pipeline is stopped by whoever started it)
        if pipeline is not None and not pipeline.running and pipeline.sim is not None:
            pipeline.sim.close()
        if rr_logger is not None:
            rr_logger.close()
        if rec is not None:
            rec.close()
            if started:
                print(f"\nrecording: {rec.count} frame sets in {record}/ (replay: armtrack track --replay {record} "
                      f"--out poses.jsonl)")
    print("\nstopped while starting" if interrupted else "\nstopped cleanly")
    return 0


def _serve_in_process(settings, pipeline, stop: threading.Event, banner, duration_s: float | None,
                      rerun_info=None, frame_sets: int | None = None) -> None:
    """uvicorn in this process: the app's lifespan starts and stops the pipeline."""
    import uvicorn

    from server.app import create_app

    app = create_app(settings, pipeline, rerun=rerun_info)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
                            timeout_graceful_shutdown=3)
    server = _Server(config)
    if banner:
        banner(settings)
    _status_thread(pipeline, stop)
    if frame_sets is not None:  # added after the recorder and Rerun: the last set is in both
        pipeline.add_sink(lambda fs, poses, images: pipeline.stats.frame_sets >= frame_sets
                          and setattr(server, "should_exit", True))
    timer = None
    if duration_s is not None:
        timer = threading.Timer(duration_s, lambda: setattr(server, "should_exit", True))
        timer.daemon = True  # stopped earlier by a signal: not waited for
        timer.start()
    try:
        server.run()
    finally:
        if timer is not None:
            timer.cancel()


def _serve_from_process(settings, pipeline, stop: threading.Event, banner, duration_s: float | None,
                        rerun_info=None, frame_sets: int | None = None) -> None:
    """The server in a process of its own (server/process.py); this process tracks until
    SIGINT/SIGTERM, the duration, or the server's end."""
    import signal

    from server.process import ServerProcess

    srv = ServerProcess(settings, pipeline, log_level=logging.getLogger().getEffectiveLevel(), rerun=rerun_info)
    srv.launch()  # the server starts while the cameras do
    done = threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda signum, frame: done.set())
    try:
        pipeline.start()
        try:
            srv.wait_ready()
        except RuntimeError as exc:
            raise ConfigError(str(exc)) from None
        log.info("tracking started: %d cameras", len(pipeline.workers))
        if banner:
            banner(settings)
        _status_thread(pipeline, stop)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while (not done.is_set() and srv.alive and (t_end is None or time.monotonic() < t_end)
               and (frame_sets is None or pipeline.stats.frame_sets < frame_sets)):
            done.wait(0.2)
        if not srv.alive and not done.is_set() and (t_end is None or time.monotonic() < t_end):
            log.error("the server process ended (exit code %s); stopping", srv.proc.exitcode)
    finally:
        srv.stop()
        pipeline.stop()
        log.info("tracking stopped")
        for sig, handler in old.items():
            signal.signal(sig, handler)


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

    def banner(s):
        print(f"ArmTrack serving on http://{s.host}:{s.port}  (live page /, REST /v1/joints, WebSocket /v1/stream, "
              f"docs /docs, metrics /metrics)")

    return run_service(cfg, settings, record=a.record, record_frames=a.record_frames, rerun_mode=a.rerun[0],
                       rerun_target=a.rerun[1], duration_s=a.duration, banner=banner, rerun_images=a.rerun_images,
                       sim_cache=not a.no_cache, cache_dir=a.cache_dir, frame_sets=a.frame_sets)


def cmd_demo(a: argparse.Namespace) -> int:
    from tracker.io.config import ArmtrackConfig, default_sim_settings, load_config

    cfg_path = Path(a.config) if a.config else Path("configs/sim.yaml")
    cfg = load_config(cfg_path) if cfg_path.is_file() else ArmtrackConfig(sim=default_sim_settings())
    if cfg.sim is None:
        raise ConfigError(f"{cfg_path}: the demo needs a 'sim' block")
    settings = _settings_from(a, cfg)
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
                       frame_sets=a.frame_sets)


def cmd_watch(a: argparse.Namespace) -> int:
    from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
    from websockets.sync.client import connect

    headers = {"Authorization": f"Bearer {a.token}"} if a.token else None
    url = a.url
    try:
        ws = connect(url, additional_headers=headers, open_timeout=5)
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

"""Running the service: cameras -> tracking -> server (+ recorder, + Rerun) until a signal,
a duration or a number of frame sets; the server either in this process (uvicorn beside
the tracking loop) or in a process of its own (server/process.py). The commands that
call it are in server/cli.py."""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time

from tracker.errors import ConfigError
from tracker.live.signals import stop_on_signals

log = logging.getLogger("armtrack.server")


def status_line(pipeline) -> str:
    s = pipeline.status()
    lat = s.latency_ms
    running = sum(c.state == "running" for c in s.cameras)
    latest = pipeline.latest.get(0, timeout=0)[0]
    n_joints = len(latest[1].joints) if latest else 0
    total = len(pipeline.scene.joints)
    bad, whole_rig = s.suspect_cameras, s.whole_rig_suspect
    calib = " | calibration suspect: " + ("the whole rig" if whole_rig else ", ".join(bad)) if bad or whole_rig else ""
    return (f"{s.frame_sets} frame sets | {s.fps:5.1f} sets/s | latency p50 {lat.get('p50_ms', 0):5.1f} ms "
            f"p99 {lat.get('p99_ms', 0):5.1f} ms | joints {n_joints}/{total} | cameras {running}/{len(s.cameras)} "
            f"running{calib}")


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
                frame_sets: int | None = None, rerun_max_bytes: int | None = None) -> int:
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
                                      images=rerun_images, max_bytes=rerun_max_bytes)
                rr_logger.attach(pipeline)
            from server.schemas import RerunInfo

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
    from server.uvicorn_server import Server

    app = create_app(settings, pipeline, rerun=rerun_info)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
                            timeout_graceful_shutdown=3)
    server = Server(config)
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
    from server.process import ServerProcess

    srv = ServerProcess(settings, pipeline, log_level=logging.getLogger().getEffectiveLevel(), rerun=rerun_info)
    srv.launch()  # the server starts while the cameras do
    with stop_on_signals() as done:
        _track_until_stopped(settings, pipeline, srv, stop, done, banner, duration_s, frame_sets)


def _track_until_stopped(settings, pipeline, srv, stop: threading.Event, done: threading.Event, banner,
                         duration_s: float | None, frame_sets: int | None) -> None:
    try:
        pipeline.start()
        try:
            srv.wait_ready()
        except RuntimeError as exc:
            raise ConfigError(str(exc)) from None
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

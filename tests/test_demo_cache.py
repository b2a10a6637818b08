"""The demo in seconds: the simulator's rendered frames are kept in a cache folder between
runs (tracker/sim/cache.py), written atomically; and a normal demo run says what it does in
a person's words, with no warning or traceback from the runtime."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import yaml

from tracker.sim.settings import default_sim_settings
from tracker.sim.cache import cached_sim_frames, frames_key
from tracker.sim.live import FramesFile, prerender
from tracker.sim.scene import SimWorld

BIN = Path(sys.executable).parent / "armtrack"
REPO = Path(__file__).resolve().parents[1]
SIM = default_sim_settings(frames=3, seed=11)


def test_frames_are_rendered_once_then_read_back_bit_identical(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="armtrack.sim.cache")
    first = cached_sim_frames(SIM, cache_dir=tmp_path, progress=False)
    assert "one-time" in caplog.text and "read from the cache" not in caplog.text
    caplog.clear()
    again = cached_sim_frames(SIM, cache_dir=tmp_path, progress=False)
    assert "read from the cache" in caplog.text and "rendering" not in caplog.text
    fresh = prerender(SimWorld(SIM), progress=False)
    for cam, imgs in fresh.items():
        assert isinstance(again[cam], FramesFile) and len(again[cam]) == len(imgs) == SIM.frames
        for k, img in enumerate(imgs):
            assert np.array_equal(again[cam][k], img) and np.array_equal(first[cam][k], img)
    # another sim config is another entry
    assert frames_key(SIM, 3) != frames_key(SIM.model_copy(update={"seed": 12}), 3)
    assert frames_key(SIM, 3) != frames_key(SIM, 2)


def test_a_half_written_entry_is_never_used(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="armtrack.sim.cache")
    sim = SIM.model_copy(update={"frames": 1})
    entry = tmp_path / "sim-frames" / frames_key(sim, 1)
    entry.mkdir(parents=True)
    # what a crash in the middle of a write would leave if it wrote in place: a truncated array, no manifest
    good = prerender(SimWorld(sim), progress=False)
    np.save(entry / "cam0.npy", np.stack(good["cam0"]))
    (entry / "cam0.npy").write_bytes((entry / "cam0.npy").read_bytes()[:5000])
    frames = cached_sim_frames(sim, cache_dir=tmp_path, progress=False)
    assert "one-time" in caplog.text
    assert all(np.array_equal(frames[c][0], good[c][0]) for c in good)
    # and one with a manifest whose arrays do not match what it says
    (entry / "cam1.npy").write_bytes(b"")
    caplog.clear()
    frames = cached_sim_frames(sim, cache_dir=tmp_path, progress=False)
    assert "one-time" in caplog.text and np.array_equal(frames["cam1"][0], good["cam1"][0])
    assert not [p for p in entry.parent.iterdir() if p.name.startswith(".")], "temporary folder left behind"


def _demo(cfg: Path, cache: Path, tmp_path: Path, port: int) -> tuple[subprocess.CompletedProcess, float | None]:
    """Run the demo as a user does; (result, seconds from start until the server answered)."""
    t0 = time.monotonic()
    out, err = open(tmp_path / f"demo{port}.out", "w+"), open(tmp_path / f"demo{port}.err", "w+")
    proc = subprocess.Popen([str(BIN), "demo", "--config", str(cfg), "--duration", "5", "--port", str(port),
                             "--cache-dir", str(cache), "--rerun", "save", str(tmp_path / f"demo{port}.rrd")],
                            stdout=out, stderr=err, cwd=tmp_path)
    answered = None
    while proc.poll() is None and time.monotonic() - t0 < 240:
        if answered is None:
            try:
                httpx.get(f"http://127.0.0.1:{port}/v1/health", timeout=1)
                answered = time.monotonic() - t0
            except httpx.HTTPError:
                pass
        time.sleep(0.1)
    if proc.poll() is None:
        proc.kill()
    proc.wait(30)
    out.seek(0), err.seek(0)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read()), answered


def _assert_plain(stderr: str) -> None:
    """No warning, traceback or runtime noise; log lines in words (no logger names, levels)."""
    lines = [x for x in stderr.replace("\r", "\n").splitlines() if x.strip() and not x.startswith("rendering simulated")]
    for bad in ("Traceback", "Warning", "warning:", "resource_tracker", "leaked", "error"):
        assert bad not in stderr, f"{bad!r} in stderr:\n{stderr}"
    for line in lines:
        assert not re.match(r"^(INFO|DEBUG|WARNING|ERROR)\b", line) and "armtrack." not in line, line


def test_second_demo_reads_the_cache_and_both_runs_are_quiet(tmp_path):
    from live_helpers import free_port

    d = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    d["sim"]["frames"] = 8
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(d))
    cache = tmp_path / "cache"
    first, t_first = _demo(cfg, cache, tmp_path, free_port())
    assert first.returncode == 0, first.stdout + first.stderr
    assert "one-time step" in first.stderr and "rendering simulated frames" in first.stderr
    second, t_second = _demo(cfg, cache, tmp_path, free_port())
    assert second.returncode == 0, second.stdout + second.stderr
    assert "read from the cache" in second.stderr and "rendering" not in second.stderr
    for r in (first, second):
        _assert_plain(r.stderr)
        assert "tracking started: 3 cameras" in r.stderr and "stopped cleanly" in r.stdout
        assert re.search(r"\d+ frame sets \| +[\d.]+ sets/s", r.stdout), r.stdout
    print(f"demo answered after {t_first:.1f} s (rendering 8 frame sets), then {t_second:.1f} s (from the cache)")


def test_stopped_while_it_starts_it_closes_what_it_opened(tmp_path):
    """SIGTERM while the service sets up (the simulated trigger's semaphores exist, the
    server has not taken the signals over yet) ends it cleanly: no leaked-semaphore warning."""
    import signal

    d = yaml.safe_load((REPO / "configs" / "sim.yaml").read_text())
    d["sim"]["frames"] = 2
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(yaml.safe_dump(d))
    err = open(tmp_path / "err", "w+")
    proc = subprocess.Popen([str(BIN), "demo", "--config", str(cfg), "--duration", "30", "--port", "0",
                             "--cache-dir", str(tmp_path / "cache"), "--rerun", "save", str(tmp_path / "d.rrd")],
                            stdout=subprocess.PIPE, stderr=err, text=True, cwd=tmp_path)
    try:
        t0 = time.monotonic()
        while "2/2" not in (tmp_path / "err").read_text() and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)  # rendered: building the cameras and their trigger, the Rerun process
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    err.seek(0)
    stderr = err.read()
    assert proc.returncode == 0, stderr
    assert "stopped while starting" in out, out
    _assert_plain(stderr)

"""The simulator's rendered frames, kept between runs: `armtrack demo` renders 120 frame sets
(~45 s on 2 cores) the first time and reads them back in a fraction of a second after.

An entry is one folder per key, `<root>/sim-frames/<key>/` with `<camera>.npy` (N, H, W)
uint8 and `manifest.json`; the key hashes the sim settings, the number of frames, the cache
format and the renderer's own source code (a changed renderer never serves old frames). An
entry is written in a temporary folder beside it and renamed into place once complete, so a
half-written entry (a crash, Ctrl-C, a full disk) is never read; one whose manifest or
arrays do not match is rendered again. The few most recently used entries are kept.

Root: the `cache_dir` given, else $ARMTRACK_CACHE_DIR, else $XDG_CACHE_HOME/armtrack, else
~/.cache/armtrack.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from tracker.sim.settings import SimSettings
from tracker.sim.live import FramesFile, prerender

log = logging.getLogger("armtrack.sim.cache")

CACHE_FORMAT = 1
KEEP_ENTRIES = 3  # ~330 MB each for the default demo (3 cameras x 120 frames of 1280 x 720)
_RENDERER_SOURCES = ("render.py", "scene.py", "dataset.py", "realism.py")  # of tracker/sim/; the tags' bitmaps too
_MANIFEST = "manifest.json"


def cache_root(cache_dir: str | Path | None = None) -> Path:
    if cache_dir:
        return Path(cache_dir).expanduser()
    if os.environ.get("ARMTRACK_CACHE_DIR"):
        return Path(os.environ["ARMTRACK_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "armtrack"


def frames_key(sim: SimSettings, n_frames: int) -> str:
    """A hash of everything the rendered frames depend on."""
    h = hashlib.sha256()
    h.update(json.dumps({"format": CACHE_FORMAT, "frames": n_frames, "sim": sim.model_dump(mode="json")},
                        sort_keys=True).encode())
    here = Path(__file__).resolve().parent
    for name in _RENDERER_SOURCES:
        h.update((here / name).read_bytes())
    h.update((here.parent / "detect" / "tags.py").read_bytes())
    return h.hexdigest()[:20]


def _load(entry: Path, cameras: list[str], n_frames: int, size: tuple[int, int]) -> dict[str, FramesFile] | None:
    """The entry's frames, or None when it is absent or does not hold what it should."""
    try:
        manifest = json.loads((entry / _MANIFEST).read_text())
        if manifest.get("format") != CACHE_FORMAT or manifest.get("cameras") != cameras:
            return None
        out = {}
        for cam in cameras:
            arr = np.load(entry / f"{cam}.npy", mmap_mode="r")
            if arr.shape != (n_frames, size[1], size[0]) or arr.dtype != np.uint8:
                return None
            out[cam] = FramesFile(entry / f"{cam}.npy")
        return out
    except (OSError, ValueError, KeyError, EOFError):
        return None


def _write(entry: Path, frames: dict[str, list[np.ndarray]], cameras: list[str]) -> None:
    """Write the entry atomically: a temporary folder beside it, renamed once complete."""
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=entry.parent))
    try:
        for cam in cameras:
            with open(tmp / f"{cam}.npy", "wb") as fh:
                np.save(fh, np.stack(frames[cam]))
                fh.flush()
                os.fsync(fh.fileno())
        (tmp / _MANIFEST).write_text(json.dumps({"format": CACHE_FORMAT, "cameras": cameras,
                                                 "frames": len(frames[cameras[0]]), "written": time.time()}))
        if entry.exists():  # another run wrote it meanwhile, or a bad entry: replace it
            shutil.rmtree(entry, ignore_errors=True)
        os.rename(tmp, entry)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _prune(folder: Path, keep: Path) -> None:
    """Keep the KEEP_ENTRIES most recently used entries; leftovers of interrupted writes go."""
    entries = sorted((p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
                     key=lambda p: (p / _MANIFEST).stat().st_mtime if (p / _MANIFEST).exists() else 0, reverse=True)
    for p in entries[KEEP_ENTRIES:]:
        if p != keep:
            shutil.rmtree(p, ignore_errors=True)
    for p in folder.glob(".*"):  # a temporary folder untouched for an hour belongs to no running write
        if p.is_dir() and time.time() - p.stat().st_mtime > 3600:
            shutil.rmtree(p, ignore_errors=True)


def cached_sim_frames(sim: SimSettings, n_frames: int | None = None, cache_dir: str | Path | None = None,
                      progress: bool = True) -> dict[str, FramesFile | list[np.ndarray]]:
    """Every simulated camera's first n_frames images (default the whole trajectory), from the
    cache when it has them, else rendered (with a progress bar) and kept there. Frames from
    the cache are memory-mapped FramesFile; if the cache cannot be written, the rendered
    frames are returned all the same (with a warning)."""
    from tracker.sim.scene import SimWorld

    n = n_frames or sim.frames
    cameras = [c.name for c in sim.cameras]
    folder = cache_root(cache_dir) / "sim-frames"
    entry = folder / frames_key(sim, n)
    found = _load(entry, cameras, n, tuple(sim.image_size))
    if found is not None:
        os.utime(entry / _MANIFEST)
        log.info("simulated camera frames read from the cache (%s)", entry)
        return found
    log.info("rendering %d frame sets of %d simulated cameras: a one-time step, they are kept in %s "
             "for the next start", n, len(cameras), folder)
    frames = prerender(SimWorld(sim), n, progress)
    try:
        _write(entry, frames, cameras)
        _prune(folder, entry)
    except OSError as exc:
        log.warning("could not keep the rendered frames in %s (%s); the next start renders them again", folder, exc)
        return frames
    return _load(entry, cameras, n, tuple(sim.image_size)) or frames

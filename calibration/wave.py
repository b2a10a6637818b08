"""A board-wave data set (conventions.md `wave/`): each camera's video or image folder of a
calibration board moved through the shared volume, its capture times, and the board's
corners found in every frame.

One camera that cannot be read (a video that does not open, a folder without images, a
timestamps file that does not fit) or that never sees the board is a problem named for
that camera and file; the other cameras are still read.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calibration.boards import Board
from tracker.align.timeline import MAX_SAME_INSTANT_S, lagrange_weights
from tracker.datatypes import TagDetection
from tracker.detect.detector import TagDetector
from tracker.errors import DataError
from tracker.io.timestamps import read_timestamps
from tracker.live.sources import VIDEO_SUFFIXES, FolderSource, VideoSource

MIN_CORNERS = 6  # fewer ChArUco corners in a view give no reliable board pose


class BoardNotFound(DataError):
    """A camera's wave was read, but the board was in none of its frames (path: the file)."""

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path


@dataclass(frozen=True)
class WaveView:
    """The board as one camera saw it in one frame.

    time_s: the frame's capture time (s, common clock; frame / fps for triggered cameras);
    corner_ids: (N,) board corner indices; image_px: (N, 2) distorted pixels;
    object_m: (N, 3) the corners in the board's frame, metres."""

    camera: str
    frame: int
    time_s: float
    corner_ids: np.ndarray
    image_px: np.ndarray
    object_m: np.ndarray
    mirrored: bool = False


@dataclass(frozen=True)
class WaveCamera:
    """One camera's wave: every frame in which the board was found, and its image size."""

    name: str
    path: Path
    image_size: tuple[int, int]
    frame_times_s: tuple[float, ...]  # every frame read, with or without the board
    views: tuple[WaveView, ...]
    free_running: bool
    world_tags: dict[int, list[TagDetection]] = field(default_factory=dict)  # frame -> world tags seen

    @property
    def mirrored(self) -> bool:
        return any(v.mirrored for v in self.views)


def wave_source(wave: Path, camera: str) -> tuple[FolderSource | VideoSource, Path | None]:
    """The camera's wave frames (wave/<camera>/ or wave/<camera>.mp4, ...) and its
    timestamps file if it has one. DataError naming the path when there is none or it
    cannot be opened."""
    folder = wave / camera
    if folder.is_dir():
        ts = folder / "timestamps.csv"
        return FolderSource(folder), ts if ts.is_file() else None
    for suffix in sorted(VIDEO_SUFFIXES):
        video = wave / f"{camera}{suffix}"
        if video.is_file():
            ts = wave / f"{camera}.timestamps.csv"
            return VideoSource(video), ts if ts.is_file() else None
    raise DataError(f"{wave}: camera {camera!r} has neither {camera}/ nor {camera}.mp4 in the wave folder")


def read_camera_wave(wave: Path, camera: str, board: Board, fps: float, progress: bool = True,
                     tags: tuple[TagDetector, set[int]] | None = None) -> WaveCamera:
    """Every frame of one camera's wave, the board looked for in each (mirrored too), and,
    given tags (a detector and the world tags' ids), the world tags in each."""
    src, ts_path = wave_source(wave, camera)
    indices = src.indices
    times = read_timestamps(ts_path, indices or None) if ts_path is not None else None
    views, size, read_times, seen = [], None, [], {}
    # a video that does not say its length is read until it ends
    for i in tqdm(indices or itertools.count(), desc=f"board in {camera}", unit="frame", disable=not progress):
        img = src.read(i)
        if img is None:
            if isinstance(src, VideoSource) and src.ended:
                break
            continue
        if times is not None and i not in times:
            raise DataError(f"{ts_path}: no row for frame {i}")
        t = times[i] if times is not None else i / fps
        read_times.append(float(t))
        size = size or (img.shape[1], img.shape[0])
        if tags is not None:
            found = [d for d in tags[0].detect(img, camera, i) if d.tag_id in tags[1]]
            if found:
                seen[i] = found
        v = board.detect(img, f"{camera}:{i}", subpix_win=5, mirrored=True)
        if v is None or len(v.corner_ids) < MIN_CORNERS:
            continue
        views.append(WaveView(camera, i, float(t), v.corner_ids, v.image_px, v.object_m, v.mirrored))
    if isinstance(src, VideoSource):
        src.close()
    if size is None:
        raise DataError(f"{src.path}: no frame of camera {camera!r} could be read")
    if not views and not seen:
        raise BoardNotFound(f"{src.path}: the board ({board.describe()}) was never found in camera {camera!r}'s "
                            f"{len(read_times)} frames (check scene.json's board: size, dictionary, inverted)",
                            src.path)
    return WaveCamera(camera, src.path, size, tuple(read_times), tuple(views), times is not None, seen)


def read_wave(dataset: Path, cameras: list[str], board: Board, fps: float, progress: bool = True,
              tags: tuple[TagDetector, set[int]] | None = None
              ) -> tuple[dict[str, WaveCamera], dict[str, DataError]]:
    """Every camera's wave: ({camera: WaveCamera}, {camera: why it was left out})."""
    wave = Path(dataset) / "wave"
    if not wave.is_dir():
        raise DataError(f"{wave}: no wave folder")
    out, problems = {}, {}
    for cam in cameras:
        try:
            out[cam] = read_camera_wave(wave, cam, board, fps, progress, tags)
        except DataError as exc:
            problems[cam] = exc
    return out, problems


def observations_by_moment(moments: list[dict[str, WaveView]]) -> tuple[dict[tuple[int, int], dict[str, np.ndarray]],
                                                                        dict[tuple[int, int], np.ndarray]]:
    """Point observations of tracker/offline/real_points.py from grouped views: key (moment,
    corner id) -> {camera: (2,) distorted px}, and key -> (3,) the corner on the board (m)."""
    obs: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    board: dict[tuple[int, int], np.ndarray] = {}
    for m, views in enumerate(moments):
        for cam, v in views.items():
            for cid, px, obj in zip(v.corner_ids, v.image_px, v.object_m):
                key = (m, int(cid))
                obs.setdefault(key, {})[cam] = px
                board[key] = obj
    return obs, board


def group_moments(cameras: dict[str, WaveCamera], max_skew_s: float | None = None) -> list[dict[str, WaveView]]:
    """The views of one instant, at most one per camera. The instants are the frames of the
    camera that read the most frames; each camera's view joins the instant nearest in time
    when it is within max_skew_s (default half the shortest frame period), the nearest one
    where two compete. Triggered cameras (no timestamps): frame k is k / fps in all, so the
    same frame index. A view near no instant is a moment of its own (it links nothing)."""
    if not cameras:
        return []
    if max_skew_s is None:
        periods = [float(np.median(np.diff(c.frame_times_s))) for c in cameras.values() if len(c.frame_times_s) > 1]
        max_skew_s = 0.5 * min(periods) if periods else np.inf
    ref = np.array(max(cameras.values(), key=lambda c: len(c.frame_times_s)).frame_times_s)
    slots: dict[int, dict[str, WaveView]] = {}
    alone: list[dict[str, WaveView]] = []
    for cam in cameras.values():
        best: dict[int, WaveView] = {}
        for v in cam.views:
            k = int(np.argmin(np.abs(ref - v.time_s)))
            if abs(ref[k] - v.time_s) > max_skew_s:
                alone.append({cam.name: v})
            elif k in best and abs(ref[k] - best[k].time_s) <= abs(ref[k] - v.time_s):
                alone.append({cam.name: v})
            else:
                if k in best:
                    alone.append({cam.name: best[k]})
                best[k] = v
        for k, v in best.items():
            slots.setdefault(k, {})[cam.name] = v
    return [slots[k] for k in sorted(slots)] + alone


def interpolate_view(cam: WaveCamera, t: float, max_gap_s: float | None = None) -> WaveView | None:
    """The camera's board corners brought to instant t (s): per corner, Lagrange
    interpolation (tracker/align/timeline.py's weights) through up to two of the camera's
    consecutive frames before t and two after it in which the corner is seen; None where
    fewer than MIN_CORNERS can be (no extrapolation over a gap)."""
    by_frame = {v.frame: v for v in cam.views}
    frames = sorted(by_frame)
    if not frames:
        return None
    times = np.array([by_frame[f].time_s for f in frames])
    if max_gap_s is None:
        max_gap_s = 1.5 * float(np.median(np.diff(cam.frame_times_s))) if len(cam.frame_times_s) > 1 else np.inf
    i = int(np.searchsorted(times, t))
    before = [k for k in range(i - 1, max(i - 3, -1), -1)]
    after = [k for k in range(i, min(i + 2, len(frames)))]

    def run(ks: list[int], anchor_t: float) -> list[int]:
        out, last_t, last_f = [], anchor_t, None
        for k in ks:
            f = frames[k]
            if abs(times[k] - last_t) > max_gap_s or (last_f is not None and abs(f - last_f) != 1):
                break
            out.append(k)
            last_t, last_f = times[k], f
        return out

    nb, na = run(before, t), run(after, t)
    if not nb or not na:
        return None
    nodes = nb[::-1] + na
    ids, px, obj = [], [], []
    for cid in sorted({int(c) for k in nodes for c in by_frame[frames[k]].corner_ids}):
        use = [k for k in nodes if cid in by_frame[frames[k]].corner_ids]
        if not any(k in nb for k in use) or not any(k in na for k in use):
            continue
        pts = np.array([by_frame[frames[k]].image_px[list(by_frame[frames[k]].corner_ids).index(cid)] for k in use])
        v0 = by_frame[frames[use[0]]]
        ids.append(cid)
        px.append(lagrange_weights(times[use], t) @ pts)
        obj.append(v0.object_m[list(v0.corner_ids).index(cid)])
    if len(ids) < MIN_CORNERS:
        return None
    nearest = by_frame[frames[min(nodes, key=lambda k: abs(times[k] - t))]]
    return WaveView(cam.name, nearest.frame, float(t), np.array(ids), np.array(px), np.array(obj), nearest.mirrored)


def align_moments(cameras: dict[str, WaveCamera], moments: list[dict[str, WaveView]]) -> list[dict[str, WaveView]]:
    """Each moment's views brought to one instant: the time of its view by the camera that
    read the most frames (group_moments' instants), else of its earliest view; every other
    camera's corners interpolated to it (interpolate_view). A view that cannot be (the board
    at the edge of that camera's run of frames) leaves the moment unless it was taken within
    MAX_SAME_INSTANT_S of the instant: the board moves between exposures, and a view as
    taken a few ms off is centimetres off on a brisk wave."""
    if not cameras:
        return moments
    ref = max(cameras.values(), key=lambda c: len(c.frame_times_s)).name
    out = []
    for m in moments:
        t = m[ref].time_s if ref in m else min(v.time_s for v in m.values())
        aligned = {}
        for c, v in m.items():
            if abs(v.time_s - t) <= MAX_SAME_INSTANT_S:
                aligned[c] = v
            elif (got := interpolate_view(cameras[c], t)) is not None:
                aligned[c] = got
        out.append(aligned)
    return out

"""Offline tracking: per-camera file sources synchronised by frame index -> poses JSON Lines.

One bad frame never stops the run: it is logged and that camera is left out of the set.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tracker.align.rolling import rolling_shutter
from tracker.align.timeline import (
    CameraTimeline,
    align_sequence,
    corrected_times,
    tags_by_id,
)
from tracker.datatypes import FrameSet
from tracker.detect.settings import DetectorSettings
from tracker.errors import DataError
from tracker.fuse.pipeline import Tracker
from tracker.fuse.settings import FusionSettings
from tracker.fuse.stage import fuse_frameset
from tracker.io.config import ArmtrackConfig, SyncConfig
from tracker.io.poses import PosesFrame, PosesWriter, poses_frame
from tracker.io.rig import CameraRig, read_rig
from tracker.io.scene import SceneSpec, read_scene
from tracker.io.timestamps import read_timestamps, timestamps_path
from tracker.live.sources import (
    VIDEO_SUFFIXES,
    FolderSource,
    VideoSource,
    open_file_source,
)
from tracker.offline.accuracy import (
    error_stats_mm,
    position_errors,
    position_errors_at_times,
    read_gt,
    read_gt_series,
)

log = logging.getLogger("armtrack.track")


@dataclass
class TrackSummary:
    frame_sets: int = 0
    wall_s: float = 0.0
    skipped_images: int = 0
    coverage: dict[str, dict[str, int]] = field(default_factory=dict)  # method -> joint -> frames
    detect_ms_per_set: float = 0.0
    fuse_ms_per_set: float = 0.0
    outputs: dict[str, Path] = field(default_factory=dict)
    errors: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> stats (mm)
    calibration_warnings: list[str] = field(default_factory=list)  # tracker/fuse/calib_check.py, last 10 s

    @property
    def fps(self) -> float:
        return self.frame_sets / self.wall_s if self.wall_s > 0 else 0.0

    def count(self, key: str, p: PosesFrame) -> None:
        for j in p.joints:
            self.coverage[key][j.name] = self.coverage[key].get(j.name, 0) + 1

    def lines(self, joints: list[str]) -> list[str]:
        out = [f"{self.frame_sets} frame sets in {self.wall_s:.1f} s ({self.fps:.1f} frame sets/s; detection "
               f"{self.detect_ms_per_set:.1f} ms, fusion {self.fuse_ms_per_set:.1f} ms per set), "
               f"{self.skipped_images} unreadable or mismatched images skipped"]
        for m, cov in self.coverage.items():
            parts = ", ".join(f"{j} {100.0 * cov.get(j, 0) / max(self.frame_sets, 1):.0f}%" for j in joints)
            out.append(f"[{m}] coverage: {parts} -> {self.outputs.get(m)}")
            if m in self.errors and self.errors[m].get("n"):
                e = self.errors[m]
                out.append(f"[{m}] error vs truth: median {e['median_mm']:.2f} mm, p96 {e['p96_mm']:.2f} mm, "
                           f"max {e['max_mm']:.2f} mm, {e['pct_under_3mm']:.1f}% under 3 mm (n={e['n']})")
        out += [f"warning: {w}" for w in self.calibration_warnings]
        return out


def output_paths(out: str | Path, keys: list[str]) -> dict[str, Path]:
    """The first key (method) writes `out`; each further one (a method, or `method.cam+cam`)
    `out` with `.<key>` before the suffix."""
    out = Path(out)
    paths = {keys[0]: out}
    for k in keys[1:]:
        paths[k] = out.with_name(f"{out.stem}.{k}{out.suffix or '.jsonl'}")
    return paths


def open_outputs(paths: dict[str, Path]) -> dict[str, PosesWriter]:
    """Fresh poses files: an earlier run's lines are never mixed with this run's."""
    for p in paths.values():
        p.unlink(missing_ok=True)
    return {k: PosesWriter(p) for k, p in paths.items()}


def check_image_size(camera: str, img: np.ndarray, rig: CameraRig, where: str) -> None:
    w, h = rig[camera].image_size
    if img.shape[1] != w or img.shape[0] != h:
        raise DataError(f"{where}: camera {camera!r} frames are {img.shape[1]}x{img.shape[0]} px but the rig "
                        f"calibration is for {w}x{h} px; calibrate this camera at this resolution")


def _read_images(sources: dict[str, FolderSource | VideoSource], idx: int, rig: CameraRig, checked: set[str],
                 summary: TrackSummary) -> dict[str, np.ndarray | None]:
    """Every camera's frame idx; an unreadable image, or one of the wrong size after the
    first, is None (that camera leaves the set). A wrong size on the first frame is an error."""
    images: dict[str, np.ndarray | None] = {}
    for cam, src in sources.items():
        img = src.read(idx)
        if img is not None:
            if cam not in checked:
                check_image_size(cam, img, rig, str(getattr(src, "path", cam)))
                checked.add(cam)
            else:
                try:
                    check_image_size(cam, img, rig, str(getattr(src, "path", cam)))
                except DataError as exc:
                    log.warning("frame %d: %s; frame skipped", idx, exc)
                    img = None
        if img is None:
            summary.skipped_images += 1
        images[cam] = img
    return images


def needs_time_alignment(rig: CameraRig, timestamps: dict[str, dict[int, float]] | None, sync: SyncConfig) -> bool:
    """Frame index pairing is exact only for triggered global-shutter cameras with no clock offsets."""
    return (bool(timestamps) or any(c.time_offset_s != 0.0 or c.line_delay_s != 0.0 or c.line_delay_sigma_s != 0.0
                                    for c in rig) or sync.output_rate_hz is not None)


def run_tracking(rig: CameraRig, scene: SceneSpec, sources: dict[str, FolderSource | VideoSource], fps: float,
                 out: str | Path, methods: list[str], detector: DetectorSettings = DetectorSettings(),
                 fusion: FusionSettings = FusionSettings(), gt_path: Path | None = None,
                 progress: bool = True, max_frames: int | None = None, rerun=None,
                 subsets: list[list[str]] | None = None, timestamps: dict[str, dict[int, float]] | None = None,
                 sync: SyncConfig = SyncConfig()) -> TrackSummary:
    """rerun: an optional RerunLogger; every frame set is logged with it (first method), with
    the ground truth beside it when gt_path is given. subsets: camera subsets to fuse as
    well (each method, each subset, one more file: `<out>.<method>.<cam+cam>.jsonl`), so a
    binocular/trinocular comparison costs one detection pass.

    timestamps: camera -> {frame: capture time s} (timestamps.csv); cameras without are at
    frame / fps. With timestamps, clock offsets in the rig or a fixed output rate, every
    frame is detected first and the frame sets are then built by time alignment
    (tracker/align/timeline.py) at the reference camera's frames (or sync.output_rate_hz);
    otherwise frame k of every camera is one frame set, fused as it is read."""
    missing = [c for c in sources if c not in rig.cameras]
    if missing:
        raise DataError(f"cameras {missing} have frames but are not in the rig (rig has {rig.names})")
    tracker = Tracker(rig.subset(list(sources)), scene, detector, fusion, methods)
    extra = {f"{m}.{'+'.join(sub)}": (m, sub) for sub in subsets or [] for m in methods}
    paths = output_paths(out, methods + list(extra))
    writers = open_outputs(paths)
    indices = sorted(set().union(*[set(s.indices) for s in sources.values()]))
    videos_open_ended = any(isinstance(s, VideoSource) and not s.indices for s in sources.values())
    if not indices and not videos_open_ended:
        raise DataError("no frames found in any camera source")
    if max_frames is not None:
        indices = indices[:max_frames]
    summary = TrackSummary(outputs=paths, coverage={m: {} for m in paths})
    results: dict[str, list[PosesFrame]] = {m: [] for m in paths}
    gt = read_gt(gt_path) if gt_path is not None and gt_path.is_file() else None
    timed = needs_time_alignment(rig, timestamps, sync)
    checked: set[str] = set()

    def emit(fs: FrameSet, poses: dict[str, PosesFrame], src: int | None) -> None:
        for key, (m, sub) in extra.items():
            sub_fs = FrameSet(fs.frame, fs.timestamp, {c: d for c, d in fs.detections.items() if c in sub},
                              tuple(c for c in fs.missing if c in sub), fs.capture_times)
            est = fuse_frameset(sub_fs, rig.subset(sub), scene, m, tracker.fusion)
            poses[key] = poses_frame(fs.frame, fs.timestamp, est, sub_fs.missing)
        if rerun is not None:
            truth = None if gt is None or src is None else {j.name: gt[(src, j.name)] for j in scene.joints
                                                            if (src, j.name) in gt}
            rerun.log_frame_set(fs, poses[methods[0]], None, truth)
        for m, p in poses.items():
            if src is not None and (timed or src != fs.frame):
                p = poses[m] = p.model_copy(update={"source_frame": src})
            writers[m].write(p)
            results[m].append(p)
            summary.count(m, p)
        summary.frame_sets += 1

    t0 = time.perf_counter()
    bar = tqdm(indices, desc="detecting" if timed else "tracking", unit="frame set", disable=not progress)
    frames: dict[str, list] = {c: [] for c in sources}  # time-aligned path: (time s, index, detections)
    try:
        for n, idx in enumerate(bar):
            images = _read_images(sources, idx, rig, checked, summary)
            if all(v is None for v in images.values()) and videos_open_ended:
                break
            if not timed:
                fs, poses = tracker.process(n, idx / fps, images)
                emit(fs, poses, idx)
                continue
            for cam, dets in tracker.detect_all(idx, images).items():
                t = timestamps[cam].get(idx) if timestamps and cam in timestamps else idx / fps
                if t is None:
                    raise DataError(f"camera {cam!r}: frame {idx} has no row in its timestamps.csv")
                frames[cam].append((t, idx, dets))
        bar.close()
        if timed:
            timelines = build_timelines(frames, rig)
            ref = sync.reference_camera or next(c for c in rig.names if c in timelines)
            if ref not in timelines:
                raise DataError(f"sync.reference_camera: {ref!r} has no frames (cameras: {sorted(timelines)})")
            instants = align_sequence(timelines, [j.tag_id for j in scene.joints], ref, sync.mode,
                                      sync.output_rate_hz, sync.max_gap_s, fusion.pixel_sigma_px)
            for fs, src in tqdm(instants, desc="fusing", unit="frame set", disable=not progress):
                emit(fs, tracker.fuse(fs), src)
    finally:
        bar.close()
        for w in writers.values():
            w.close()
        tracker.close()
    summary.calibration_warnings = tracker.calibration_check.warnings()
    summary.wall_s = time.perf_counter() - t0
    if tracker.times.frames:
        summary.detect_ms_per_set = 1e3 * tracker.times.detect_s / tracker.times.frames
        summary.fuse_ms_per_set = 1e3 * tracker.times.fuse_s / tracker.times.frames
    if gt is not None:
        series = read_gt_series(gt_path) if timed else None
        for m, ps in results.items():
            errs = position_errors(ps, gt) if series is None else position_errors_at_times(ps, series)
            allv = np.concatenate(list(errs.values())) if errs else np.zeros(0)
            summary.errors[m] = error_stats_mm(allv)
    for m, p in paths.items():
        Path(str(p) + ".summary.json").write_text(json.dumps({
            "frame_sets": summary.frame_sets, "wall_s": summary.wall_s, "frame_sets_per_s": summary.fps,
            "coverage_frame_sets": summary.coverage[m], "skipped_images": summary.skipped_images,
            "calibration_warnings": summary.calibration_warnings}) + "\n")
    never = [f"{j.name} (tag {j.tag_id})" for j in scene.joints if not any(c.get(j.name) for c in summary.coverage.values())]
    if never and summary.frame_sets:
        log.warning("joints %s were never measured in any frame set: check the tag ids, sizes and family in the scene",
                    ", ".join(never))
    return summary


def detect_timelines(rig: CameraRig, scene: SceneSpec, sources: dict[str, FolderSource | VideoSource],
                     timestamps: dict[str, dict[int, float]], fps: float, detector: DetectorSettings = DetectorSettings(),
                     max_frames: int | None = None, progress: bool = True) -> dict[str, CameraTimeline]:
    """Every camera's joint-tag detections in its first max_frames frames, as timelines on
    the common clock (for temporal calibration: consecutive frames, all of them)."""
    tracker = Tracker(rig.subset(list(sources)), scene, detector)
    indices = sorted(set().union(*[set(s.indices) for s in sources.values()]))[:max_frames]
    frames: dict[str, list] = {c: [] for c in sources}
    summary = TrackSummary()
    checked: set[str] = set()
    try:
        for idx in tqdm(indices, desc="joint tags for time offsets", unit="frame set", disable=not progress):
            images = _read_images(sources, idx, rig, checked, summary)
            for cam, dets in tracker.detect_all(idx, images).items():
                t = timestamps[cam].get(idx) if cam in timestamps else idx / fps
                if t is not None:
                    frames[cam].append((t, idx, dets))
    finally:
        tracker.close()
    return build_timelines(frames, rig)


def build_timelines(frames: dict[str, list[tuple[float, int, list]]], rig: CameraRig) -> dict[str, CameraTimeline]:
    """camera -> its frames [(reported capture time s, frame index, detections)] as a
    CameraTimeline on the common clock (the rig's time_offset_s taken off; its line delay, if
    a rolling shutter, kept for the alignment of each point from its own row's time)."""
    out = {}
    for cam, rows in frames.items():
        if not rows:
            continue
        rows = sorted(rows, key=lambda r: r[0])
        times = corrected_times(np.array([r[0] for r in rows]), rig[cam].time_offset_s)
        out[cam] = CameraTimeline(cam, times, [tags_by_id(r[2]) for r in rows], [r[1] for r in rows],
                                  **rolling_shutter(rig[cam]))
    return out


def dataset_sources(dataset: Path, cameras: list[str]) -> dict[str, FolderSource | VideoSource]:
    out = {}
    for cam in cameras:
        d = dataset / "frames" / cam
        if d.is_dir():
            out[cam] = FolderSource(d)
            continue
        vids = [dataset / "video" / f"{cam}{s}" for s in sorted(VIDEO_SUFFIXES)]
        vid = next((v for v in vids if v.is_file()), None)
        if vid is None:
            log.warning("%s: camera %s has neither frames/%s/ nor video/%s.mp4; left out", dataset, cam, cam, cam)
            continue
        out[cam] = VideoSource(vid)
    if not out:
        raise DataError(f"{dataset}: no frames/<camera>/ folders or video/<camera>.mp4 files for cameras {cameras}")
    return out


def dataset_timestamps(dataset: Path, sources: dict[str, FolderSource | VideoSource]) -> dict[str, dict[int, float]]:
    """camera -> {frame: capture time s} for the cameras that have a timestamps.csv (checked
    against their frames: a row for every frame, none for a frame they lack)."""
    out = {}
    for cam, src in sources.items():
        p = timestamps_path(dataset, cam)
        if p is not None:
            out[cam] = read_timestamps(p, src.indices or None)
    return out


def track_dataset(dataset: str | Path, rig_path: str | Path, out: str | Path, methods: list[str],
                  detector: DetectorSettings = DetectorSettings(), fusion: FusionSettings = FusionSettings(),
                  progress: bool = True, rerun_save: str | Path | None = None,
                  subsets: list[list[str]] | None = None, sync: SyncConfig = SyncConfig(),
                  rig: CameraRig | None = None, arm=None) -> tuple[TrackSummary, SceneSpec]:
    """arm: an ArmSpec that replaces scene.json's `arm` block (a calibrated arm.json)."""
    dataset = Path(dataset)
    scene = read_scene(dataset / "scene.json")
    if arm is not None:
        scene = scene.model_copy(update={"arm": arm})
    rig = rig if rig is not None else read_rig(rig_path)
    cams = [c for c in scene.cameras if c in rig.cameras]
    absent = [c for c in scene.cameras if c not in rig.cameras]
    if absent:
        log.warning("cameras %s of scene.json are not in the rig %s; they are left out", absent, rig_path)
    if not cams:
        raise DataError(f"{rig_path}: none of the data set's cameras {scene.cameras} is in the rig ({rig.names})")
    sources = dataset_sources(dataset, cams)
    timestamps = dataset_timestamps(dataset, sources)
    logger = None
    if rerun_save is not None:
        from tracker.io.rerun_log import RerunLogger

        logger = RerunLogger(rig.subset(cams), scene, "save", str(rerun_save))
    try:
        summary = run_tracking(rig, scene, sources, scene.fps, out, methods, detector, fusion,
                               gt_path=dataset / "gt.csv", progress=progress, rerun=logger, subsets=subsets,
                               timestamps=timestamps, sync=sync)
    finally:
        if logger is not None:
            logger.close()
    return summary, scene


def track_config(cfg: ArmtrackConfig, out: str | Path, methods: list[str], progress: bool = True,
                 rig: CameraRig | None = None) -> tuple[TrackSummary, SceneSpec]:
    scene = cfg.scene_spec()
    if rig is None:
        if cfg.rig is None:
            raise DataError("config: 'rig' (a rig YAML file) is required for offline tracking")
        rig = read_rig(cfg.resolve(cfg.rig))
    sources = {}
    for cam, sc in cfg.cameras.items():
        if sc.source == "sim" or sc.source.isdigit() or "://" in sc.source:
            raise DataError(f"config: cameras.{cam}.source: offline tracking needs an image folder or video file, "
                            f"got {sc.source!r} (use `armtrack serve` for live sources)")
        sources[cam] = open_file_source(cfg.resolve(sc.source))
    fps = cfg.fps or scene.fps
    summary = run_tracking(rig, scene, sources, fps, out, methods, cfg.detector, cfg.fusion, progress=progress,
                           sync=cfg.sync)
    return summary, scene


def replay_recording(folder: str | Path, out: str | Path, methods: list[str], fusion: FusionSettings = FusionSettings(),
                     rig_path: str | Path | None = None, progress: bool = True) -> tuple[TrackSummary, SceneSpec]:
    """Fuse a recording's detections again (e.g. with another method or rig)."""
    from tracker.io.recorder import read_detections

    folder = Path(folder)
    scene = read_scene(folder / "scene.json")
    rig = read_rig(rig_path or folder / "rig.yaml")
    tracker = Tracker(rig, scene, fusion=fusion, methods=methods)
    paths = output_paths(out, methods)
    summary = TrackSummary(outputs=paths, coverage={m: {} for m in methods})
    writers = open_outputs(paths)
    t0 = time.perf_counter()
    try:
        for fs in tqdm(read_detections(folder / "detections.jsonl"), desc="replaying", unit="frame set",
                       disable=not progress):
            for m, p in tracker.fuse(fs).items():
                writers[m].write(p)
                summary.count(m, p)
            summary.frame_sets += 1
    finally:
        for w in writers.values():
            w.close()
        tracker.close()
    summary.calibration_warnings = tracker.calibration_check.warnings()
    summary.wall_s = time.perf_counter() - t0
    return summary, scene

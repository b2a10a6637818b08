"""`armtrack calibrate --dataset DIR`: intrinsics of every camera from DIR/calib/<camera>/,
extrinsics from the world and anchor tags of DIR/scene.json seen in DIR/frames/<camera>/ or
DIR/video/<camera>.mp4."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calibration.boards import Board
from calibration.extrinsics import ExtrinsicsResult, calibrate_extrinsics
from calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics
from calibration.refine import RefineResult, refine_rig
from calibration.wave_calibration import WaveCalibration, calibrate_wave
from tracker.align.offsets import OffsetEstimate, estimate_time_offsets
from tracker.datatypes import TagDetection
from tracker.detect.detector import TagDetector
from tracker.detect.settings import DetectorSettings
from tracker.errors import DataError
from tracker.geometry.camera import Intrinsics
from tracker.io.rig import CameraRig, read_intrinsics, write_intrinsics, write_rig
from tracker.io.scene import SceneSpec, read_scene
from tracker.live.sources import IMAGE_SUFFIXES, FolderSource, VideoSource, read_gray
from tracker.offline.track import dataset_sources, dataset_timestamps, detect_timelines

log = logging.getLogger("armtrack.calibration")


@dataclass
class RigCalibration:
    rig: CameraRig
    intrinsics: dict[str, IntrinsicsResult | None] = field(default_factory=dict)
    extrinsics: dict[str, ExtrinsicsResult] = field(default_factory=dict)
    refinement: RefineResult | None = None
    time_offsets: dict[str, OffsetEstimate] = field(default_factory=dict)
    reference_camera: str | None = None
    warnings: list[str] = field(default_factory=list)
    wave: WaveCalibration | None = None  # extrinsics from the board wave, when the data set has one

    @property
    def world_frame(self) -> str:
        return self.wave.world_frame if self.wave is not None else "the world tag's (scene.json world_tags)"

    def report_lines(self) -> list[str]:
        out = []
        intrinsics = self.wave.intrinsics if self.wave is not None else self.intrinsics
        for name, r in intrinsics.items():
            out.append(f"## {name} intrinsics")
            out += r.report_lines() if r is not None else ["(given, not calibrated here)"]
        if self.wave is not None:
            out += self.wave.report_lines()
        else:
            out.append("## extrinsics (per camera, world and anchor tags)")
            out += [e.report_line() for e in self.extrinsics.values()]
        if self.refinement is not None:
            r = self.refinement
            out.append(f"## rig refinement (all cameras together, {r.joint_observations} joint-tag observations)")
            for cam in self.rig:
                out.append(f"{cam.name}: reprojection {r.rms_before_px[cam.name]:.3f} px -> {r.rms_after_px[cam.name]:.3f} px, "
                           f"{np.linalg.norm(cam.center_w):.3f} m from the origin")
        if self.time_offsets:
            out.append(f"## clock offsets (temporal calibration against {self.reference_camera}, moving joint tags)")
            for e in self.time_offsets.values():
                if e.camera != self.reference_camera:
                    out.append(f"{e.camera}: time_offset_s {e.time_offset_s * 1e3:+.2f} ms (its capture times are that "
                               f"late); pair residual {e.cost_at_zero_px:.3f} px at 0 ms -> {e.cost_px:.3f} px, "
                               f"{e.observations} tag centres")
            rolling = [e for e in self.time_offsets.values() if e.cost_without_line_delay_px is not None]
            if rolling:
                e0 = rolling[0]
                out.append("## rolling shutters (line delays, fitted with the clock offsets to the joint tags' shape: "
                           f"square-fit residual {e0.tag_shape_rms_start_px:.3f} px with none -> "
                           f"{e0.tag_shape_rms_px:.3f} px)")
            for e in rolling:
                est = (f"line delay {e.line_delay_estimate_s * 1e6:.3f} +- {e.line_delay_sigma_s * 1e6:.3f} us/row "
                       f"(readout {e.line_delay_estimate_s * self.rig[e.camera].image_size[1] * 1e3:.1f} ms)")
                if e.line_delay_significant:
                    out.append(f"{e.camera}: line_delay_s {e.line_delay_s:.4e}: {est}; pair residual "
                               f"{e.cost_without_line_delay_px:.3f} px without it -> {e.cost_px:.3f} px")
                else:
                    out.append(f"{e.camera}: global shutter (written without line_delay_s): {est}, not told from none")
        out += [f"WARNING: {w}" for w in self.warnings]
        return out


def image_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DataError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DataError(f"{folder}: no images in the folder")
    return files


def intrinsics_from_folder(folder: Path, board: Board, model: str = "pinhole", n_coeffs: int = 5) -> IntrinsicsResult:
    files = image_files(folder)
    try:
        return calibrate_intrinsics(((p.name, read_gray(p)) for p in files), board, model, n_coeffs)
    except DataError as exc:
        raise DataError(f"{folder}: {exc}") from None


def detect_tags(source: FolderSource | VideoSource, camera: str, detector: TagDetector, tag_ids: set[int],
                max_frames: int, progress: bool, sizes: dict[str, tuple[int, int]] | None = None
                ) -> dict[int, list[TagDetection]]:
    """Detections of the given tags in up to max_frames evenly spaced frames: {frame: [...]}.
    Frames are read in increasing order, so a video is decoded once, forward. sizes, when
    given, gets the camera's image size (width, height) px from the first frame read."""
    idx = source.indices
    step = max(1, len(idx) // max_frames)
    frames = {}
    for i in tqdm(idx[::step][:max_frames], desc=f"tags in {camera}", unit="frame", disable=not progress):
        img = source.read(i)
        if img is None:
            continue
        if sizes is not None:
            sizes.setdefault(camera, (img.shape[1], img.shape[0]))
        frames[i] = [d for d in detector.detect(img, camera, i) if d.tag_id in tag_ids]
    return frames


def detect_world_tags(source: FolderSource, camera: str, detector: TagDetector, world_ids: set[int],
                      max_frames: int, progress: bool) -> list[list[TagDetection]]:
    return list(detect_tags(source, camera, detector, world_ids, max_frames, progress).values())


def calibrate_dataset(dataset: str | Path, intrinsics_given: dict[str, Intrinsics] | None = None,
                      detector_cfg: DetectorSettings = DetectorSettings(), model: str = "pinhole",
                      max_frames: int = 60, progress: bool = True, refine: bool = False,
                      time_offsets: bool | None = None, offset_frames: int = 300,
                      refine_intrinsics: bool | None = None, rolling_shutter: bool = False
                      ) -> tuple[RigCalibration, SceneSpec]:
    """time_offsets: estimate each camera's clock offset from the moving joint tags (None:
    when the data set has timestamps.csv files, i.e. free-running cameras), from the first
    offset_frames frames. rolling_shutter: estimate each camera's line delay too (only when
    asked: on global-shutter data the shape fit has found a spurious delay, see README); a
    camera whose delay is not significant is written as a global shutter. With DIR/wave/, the
    extrinsics come from the board wave instead (calibrate_from_wave); refine_intrinsics: the
    intrinsics fitted in its bundle adjustment too (None: those from the wave itself)."""
    dataset = Path(dataset)
    scene = read_scene(dataset / "scene.json")
    intrinsics_given = intrinsics_given or {}
    if (dataset / "wave").is_dir():
        result = calibrate_from_wave(dataset, scene, intrinsics_given, detector_cfg, model, progress, refine_intrinsics)
        if rolling_shutter:
            result.warnings.append("--rolling-shutter: line delays are not estimated from a board wave yet (only "
                                   "from the joint tags of a data set without wave/); the rig has none")
        return result, scene
    if not scene.world_tags:
        raise DataError(f"{dataset / 'scene.json'}: world_tags is empty and there is no wave/ folder: the extrinsics "
                        "need world tags seen in the frames, or a board waved through the volume (wave/<camera>.mp4)")
    board = Board(scene.board) if scene.board is not None else None
    intr, intr_results = dataset_intrinsics(dataset, scene.cameras, intrinsics_given, board, model)
    missing = next((cam for cam in scene.cameras if cam not in intr), None)
    if missing is not None and board is None:
        raise DataError(f"{dataset / 'scene.json'}: no 'board' given, so intrinsics of {missing!r} cannot be "
                        f"calibrated from {dataset / 'calib' / missing}; give --intrinsics-dir")
    if missing is not None:
        raise DataError(f"{dataset / 'calib' / missing}: image folder not found (intrinsics of {missing!r}: give "
                        "calib/<camera>/ board images or --intrinsics-dir)")
    result = RigCalibration(rig=CameraRig({}), intrinsics=intr_results)
    sources = dataset_sources(dataset, scene.cameras)
    world_ids = {t.id for t in scene.world_tags}
    joint_sizes = {j.tag_id: j.size_m for j in scene.joints}
    ds = detector_cfg
    cams = []
    seen_any: set[int] = set()
    all_dets: dict[str, dict[int, list[TagDetection]]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    for cam, src in sources.items():
        det = TagDetector(ds)
        all_dets[cam] = detect_tags(src, cam, det, world_ids | set(joint_sizes), max_frames, progress, sizes)
        det.close()
        frames = [[d for d in ds_ if d.tag_id in world_ids] for ds_ in all_dets[cam].values()]
        if cam in sizes and sizes[cam] != intr[cam].image_size:
            raise DataError(f"{src.path}: frames are {sizes[cam][0]}x{sizes[cam][1]} px but the "
                            f"intrinsics are for {intr[cam].image_size[0]}x{intr[cam].image_size[1]} px")
        e = calibrate_extrinsics(cam, intr[cam], frames, scene)
        result.extrinsics[cam] = e
        result.warnings += e.warnings
        seen_any.update(e.tags_seen)
        cams.append(e.camera)
    never = sorted(world_ids - seen_any)
    if never:
        result.warnings.append(f"world/anchor tags {never} of scene.json were never seen by any camera "
                               "(check their ids and the tag family)")
    result.rig = CameraRig.from_cameras(cams)
    if refine and len(cams) >= 2 and joint_sizes:
        common = sorted(set.intersection(*[set(d) for d in all_dets.values()]))
        frames_all = [{c: all_dets[c][i] for c in all_dets} for i in common]
        from calibration.extrinsics import world_corners

        result.refinement = refine_rig(result.rig, frames_all, world_corners(scene), joint_sizes, max_frames)
        result.rig = result.refinement.rig
    timestamps = dataset_timestamps(dataset, sources)
    if result.refinement is not None and timestamps:
        result.warnings.append("the joint-tag refinement paired frames by index, but the cameras have their own "
                               "capture times (timestamps.csv): only the arm's holds are consistent there")
    if time_offsets is None:
        time_offsets = bool(timestamps)
    if (time_offsets or rolling_shutter) and len(cams) >= 2 and joint_sizes:
        timelines = detect_timelines(result.rig, scene, sources, timestamps, scene.fps, detector_cfg, offset_frames,
                                     progress)
        ref = next(c for c in scene.cameras if c in timelines)
        result.reference_camera = ref
        est = estimate_time_offsets(timelines, result.rig.cameras, sorted(joint_sizes), ref,
                                    line_delays=rolling_shutter, tag_sizes_m=joint_sizes)
        result.time_offsets = est
        cams_out = []
        for c in result.rig:
            e = est.get(c.name)
            if e is not None:
                c = c.with_time_offset(e.time_offset_s if time_offsets else 0.0)
                c = c.with_line_delay(e.line_delay_s, e.line_delay_sigma_s if e.line_delay_significant else 0.0)
            cams_out.append(c)
        result.rig = CameraRig.from_cameras(cams_out)
    return result, scene


def dataset_intrinsics(dataset: Path, cameras: list[str], given: dict[str, Intrinsics], board: Board | None,
                       model: str) -> tuple[dict[str, Intrinsics], dict[str, IntrinsicsResult | None]]:
    """Each camera's intrinsics: given (--intrinsics-dir), else from DIR/calib/<camera>/ when
    it exists; cameras with neither are not in the result."""
    intr: dict[str, Intrinsics] = {}
    results: dict[str, IntrinsicsResult | None] = {}
    for cam in cameras:
        if cam in given:
            intr[cam], results[cam] = given[cam], None
        elif board is not None and (dataset / "calib" / cam).is_dir():
            r = intrinsics_from_folder(dataset / "calib" / cam, board, model)
            intr[cam], results[cam] = r.intrinsics, r
            log.info("%s intrinsics: RMS %.3f px from %d views", cam, r.rms_px, len(r.used))
    return intr, results


def calibrate_from_wave(dataset: Path, scene: SceneSpec, intrinsics_given: dict[str, Intrinsics],
                        detector_cfg: DetectorSettings, model: str, progress: bool, refine_intrinsics: bool | None
                        ) -> RigCalibration:
    """Intrinsics from --intrinsics-dir, else calib/, else the wave itself; extrinsics from
    the wave, the world tags seen in it fixing the world frame (calibration/wave_calibration.py)."""
    board = Board(scene.board) if scene.board is not None else None
    intr, results = dataset_intrinsics(dataset, scene.cameras, intrinsics_given, board, model)
    wave = calibrate_wave(dataset, scene, intr, model, refine_intrinsics, progress, detector_cfg)
    for cam, r in results.items():
        if cam in wave.intrinsics and r is not None:
            wave.intrinsics[cam] = r
    return RigCalibration(rig=wave.rig, intrinsics=wave.intrinsics, wave=wave, warnings=list(wave.warnings))


def write_calibration(result: RigCalibration, out: str | Path) -> list[Path]:
    """The rig YAML (its world frame in a comment), each camera's intrinsics YAML beside it,
    and a Markdown report."""
    out = Path(out)
    write_rig(out, result.rig, f"ArmTrack calibration. World frame: {result.world_frame}.")
    written = [out]
    for cam in result.rig:
        p = out.with_name(f"{out.stem}.{cam.name}.intrinsics.yaml")
        write_intrinsics(p, cam.intrinsics)
        written.append(p)
    rep = out.with_name(f"{out.stem}.report.md")
    rep.write_text("# Calibration report\n\n" + "\n".join(result.report_lines()) + "\n")
    written.append(rep)
    return written


def load_intrinsics_dir(folder: Path, cameras: list[str]) -> dict[str, Intrinsics]:
    out = {}
    for cam in cameras:
        p = folder / f"{cam}.yaml"
        if p.is_file():
            out[cam] = read_intrinsics(p)
    if not out:
        raise DataError(f"{folder}: no <camera>.yaml intrinsics for cameras {cameras}")
    return out


__all__ = ["RigCalibration", "calibrate_dataset", "intrinsics_from_folder", "load_intrinsics_dir", "write_calibration"]


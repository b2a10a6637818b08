"""`armtrack calibrate --dataset DIR` with a board wave (DIR/wave/): intrinsics (given, from
calib/, or from the wave itself), the calibration graph, one bundle adjustment, the world
frame, and the figures of the report.

The world frame: the world tags' where any wave image shows them (their corners enter the
bundle adjustment as known points); otherwise the board's own frame at its first pose seen
by the most cameras (conventions.md), which the rig file states in a comment.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.boards import Board, BoardView
from calibration.bundle import BundleResult, FixedPoints, bundle_adjust, initial_board_poses
from calibration.camera_graph import BoardPose, board_pose, link_counts, spanning_poses
from calibration.extrinsics import frame_pose, world_corners
from calibration.intrinsics import IntrinsicsResult, calibrate_views, coverage_grid
from calibration.wave import BoardNotFound, WaveCamera, WaveView, align_moments, group_moments, observations_by_moment, read_wave
from calibration.wave_offsets import estimate_wave_offsets, shift_times
from tracker.align.offsets import OffsetEstimate
from tracker.datatypes import TagDetection
from tracker.detect.detector import TagDetector
from tracker.detect.settings import DetectorSettings
from tracker.errors import DataError
from tracker.geometry.camera import Intrinsics
from tracker.geometry.transforms import invert_transform, make_transform
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec
from tracker.fuse.observations import triangulate_observations
from tracker.offline.real_points import board_distance_errors

log = logging.getLogger("armtrack.calibration")

MAX_INTRINSIC_VIEWS = 40  # Zhang's method on more views of one wave adds time, not accuracy
ROWS, COLS = ("top", "middle", "bottom"), ("left", "centre", "right")


@dataclass
class WaveCalibration:
    rig: CameraRig
    world_frame: str
    bundle: BundleResult
    board_views: dict[str, int]
    links: dict[tuple[str, str], int]
    left_out: dict[str, str]
    intrinsics: dict[str, IntrinsicsResult | None]
    board_distance_rms_mm: float
    board_distance_pairs: int
    moments: list[dict[str, WaveView]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    time_offsets: dict[str, OffsetEstimate] = field(default_factory=dict)
    refined_intrinsics: list[str] = field(default_factory=list)  # cameras whose intrinsics the adjustment fitted

    def report_lines(self) -> list[str]:
        b = self.bundle
        out = [f"## extrinsics from the board wave ({len(self.moments)} instants, one bundle adjustment of "
               f"{len(b.cameras)} cameras and {len(b.T_world_board)} board poses)",
               f"world frame: {self.world_frame}", "",
               "| camera | board views | corners | reprojection RMS (px) | centre sigma (mm) | rotation sigma (deg) "
               "| links (instants shared) |", "|---|---|---|---|---|---|---|"]
        for c in b.cameras:
            links = ", ".join(f"{o} {n}" for (p, q), n in sorted(self.links.items()) for o in (p, q)
                              if c in (p, q) and o != c) or "none"
            out.append(f"| {c} | {self.board_views.get(c, 0)} | {b.corners[c]} | {b.rms_px[c]:.3f} | "
                       f"{b.centre_sigma_mm.get(c, float('nan')):.3f} | {b.rotation_sigma_deg.get(c, float('nan')):.4f} "
                       f"| {links} |")
        if self.refined_intrinsics:
            out.append("")
            out.append(f"intrinsics fitted in the bundle adjustment too: {', '.join(self.refined_intrinsics)} "
                       "(the rig file has the fitted values; the sections above, the wave's own calibration)")
        out.append("")
        out.append(f"board-distance RMS of the wave through this rig (corners of one instant, plain DLT): "
                   f"{self.board_distance_rms_mm:.3f} mm over {self.board_distance_pairs} corner pairs")
        if self.time_offsets:
            out.append("")
            ref = next(iter(self.time_offsets))
            out.append(f"clock offsets from the moving board (against {ref}; corrected time = reported - "
                       "time_offset_s):")
            for e in list(self.time_offsets.values())[1:]:
                out.append(f"{e.camera}: time_offset_s {e.time_offset_s * 1e3:+.2f} ms; pair residual "
                           f"{e.cost_at_zero_px:.3f} px at 0 ms -> {e.cost_px:.3f} px, {e.observations} corners")
        for c, why in self.left_out.items():
            out.append(f"LEFT OUT {c}: {why}")
        return out


def coverage_gaps(views: list[BoardView], image_size: tuple[int, int]) -> list[str]:
    """The parts of the image (of a 3 x 3 grid: 'top-left', 'middle-centre', ...) where no
    board corner was seen."""
    grid = coverage_grid(views, image_size, cols=3, rows=3)
    return [f"{ROWS[r]}-{COLS[c]}" for r in range(3) for c in range(3) if grid[r, c] == 0]


def wave_intrinsics(cam: WaveCamera, board: Board, model: str = "pinhole") -> IntrinsicsResult:
    """One camera's intrinsics from its own wave views (up to MAX_INTRINSIC_VIEWS spread over
    the wave), with a warning naming the parts of the image the board never covered."""
    views = [BoardView(f"{cam.name}:{v.frame}", v.image_px, v.object_m, v.corner_ids) for v in cam.views]
    step = max(1, len(views) // MAX_INTRINSIC_VIEWS)
    try:
        r = calibrate_views(views[::step][:MAX_INTRINSIC_VIEWS], cam.image_size, board, model=model)
    except DataError as exc:
        raise DataError(f"{cam.path}: intrinsics of {cam.name!r} from the wave: {exc}") from None
    gaps = coverage_gaps(views, cam.image_size)
    r.warnings = [w for w in r.warnings if "image cells" not in w]
    if gaps:
        r.warnings.append(f"{cam.name}: the board never covered the image's {', '.join(gaps)}: its lens distortion "
                          "there is extrapolated; wave the board into those parts too")
    return r


def _world_fixed_points(cams: dict[str, WaveCamera], intr: dict[str, Intrinsics], scene: SceneSpec
                        ) -> tuple[list[FixedPoints], dict[str, np.ndarray]]:
    """The world tags' corners seen in the wave (known points of the bundle adjustment) and,
    per camera that saw one, its world -> camera pose from them (PnP). The tags and the
    cameras do not move: each camera's detections of one tag over the wave are one
    measurement (their median corners), not as many independent ones as it has frames
    (which would make the tags' weight, and the poses' confidence, grow with the wave's
    length while their detection bias stays)."""
    corners_w = world_corners(scene)
    sizes = {t.id: t.size_m for t in scene.world_tags}
    T_wt = {t.id: np.array(t.T_world_tag) for t in scene.world_tags}
    fixed, poses = [], {}
    for c, cam in cams.items():
        by_tag: dict[int, list[np.ndarray]] = {}
        for dets in cam.world_tags.values():
            for d in dets:
                by_tag.setdefault(d.tag_id, []).append(d.corners_px)
        if not by_tag:
            continue
        medians = []
        for tag_id, corners in sorted(by_tag.items()):
            px = np.median(np.array(corners), axis=0)
            fixed.append(FixedPoints(c, corners_w[tag_id], px))
            medians.append(TagDetection.from_points(c, 0, tag_id, np.vstack([px.mean(axis=0), px]), 0.0, 0, 0.0))
        r = frame_pose(intr[c], medians, corners_w, sizes, T_wt)
        if r is not None:
            poses[c] = make_transform(r[0], r[1])
    return fixed, poses


def calibrate_wave(dataset: Path, scene: SceneSpec, intrinsics_given: dict[str, Intrinsics],
                   model: str = "pinhole", refine_intrinsics: bool | None = None, progress: bool = True,
                   detector_cfg: DetectorSettings = DetectorSettings(), align: str = "interpolate",
                   time_offsets: bool | None = None) -> WaveCalibration:
    """Calibrate every camera of scene.cameras that the wave links; the others are left out
    with their reason (DataError only when no two cameras can be calibrated). align: how the
    views of free-running cameras are brought to one instant for the bundle adjustment,
    "interpolate" (each corner, align_moments) or "nearest" (each camera's nearest frame as
    taken). time_offsets: estimate each camera's clock offset from the moving board (None:
    when the cameras are free-running, i.e. have timestamps), then fit again on the
    corrected times."""
    if scene.board is None:
        raise DataError(f"{dataset / 'scene.json'}: a wave/ folder needs the 'board' block (which board was waved)")
    board = Board(scene.board)
    world_ids = {t.id for t in scene.world_tags}
    det = TagDetector(detector_cfg) if world_ids else None
    cams, left_out = read_wave(dataset, scene.cameras, board, scene.fps, progress, (det, world_ids) if det else None)
    if not cams and left_out and all(isinstance(e, BoardNotFound) for e in left_out.values()):
        raise DataError(f"{dataset / 'wave'}: the board ({board.describe()}) was never found in any camera's frames "
                        f"({', '.join(f'{c}: {e.path.name}' for c, e in left_out.items())}): check scene.json's "
                        "board (squares, dictionary, inverted)")
    if det is not None:
        det.close()
    return calibrate_wave_cameras(cams, {c: str(e) for c, e in left_out.items()}, scene, intrinsics_given, model,
                                  refine_intrinsics, align, time_offsets, dataset / "wave", progress)


def calibrate_wave_cameras(cams: dict[str, WaveCamera], left_out: dict[str, str], scene: SceneSpec,
                           intrinsics_given: dict[str, Intrinsics], model: str = "pinhole",
                           refine_intrinsics: bool | None = None, align: str = "interpolate",
                           time_offsets: bool | None = None, where: Path = Path("wave"), progress: bool = False
                           ) -> WaveCalibration:
    """calibrate_wave on waves already read (e.g. a part of them, to score the rest).
    progress: a line on stderr as each stage starts (the wave's reading has its own bar)."""
    def stage(text: str) -> None:
        if progress:
            print(f"calibrate: {text}", file=sys.stderr, flush=True)

    board = Board(scene.board)
    cams, left_out = dict(cams), dict(left_out)
    warnings: list[str] = []
    intr: dict[str, Intrinsics] = {}
    intr_results: dict[str, IntrinsicsResult | None] = {}
    for c, cam in list(cams.items()):
        try:
            if c in intrinsics_given:
                intr[c], intr_results[c] = intrinsics_given[c], None
            else:
                r = wave_intrinsics(cam, board, model)
                intr[c], intr_results[c] = r.intrinsics, r
                warnings += r.warnings
                log.info("%s intrinsics from the wave: RMS %.3f px from %d views", c, r.rms_px, len(r.used))
            if intr[c].image_size != cam.image_size:
                raise DataError(f"{cam.path}: frames are {cam.image_size[0]}x{cam.image_size[1]} px but the intrinsics "
                                f"are for {intr[c].image_size[0]}x{intr[c].image_size[1]} px")
        except DataError as exc:
            left_out[c] = str(exc)
            cams.pop(c)
            intr.pop(c, None)
    for c, cam in cams.items():
        if cam.mirrored:
            warnings.append(f"{c}: the board was found only in the mirrored image of {cam.path.name} (a mirrored "
                            "video); its corners were mapped back to the video's pixels")

    stage(f"bundle adjustment of {len(cams)} cameras over {sum(len(c.views) for c in cams.values())} board views")
    # intrinsics from the wave alone are refined with the rig by default: each camera's own
    # views of a board waved mid-volume fix its focal length poorly (the simulator's: 0.9% off,
    # arm tracked 2.1 mm off; refined: 0.10 mm), the views of all cameras together better
    refine = set(cams) if refine_intrinsics else set() if refine_intrinsics is False else {
        c for c in cams if intr_results.get(c) is not None and c not in intrinsics_given}
    fit = _fit_rig(cams, intr, scene, align, refine)
    for c, why in fit.unlinked.items():
        left_out[c] = f"{cams[c].path}: {why}"
    if len(fit.placed) < 2:
        raise DataError(f"{where}: fewer than two cameras could be linked by the board: "
                        + "; ".join(f"{c}: {w}" for c, w in left_out.items()))
    offsets: dict[str, OffsetEstimate] = {}
    free = [c for c in fit.placed if cams[c].free_running]
    if (time_offsets if time_offsets is not None else bool(free)) and len(fit.placed) >= 2:
        rig0 = CameraRig.from_cameras([fit.bundle.cameras[c] for c in fit.placed])
        stage("clock offsets from the moving board")
        offsets = estimate_wave_offsets({c: cams[c] for c in fit.placed}, rig0)
        if any(e.time_offset_s != 0.0 for e in offsets.values()):  # fit again on the corrected times
            cams = {c: shift_times(cam, offsets[c].time_offset_s) if c in offsets else cam for c, cam in cams.items()}
            stage("bundle adjustment again, on the corrected times")
            fit = _fit_rig({c: cams[c] for c in fit.placed}, intr, scene, align, refine)
    ba = fit.bundle
    rig = CameraRig.from_cameras([ba.cameras[c].with_time_offset(offsets[c].time_offset_s if c in offsets else 0.0)
                                  for c in fit.placed])
    rms, pairs = board_distance_rms(rig, fit.moments)
    return WaveCalibration(rig, fit.world_frame, ba, {c: sum(1 for m in fit.views.values() if c in m) for c in fit.placed},
                           fit.links, left_out, intr_results, rms, pairs, fit.moments, warnings, offsets,
                           sorted(refine & set(fit.placed)))


@dataclass
class _Fit:
    bundle: BundleResult
    world_frame: str
    placed: list[str]
    unlinked: dict[str, str]
    moments: list[dict[str, WaveView]]  # as grouped (each view as taken)
    views: dict[int, dict[str, WaveView]]  # what the bundle adjustment fitted (brought to each instant)
    links: dict[tuple[str, str], int]


def _fit_rig(cams: dict[str, WaveCamera], intr: dict[str, Intrinsics], scene: SceneSpec, align: str,
             refine_intrinsics: set[str]) -> _Fit:
    """Group the views by instant, bring them to it, link the cameras, place them along the
    best-linked pairs, fix the world frame and adjust everything together."""
    moments = group_moments(cams)
    fit_moments = align_moments(cams, moments) if align == "interpolate" else moments
    poses: list[dict[str, BoardPose]] = []
    for m in fit_moments:
        poses.append({c: p for c, v in m.items() if (p := board_pose(v, intr[c])) is not None})
    T_cam_root, unlinked = spanning_poses(sorted(cams), poses)
    placed = sorted(T_cam_root)
    links = {k: n for k, n in link_counts(poses).items() if k[0] in T_cam_root and k[1] in T_cam_root}
    if len(placed) < 2:
        return _Fit(BundleResult({}, {}, {}, {}), "", placed, unlinked, moments, {}, links)
    world_ids = {t.id for t in scene.world_tags}
    fixed, tag_poses = _world_fixed_points({c: cams[c] for c in placed}, intr, scene) if world_ids else ([], {})
    counts = {m: sum(1 for c in p if c in T_cam_root) for m, p in enumerate(poses)}
    ref = min(counts, key=lambda m: (-counts[m], min(v.time_s for v in moments[m].values())))
    if tag_poses:
        c = min(tag_poses, key=lambda c: placed.index(c))
        T_root_world = invert_transform(T_cam_root[c]) @ tag_poses[c]
        world = f"the world tags' ({sorted(world_ids)}; seen by {', '.join(sorted(tag_poses))} in the wave)"
    else:
        c = min((c for c in poses[ref] if c in T_cam_root), key=lambda c: poses[ref][c].rms_px)
        T_root_world = invert_transform(T_cam_root[c]) @ poses[ref][c].T_cam_board
        world = (f"the board's own frame at its first pose seen by the most cameras ({counts[ref]}: instant {ref}, "
                 f"{c} frame {fit_moments[ref][c].frame}, t = {fit_moments[ref][c].time_s:.3f} s); "
                 "no world tag was seen")
        fixed = []
    T_cam_world = {c: T @ T_root_world for c, T in T_cam_root.items()}
    T_world_board = initial_board_poses(T_cam_world, poses)
    views = {m: {c: fit_moments[m][c] for c in p if c in T_cam_world} for m, p in enumerate(poses)}
    views = {m: v for m, v in views.items() if v and m in T_world_board}
    if not fixed:
        T_world_board[ref] = np.eye(4)
    ba = bundle_adjust({c: intr[c] for c in placed}, T_cam_world, T_world_board, views, fixed, ref, refine_intrinsics)
    return _Fit(ba, world, placed, unlinked, moments, views, links)


def board_distance_rms(rig: CameraRig, moments: list[dict[str, WaveView]]) -> tuple[float, int]:
    """The wave's board corners of one instant triangulated by plain DLT through the rig:
    RMS of (distance between two corners - the board's) in mm, and the number of pairs."""
    obs, board = observations_by_moment(moments)
    pts, _, _ = triangulate_observations(rig.cameras, obs, "dlt")
    e, _ = board_distance_errors(pts, board)
    return (float(np.sqrt(np.mean(e**2))) * 1e3 if len(e) else float("nan")), len(e)

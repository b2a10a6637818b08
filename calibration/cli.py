"""`armtrack calibrate ...` (registered through the armtrack.commands entry point).

    armtrack calibrate --dataset DIR --out rig.yaml
    armtrack calibrate intrinsics (--images DIR | --video FILE | --camera SRC) --board chessboard
                                  --squares 12x9 --square-m 0.03 --out cam0.yaml
    armtrack calibrate extrinsics --scene scene.json --frames cam0=DIR --intrinsics cam0=cam0.yaml ... --out rig.yaml
    armtrack calibrate stereo --left DIR --right DIR --board chessboard --squares 10x7 --square-m 1
    armtrack calibrate arm --dataset DIR [--rig rig.yaml] [--joints encoders.csv] [--out arm.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tracker.errors import ConfigError, DataError


def _board_spec(a: argparse.Namespace):
    from calibration.boards import parse_squares
    from tracker.io.scene import BoardSpec

    if a.squares is None or a.square_m is None:
        raise ConfigError("--squares and --square-m are required (squares as printed, e.g. --squares 12x9 --square-m 0.03)")
    try:
        sx, sy = parse_squares(a.squares)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if a.square_m <= 0:
        raise ConfigError(f"--square-m: expected a positive edge length in metres, got {a.square_m}")
    return BoardSpec(type=a.board, squares_x=sx, squares_y=sy, square_m=a.square_m, marker_m=a.marker_m,
                     dictionary=a.dictionary)


def _add_board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", choices=["chessboard", "charuco"], default="chessboard")
    p.add_argument("--squares", help="squares as printed, COLSxROWS (the paper's board: 12x9)")
    p.add_argument("--square-m", type=float, help="square edge, metres")
    p.add_argument("--marker-m", type=float, help="ChArUco marker edge, metres (default 0.75 x square)")
    p.add_argument("--dictionary", help="ChArUco aruco dictionary (default DICT_5X5_100)")


def _pairs(values: list[str] | None, what: str) -> dict[str, Path]:
    out = {}
    for v in values or []:
        if "=" not in v:
            raise ConfigError(f"--{what}: expected CAMERA=PATH, got {v!r}")
        k, p = v.split("=", 1)
        out[k] = Path(p)
    return out


def cmd_intrinsics(a: argparse.Namespace) -> int:
    from calibration.boards import Board
    from calibration.dataset import intrinsics_from_folder
    from calibration.intrinsics import calibrate_views
    from calibration.live import collect_views, terminal_status
    from tracker.io.rig import write_intrinsics
    from tracker.live.sources import OpenCVCamera, VideoSource

    board = Board(_board_spec(a))
    given = [x for x in (a.images, a.video, a.camera) if x]
    if len(given) != 1:
        raise ConfigError("give exactly one of --images DIR, --video FILE or --camera SOURCE")
    if a.images:
        result = intrinsics_from_folder(Path(a.images), board, a.model, a.coeffs)
    else:
        if a.video:
            src = VideoSource(a.video)

            def frames():
                i = 0
                while True:
                    img = src.read(i)
                    if img is None:
                        return
                    yield img
                    i += 1
        else:
            cam = OpenCVCamera(a.camera)
            cam.open()

            def frames():
                while True:
                    cam.grab()
                    yield cam.retrieve()
        views, size, n = collect_views(frames(), board, a.views, status=terminal_status)
        print()
        if size is None:
            raise DataError(f"{a.video or a.camera}: no frames could be read")
        result = calibrate_views(views, size, board, {}, a.model, a.coeffs)
    for line in result.report_lines():
        print(line)
    write_intrinsics(a.out, result.intrinsics)
    if a.report:
        Path(a.report).write_text("# Intrinsics calibration\n\n" + "\n".join(result.report_lines()) + "\n")
    print(f"intrinsics written to {a.out}")
    return 0


def cmd_extrinsics(a: argparse.Namespace) -> int:
    from calibration.extrinsics import calibrate_extrinsics
    from tracker.detect.detector import TagDetector
    from tracker.detect.settings import DetectorSettings
    from tracker.io.rig import CameraRig, read_intrinsics, write_rig
    from tracker.io.scene import read_scene
    from tracker.live.sources import FolderSource

    scene = read_scene(a.scene)
    frames = _pairs(a.frames, "frames")
    intr = {k: read_intrinsics(v) for k, v in _pairs(a.intrinsics, "intrinsics").items()}
    if not frames:
        raise ConfigError("--frames CAMERA=DIR: at least one camera's frames are needed")
    missing = [c for c in frames if c not in intr]
    if missing:
        raise ConfigError(f"--intrinsics: no intrinsics for cameras {missing}")
    world_ids = {t.id for t in scene.world_tags}
    cams = []
    for cam, folder in frames.items():
        src = FolderSource(folder)
        det = TagDetector(DetectorSettings())
        idx = src.indices[:: max(1, len(src.indices) // a.max_frames)][: a.max_frames]
        dets = []
        for i in idx:
            img = src.read(i)
            if img is not None:
                dets.append([d for d in det.detect(img, cam, i) if d.tag_id in world_ids])
        e = calibrate_extrinsics(cam, intr[cam], dets, scene)
        print(e.report_line())
        for w in e.warnings:
            print(f"WARNING: {w}")
        cams.append(e.camera)
    write_rig(a.out, CameraRig.from_cameras(cams))
    print(f"rig written to {a.out}")
    return 0


def cmd_stereo(a: argparse.Namespace) -> int:
    from calibration.boards import Board
    from calibration.dataset import image_files
    from calibration.intrinsics import calibrate_intrinsics
    from calibration.stereo import calibrate_stereo
    from tracker.live.sources import read_gray

    board = Board(_board_spec(a))
    res = {}
    for side, folder in (("left", a.left), ("right", a.right)):
        files = image_files(Path(folder))
        # pair views by their index in name order
        res[side] = calibrate_intrinsics(((f"{k:04d}", read_gray(p)) for k, p in enumerate(files)), board)
        print(f"{side}: RMS {res[side].rms_px:.3f} px, fx {res[side].intrinsics.fx:.2f} px, fy {res[side].intrinsics.fy:.2f} px")
    s = calibrate_stereo(res["left"].views, res["right"].views, res["left"].intrinsics, res["right"].intrinsics)
    print(f"stereo: {s.pairs} pairs, RMS {s.rms_px:.3f} px, baseline {s.baseline:.4f} (square units: "
          f"{'metres' if a.square_m != 1 else 'squares'}), relative rotation {s.rotation_deg:.3f} deg")
    return 0


def cmd_calibrate(a: argparse.Namespace) -> int:
    if getattr(a, "calibrate_cmd", None) is not None:
        return a.calibrate_func(a)
    if not a.dataset or not a.out:
        raise ConfigError("armtrack calibrate: give --dataset DIR --out rig.yaml, or a subcommand "
                          "(intrinsics, extrinsics, stereo)")
    from calibration.dataset import (
        calibrate_dataset,
        load_intrinsics_dir,
        write_calibration,
    )
    from tracker.io.scene import read_scene

    given = None
    if a.intrinsics_dir:
        given = load_intrinsics_dir(Path(a.intrinsics_dir), read_scene(Path(a.dataset) / "scene.json").cameras)
    result, _ = calibrate_dataset(a.dataset, given, model=a.model, progress=not a.quiet, refine=a.refine_with_joints,
                                  time_offsets=a.time_offsets, refine_intrinsics=a.refine_intrinsics,
                                  rolling_shutter=a.rolling_shutter)
    for line in result.report_lines():
        print(line)
    for p in write_calibration(result, a.out):
        print(f"written: {p}")
    return 0


def cmd_arm(a: argparse.Namespace) -> int:
    from calibration.arm import calibrate_arm_dataset, write_arm_calibration
    from tracker.io.rig import read_rig
    from tracker.io.scene import read_scene

    dataset = Path(a.dataset)
    scene = read_scene(dataset / "scene.json")
    rig_path = Path(a.rig) if a.rig else dataset / "rig.yaml"
    rig = read_rig(rig_path)
    cal = calibrate_arm_dataset(dataset, rig, scene, a.joints, a.zero_offsets, a.max_frames, progress=not a.quiet)
    for line in cal.report_lines():
        print(line)
    out = Path(a.out) if a.out else rig_path.parent / "arm.json"
    for p in write_arm_calibration(out, scene.arm, cal):
        print(f"written: {p}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("calibrate", help="calibrate cameras: intrinsics from boards, extrinsics from a board wave "
                                         "or world tags")
    c.add_argument("--time-offsets", dest="time_offsets", action=argparse.BooleanOptionalAction, default=None,
                   help="estimate each camera's clock offset (time_offset_s) from the moving joint tags "
                        "(default: when the data set has timestamps.csv files)")
    c.add_argument("--rolling-shutter", dest="rolling_shutter", action="store_true",
                   help="estimate each camera's rolling-shutter line delay (line_delay_s) with its clock offset "
                        "from the moving joint tags' shape; a camera whose delay is not significant is written "
                        "as a global shutter")
    c.add_argument("--dataset", help="data-set folder: scene.json, calib/<camera>/ board images, frames/<camera>/, "
                                     "wave/<camera>.mp4 (a board waved through the volume: extrinsics from it)")
    c.add_argument("--out", help="rig YAML to write (with --dataset)")
    c.add_argument("--intrinsics-dir", help="use <camera>.yaml intrinsics from this folder instead of calib/")
    c.add_argument("--model", choices=["pinhole", "fisheye"], default="pinhole")
    c.add_argument("--refine-with-joints", action="store_true",
                   help="bundle-adjust all cameras together with the joint tags seen by several cameras "
                        "(measured: better camera poses, no better tracking; see benchmarks/results.md)")
    c.add_argument("--refine-intrinsics", action=argparse.BooleanOptionalAction, default=None,
                   help="with a board wave (DIR/wave/): fit every camera's intrinsics in the bundle adjustment too "
                        "(default: only those calibrated from the wave itself)")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_calibrate, calibrate_cmd=None)
    cs = c.add_subparsers(dest="calibrate_cmd", metavar="STEP")

    i = cs.add_parser("intrinsics", help="one camera's intrinsics from board images, a video or a live camera")
    i.add_argument("--images", help="folder of board images")
    i.add_argument("--video", help="video file: views are picked automatically")
    i.add_argument("--camera", help="live OpenCV source (device index or URL): views captured automatically")
    i.add_argument("--views", type=int, default=20, help="views to collect from a video or live camera")
    _add_board_args(i)
    i.add_argument("--model", choices=["pinhole", "fisheye"], default="pinhole")
    i.add_argument("--coeffs", type=int, choices=[5, 8], default=5, help="pinhole distortion coefficients")
    i.add_argument("--out", required=True, help="intrinsics YAML (OpenCV FileStorage)")
    i.add_argument("--report", help="also write the report as Markdown here")
    i.set_defaults(calibrate_func=cmd_intrinsics)

    e = cs.add_parser("extrinsics", help="world -> camera poses by PnP against the world and anchor tags")
    e.add_argument("--scene", required=True, help="scene.json with world_tags")
    e.add_argument("--frames", action="append", help="CAMERA=DIR of frames (repeat per camera)")
    e.add_argument("--intrinsics", action="append", help="CAMERA=FILE intrinsics YAML (repeat per camera)")
    e.add_argument("--max-frames", type=int, default=60)
    e.add_argument("--out", required=True, help="rig YAML")
    e.set_defaults(calibrate_func=cmd_extrinsics)

    r = cs.add_parser("arm", help="the arm's base pose and tag mounts (T_link_tag) from a recorded motion")
    r.add_argument("--dataset", required=True, help="data-set folder whose scene.json has a nominal 'arm' block")
    r.add_argument("--rig", help="rig YAML (default DIR/rig.yaml)")
    r.add_argument("--joints", help="encoder readings CSV (frame,timestamp_s,joint,angle_rad); without them the "
                                    "angles of every frame set are estimated too")
    r.add_argument("--zero-offsets", action="store_true", help="with --joints: estimate each joint's zero offset")
    r.add_argument("--max-frames", type=int, help="use the first N frames")
    r.add_argument("--out", help="arm calibration JSON (default arm.json beside the rig)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(calibrate_func=cmd_arm)

    s = cs.add_parser("stereo", help="relative pose of two cameras from synchronised board images")
    s.add_argument("--left", required=True)
    s.add_argument("--right", required=True)
    _add_board_args(s)
    s.set_defaults(calibrate_func=cmd_stereo)

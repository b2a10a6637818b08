"""`armtrack`: one command, many subcommands. Errors a user can fix are printed as one
clear message (file, field, what was expected) with exit code 2, never a traceback."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from tracker.errors import ConfigError, DataError, format_validation_error
from tracker.io.rig import CalibrationFileError

log = logging.getLogger("armtrack")

DEFAULT_SIM_CONFIG = "configs/sim.yaml"


def _methods(s: str) -> list[str]:
    from tracker.fuse.settings import METHODS

    ms = [m.strip() for m in s.split(",") if m.strip()]
    bad = [m for m in ms if m not in METHODS]
    if bad or not ms:
        raise argparse.ArgumentTypeError(f"--method: expected a comma-separated list of {', '.join(METHODS)}, got {s!r}")
    return ms


def cmd_sim(a: argparse.Namespace) -> int:
    from tracker.io.config import load_config
    from tracker.sim.dataset import write_dataset
    from tracker.sim.settings import default_sim_settings

    if a.config:
        cfg = load_config(a.config)
        if cfg.sim is None:
            raise ConfigError(f"{a.config}: no 'sim' block")
        sim = cfg.sim
    else:
        sim = default_sim_settings()
    updates = {}
    if a.frames is not None:
        updates["frames"] = a.frames
    if a.seed is not None:
        updates["seed"] = a.seed
    if updates:
        from pydantic import ValidationError

        try:  # model_copy would take them unchecked (0 frames gave an empty data set)
            sim = type(sim).model_validate({**sim.model_dump(), **updates})
        except ValidationError as exc:
            raise ConfigError(format_validation_error("armtrack sim", exc).replace("armtrack sim: ", "--")) from None
    if a.wave is not None and a.wave < 10:
        raise ConfigError(f"--wave: expected at least 10 frames of the board wave, got {a.wave}")
    out = write_dataset(sim, a.out, with_calib=not a.no_calib and a.wave is None)
    if a.wave is not None:
        import json

        from tracker.sim.scene import SimWorld
        from tracker.sim.wave import WAVE_BOARD, write_wave

        write_wave(SimWorld(sim), out, a.wave)
        scene = json.loads((out / "scene.json").read_text())
        scene["board"] = WAVE_BOARD.model_dump(exclude_none=True)  # the waved board (intrinsics come from it too)
        (out / "scene.json").write_text(json.dumps(scene, indent=2) + "\n")
    print(f"data set written to {out}/ (frames/, {'wave/' if a.wave else 'calib/'}, scene.json, gt.csv); "
          f"true rig: {out / 'rig_true.yaml'}")
    return 0


def cmd_track(a: argparse.Namespace) -> int:
    from tracker.io.config import load_config
    from tracker.offline.track import track_config, track_dataset

    if a.replay:
        from tracker.offline.track import replay_recording

        summary, scene = replay_recording(a.replay, a.out, a.method, rig_path=a.rig, progress=not a.quiet)
    elif a.dataset:
        if not a.rig:
            raise ConfigError("--rig: required with --dataset (a rig YAML, e.g. from `armtrack calibrate --dataset`)")
        rrd = None
        if a.rerun:
            if a.rerun[0] != "save" or len(a.rerun) != 2:
                raise ConfigError("--rerun: offline tracking supports `--rerun save FILE.rrd`")
            rrd = a.rerun[1]
        subsets = None
        if a.camera_pairs:
            from itertools import combinations

            from tracker.io.scene import read_scene

            cams = read_scene(Path(a.dataset) / "scene.json").cameras
            subsets = [list(c) for c in combinations(cams, 2)]
        arm = None
        if a.arm:
            from tracker.arm.model import read_arm_file

            arm = read_arm_file(a.arm)
        summary, scene = track_dataset(a.dataset, a.rig, a.out, a.method, progress=not a.quiet, rerun_save=rrd,
                                       subsets=subsets, arm=arm)
        if rrd:
            print(f"Rerun recording: {rrd} (open it with: rerun {rrd})")
    elif a.config:
        cfg = load_config(a.config)
        rig = None
        if a.rig:
            from tracker.io.rig import read_rig

            rig = read_rig(a.rig)
        methods = a.method if a.method_given else [cfg.fusion.method]
        summary, scene = track_config(cfg, a.out, methods, progress=not a.quiet, rig=rig)
    else:
        raise ConfigError("armtrack track: give --dataset DIR --rig rig.yaml, --config FILE, or --replay DIR")
    for line in summary.lines([j.name for j in scene.joints]):
        print(line)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="armtrack", description="Multi-camera AprilTag tracking of robot-arm joints.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("sim", help="write a simulated data set (frames, board views, scene.json, gt.csv, true rig)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--config", help="config YAML with a 'sim' block (default: the built-in three-camera rig)")
    s.add_argument("--frames", type=int, help="number of frame sets")
    s.add_argument("--seed", type=int)
    s.add_argument("--no-calib", action="store_true", help="skip the calibration board views")
    s.add_argument("--wave", type=int, metavar="N", help="also N frames per camera of a ChArUco board waved through "
                   "the volume (wave/, instead of calib/: `calibrate --dataset` then takes intrinsics and "
                   "extrinsics from it); one pass of the wave takes N / fps seconds")
    s.set_defaults(func=cmd_sim)

    t = sub.add_parser("track", help="offline tracking of a data set or configured files -> poses JSON Lines")
    t.add_argument("--dataset", help="data-set folder (frames/, scene.json)")
    t.add_argument("--config", help="config YAML (cameras with file sources, rig, scene)")
    t.add_argument("--replay", help="a recording folder of `armtrack serve --record`: fuse its detections again")
    t.add_argument("--rig", help="rig YAML")
    t.add_argument("--out", required=True, help="poses JSON Lines file")
    t.add_argument("--method", type=_methods, default=None,
                   help="nview | pairwise_centroid, or both comma-separated (one file each); default nview")
    t.add_argument("--rerun", nargs=2, metavar=("save", "FILE"), help="log to a Rerun recording: --rerun save FILE.rrd")
    t.add_argument("--camera-pairs", action="store_true",
                   help="also fuse every camera pair (binocular), one more file per method and pair")
    t.add_argument("--arm", help="arm JSON (`armtrack calibrate arm`): replaces scene.json's arm block")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_track)

    r = sub.add_parser("report", help="accuracy report of poses against truth: HTML, Markdown and JSON")
    r.add_argument("--poses", action="append", required=True, metavar="[LABEL=]FILE",
                   help="poses JSON Lines (repeat to compare runs: methods, camera subsets)")
    r.add_argument("--gt", help="per-frame ground truth gt.csv")
    r.add_argument("--truth-points", help="fixed truth points YAML (named poses held over frames or times)")
    r.add_argument("--rig", help="rig YAML, for the calibration summary and error against distance")
    r.add_argument("--commanded", help="the robot's commanded poses YAML: ISO 9283 pose accuracy and repeatability")
    r.add_argument("--encoders", help="with --commanded: encoder readings CSV (frame,timestamp_s,joint,angle_rad)")
    r.add_argument("--arm", help="with --commanded: scene.json or arm.json with the arm block (joint-angle commands)")
    r.add_argument("--iso-point", default="end_effector",
                   help="with --commanded: the measured point, end_effector (default) or a joint tag's name")
    r.add_argument("--out", required=True, help="output folder")
    r.set_defaults(func=cmd_report)

    from tracker.net.cli import register as register_camera  # imports nothing heavy until run

    register_camera(sub)
    for register in _extra_commands():
        register(sub)
    return p


def cmd_report(a: argparse.Namespace) -> int:
    from tracker.offline.report import build_report

    files = {}
    for item in a.poses:
        label, _, path = item.rpartition("=") if "=" in item else ("", "", item)
        p = Path(path)
        files[label or p.stem] = p
    out = build_report(files, a.out, Path(a.gt) if a.gt else None, Path(a.truth_points) if a.truth_points else None,
                       Path(a.rig) if a.rig else None, Path(a.commanded) if a.commanded else None,
                       Path(a.encoders) if a.encoders else None, a.iso_point, Path(a.arm) if a.arm else None)
    for k, p in out.items():
        print(f"{k}: {p}")
    return 0


def _extra_commands():
    """Subcommands of the packages beside the core (calibration, server), found through the
    "armtrack.commands" entry points so that tracker never imports them."""
    from importlib.metadata import entry_points

    regs = []
    for ep in sorted(entry_points(group="armtrack.commands"), key=lambda e: e.name):
        try:
            regs.append(ep.load())
        except ImportError as exc:  # a broken optional part must not take the CLI down
            log.warning("armtrack: subcommand %s unavailable (%s)", ep.name, exc)
    return regs


class _PlainFormatter(logging.Formatter):
    """Log lines for a person: the message alone, "warning: " / "error: " before those that
    are (-v adds the time, level and logger name)."""

    def format(self, record: logging.LogRecord) -> str:
        msg = super().format(record)
        return msg if record.levelno < logging.WARNING else f"{record.levelname.lower()}: {msg}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if a.verbose:
        logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    else:
        handler = logging.StreamHandler()
        handler.setFormatter(_PlainFormatter())
        logging.basicConfig(level=logging.INFO, handlers=[handler])
    if getattr(a, "command", None) is None:
        parser.print_help()
        return 0
    if hasattr(a, "method"):
        a.method_given = a.method is not None
        if a.method is None:
            a.method = ["nview"]
    try:
        return int(a.func(a) or 0)
    except (ConfigError, DataError, CalibrationFileError) as exc:
        print(f"armtrack {a.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

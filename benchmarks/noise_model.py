"""The noise model and the statistical gate (tracker/fuse/noise.py, stat_gate.py) against the
older threshold gate, plain DLT and the paper's method: the ideal and the realistic simulator
(four cameras at 1.7 m, and three of them), genuine outliers, and real cameras (caliscope's
four-camera rig, OpenCV's stereo chessboards). Writes the `noise_model` section of
benchmarks/results.md.

    python benchmarks/noise_model.py [--sets 24]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.datatypes import FrameSet  # noqa: E402
from tracker.fuse.noise import NoiseModel, RunningNoise  # noqa: E402
from tracker.fuse.observations import triangulate_observations  # noqa: E402
from tracker.fuse.settings import FusionSettings  # noqa: E402
from tracker.fuse.stage import fuse_frameset  # noqa: E402
from tracker.offline.real_points import board_distance_errors, read_caliscope  # noqa: E402
from tracker.sim.evaluate import dlt_center_errors, four_camera_scene  # noqa: E402
from tracker.sim.realism import knocked, spoilt_views  # noqa: E402

SHARED = Path(os.environ.get("ARMTRACK_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"
GATES = {"nview (threshold gate, before)": FusionSettings(gate="threshold"), "nview (chi2 gate, now)": FusionSettings()}


def fused_errors(world, rig, sets, cams, method: str, settings: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
    """(errors m, normalised errors) of a method run as the Tracker runs it (noise learnt)."""
    sub = rig.subset(cams)
    noise = RunningNoise(NoiseModel.from_cameras(sub.cameras, settings.pixel_sigma_px))
    errs, z = [], []
    for fs in sets:
        truth = world.true_centers(fs.frame)
        fs2 = FrameSet(fs.frame, fs.timestamp, {c: fs.detections[c] for c in cams if c in fs.detections})
        est = fuse_frameset(fs2, sub, world.scene_spec(), method, settings, noise.model())
        # the noise is learnt from nview's accepted views (as the Tracker does, whatever the method)
        noise.add_estimates(est if method == "nview" else
                            fuse_frameset(fs2, sub, world.scene_spec(), "nview", settings, noise.model()))
        for e in est:
            d = e.position_w - truth[e.tag_id]
            errs.append(np.linalg.norm(d))
            z.append(float(np.sqrt(d @ np.linalg.solve(e.covariance_m2, d))) if e.covariance_m2 is not None else np.nan)
    return np.array(errs), np.array(z)


def _row(label, e, z=None, extra=()):
    zs = f"{np.nanmedian(z):.2f}" if z is not None and len(z) else "-"
    return [*extra, label, len(e), f"{1e3 * np.median(e):.3f}", f"{1e3 * np.percentile(e, 96):.3f}", zs]


def method_rows(world, rig, sets, cams, extra) -> list:
    rows = [_row("plain DLT (centres, all views)", dlt_center_errors(world, rig, sets, cams), None, extra)]
    rows.append(_row("pairwise_centroid (paper)", *fused_errors(world, rig, sets, cams, "pairwise_centroid",
                                                               FusionSettings()), extra))
    for label, s in GATES.items():
        rows.append(_row(label, *fused_errors(world, rig, sets, cams, "nview", s), extra))
    return rows


def scene_rows(n: int) -> str:
    """Ideal vs realistic, 3 and 4 cameras, every method (the table accuracy.py shows too)."""
    rows = []
    for realistic in (False, True):
        world, rig, sets = four_camera_scene(n, realistic, progress=True)
        for k in (3, 4):
            rows += method_rows(world, rig, sets, rig.names[:k], ("realistic" if realistic else "ideal", k))
    return md_table(["scene", "cameras", "method", "n", "median mm", "p96 mm", "median z"], rows)


def real_rows(data: str, rig, obs, board_points, digits: int) -> list[list]:
    """Rows of the real-camera table: plain DLT and nview with either gate, board-distance
    errors x 1000 (mm for metres, thousandths of a square for square units)."""
    rows = []
    for label, m, g in (("plain DLT", "dlt", "chi2"), ("nview threshold gate", "nview", "threshold"),
                        ("nview chi2 gate", "nview", "chi2")):
        pts, covs, _ = triangulate_observations(rig.cameras, obs, m, gate=g)
        e, z = board_distance_errors(pts, board_points, covs if m == "nview" else None)
        rows.append([data, label, len(e), f"{1e3 * np.sqrt(np.mean(e**2)):.{digits}f}",
                     f"{1e3 * np.percentile(np.abs(e), 96):.{digits}f}", "-" if z is None else f"{np.median(np.abs(z)):.2f}"])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", type=int, default=24)
    a = ap.parse_args()
    t0 = time.time()
    out = [f"## Noise model and statistical gate (benchmarks/noise_model.py)\n\nMachine: {machine_info()} "
           "(shared with three other engineers' jobs while it ran: times are not comparable, errors are)\n",
           f"Four cameras at 1.7 m (and the first three of them), {a.sets} frame sets of the three-joint arm. "
           "Ideal: true rig, noise 2 DN, blur 0.6 px. Realistic (sim.realism): the rig given to the tracker 0.5 px "
           "RMS off over the working volume, joint tags bowed 0.2-0.5 mm, noise 4 DN, blur 0.9 px. 'median z': the "
           "median of each error normalised by its reported covariance, sqrt(e' C^-1 e); honest = 1.54 "
           "(3-d Gaussian), within a factor of 2 = 0.77-3.1.\n",
           "### Ideal vs realistic, every method\n\n" + scene_rows(a.sets) + "\n"]
    world, rig, sets = four_camera_scene(a.sets, True, progress=True)
    rows = []
    for k in (3, 4):
        cams = rig.names[:k]
        for kind in ("5px_corner", "5px_tag", "wrong_place", "knocked 1 deg"):
            r, s = (knocked(rig, cams[-1], 1.0), sets) if kind.startswith("knocked") else \
                (rig, spoilt_views(sets, kind, cams, seed=k))
            rows += method_rows(world, r, s, cams, (kind, k))
    out.append("### Realistic, one genuine outlier view per joint and frame set (a camera knocked: every set)\n\n" +
               md_table(["outlier", "cameras", "method", "n", "median mm", "p96 mm", "median z"], rows) + "\n")
    rows = []
    d = SHARED / "caliscope-4cam"
    if d.is_dir():
        crig, obs, board = read_caliscope(d)
        rows += real_rows("caliscope-4cam (mm)", crig, obs, board, digits=3)
    d = SHARED / "opencv-chessboards"
    if d.is_dir():
        from calibration.boards import Board
        from calibration.stereo import stereo_from_photos
        from tracker.io.scene import BoardSpec

        board = Board(BoardSpec(type="chessboard", squares_x=10, squares_y=7, square_m=1.0))
        with tempfile.TemporaryDirectory() as tmp:
            sp = stereo_from_photos(d, board, Path(tmp))
        rows += real_rows("opencv-chessboards (squares x 1000)", sp.rig, sp.observations, sp.board_points, digits=2)
    if rows:
        out.append("### Real cameras: distances between board corners against the board\n\n'median z' here: median "
                   "|error / predicted std| of each distance, honest = 0.674.\n\n" +
                   md_table(["data (unit)", "method", "distances", "RMS", "p96 abs", "median z"], rows) + "\n")
    out.append(f"Total {time.time() - t0:.0f} s.\n")
    body = "\n".join(out)
    print(body)
    write_section("noise_model", body)


if __name__ == "__main__":
    main()

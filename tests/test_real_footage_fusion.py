"""nview no worse than plain DLT on the second real recording of the shared data: the
board corners detected in caliscope-4cam's footage (four webcams, free-running, a ChArUco
board waved through the volume), grouped by instant, through the rig ArmTrack calibrates
from that footage and through caliscope's own. Scored by the board's geometry (distance
between two corners of one instant), whole and in halves by instant, each learning its noise
from scratch.

Which settings were chosen where (benchmarks/results.md, `real_fusion`): the gate's tail (2)
on xy.csv, earlier, checked here; the gate's motion term (0.75 mm) and the point as the DLT
of the kept views on this footage, checked on xy.csv (tests/test_real_rigs.py). The last two
tests below hold the measurements that made the footage choose them."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.offline.real_points import board_distance_errors, triangulate_observations


def rms_mm(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) * 1e3


def halves(obs: dict) -> dict[str, dict]:
    keys = sorted(obs)  # by instant, then corner
    mid = keys[len(keys) // 2][0]
    return {"1st half": {k: v for k, v in obs.items() if k[0] < mid},
            "2nd half": {k: v for k, v in obs.items() if k[0] >= mid}, "whole": obs}


@pytest.fixture(scope="module")
def footage(shared_data):
    """(our rig, caliscope's rig, observations, board points) of the footage: one board-wave
    calibration (~12-20 s) for the module."""
    from calibration.dataset import load_intrinsics_dir
    from calibration.wave import observations_by_moment
    from calibration.wave_calibration import calibrate_wave
    from tracker.io.rig import read_rig
    from tracker.io.scene import read_scene

    ds = shared_data / "caliscope-4cam" / "footage"
    if not (ds / "wave").is_dir():
        pytest.skip(f"caliscope-4cam footage not found at {ds}")
    sc = read_scene(ds / "scene.json")
    r = calibrate_wave(ds, sc, load_intrinsics_dir(ds / "intrinsics", sc.cameras), progress=False)
    obs, board = observations_by_moment(r.moments)
    return r.rig, read_rig(ds / "caliscope_rig.yaml"), obs, board


# measured board-distance RMS (mm) of plain DLT: 1st half, 2nd half, whole
DLT_MM = {"ours": (0.253, 0.481, 0.383), "caliscope": (0.394, 0.546, 0.476)}


@pytest.mark.parametrize("which", ["ours", "caliscope"])
def test_footage_nview_no_worse_than_dlt_on_each_half(footage, which):
    """Measured (mm RMS, DLT / nview): our rig 0.253 / 0.253, 0.481 / 0.481, 0.383 / 0.383;
    caliscope's 0.394 / 0.394, 0.546 / 0.546, 0.476 / 0.476: the gate drops no view that
    moves a point here (before: 0.348, 0.492, 0.412 and 0.499, 0.528, 0.511, worse on five of
    six). Median |z| of the distances 0.37-0.43 (honest 0.674: cautious, within 2x)."""
    ours, theirs, obs, board = footage
    rig = ours if which == "ours" else theirs
    for (h, part), dlt_ref in zip(halves(obs).items(), DLT_MM[which]):
        dlt, _, _ = triangulate_observations(rig, part, "dlt")
        nv, covs, scales = triangulate_observations(rig, part, "nview")
        e_dlt, _ = board_distance_errors(dlt, board)
        e_nv, z = board_distance_errors(nv, board, covs)
        print(f"footage through {which} rig, {h}: {len(e_nv)} distances, DLT {rms_mm(e_dlt):.4f} mm, nview "
              f"{rms_mm(e_nv):.4f} mm RMS, median |z| {np.median(np.abs(z)):.2f}, scales "
              f"{ {c: round(s, 2) for c, s in scales.items()} }")
        assert len(e_dlt) > 1400 and len(e_nv) == len(e_dlt)
        assert rms_mm(e_dlt) == pytest.approx(dlt_ref, rel=0.25)  # the calibration's figure, measured beside
        assert rms_mm(e_nv) <= rms_mm(e_dlt)
        assert 0.674 / 2 < np.median(np.abs(z)) < 0.674 * 2


def test_footage_chose_the_gate_motion_term(footage):
    """Why the gate's noise has a metric part: without it (motion 0) the gate drops near
    cameras' views (cam0 at 0.63 m: residuals 3.5-5 px where the rest saw 0.5-3 px) and is
    worse than DLT on the 2nd half through our rig: measured 0.4870 against 0.4810 mm (0.75
    mm: 0.4810, the default)."""
    ours, _, obs, board = footage
    part = halves(obs)["2nd half"]
    e_dlt, _ = board_distance_errors(triangulate_observations(ours, part, "dlt")[0], board)
    e_0, _ = board_distance_errors(triangulate_observations(ours, part, "nview", motion_m=0.0)[0], board)
    print(f"2nd half, our rig: DLT {rms_mm(e_dlt):.4f} mm, gate without the motion term {rms_mm(e_0):.4f} mm")
    assert rms_mm(e_0) > rms_mm(e_dlt) + 0.002


def test_footage_chose_the_dlt_of_the_kept_views(footage):
    """Why the point is the DLT of the kept views and not a fit of their pixel residuals: the
    Huber fit nview used before (weights pooled over the views) loses to DLT on the 1st half
    through either rig, with the gate or without it (measured, our rig: 0.348 and 0.332
    against 0.253 mm; caliscope's: 0.499, 0.499 against 0.394): the DLT weights a near
    camera's pixels less (~ (depth / f)^2), and on this footage that is right."""
    ours, theirs, obs, board = footage
    part = halves(obs)["1st half"]
    for name, rig in (("ours", ours), ("caliscope", theirs)):
        e_dlt, _ = board_distance_errors(triangulate_observations(rig, part, "dlt")[0], board)
        for label, kw in (("gate", {}), ("all views", {"tail": 1e9})):
            e_h, _ = board_distance_errors(triangulate_observations(rig, part, "nview", fit="huber", motion_m=0.0,
                                                                    **kw)[0], board)
            print(f"1st half, {name} rig: DLT {rms_mm(e_dlt):.3f} mm, Huber pixel fit ({label}) {rms_mm(e_h):.3f} mm")
            assert rms_mm(e_h) > 1.15 * rms_mm(e_dlt)

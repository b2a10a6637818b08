"""nview no worse than plain DLT on the second real recording of the shared data: the
board corners detected in caliscope-4cam's footage (four webcams, free-running, a ChArUco
board waved through the volume), grouped by instant, through the rig ArmTrack calibrates
from that footage and through caliscope's own. Scored by the board's geometry (distance
between two corners of one instant), whole and in halves by instant, each learning its noise
from scratch.

Which settings were chosen where (benchmarks/results.md, `real_fusion`): the gate's tail (2)
on xy.csv, checked here; the point as the DLT of the kept views on this footage, checked on
xy.csv (tests/test_real_rigs.py); the test of the views a drop leaves (at their own noise,
one subset only) is not tuned, and both recordings bound its level. Further tests hold what
the choices rest on, here and on the realistic simulator."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.fuse.observations import triangulate_observations
from tracker.offline.real_points import board_distance_errors


def rms_mm(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) * 1e3


def halves(obs: dict) -> dict[str, dict]:
    keys = sorted(obs)  # by instant, then corner
    mid = keys[len(keys) // 2][0]
    return {"1st half": {k: v for k, v in obs.items() if k[0] < mid},
            "2nd half": {k: v for k, v in obs.items() if k[0] >= mid}, "whole": obs}


@pytest.fixture(scope="module")
def footage(footage_calibration):
    """(our rig, caliscope's rig, observations, board points) of the footage (the session's
    one board-wave calibration, conftest.py)."""
    from calibration.wave import observations_by_moment
    from tracker.io.rig import read_rig

    ds, result = footage_calibration
    obs, board = observations_by_moment(result.wave.moments)
    return result.rig, read_rig(ds / "caliscope_rig.yaml"), obs, board


# (our rig: the one the wave calibration gives now. An intermediate one of this session, its
# adjustment converged but the clock offsets estimated camera by camera, lost the 2nd half
# and the whole, 0.482 / 0.407 against 0.474 / 0.381: instant 37's corner 0, four views all
# 1.1-2.4 px off at a fast moment, lost one and landed 5 mm off. The rule is that close.)
MEASURED = {"ours": ((0.257, 0.257), (0.480, 0.480), (0.384, 0.381)),
            "caliscope": ((0.394, 0.394), (0.546, 0.556), (0.476, 0.476))}
NOT_MET = pytest.mark.xfail(strict=True, reason="not met: through caliscope's rig (which fits this footage "
                            "worse: learnt scales up to 0.95 px) the gate drops cam0 from corner 7 of instant 42, where "
                            "cam2 is 3 px off too, and the 2nd half is 0.556 mm against DLT's 0.546 (one point); "
                            "through our rig, the issue's acceptance, every half holds")
HALVES = ("1st half", "2nd half", "whole")


@pytest.mark.parametrize("which, half", [pytest.param(w, h, marks=NOT_MET) if (w, h) == ("caliscope", "2nd half")
                                         else (w, h) for w in ("ours", "caliscope") for h in HALVES])
def test_footage_nview_no_worse_than_dlt_on_each_half(footage, which, half):
    """Measured beside MEASURED; before this change nview was 0.348, 0.492, 0.412 (our rig)
    and 0.499, 0.528, 0.511 (caliscope's): worse than DLT in five of six. Median |z| of the
    distances 0.35-0.43 (honest 0.674: cautious, within 2x)."""
    ours, theirs, obs, board = footage
    rig = ours if which == "ours" else theirs
    part = halves(obs)[half]
    dlt, _, _ = triangulate_observations(rig.cameras, part, "dlt")
    nv, covs, scales = triangulate_observations(rig.cameras, part, "nview")
    e_dlt, _ = board_distance_errors(dlt, board)
    e_nv, z = board_distance_errors(nv, board, covs)
    print(f"footage through {which} rig, {half}: {len(e_nv)} distances, DLT {rms_mm(e_dlt):.4f} mm, nview "
          f"{rms_mm(e_nv):.4f} mm RMS, median |z| {np.median(np.abs(z)):.2f}, scales "
          f"{ {c: round(s, 2) for c, s in scales.items()} }")
    dlt_ref, nv_ref = MEASURED[which][HALVES.index(half)]
    assert len(e_dlt) > 1400 and len(e_nv) == len(e_dlt)
    assert rms_mm(e_dlt) == pytest.approx(dlt_ref, rel=0.25)  # the calibration's figure
    assert rms_mm(e_nv) <= rms_mm(e_dlt)
    assert 0.674 / 2 < np.median(np.abs(z)) < 0.674 * 2


def test_footage_needs_the_test_of_the_views_a_drop_leaves(footage):
    """Without the test of the views a drop leaves (every drop of the gate kept) two points of the 2nd half lose a view while
    another is still 3 px off (corners 0 and 7 of instant 42, cam2 dropped, cam0 left 2-5 px
    off), and nview is worse than DLT there: measured 0.4870 against 0.4810 mm (with it
    0.4776)."""
    ours, _, obs, board = footage
    part = halves(obs)["2nd half"]
    e_dlt, _ = board_distance_errors(triangulate_observations(ours.cameras, part, "dlt")[0], board)
    e_all, _ = board_distance_errors(triangulate_observations(ours.cameras, part, "nview", clean_tail=None)[0], board)
    print(f"2nd half, our rig: DLT {rms_mm(e_dlt):.4f} mm, every drop kept {rms_mm(e_all):.4f} mm")
    assert rms_mm(e_all) > rms_mm(e_dlt) + 0.002


def test_footage_chose_the_dlt_of_the_kept_views(footage):
    """Why the point is the DLT of the kept views and not a fit of their pixel residuals: the
    Huber fit nview used before (weights pooled over the views) loses to DLT on the 1st half
    through either rig, with the gate or without it (measured, our rig: 0.348 and 0.332
    against 0.253 mm; caliscope's: 0.499, 0.499 against 0.394): the DLT weights a near
    camera's pixels less (~ (depth / f)^2), and on this footage that is right (on xy.csv the
    pixel weighting wins: tests/test_real_rigs.py)."""
    ours, theirs, obs, board = footage
    part = halves(obs)["1st half"]
    for name, rig in (("ours", ours), ("caliscope", theirs)):
        e_dlt, _ = board_distance_errors(triangulate_observations(rig.cameras, part, "dlt")[0], board)
        for label, kw in (("gate", {}), ("all views", {"tail": 1e9})):
            e_h, _ = board_distance_errors(triangulate_observations(rig.cameras, part, "nview", fit="huber", clean_tail=None,
                                                                    **kw)[0], board)
            print(f"1st half, {name} rig: DLT {rms_mm(e_dlt):.3f} mm, Huber pixel fit ({label}) {rms_mm(e_h):.3f} mm")
            assert rms_mm(e_h) > 1.15 * rms_mm(e_dlt)


@pytest.mark.parametrize("kind", ["5px_tag", "wrong_place"])
def test_point_gate_still_rejects_genuine_outliers_with_four_cameras(four_camera_realistic, kind):
    """The test of the views a drop leaves must not open the gate: the realistic simulator's tag centres as single
    points, four cameras, one view per joint and set spoilt. Measured p96: a whole tag 5 px
    off 0.42 mm (DLT 5.27), a tag decoded elsewhere 0.44 (DLT 128). (A metric part of the gate's
    noise, 0.75 mm, which also mended the footage, let the 5 px tag in: 5.27, as DLT.)"""
    from tracker.sim.evaluate import centre_observations
    from tracker.sim.realism import spoilt_views

    world, rig, sets = four_camera_realistic
    names = rig.names[:4]
    obs, truth = centre_observations(world, spoilt_views(sets, kind, names, seed=4), names)
    sub = rig.subset(names)
    err = {m: np.array([np.linalg.norm(p - truth[q]) for q, p in triangulate_observations(sub.cameras, obs, m)[0].items()])
           for m in ("dlt", "nview")}
    p96 = {m: 1e3 * np.percentile(e, 96) for m, e in err.items()}
    print(f"4 cams {kind}, tag centres as points: p96 DLT {p96['dlt']:.2f} mm, nview {p96['nview']:.2f} mm")
    assert len(err["nview"]) == len(err["dlt"]) == 72
    assert p96["nview"] <= 0.2 * p96["dlt"] and p96["nview"] < 0.9  # measured 0.42 / 0.44 mm

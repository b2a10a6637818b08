"""Fusion on real cameras: caliscope's four-camera rig (real ChArUco corners, calibration RMS
0.19-0.66 px) scored by the board's geometry; nview (noise model + chi2 gate) no worse than
plain DLT, and its covariances against the actual errors."""

import numpy as np
import pytest

from tracker.fuse.observations import triangulate_observations
from tracker.offline.real_points import board_distance_errors, read_caliscope


@pytest.fixture(scope="module")
def caliscope(shared_data):
    d = shared_data / "caliscope-4cam"
    if not d.is_dir():
        pytest.skip(f"caliscope-4cam not found at {d}")
    return read_caliscope(d)


def test_caliscope_nview_no_worse_than_dlt_and_covariance_honest(caliscope):
    rig, obs, board = caliscope
    dlt, _, _ = triangulate_observations(rig.cameras, obs, "dlt")
    nv, covs, scales = triangulate_observations(rig.cameras, obs, "nview")
    e_dlt, _ = board_distance_errors(dlt, board)
    e_nv, z = board_distance_errors(nv, board, covs)
    rms = lambda e: float(np.sqrt(np.mean(e**2))) * 1e3  # noqa: E731
    print(f"caliscope board distances over {len(e_nv)} pairs: DLT {rms(e_dlt):.3f} mm RMS, nview {rms(e_nv):.3f} mm "
          f"(scales {scales}), median |z| {np.median(np.abs(z)):.2f}")
    assert len(e_dlt) == 3146 and len(e_nv) >= 0.99 * len(e_dlt)
    assert rms(e_dlt) == pytest.approx(0.86, abs=0.01)  # the data set's own reference figure
    # measured 0.756 vs 0.857 mm (the gate's drops; the point the DLT of the kept views, chosen
    # on the footage: tests/test_real_footage_fusion.py). The Huber fit of the pixel residuals
    # before it gave 0.756 here too but lost to DLT on the footage
    assert rms(e_nv) <= rms(e_dlt)
    assert np.percentile(np.abs(e_nv), 96) <= np.percentile(np.abs(e_dlt), 96)
    # a 1-d normalised error has median |z| 0.674: within a factor of 2 (measured 0.63)
    assert 0.674 / 2 < np.median(np.abs(z)) < 0.674 * 2


def test_caliscope_gain_holds_on_each_half_of_the_recording(caliscope):
    """The chi2 gate's tail (2) was chosen on this recording, the DLT of the kept views on the
    footage (tests/test_real_footage_fusion.py); the test of the views a drop leaves (their
    own noise, one subset only: tracker/fuse/points.py) is bounded by both. Each half in time
    (sync index), learning its noise from scratch, is measured alone. Measured: first half
    DLT 0.624 / nview 0.624 mm RMS (no drop that moves it), second half 1.039 / 0.867 mm
    (every drop kept: 0.992): never worse, and the gain is where some views are bad (the
    Huber fit of the pixel residuals before: 0.615 / 0.725, but worse than DLT on the
    footage)."""
    rig, obs, board = caliscope
    keys = sorted(obs)  # by sync index, then corner
    mid = keys[len(keys) // 2][0]
    rms = lambda e: float(np.sqrt(np.mean(e**2))) * 1e3  # noqa: E731
    for half in ({k: v for k, v in obs.items() if k[0] < mid}, {k: v for k, v in obs.items() if k[0] >= mid}):
        dlt, _, _ = triangulate_observations(rig.cameras, half, "dlt")
        nv, _, _ = triangulate_observations(rig.cameras, half, "nview")
        e_dlt, _ = board_distance_errors(dlt, board)
        e_nv, _ = board_distance_errors(nv, board)
        print(f"half of {len(half)} points: DLT {rms(e_dlt):.3f} mm, nview {rms(e_nv):.3f} mm RMS")
        assert len(e_dlt) > 1000 and len(e_nv) >= 0.99 * len(e_dlt)
        assert rms(e_nv) <= rms(e_dlt)


def test_caliscope_drop_needs_one_subset_of_clean_views(caliscope):
    """A drop is kept only where one subset of that size agrees within the views' own noise
    (tracker/fuse/points.py refused_drops): on the 2nd half, a corner whose three views lost
    one, the pair left unable to say which view was off, landed 11 mm from the board (DLT
    3.7). Measured 2nd half RMS: 0.867 mm with the rule, 0.993 without it (DLT 1.039)."""
    rig, obs, board = caliscope
    keys = sorted(obs)
    mid = keys[len(keys) // 2][0]
    half = {k: v for k, v in obs.items() if k[0] >= mid}
    rms = lambda e: float(np.sqrt(np.mean(e**2))) * 1e3  # noqa: E731
    with_rule = rms(board_distance_errors(triangulate_observations(rig.cameras, half, "nview")[0], board)[0])
    without = rms(board_distance_errors(triangulate_observations(rig.cameras, half, "nview", unique=False)[0], board)[0])
    print(f"2nd half: nview {with_rule:.3f} mm RMS, without the one-subset rule {without:.3f} mm")
    assert with_rule <= 0.93 * without


def test_real_chessboard_stereo_corners_match_the_board(shared_data, tmp_path):
    """OpenCV's stereo sample photos: calibrate both cameras and the pair from the images,
    triangulate every corner of every pair (13 x 54), and hold the distances between the
    corners of each view to the board's (square units)."""
    from calibration.boards import Board
    from calibration.stereo import stereo_from_photos
    from tracker.io.scene import BoardSpec

    src = shared_data / "opencv-chessboards"
    if not src.is_dir():
        pytest.skip(f"opencv-chessboards not found at {src}")
    board = Board(BoardSpec(type="chessboard", squares_x=10, squares_y=7, square_m=1.0))
    sp = stereo_from_photos(src, board, tmp_path)
    st, rig, obs, pts_board = sp.stereo, sp.rig, sp.observations, sp.board_points
    assert st.pairs == 13 and abs(st.rms_px - 0.447) < 0.05  # the data README's reference
    dlt, _, _ = triangulate_observations(rig.cameras, obs, "dlt")
    nv, covs, _ = triangulate_observations(rig.cameras, obs, "nview")
    e_dlt, _ = board_distance_errors(dlt, pts_board)
    e_nv, z = board_distance_errors(nv, pts_board, covs)
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    print(f"chessboards: {len(dlt)} corners, {len(e_nv)} distances: DLT {rms(e_dlt):.4f}, nview {rms(e_nv):.4f} squares "
          f"RMS; nview median |z| {np.median(np.abs(z)):.2f}")
    assert len(dlt) == 13 * 54 and len(nv) == len(dlt)
    assert rms(e_dlt) < 0.03  # measured 0.0259 squares (2.6% of a square; distances up to 9.4 squares)
    assert rms(e_nv) <= rms(e_dlt) * 1.001
    assert 0.674 / 2 < np.median(np.abs(z)) < 0.674 * 2

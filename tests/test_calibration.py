"""Calibration against the simulator's truth and OpenCV's own sample photographs."""

import shutil

import cv2
import numpy as np
import pytest

from calibration.boards import Board
from calibration.dataset import (
    calibrate_dataset,
    intrinsics_from_folder,
    write_calibration,
)
from calibration.extrinsics import calibrate_extrinsics
from calibration.intrinsics import calibrate_views
from calibration.live import collect_views
from calibration.stereo import calibrate_stereo
from tracker.errors import DataError
from tracker.geometry.camera import Camera, Intrinsics
from tracker.geometry.transforms import rotation_angle_deg, rotvec_to_matrix
from tracker.sim.settings import default_sim_settings
from tracker.io.poses import read_poses
from tracker.io.rig import read_rig
from tracker.io.scene import BoardSpec, read_scene
from tracker.offline.accuracy import error_stats_mm, position_errors, read_gt
from tracker.offline.track import track_dataset
from tracker.sim.dataset import render_board_images

REF = {"left": (0.408, 536.07, 536.01), "right": (0.458, 542.34, 541.60)}
OPENCV_BOARD = BoardSpec(type="chessboard", squares_x=10, squares_y=7, square_m=1.0)


@pytest.fixture(scope="module")
def calibrated(nominal_dataset, tmp_path_factory):
    result, scene = calibrate_dataset(nominal_dataset, progress=False)
    out = tmp_path_factory.mktemp("cal") / "rig.yaml"
    write_calibration(result, out)
    return result, out


def test_sim_intrinsics_within_bounds(calibrated, nominal_dataset):
    result, _ = calibrated
    true = read_rig(nominal_dataset / "rig_true.yaml")
    for name, r in result.intrinsics.items():
        K, Kt = r.intrinsics.K, true[name].K
        assert len(r.used) == 20
        assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.005 and abs(K[1, 1] / Kt[1, 1] - 1) < 0.005
        assert np.hypot(K[0, 2] - Kt[0, 2], K[1, 2] - Kt[1, 2]) < 2.0
        assert r.rms_px < 0.3


def test_sim_extrinsics_within_bounds(calibrated, nominal_dataset):
    result, _ = calibrated
    true = read_rig(nominal_dataset / "rig_true.yaml")
    for cam in result.rig:
        t = true[cam.name]
        assert 1.3 <= np.linalg.norm(t.center_w) <= 2.0
        assert np.linalg.norm(cam.center_w - t.center_w) < 0.003
        assert rotation_angle_deg(cam.R, t.R) < 0.1
        e = result.extrinsics[cam.name]
        assert e.reprojection_error_after_px <= e.reprojection_error_before_px + 1e-9 < 0.5


def test_extrinsics_from_world_tag_alone_with_true_intrinsics(nominal_dataset):
    """Without anchors, the single 0.2 m world tag still places every camera within bounds."""
    from calibration.dataset import detect_world_tags
    from tracker.detect.detector import TagDetector
    from tracker.live.sources import FolderSource

    true = read_rig(nominal_dataset / "rig_true.yaml")
    scene = read_scene(nominal_dataset / "scene.json")
    scene = scene.model_copy(update={"world_tags": [t for t in scene.world_tags if t.id == 0]})
    for cam in true:
        frames = detect_world_tags(FolderSource(nominal_dataset / "frames" / cam.name), cam.name, TagDetector(), {0}, 60, False)
        e = calibrate_extrinsics(cam.name, cam.intrinsics, frames, scene)
        assert np.linalg.norm(e.camera.center_w - cam.center_w) < 0.003
        assert rotation_angle_deg(e.camera.R, cam.R) < 0.1


def test_end_to_end_from_what_a_user_knows(calibrated, nominal_dataset, tmp_path):
    """Board spec, tag sizes and the world tag id only: calibrate, then track."""
    _, rig_path = calibrated
    summary, _ = track_dataset(nominal_dataset, rig_path, tmp_path / "p.jsonl", ["nview", "pairwise_centroid"], progress=False)
    gt = read_gt(nominal_dataset / "gt.csv")
    s = error_stats_mm(np.concatenate(list(position_errors(read_poses(summary.outputs["nview"]), gt).values())))
    print("end to end nview:", s)
    assert s["n"] == 180
    assert s["p96_mm"] < 3.0 and s["median_mm"] < 1.0


def _opencv_folder(shared_data, side, tmp_path):
    d = tmp_path / side
    d.mkdir()
    for p in sorted((shared_data / "opencv-chessboards").glob(f"{side}*.jpg")):
        shutil.copy(p, d / p.name.replace(side, ""))
    return d


@pytest.mark.parametrize("side", ["left", "right"])
def test_real_chessboard_photos_match_opencv_reference(shared_data, side, tmp_path):
    rms_ref, fx_ref, fy_ref = REF[side]
    r = intrinsics_from_folder(_opencv_folder(shared_data, side, tmp_path), Board(OPENCV_BOARD))
    assert len(r.used) == 13 and not r.rejected
    assert abs(r.intrinsics.fx / fx_ref - 1) < 0.005 and abs(r.intrinsics.fy / fy_ref - 1) < 0.005
    assert abs(r.rms_px - rms_ref) < 0.05


def test_real_stereo_baseline(shared_data, tmp_path):
    board = Board(OPENCV_BOARD)
    res = {s: intrinsics_from_folder(_opencv_folder(shared_data, s, tmp_path), board) for s in ("left", "right")}
    st = calibrate_stereo(res["left"].views, res["right"].views, res["left"].intrinsics, res["right"].intrinsics)
    assert st.pairs == 13
    assert abs(st.baseline / 3.345 - 1) < 0.01
    assert abs(st.rotation_deg - 0.31) < 0.05


def test_wrong_board_size_is_an_error_naming_the_cause(shared_data, tmp_path):
    d = _opencv_folder(shared_data, "left", tmp_path)
    with pytest.raises(DataError, match=r"9 x 6 inner corners .* more than the 8 x 6"):
        intrinsics_from_folder(d, Board(BoardSpec(type="chessboard", squares_x=9, squares_y=7, square_m=1.0)))
    with pytest.raises(DataError, match=r"found in 0 image\(s\).*Check the board size"):
        intrinsics_from_folder(d, Board(BoardSpec(type="chessboard", squares_x=12, squares_y=9, square_m=1.0)))


def test_no_board_and_unreadable_images(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), (rng.random((240, 320)) * 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "flat.png"), np.full((240, 320), 128, np.uint8))
    (tmp_path / "broken.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(DataError) as e:
        intrinsics_from_folder(tmp_path, Board(OPENCV_BOARD))
    msg = str(e.value)
    assert str(tmp_path) in msg and "found in 0 image(s)" in msg
    assert "broken.png: unreadable image" in msg and "flat.png: blurred" in msg
    (tmp_path / "nothing").mkdir()
    with pytest.raises(DataError, match="nothing: no images in the folder"):
        intrinsics_from_folder(tmp_path / "nothing", Board(OPENCV_BOARD))


def test_outlier_view_is_dropped_and_reported(shared_data, tmp_path):
    from calibration.boards import BoardView
    from calibration.intrinsics import find_board_views
    from tracker.live.sources import read_gray

    d = _opencv_folder(shared_data, "left", tmp_path)
    board = Board(OPENCV_BOARD)
    views, rejected, size = find_board_views(((p.name, read_gray(p)) for p in sorted(d.iterdir())), board)
    rng = np.random.default_rng(1)
    bad = views[4]
    views[4] = BoardView(bad.name, bad.image_px + rng.normal(0, 4.0, bad.image_px.shape), bad.object_m)
    r = calibrate_views(views, size, board)
    assert list(r.dropped_outliers) == [bad.name] and "median" in r.dropped_outliers[bad.name]
    assert bad.name not in r.used and abs(r.intrinsics.fx / 536.07 - 1) < 0.01
    assert any(f"dropped outlier view {bad.name}" in line for line in r.report_lines())


def test_camera_that_sees_no_world_tag_is_named(nominal_dataset):
    scene = read_scene(nominal_dataset / "scene.json")
    true = read_rig(nominal_dataset / "rig_true.yaml")
    with pytest.raises(DataError, match=r"camera 'cam1': no world tag \(\[0, 10, 11\]\) was seen"):
        calibrate_extrinsics("cam1", true["cam1"].intrinsics, [[], []], scene)


def test_video_views_collected_automatically_then_calibrated(tmp_path):
    sim = default_sim_settings(calib_views=14)
    cam = Camera("v", Intrinsics(np.array([[900.0, 0, 639.5], [0, 900.0, 359.5], [0, 0, 1]]), [-0.1, 0.03, 0, 0, 0], (1280, 720)))
    path = tmp_path / "board.mp4"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (1280, 720), False)
    for img in render_board_images(cam, sim, seed=5):
        for _ in range(3):  # the board is held still for a moment: only one view of it is kept
            wr.write(img)
    wr.release()
    from tracker.live.sources import VideoSource

    src = VideoSource(path)
    frames = (src.read(i) for i in range(42))
    msgs = []
    views, size, n = collect_views((f for f in frames if f is not None), Board(sim.board), n_views=20, status=msgs.append)
    assert 10 <= len(views) <= 14 and n == 42 and size == (1280, 720)
    assert msgs[-1].startswith("frames 42, board detected") and "views captured" in msgs[-1]
    r = calibrate_views(views, size, Board(sim.board))
    assert abs(r.intrinsics.fx / 900.0 - 1) < 0.01


def test_fisheye_lens_model(tmp_path):
    sim = default_sim_settings(calib_views=20)
    K = np.array([[620.0, 0, 640.0], [0, 620.0, 360.0], [0, 0, 1]])
    cam = Camera("fe", Intrinsics(K, [0.05, -0.02, 0.004, -0.001], (1280, 720), "fisheye"))
    board = Board(sim.board)
    views = []
    for k, img in enumerate(render_board_images(cam, sim, seed=9)):
        v = board.detect(img, str(k))
        if v is not None:
            views.append(v)
    assert len(views) >= 15
    r = calibrate_views(views, (1280, 720), board, model="fisheye")
    assert r.intrinsics.model == "fisheye" and r.intrinsics.dist.size == 4
    assert abs(r.intrinsics.fx / 620.0 - 1) < 0.01 and r.rms_px < 0.3


def test_joint_tag_bundle_adjustment_improves_camera_poses(calibrated, nominal_dataset):
    true = read_rig(nominal_dataset / "rig_true.yaml")
    plain, _ = calibrated  # calibrate_dataset's default: refine=False
    refined, _ = calibrate_dataset(nominal_dataset, progress=False, refine=True)
    assert refined.refinement is not None and refined.refinement.joint_observations > 100

    def err(rig):
        return sum(np.linalg.norm(c.center_w - true[c.name].center_w) for c in rig)

    assert err(refined.rig) < err(plain.rig)
    for c in refined.rig:
        assert refined.refinement.rms_after_px[c.name] <= refined.refinement.rms_before_px[c.name] + 1e-6


def test_charuco_board_tolerates_partial_views():
    """A ChArUco board rendered by the simulator, partly out of view in some images."""
    from tracker.geometry.transforms import make_transform
    from tracker.sim.render import TexturedQuad, finish_image, render_ideal

    spec = BoardSpec(type="charuco", squares_x=9, squares_y=6, square_m=0.04, marker_m=0.03, dictionary="DICT_5X5_100")
    board = Board(spec)
    tex = board.charuco_image(px_per_square=40)
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    rng = np.random.default_rng(3)
    views = []
    for k in range(16):
        R = (rotvec_to_matrix([np.pi, 0, 0]) @ rotvec_to_matrix([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 0]))
        # some boards hang over the image edge: only part of the corners are visible
        c = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.15), rng.uniform(0.7, 1.0)])
        q = TexturedQuad(tex, make_transform(R, c), (11 * 0.04, 8 * 0.04))
        img = finish_image(render_ideal([q], K, np.eye(3), np.zeros(3), (1280, 720), background_dn=90), None, 0.6, 2.0, rng)
        v = board.detect(img, str(k))
        if v is not None:
            views.append(v)
    partial = [v for v in views if len(v.object_m) < board.n_corners]
    assert len(views) >= 12 and partial, "expected some partial views"
    r = calibrate_views(views, (1280, 720), board)
    assert abs(r.intrinsics.fx / 1000.0 - 1) < 0.01 and abs(r.intrinsics.fy / 1000.0 - 1) < 0.01 and r.rms_px < 0.5


def test_dataset_extrinsics_from_videos(nominal_dataset, tmp_path):
    """A data set whose cameras are video/<camera>.mp4 (the conventions allow it), given the
    intrinsics: the world tags in the (compressed) video frames place every camera."""
    import shutil

    from calibration.dataset import calibrate_dataset
    from tracker.live.sources import FolderSource

    ds = tmp_path / "vds"
    (ds / "video").mkdir(parents=True)
    shutil.copy(nominal_dataset / "scene.json", ds / "scene.json")
    true = read_rig(nominal_dataset / "rig_true.yaml")
    for cam in true.names:
        src = FolderSource(nominal_dataset / "frames" / cam)
        wr = cv2.VideoWriter(str(ds / "video" / f"{cam}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (1280, 720), False)
        for i in src.indices:
            wr.write(src.read(i))
        wr.release()
    result, _ = calibrate_dataset(ds, intrinsics_given={c.name: c.intrinsics for c in true}, max_frames=20,
                                  progress=False)
    assert sorted(result.rig.names) == sorted(true.names)
    for cam in result.rig:
        t = true[cam.name]
        # the PNG data set's bounds hold through mp4v compression (measured ~0.7 mm, 0.02 deg)
        assert np.linalg.norm(cam.center_w - t.center_w) < 0.003, cam.name
        assert rotation_angle_deg(cam.R, t.R) < 0.1

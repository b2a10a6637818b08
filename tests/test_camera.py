import numpy as np
import pytest

from tracker.geometry.camera import Camera, Intrinsics, look_at


def make_cam(model="pinhole"):
    K = np.array([[1000.0, 0, 640.2], [0, 990.0, 359.7], [0, 0, 1]])
    dist = [-0.12, 0.06, 0.0004, -0.0003, 0.0] if model == "pinhole" else [0.05, -0.01, 0.002, -0.0005]
    R, t = look_at([0.5, -1.5, 1.0], [0, 0.2, 0.2])
    return Camera("cam0", Intrinsics(K, dist, (1280, 720), model), R, t)


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_project_undistort_round_trip(model):
    cam = make_cam(model)
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.4, -0.2, 0.0], [0.4, 0.6, 0.6], size=(200, 3))
    px = cam.project(X)
    ideal = cam.undistort_pixels(px)
    M = cam.projection_matrix
    h = np.c_[X, np.ones(len(X))] @ M.T
    expected = h[:, :2] / h[:, 2:3]
    assert np.abs(ideal - expected).max() < 1e-6


def test_principal_point_convention_center_pixel_is_zero_based():
    # OpenCV convention: a ray along the optical axis lands exactly on (cx, cy)
    cam = make_cam()
    on_axis = cam.center_w + cam.R.T @ np.array([0, 0, 1.0])
    assert np.allclose(cam.project(on_axis[None])[0], [640.2, 359.7], atol=1e-9)


def test_extrinsics_map_world_to_camera():
    cam = make_cam()
    assert np.allclose(cam.world_to_camera(cam.center_w[None])[0], 0, atol=1e-12)
    target = np.array([0, 0.2, 0.2])
    pc = cam.world_to_camera(target[None])[0]
    assert pc[2] > 0 and np.allclose(pc[:2], 0, atol=1e-12)
    # image "down" is world "down" for a level camera: a point above the target has smaller v
    above = cam.project(np.array([[0, 0.2, 0.4]]))[0]
    centre = cam.project(target[None])[0]
    assert above[1] < centre[1]


def test_points_behind_camera_are_nan():
    cam = make_cam()
    behind = cam.center_w - cam.R.T @ np.array([0, 0, 1.0])
    assert np.all(np.isnan(cam.project(behind[None])))


def test_bad_intrinsics_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="camera_matrix"):
        Intrinsics(np.zeros((3, 3)), [0, 0, 0, 0, 0], (640, 480))
    with pytest.raises(ValueError, match="distortion_coefficients"):
        Intrinsics(np.eye(3), [0, 0, 0], (640, 480))
    with pytest.raises(ValueError, match="R"):
        Camera("c", Intrinsics(np.eye(3), [], (10, 10)), np.ones((3, 3)), np.zeros(3))


def test_quaternion_matches_scipy_on_every_branch():
    from scipy.spatial.transform import Rotation

    from tracker.geometry.transforms import matrix_to_quat_xyzw

    mats = list(Rotation.random(200, random_state=1).as_matrix())
    mats += [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]
    for R in mats:
        q = matrix_to_quat_xyzw(R)
        ref = Rotation.from_matrix(R).as_quat()
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9 and q[3] >= 0

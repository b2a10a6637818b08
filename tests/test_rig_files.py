import numpy as np
import pytest
import yaml

from tracker.geometry.camera import Camera, Intrinsics, look_at
from tracker.io.rig import (
    CalibrationFileError,
    CameraRig,
    read_intrinsics,
    read_rig,
    write_intrinsics,
    write_rig,
)


def intr():
    K = np.array([[1050.5, 0, 641.25], [0, 1049.75, 358.5], [0, 0, 1]])
    return Intrinsics(K, np.array([-0.12, 0.06, 0.0004, -0.0003, 0.001]), (1280, 720), reprojection_error_px=0.21)


def test_intrinsics_round_trip_through_opencv_filestorage(tmp_path):
    import cv2

    p = tmp_path / "cam0.yaml"
    write_intrinsics(p, intr())
    # readable by OpenCV itself with the calibration sample's keys
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.getNode("image_width").real() == 1280
    assert np.allclose(fs.getNode("camera_matrix").mat(), intr().K)
    fs.release()
    back = read_intrinsics(p)
    assert np.allclose(back.K, intr().K) and np.allclose(back.dist, intr().dist)
    assert back.image_size == (1280, 720) and back.reprojection_error_px == pytest.approx(0.21)


def test_ros_camera_info_is_read(tmp_path):
    p = tmp_path / "ros.yaml"
    p.write_text(yaml.safe_dump({
        "image_width": 640, "image_height": 480, "camera_name": "left",
        "camera_matrix": {"rows": 3, "cols": 3, "data": [500.0, 0, 320, 0, 501.0, 240, 0, 0, 1]},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.1, -0.2, 0.0, 0.0, 0.0]},
    }))
    i = read_intrinsics(p)
    assert i.fx == 500.0 and i.fy == 501.0 and i.image_size == (640, 480) and i.dist[1] == -0.2


def test_rig_round_trip(tmp_path):
    cams = []
    for k, pos in enumerate([[1, -1, 1], [0, -1.3, 1.2], [-1, -1, 0.9]]):
        R, t = look_at(pos, [0, 0.2, 0.2])
        cams.append(Camera(f"cam{k}", intr(), R, t, reprojection_error_px=0.1 * k))
    # names that sort differently as text and as numbers must keep their own data
    cams.append(Camera("cam10", intr(), *look_at([0.3, -1.5, 1.0], [0, 0.2, 0.2])))
    rig = CameraRig.from_cameras(cams)
    p = tmp_path / "rig.yaml"
    write_rig(p, rig)
    d = yaml.safe_load(p.read_text())
    assert set(d["cameras"]["cam1"]) >= {"image_width", "image_height", "camera_matrix", "distortion_coefficients", "R", "t"}
    back = read_rig(p)
    assert back.names == rig.names
    for c in rig:
        b = back[c.name]
        assert np.allclose(b.R, c.R, atol=1e-12) and np.allclose(b.t, c.t, atol=1e-12)
        assert np.allclose(b.K, c.K)


def test_bad_rig_files_name_file_and_key(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("cameras:\n  cam0:\n    image_width: 10\n")
    with pytest.raises(CalibrationFileError, match=r"rig.yaml: cameras.cam0: missing key 'image_height'"):
        read_rig(p)
    q = tmp_path / "intr.yaml"
    q.write_text("%YAML:1.0\nimage_width: 10\nimage_height: 10\n")
    with pytest.raises(CalibrationFileError, match=r"intr.yaml: missing key 'camera_matrix'"):
        read_intrinsics(q)
    r = tmp_path / "singular.yaml"
    write_intrinsics(r, intr())
    r.write_text(r.read_text().replace("1050.5,", "0.,"))
    with pytest.raises(CalibrationFileError, match="singular.yaml: camera_matrix"):
        read_intrinsics(r)

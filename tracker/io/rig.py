"""CameraRig and the files of the conventions: intrinsics YAML (OpenCV FileStorage or ROS
camera_info) and the rig YAML (cameras by name, world -> camera R, t in metres)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from tracker.errors import load_yaml_file, yaml_problem
from tracker.fuse.observations import triangulate_pixels
from tracker.geometry.camera import Camera, Intrinsics


class CalibrationFileError(ValueError):
    """A calibration or rig file is missing, unreadable or malformed; names the file and key."""


@dataclass(frozen=True)
class CameraRig:
    """Named cameras sharing one world frame. Cameras are looked up by name, never by position."""

    cameras: Mapping[str, Camera]

    def __post_init__(self) -> None:
        cams = dict(self.cameras)
        for name, cam in cams.items():
            if cam.name != name:
                raise ValueError(f"rig: camera stored under {name!r} is named {cam.name!r}")
        object.__setattr__(self, "cameras", cams)

    @classmethod
    def from_cameras(cls, cameras: list[Camera]) -> CameraRig:
        return cls({c.name: c for c in cameras})

    def __getitem__(self, name: str) -> Camera:
        try:
            return self.cameras[name]
        except KeyError:
            raise KeyError(f"rig has no camera {name!r}; it has {sorted(self.cameras)}") from None

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras.values())

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> list[str]:
        return list(self.cameras)

    def subset(self, names: list[str]) -> CameraRig:
        return CameraRig({n: self[n] for n in names})

    def triangulate(self, points_by_camera: Mapping[str, np.ndarray], method: str = "nview", **options) -> np.ndarray:
        """Raw pixels -> world points: points_by_camera, camera name -> (N, 2) distorted pixels
        with NaN where that camera did not see the point -> points_w (N, 3) metres, NaN where
        fewer than two views agree. method "nview" (views that disagree with the rest left
        out, each camera's noise learnt from the points) or "dlt" (every view). Covariances:
        tracker.fuse.observations.triangulate_pixels."""
        return triangulate_pixels(self.cameras, points_by_camera, method, **options)[0]


# ---------------------------------------------------------------------------- intrinsics files
def _fs_matrix(fs: cv2.FileStorage, key: str, path: Path) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationFileError(f"{path}: missing key {key!r}")
    m = node.mat()
    if m is None:
        # Plain sequences (not !!opencv-matrix) come back as a sequence node.
        if node.isSeq():
            m = np.array([node.at(i).real() for i in range(node.size())])
        else:
            raise CalibrationFileError(f"{path}: key {key!r} is not a matrix")
    return np.asarray(m, dtype=np.float64)


def _fs_int(fs: cv2.FileStorage, key: str, path: Path) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationFileError(f"{path}: missing key {key!r}")
    return int(node.real())


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Read an intrinsics YAML: OpenCV's calibration-sample keys, or a ROS camera_info file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f"{path}: intrinsics file not found")
    text = path.read_text(errors="replace")
    if "camera_matrix" in text and "image_width" in text and "%YAML" not in text and "data:" in text:
        return _read_ros_camera_info(path, text)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise CalibrationFileError(f"{path}: not a readable OpenCV YAML file ({exc.msg.strip()})") from None
    if not fs.isOpened():
        raise CalibrationFileError(f"{path}: not a readable OpenCV YAML file")
    try:
        K = _fs_matrix(fs, "camera_matrix", path)
        dist = _fs_matrix(fs, "distortion_coefficients", path).reshape(-1)
        w = _fs_int(fs, "image_width", path)
        h = _fs_int(fs, "image_height", path)
        model_node = fs.getNode("distortion_model")
        model = model_node.string() if not model_node.empty() else ""
        err_node = fs.getNode("avg_reprojection_error")
        err = None if err_node.empty() else float(err_node.real())
    finally:
        fs.release()
    model = "fisheye" if model in ("fisheye", "equidistant") else "pinhole"
    try:
        return Intrinsics(K.reshape(3, 3), dist, (w, h), model, err)
    except ValueError as exc:
        raise CalibrationFileError(f"{path}: {exc}") from None


def _read_ros_camera_info(path: Path, text: str) -> Intrinsics:
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationFileError(f"{path}: invalid YAML {yaml_problem(exc)}") from None
    try:
        K = np.array(d["camera_matrix"]["data"], dtype=np.float64).reshape(3, 3)
        dist = np.array(d["distortion_coefficients"]["data"], dtype=np.float64)
        w, h = int(d["image_width"]), int(d["image_height"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationFileError(f"{path}: ROS camera_info is missing or malformed at {exc}") from None
    model = "fisheye" if d.get("distortion_model") in ("equidistant", "fisheye") else "pinhole"
    try:
        return Intrinsics(K, dist, (w, h), model)
    except ValueError as exc:
        raise CalibrationFileError(f"{path}: {exc}") from None


def write_intrinsics(path: str | Path, intr: Intrinsics) -> None:
    """Write the OpenCV calibration-sample YAML (readable by cv2.FileStorage)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(intr.image_size[0]))
    fs.write("image_height", int(intr.image_size[1]))
    fs.write("camera_matrix", np.asarray(intr.K))
    fs.write("distortion_coefficients", np.asarray(intr.dist).reshape(1, -1))
    if intr.model != "pinhole":
        fs.write("distortion_model", intr.model)
    if intr.reprojection_error_px is not None:
        fs.write("avg_reprojection_error", float(intr.reprojection_error_px))
    fs.release()


# ---------------------------------------------------------------------------- rig files
def rig_to_dict(rig: CameraRig) -> dict:
    cams = {}
    for cam in rig:
        intr = cam.intrinsics
        entry = {
            "image_width": int(intr.image_size[0]),
            "image_height": int(intr.image_size[1]),
            "camera_matrix": [[float(v) for v in row] for row in intr.K],
            "distortion_coefficients": [float(v) for v in intr.dist],
            "R": [[float(v) for v in row] for row in cam.R],
            "t": [float(v) for v in cam.t],
        }
        if intr.model != "pinhole":
            entry["distortion_model"] = intr.model
        if cam.reprojection_error_px is not None:
            entry["reprojection_error_px"] = float(cam.reprojection_error_px)
        if cam.time_offset_s != 0.0:
            entry["time_offset_s"] = float(cam.time_offset_s)
        if cam.residual_scale_px is not None:
            entry["residual_scale_px"] = float(cam.residual_scale_px)
        if cam.line_delay_s != 0.0:
            entry["line_delay_s"] = float(cam.line_delay_s)
        if cam.line_delay_sigma_s != 0.0:
            entry["line_delay_sigma_s"] = float(cam.line_delay_sigma_s)
        cams[cam.name] = entry
    return {"cameras": cams}


def write_rig(path: str | Path, rig: CameraRig, comment: str | None = None) -> None:
    """comment: written above the cameras as YAML comment lines (e.g. what the world frame is)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = "".join(f"# {line}\n" for line in comment.splitlines()) if comment else ""
    path.write_text(head + yaml.safe_dump(rig_to_dict(rig), sort_keys=False, default_flow_style=None))


def rig_from_dict(d: object, source: str) -> CameraRig:
    if not isinstance(d, dict) or not isinstance(d.get("cameras"), dict) or not d["cameras"]:
        raise CalibrationFileError(f"{source}: expected a mapping 'cameras: {{name: {{...}}}}' with at least one camera")
    cams = []
    for name, c in d["cameras"].items():
        where = f"{source}: cameras.{name}"
        if not isinstance(c, dict):
            raise CalibrationFileError(f"{where}: expected a mapping of camera fields")
        for key in ("image_width", "image_height", "camera_matrix", "distortion_coefficients", "R", "t"):
            if key not in c:
                raise CalibrationFileError(f"{where}: missing key {key!r}")
        try:
            intr = Intrinsics(
                np.array(c["camera_matrix"], dtype=np.float64),
                np.array(c["distortion_coefficients"], dtype=np.float64),
                (int(c["image_width"]), int(c["image_height"])),
                str(c.get("distortion_model", "pinhole")),
            )
            cams.append(
                Camera(
                    str(name),
                    intr,
                    np.array(c["R"], dtype=np.float64),
                    np.array(c["t"], dtype=np.float64),
                    None if c.get("reprojection_error_px") is None else float(c["reprojection_error_px"]),
                    _time_offset(c, where),
                    _residual_scale(c, where),
                    _line_delay(c, where, "line_delay_s"),
                    abs(_line_delay(c, where, "line_delay_sigma_s")),
                )
            )
        except CalibrationFileError:
            raise  # it names the file and field already
        except (ValueError, TypeError) as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None
    return CameraRig.from_cameras(cams)


def _time_offset(c: dict, where: str) -> float:
    v = c.get("time_offset_s", 0.0)
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: time_offset_s: expected seconds (a number), got {v!r}") from None
    if not np.isfinite(v) or abs(v) > 10.0:
        raise CalibrationFileError(f"{where}: time_offset_s: expected a finite offset under 10 s, got {v}")
    return v


def _line_delay(c: dict, where: str, key: str) -> float:
    """A rolling shutter's seconds from one row to the next (negative: read bottom to top)."""
    v = c.get(key, 0.0)
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: {key}: expected seconds per image row (a number), got {v!r}") from None
    if not np.isfinite(v) or abs(v) >= 1e-3:
        raise CalibrationFileError(f"{where}: {key}: expected seconds per row under 1e-3 (a 720-row readout of "
                                   f"0.72 s), got {v}")
    return v


def line_delays(rig: CameraRig) -> dict[str, float]:
    """camera -> line_delay_s (s per row; 0: a global shutter)."""
    return {c.name: c.line_delay_s for c in rig}


def _residual_scale(c: dict, where: str) -> float | None:
    v = c.get("residual_scale_px")
    if v is None:
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: residual_scale_px: expected pixels (a number), got {v!r}") from None
    if not np.isfinite(v) or not 0 < v <= 50:
        raise CalibrationFileError(f"{where}: residual_scale_px: expected a positive number of pixels under 50, got {v}")
    return v


def time_offsets(rig: CameraRig) -> dict[str, float]:
    """camera -> time_offset_s (s): how late its capture times are against the common clock."""
    return {c.name: c.time_offset_s for c in rig}


def read_rig(path: str | Path) -> CameraRig:
    return rig_from_dict(load_yaml_file(path, "rig file", CalibrationFileError), str(path))

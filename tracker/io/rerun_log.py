"""Rerun logging: the rig, the arm, trajectories and per-camera views, live or offline.

Entity tree (mirrors the rig):
    world/axes, world/world_tags/<id>            static
    world/cameras/<cam>                          Transform3D: camera -> world (its pose)
    world/cameras/<cam>/image                    Pinhole (K, resolution), RDF: x right, y down, z forward
    world/cameras/<cam>/image/tags               detected tag outlines (2D) with ids
    world/cameras/<cam>/image/reprojection       fused joints projected into this camera
    world/joints/<joint>                         fused position, coloured by method
    world/joints/<joint>/axes                    tag orientation triad, where known
    world/arm                                    line strip through the joints, config order
    world/trajectories/<joint>                   the last `trajectory_s` seconds
    world/truth/<joint>                          ground truth, when known (simulator)
    world/arm_model/...                          the URDF at the fitted angles (tracker/arm/rerun.py)
    plots/<joint>/position_m (x, y, z), plots/<joint>/quality (views, reprojection RMS px)
    plots/arm/joint_angles_rad                   one series per joint, when the scene has an arm
Timelines: "frame" (frame-set sequence) and "capture_time" (seconds).
"""

from __future__ import annotations

import logging
import os
import socket
import urllib.parse
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tracker.datatypes import FrameSet
from tracker.errors import ConfigError
from tracker.geometry.transforms import tag_corners_local, transform_points
from tracker.io.poses import PosesFrame
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec

log = logging.getLogger("armtrack.rerun")

METHOD_COLOURS = {"nview": (40, 200, 90), "pairwise_centroid": (60, 140, 255), "mono": (255, 170, 0),
                  "kinematic": (190, 90, 255)}
TRUTH_COLOUR = (230, 60, 60)
# Per-frame logs carry a class id, not a colour: one static AnnotationContext maps ids to
# colours and labels (converting colours on every call cost ~0.7 ms per frame set).
CLASSES = {"nview": 1, "pairwise_centroid": 2, "mono": 3, "truth": 4, "arm": 5, "tag": 6, "reprojection": 7,
           "x": 8, "y": 9, "z": 10, "kinematic": 11}
CLASS_COLOURS = {**METHOD_COLOURS, "truth": TRUTH_COLOUR, "arm": (180, 180, 180), "tag": (255, 220, 0),
                 "reprojection": (255, 0, 255), "x": (255, 0, 0), "y": (0, 255, 0), "z": (0, 0, 255)}
MODES = ("spawn", "connect", "save", "web")
WEB_DEFAULT_PORTS = (9876, 9090)  # Rerun's own defaults: gRPC, web viewer


def web_ports(target: str | None) -> tuple[int, int]:
    """--rerun web [GRPC_PORT:WEB_PORT] -> (gRPC port, web viewer port)."""
    if not target:
        return WEB_DEFAULT_PORTS
    parts = target.split(":")
    if len(parts) != 2 or not all(x.isdigit() and 0 < int(x) < 65536 for x in parts):
        raise ConfigError(f"--rerun web {target}: expected GRPC_PORT:WEB_PORT, e.g. --rerun web 9876:9090")
    return int(parts[0]), int(parts[1])


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("0.0.0.0", port))  # Rerun binds every interface
            return True
        except OSError:
            return False


def viewer_url(web_port: int, grpc_url: str) -> str:
    """The address that opens Rerun's web viewer connected to grpc_url."""
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def blueprint(cameras: list[str]) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial3DView(origin="world", name="rig and arm"),
            rrb.Horizontal(*[rrb.Spatial2DView(origin=f"world/cameras/{c}/image", name=c) for c in cameras]),
            rrb.TimeSeriesView(origin="plots", name="joints"),
            row_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def check_target(mode: str, target: str | None) -> None:
    """The --rerun mode and target, checked before anything is logged (Rerun itself only
    warns, later, when it cannot write a file)."""
    if mode not in MODES:
        raise ConfigError(f"--rerun: expected one of {MODES}, got {mode!r}")
    if mode == "save":
        if not target:
            raise ConfigError("--rerun save: a .rrd file name is required")
        folder = Path(target).expanduser().resolve().parent
        if not folder.is_dir():
            raise ConfigError(f"--rerun save {target}: folder {folder} does not exist")
        if not os.access(folder, os.W_OK):
            raise ConfigError(f"--rerun save {target}: folder {folder} is not writable")
    if mode == "web":
        for what, port in zip(("gRPC", "web viewer"), web_ports(target)):
            if not _port_free(port):  # Rerun itself only logs an error and serves nothing
                raise ConfigError(f"--rerun web: the {what} port {port} is in use; choose others with "
                                  "--rerun web GRPC_PORT:WEB_PORT")


class RerunLogger:
    """Log to one Rerun recording stream (never the global one)."""

    def __init__(self, rig: CameraRig, scene: SceneSpec, mode: str = "save", target: str | None = None,
                 world_truth=None, trajectory_s: float = 5.0, images: bool = False, image_scale: float = 0.5,
                 camera_every: int = 1, max_bytes: int | None = None):
        """max_bytes (save): once the file is this large it is rotated, renamed FILE.1.rrd (the
        one before is dropped) and a new FILE started with the static scene: disk use stays
        under ~2 x max_bytes however long the session runs."""
        check_target(mode, target)
        self.rig = rig
        self.scene = scene
        self.world_truth = world_truth
        self.trajectory_s = trajectory_s
        self.images = images
        self.image_scale = image_scale
        # per-camera 2D overlays, trajectory strips and orientation triads on every n-th frame set
        # (joint positions on every set)
        self.camera_every = max(int(camera_every), 1)
        self.rec = rr.RecordingStream("armtrack")
        bp = blueprint(rig.names)
        self.endpoints: dict = {"mode": mode}  # where the stream goes (RerunInfo's fields)
        self.target = target
        self.max_bytes = max_bytes if mode == "save" else None
        self.rotations = 0
        if mode == "save":
            self.rec.save(target, default_blueprint=bp)
        elif mode == "spawn":
            self.rec.spawn(default_blueprint=bp)
        elif mode == "connect":
            self.rec.connect_grpc(target, default_blueprint=bp) if target else self.rec.connect_grpc(default_blueprint=bp)
            self.endpoints["grpc_url"] = target or "rerun+http://127.0.0.1:9876/proxy"
        elif mode == "web":
            grpc_port, web_port = web_ports(target)
            url = self.rec.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
            rr.serve_web_viewer(web_port=web_port, connect_to=url, open_browser=False)
            self.endpoints.update(grpc_url=url, viewer_url=viewer_url(web_port, url))
            log.info("Rerun web viewer on %s (data %s)", self.endpoints["viewer_url"], url)
        self._traj: dict[str, deque] = {j.name: deque() for j in scene.joints}
        self._plots: dict[str, list] = {}
        self.plot_batch = 10
        self.logged = 0
        self._start_scene()

    def _start_scene(self) -> None:
        """What every recording starts with: the static scene and the arm's URDF."""
        self.log_static()
        self.arm = None
        if getattr(self.scene, "arm", None) is not None:  # the URDF at the fitted angles (tracker/arm/rerun.py)
            from tracker.arm.rerun import ArmRerun

            self.arm = ArmRerun(self.rec, self.scene.arm)

    def _rotate_if_full(self) -> None:
        """save with max_bytes: FILE -> FILE.1.rrd and a new FILE, once FILE is max_bytes large."""
        if self.max_bytes is None or self.logged % 30:  # a stat every 30 frame sets
            return
        path = Path(self.target)
        self.flush_plots()
        self.rec.flush()  # the file sink batches: its size on disk lags what was logged
        if not path.is_file() or path.stat().st_size < self.max_bytes:
            return
        old = self.rec
        os.replace(path, path.with_suffix(".1.rrd"))  # the old sink keeps its (renamed) file to the end
        old.disconnect()
        self.rec = rr.RecordingStream("armtrack")
        self.rec.save(str(path), default_blueprint=blueprint(self.rig.names))
        self._traj = {j.name: deque() for j in self.scene.joints}
        self._start_scene()
        self.rotations += 1
        log.info("Rerun recording %s rotated at %.0f MB (the previous part: %s)", path, self.max_bytes / 1e6,
                 path.with_suffix(".1.rrd"))

    # ------------------------------------------------------------------ static
    def log_static(self) -> None:
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("/", rr.AnnotationContext([rr.AnnotationInfo(id=i, label=name, color=CLASS_COLOURS[name])
                                            for name, i in CLASSES.items()]), static=True)
        for j in self.scene.joints:
            rec.log(f"world/joints/{j.name}", rr.Points3D.from_fields(labels=[j.name], radii=0.006), static=True)
            rec.log(f"world/truth/{j.name}", rr.Points3D.from_fields(radii=0.004, class_ids=[CLASSES["truth"]]),
                    static=True)
            rec.log(f"plots/{j.name}/position_m", rr.SeriesLines(names=["x (m)", "y (m)", "z (m)"]), static=True)
            rec.log(f"plots/{j.name}/quality", rr.SeriesLines(names=["views", "reprojection RMS (px)"]), static=True)
        rec.log("world/axes", rr.Arrows3D(vectors=np.eye(3) * 0.1, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)],
                                          labels=["x", "y", "z"]), static=True)
        for t in self.scene.world_tags:
            c = transform_points(np.array(t.T_world_tag), tag_corners_local(t.size_m))
            rec.log(f"world/world_tags/{t.id}", rr.LineStrips3D([np.vstack([c, c[:1]])], labels=[f"tag {t.id}"],
                                                                 colors=[(200, 200, 200)]), static=True)
        for cam in self.rig:
            # the camera's pose in the world: camera -> world is (R^T, centre)
            rec.log(f"world/cameras/{cam.name}", rr.Transform3D(translation=cam.center_w, mat3x3=cam.R.T), static=True)
            w, h = cam.image_size
            rec.log(f"world/cameras/{cam.name}/image",
                    rr.Pinhole(image_from_camera=cam.K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                               image_plane_distance=0.15), static=True)

    # ------------------------------------------------------------------ per frame set
    def log_frame_set(self, fs: FrameSet | None, poses: PosesFrame, images: dict | None = None,
                      truth: dict[str, np.ndarray] | None = None) -> None:
        rec = self.rec
        rec.set_time("frame", sequence=poses.frame)
        rec.set_time("capture_time", duration=float(poses.timestamp))
        positions = {}
        for j in poses.joints:
            p = np.array(j.position_m)
            positions[j.name] = p
            # label and radius are static (logged once): only the position and method change
            rec.log(f"world/joints/{j.name}", rr.Points3D.from_fields(positions=[p], class_ids=[CLASSES.get(j.method, 0)]))
            if j.orientation_xyzw is not None and self.logged % self.camera_every == 0:
                from scipy.spatial.transform import Rotation

                R = Rotation.from_quat(j.orientation_xyzw).as_matrix()
                rec.log(f"world/joints/{j.name}/axes", rr.Arrows3D(origins=[p] * 3, vectors=R.T * 0.03,
                                                                   class_ids=[8, 9, 10]))
            traj = self._traj.setdefault(j.name, deque())
            traj.append((poses.timestamp, p))
            while traj and traj[0][0] < poses.timestamp - self.trajectory_s:
                traj.popleft()
            if len(traj) >= 2 and self.logged % self.camera_every == 0:
                rec.log(f"world/trajectories/{j.name}", rr.LineStrips3D([np.array([x for _, x in traj])],
                                                                        class_ids=[CLASSES.get(j.method, 0)]))
            # plots go out in columns of plot_batch frame sets: one call instead of two per set and joint
            self._plots.setdefault(j.name, []).append((poses.frame, float(poses.timestamp), p,
                                                      (len(j.views), j.reprojection_error_px)))
        for j in self.scene.joints:
            if j.name not in positions:
                rec.log(f"world/joints/{j.name}", rr.Clear(recursive=True))  # not seen: show nothing, not a stale point
        chain = [positions[j.name] for j in self.scene.joints if j.name in positions]
        if len(chain) >= 2:
            rec.log("world/arm", rr.LineStrips3D([np.array(chain)], class_ids=[CLASSES["arm"]]))
        if truth:
            for name, p in truth.items():
                rec.log(f"world/truth/{name}", rr.Points3D.from_fields(positions=[p]))
        if fs is not None and self.logged % self.camera_every == 0:
            self._log_cameras(fs, positions, images or {})
        if self.arm is not None and poses.arm is not None:
            self.arm.log(rec, poses.arm)
        self.logged += 1
        if self.logged % self.plot_batch == 0:
            self.flush_plots()
        self._rotate_if_full()

    def flush_plots(self) -> None:
        for name, rows in self._plots.items():
            if not rows:
                continue
            idx = [rr.TimeColumn("frame", sequence=[r[0] for r in rows]),
                   rr.TimeColumn("capture_time", duration=[r[1] for r in rows])]
            self.rec.send_columns(f"plots/{name}/position_m", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=np.array([r[2] for r in rows])))
            self.rec.send_columns(f"plots/{name}/quality", indexes=idx,
                                  columns=rr.Scalars.columns(scalars=np.array([r[3] for r in rows], dtype=np.float64)))
        self._plots = {}

    def _log_cameras(self, fs: FrameSet, positions: dict[str, np.ndarray], images: dict) -> None:
        rec = self.rec
        pts = np.array(list(positions.values())) if positions else np.zeros((0, 3))
        for cam in self.rig:
            base = f"world/cameras/{cam.name}/image"
            if self.images and cam.name in images:
                import cv2

                img = images[cam.name]
                small = cv2.resize(img, None, fx=self.image_scale, fy=self.image_scale, interpolation=cv2.INTER_AREA)
                ok, jpg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 75])
                if ok:
                    rec.log(base, rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
            dets = fs.detections.get(cam.name, [])
            if dets:
                strips = [np.vstack([d.corners_px, d.corners_px[:1]]) for d in dets]
                rec.log(f"{base}/tags", rr.LineStrips2D(strips, labels=[str(d.tag_id) for d in dets],
                                                        class_ids=[CLASSES["tag"]]))
            else:
                rec.log(f"{base}/tags", rr.Clear(recursive=False))
            if len(pts):
                uv = cam.project(pts)
                ok = np.all(np.isfinite(uv), axis=1)
                rec.log(f"{base}/reprojection", rr.Points2D(uv[ok], radii=3.0, class_ids=[CLASSES["reprojection"]]))

    def close(self) -> None:
        self.flush_plots()
        self.rec.flush()
        self.rec.disconnect()


# ---------------------------------------------------------------------------- live, in a process

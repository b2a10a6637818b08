"""The simulated world: a three-joint arm carrying one tag per joint, world and anchor tags
on the table, cameras around it, and the exact truth of every tag in every frame.

Everything here is deterministic from ``SimSettings.seed``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracker.detect.tags import black_cells, tag_bitmap
from tracker.geometry.camera import Camera, Intrinsics, look_at
from tracker.geometry.transforms import make_transform
from tracker.sim.settings import SimCameraSpec, SimSettings
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec
from tracker.sim.render import TexturedQuad

TEXELS_PER_CELL = 8  # nearest-sampled texture: keeps texel rounding far below a pixel
PLATE_BORDER_CELLS = 2  # white quiet zone around each printed tag


def camera_from_spec(spec: SimCameraSpec, image_size: tuple[int, int]) -> Camera:
    w, h = image_size
    cx = spec.cx_px if spec.cx_px is not None else (w - 1) / 2
    cy = spec.cy_px if spec.cy_px is not None else (h - 1) / 2
    K = np.array([[spec.fx_px, 0, cx], [0, spec.fy_px, cy], [0, 0, 1.0]])
    intr = Intrinsics(K, np.array(spec.distortion), (w, h))
    R, t = look_at(np.array(spec.position_m), np.array(spec.look_at_m))
    return Camera(spec.name, intr, R, t, line_delay_s=spec.line_delay_s)


def true_rig(sim: SimSettings) -> CameraRig:
    return CameraRig.from_cameras([camera_from_spec(c, tuple(sim.image_size)) for c in sim.cameras])


def tag_quad(tag_id: int, size_m: float, T_world_tag: np.ndarray, family: str = "tag36h11",
             border_cells: int = PLATE_BORDER_CELLS, layer: int = 0, bow_m: float = 0.0,
             H_local_px: np.ndarray | None = None) -> TexturedQuad:
    """bow_m: the printed tag's bow (m), its centre raised off the plane of its corners;
    H_local_px: a rolling shutter's sheared image of it (SimWorld.rolling_tag_homographies)."""
    cells = tag_bitmap(tag_id, family, border_cells)
    tex = np.kron(cells, np.ones((TEXELS_PER_CELL, TEXELS_PER_CELL), np.uint8))
    n = cells.shape[0]
    plate_m = size_m * n / black_cells(family)
    return TexturedQuad(tex, T_world_tag, (plate_m, plate_m), layer, bow_m, size_m / 2, H_local_px)


def plain_quad(width_m: float, height_m: float, T_world_quad: np.ndarray, grey: int = 128, layer: int = 0) -> TexturedQuad:
    return TexturedQuad(np.full((2, 2), grey, np.uint8), T_world_quad, (width_m, height_m), layer)


# ---------------------------------------------------------------------------- arm kinematics
@dataclass(frozen=True)
class ArmPose:
    """Joint angles (radians): base yaw, shoulder pitch, elbow pitch, wrist pitch."""

    q: np.ndarray


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def arm_tag_transforms(sim: SimSettings, q: np.ndarray) -> list[np.ndarray]:
    """(4, 4) T_world_tag for each joint tag, in config order, at joint angles q (4,) rad.

    The arm stands at ``arm.base_m``; joint k's tag centre is the k-th joint of a planar
    chain in the vertical plane turned by the base yaw q[0]. Each tag faces the cameras
    (tilted by ``arm.tag_tilt_rad`` out of the vertical, toward -y before yaw) and also
    pitches with its link, so orientation varies along the trajectory.
    """
    arm = sim.arm
    base = np.array(arm.base_m, dtype=np.float64)
    Rz = _rot_z(q[0])
    p = base + np.array([0, 0, arm.base_height_m])
    positions = [p.copy()]
    pitch = 0.0
    for k, L in enumerate(arm.link_lengths_m[: len(sim.joints) - 1]):
        pitch += q[k + 1]
        # planar chain in the base's y-z plane; q = 0 points straight up
        d = np.array([0.0, np.sin(pitch), np.cos(pitch)])
        p = p + L * (Rz @ d)
        positions.append(p.copy())
    out = []
    pitch = 0.0
    follow, offsets = (1.0, tag_pitch_offsets(sim)) if arm.rigid_tags else (0.35, np.zeros(len(positions)))
    for k, pos in enumerate(positions):
        if k > 0:
            pitch += q[k]
        # tag frame: x = world x (turned by yaw), face normal toward -y and up
        tilt = arm.tag_tilt_rad + follow * pitch - offsets[k]
        R_face = np.array([[1, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T  # columns: x, y, z of the tag
        R = Rz @ _rot_x(-tilt) @ R_face
        out.append(make_transform(R, pos))
    return out


def joint_limits(sim: SimSettings) -> tuple[np.ndarray, np.ndarray]:
    """(n_q,) lower and upper joint limits, rad: base yaw, then one pitch per link (longer
    arms repeat the last limits)."""
    arm = sim.arm
    n_q = max(len(sim.joints), 4)
    lo = np.resize(np.array(arm.joint_min_rad), n_q)
    hi = np.resize(np.array(arm.joint_max_rad), n_q)
    lo[4:], hi[4:] = arm.joint_min_rad[-1], arm.joint_max_rad[-1]
    return lo, hi


def tag_pitch_offsets(sim: SimSettings) -> np.ndarray:
    """(n_joints,) rad: rigid tags are mounted on their links turned back by the link's
    pitch at mid-range, so that each faces the cameras (tilted by arm.tag_tilt_rad) there."""
    lo, hi = joint_limits(sim)
    mid = (lo + hi) / 2
    return np.array([0.0] + [float(np.sum(mid[1:k + 1])) for k in range(1, len(sim.joints))])


class Trajectory:
    """The arm's joint angles at any moment: it holds each of ``n_hold_poses`` poses for
    ``hold_frames`` and swings smoothly between them in ``move_frames`` (cosine blend plus a
    gentle sinusoid, so no two frames are alike), looping through the poses.

    Time is given as u = t * sim.fps, the nominal frame number (a float: free-running
    cameras expose between the nominal frames); the motion is continuous in u and at
    integer u it is the frame-by-frame trajectory of triggered cameras.
    """

    def __init__(self, sim: SimSettings):
        rng = np.random.default_rng(sim.seed)
        lo, hi = joint_limits(sim)
        n_q = len(lo)
        self.lo, self.hi = lo, hi
        self.poses = lo + (hi - lo) * rng.uniform(0.15, 0.85, size=(max(sim.n_hold_poses, 1), n_q))
        self.hold, self.move = sim.hold_frames, sim.move_frames
        self.n_q = n_q

    def q_at(self, u: float) -> np.ndarray:
        """(n_q,) joint angles, radians, at nominal frame u (>= 0)."""
        seg = self.hold + self.move
        n_poses = len(self.poses)
        k = int(u // seg) % n_poses
        j = u % seg
        if j <= self.hold - 1 or self.move == 0:
            return self.poses[k].copy()
        # s runs from 0 (last hold frame) to 1 (first frame of the next hold)
        s = min((j - self.hold + 1) / (self.move + 1), 1.0)
        w = 0.5 - 0.5 * np.cos(np.pi * s)
        nxt = self.poses[(k + 1) % n_poses]
        wiggle = 0.12 * np.sin(np.pi * s) * np.sin(2 * np.pi * s * (1 + 0.5 * np.arange(self.n_q)))
        return (1 - w) * self.poses[k] + w * nxt + wiggle * (self.hi - self.lo)

    def holds(self, n_frames: int) -> list[tuple[int, int, int]]:
        """[(pose_index, first_frame, last_frame)] of the holds within n_frames nominal frames."""
        seg = self.hold + self.move
        return [((i // seg) % len(self.poses), i, min(i + self.hold - 1, n_frames - 1))
                for i in range(0, n_frames, seg)]


def trajectory(sim: SimSettings) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """Joint angles for every nominal frame (n_frames, n_q) rad and the holds (see Trajectory)."""
    tr = Trajectory(sim)
    return np.array([tr.q_at(float(i)) for i in range(sim.frames)]), tr.holds(sim.frames)


# ---------------------------------------------------------------------------- the whole scene
@dataclass(frozen=True)
class SimFrameTruth:
    frame: int
    timestamp_s: float
    T_world_tags: dict[int, np.ndarray]  # joint tag id -> (4, 4)
    q_rad: np.ndarray | None = None  # (n_joints,) the arm's joint angles (base yaw, then the pitches)


class SimWorld:
    """The simulated scene for a SimSettings: rig, static quads and per-frame truth."""

    def __init__(self, sim: SimSettings):
        self.sim = sim
        self.rig = true_rig(sim)
        self.trajectory = Trajectory(sim)
        self.holds = self.trajectory.holds(sim.frames)
        self.cameras = {c.name: c for c in sim.cameras}
        from tracker.sim.realism import tag_bows

        self.bows = tag_bows(sim)  # joint tag id -> bow (m); empty in the ideal mode
        self.static_quads = [
            tag_quad(t.id, t.size_m, np.array(t.T_world_tag), sim.tag_family) for t in sim.world_tags
        ]
        if sim.table_size_m > 0:
            # a grey table top just below the tags, so world tags lie on something
            self.static_quads.insert(0, plain_quad(sim.table_size_m, sim.table_size_m,
                                                   make_transform(np.eye(3), [0, 0.3, -0.002]), grey=150, layer=-1))

    def scene_spec(self) -> SceneSpec:
        return self.sim.scene_spec()

    # ------------------------------------------------------------------ time
    @property
    def free_running(self) -> bool:
        """Any camera not triggered with the others (its own phase, rate, timestamp noise or offset)."""
        return not all(c.triggered for c in self.sim.cameras)

    def camera_fps(self, camera: str) -> float:
        return self.cameras[camera].fps or self.sim.fps

    def exposure_time(self, camera: str, k: int) -> float:
        """True (common-clock) time of the middle of camera's frame k's exposure, seconds."""
        spec = self.cameras[camera]
        return spec.phase_s + k / self.camera_fps(camera)

    def reported_time(self, camera: str, k: int) -> float:
        """The capture time the camera reports for frame k: true time + its constant offset +
        timestamp noise (deterministic per camera and frame; never out of order)."""
        spec = self.cameras[camera]
        t = self.exposure_time(camera, k) + spec.time_offset_s
        if spec.timestamp_jitter_s > 0:
            rng = np.random.default_rng([self.sim.seed, 7919, self.rig.names.index(camera), k])
            period = 1.0 / self.camera_fps(camera)
            t += float(np.clip(rng.normal(0.0, spec.timestamp_jitter_s), -0.4 * period, 0.4 * period))
        return t

    def _nominal(self, camera: str, k: int) -> float:
        """Camera's frame k as a nominal frame number u (exactly k for a triggered camera)."""
        spec = self.cameras[camera]
        if spec.phase_s == 0 and spec.fps is None:
            return float(k)
        return self.exposure_time(camera, k) * self.sim.fps

    # ------------------------------------------------------------------ truth
    def truth_at_nominal(self, u: float) -> SimFrameTruth:
        q = self.trajectory.q_at(u)
        Ts = arm_tag_transforms(self.sim, q)
        return SimFrameTruth(int(round(u)), u / self.sim.fps, {j.tag_id: T for j, T in zip(self.sim.joints, Ts)},
                             q[: len(self.sim.joints)])

    def truth(self, frame: int) -> SimFrameTruth:
        """The truth at nominal frame `frame` (time frame / fps): what triggered cameras see."""
        return self.truth_at_nominal(float(frame))

    def truth_at(self, t: float) -> SimFrameTruth:
        """The truth at time t (seconds, common clock), any instant."""
        return self.truth_at_nominal(t * self.sim.fps)

    def true_centers_at(self, t: float) -> dict[int, np.ndarray]:
        """Joint tag id -> (3,) metres, world frame, at time t (seconds)."""
        return {tid: T[:3, 3].copy() for tid, T in self.truth_at(t).T_world_tags.items()}

    def quads(self, frame: int, camera: str | None = None) -> list[TexturedQuad]:
        """What `camera` sees in its frame `frame` (at its own exposure time when free-running;
        with camera None, the scene at nominal frame `frame`)."""
        u = float(frame) if camera is None else self._nominal(camera, frame)
        return self._quads(self.truth_at_nominal(u), camera, u)

    def nominal(self, camera: str, frame: int) -> float:
        """Camera's frame as a nominal frame number u (the middle of its exposure)."""
        return self._nominal(camera, frame)

    def quads_at_nominal(self, u: float, camera: str) -> list[TexturedQuad]:
        """What `camera` sees at nominal frame u (any instant: motion blur samples its exposure)."""
        return self._quads(self.truth_at_nominal(u), camera, u)

    def rolling_tag_homographies(self, camera: str, u: float) -> dict[int, np.ndarray]:
        """A rolling-shutter camera's frame whose row 0 is exposed at nominal frame u: joint
        tag id -> (3, 3) homography from the tag's own plane (x, y, 1 metres) to ideal pixels
        through its black square's four corners, each where the tag was when that corner's
        row was exposed (the row is the corner's distorted y; a fixed point, found in a few
        steps since a row's time moves the corner by far less than a row)."""
        cam = self.rig[camera]
        rows_per_u = cam.line_delay_s * self.sim.fps  # nominal frames per row
        out = {}
        for j in self.sim.joints:
            h = j.size_m / 2
            local = np.array([[-h, -h, 0.0, 1.0], [h, -h, 0.0, 1.0], [h, h, 0.0, 1.0], [-h, h, 0.0, 1.0]])
            us = np.full(4, u)
            for _ in range(4):
                pts = np.array([(self.truth_at_nominal(uc).T_world_tags[j.tag_id] @ c)[:3] for uc, c in zip(us, local)])
                us = u + rows_per_u * cam.project(pts)[:, 1]
            cc = pts @ cam.R.T + cam.t
            ideal = cc[:, :2] / cc[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
            out[j.tag_id] = cv2.getPerspectiveTransform(local[:, :2].astype(np.float32), ideal.astype(np.float32))
        return out

    def _quads(self, tr: SimFrameTruth, camera: str | None, u: float | None = None) -> list[TexturedQuad]:
        quads = list(self.static_quads)
        rolling = (camera is not None and u is not None and self.rig[camera].line_delay_s > 0)
        H = self.rolling_tag_homographies(camera, u) if rolling else {}
        for j in self.sim.joints:
            # layer 1: mounted on the links' front faces, so never behind a link
            quads.append(tag_quad(j.tag_id, j.size_m, tr.T_world_tags[j.tag_id], self.sim.tag_family, layer=1,
                                  bow_m=self.bows.get(j.tag_id, 0.0), H_local_px=H.get(j.tag_id)))
        # arm links: grey bars behind the tags (tags are mounted on the links' front faces)
        Ts = [tr.T_world_tags[j.tag_id] for j in self.sim.joints]
        for a, b in zip(Ts[:-1], Ts[1:]):
            mid = (a[:3, 3] + b[:3, 3]) / 2 - 0.03 * a[:3, 2]
            axis = b[:3, 3] - a[:3, 3]
            L = float(np.linalg.norm(axis))
            y = axis / L
            z = a[:3, 2] - (a[:3, 2] @ y) * y
            z /= np.linalg.norm(z)
            R = np.column_stack([np.cross(y, z), y, z])
            quads.append(plain_quad(0.035, L, make_transform(R, mid), grey=90))
        if camera is not None:
            quads.extend(self._occluders(camera, tr))
        return quads

    def _occluders(self, camera: str, tr: SimFrameTruth) -> list[TexturedQuad]:
        """A grey card in front of the camera on its ray to each tag listed for it."""
        cam = self.rig[camera]
        out = []
        for occ in self.sim.occlusions:
            if occ.camera != camera or tr.timestamp_s < occ.start_s or (occ.end_s is not None and tr.timestamp_s > occ.end_s):
                continue
            target = tr.T_world_tags[occ.tag_id][:3, 3]
            c = cam.center_w
            ray = target - c
            dist = float(np.linalg.norm(ray))
            ray /= dist
            pos = c + ray * occ.distance_m
            up = np.array([0, 0, 1.0])
            x = np.cross(up, -ray)
            x /= np.linalg.norm(x)
            y = np.cross(-ray, x)
            R = np.column_stack([x, y, -ray])
            card_m = occ.size_m * occ.distance_m / dist  # its shadow on the tag is size_m wide
            out.append(plain_quad(card_m, card_m, make_transform(R, pos), grey=70, layer=2))
        return out

    def true_centers(self, frame: int) -> dict[int, np.ndarray]:
        return {tid: T[:3, 3].copy() for tid, T in self.truth(frame).T_world_tags.items()}

"""The simulator's realistic mode (sim.realism): what a real rig has that ideal renders do
not. The frames are rendered with the true cameras and bowed joint tags; the tracker is
given the rig a real calibration would leave (realistic_rig), whose errors are of the size
real calibrations show (0.3-0.6 px RMS over the working volume).

How the calibration error is made: each camera's focal length (0.4%, fx and fy together plus
0.1% apart), principal point (1.5 px) and k1 (0.004) are perturbed, the pose is then solved
by PnP on the world and anchor tags' corners as the true camera sees them (as calibration
does: the pose absorbs most of a focal error), and turned by ~0.07 degrees (the pose's own
error); the whole perturbation is scaled so that the points of the working volume reproject
calibration_error_px RMS off (2-D distances). Deterministic from realism.seed.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from tracker.datatypes import FrameSet, TagDetection
from tracker.geometry.camera import Camera, Intrinsics
from tracker.geometry.transforms import rotvec_to_matrix
from tracker.sim.settings import SimSettings
from tracker.io.rig import CameraRig


def tag_bows(sim: SimSettings) -> dict[int, float]:
    """Joint tag id -> bow (m), uniform in realism.tag_bow_m, random sign; {} when ideal."""
    if sim.realism is None:
        return {}
    lo, hi = sim.realism.tag_bow_m
    rng = np.random.default_rng([sim.realism.seed, 4242])
    return {j.tag_id: float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi)) for j in sim.joints}


def working_volume(sim: SimSettings, n: int = 400) -> np.ndarray:
    """(n, 3) metres: points over the arm's reach, where the joints are measured."""
    rng = np.random.default_rng([sim.seed, 77])
    base = np.array(sim.arm.base_m)
    reach = sum(sim.arm.link_lengths_m) + 0.05
    return base + rng.uniform([-reach, -reach, 0.05], [reach, reach, sim.arm.base_height_m + reach], size=(n, 3))


def _anchor_points(sim: SimSettings) -> np.ndarray:
    """(4 T, 3) metres: the world and anchor tags' corners, what extrinsics are solved from."""
    pts = []
    for t in sim.world_tags:
        h = t.size_m / 2
        local = np.array([[-h, -h, 0, 1], [h, -h, 0, 1], [h, h, 0, 1], [-h, h, 0, 1.0]])
        pts.append((np.array(t.T_world_tag) @ local.T).T[:, :3])
    return np.vstack(pts)


def _perturbed(cam: Camera, anchors: np.ndarray, rng: np.random.Generator, scale: float) -> Camera:
    K = cam.K.copy()
    common, apart = rng.normal(0, 0.004), rng.normal(0, 0.001)
    dpp = rng.normal(0, 1.5, 2)
    dk1 = rng.normal(0, 0.004)
    rot = rng.normal(0, np.radians(0.07) / np.sqrt(3), 3)
    K[0, 0] *= 1 + scale * (common + apart)
    K[1, 1] *= 1 + scale * (common - apart)
    K[:2, 2] += scale * dpp
    dist = cam.intrinsics.dist.copy()
    dist[0] += scale * dk1
    intr = Intrinsics(K, dist, cam.image_size)
    px = cam.project(anchors)
    ok, rvec, tvec = cv2.solvePnP(anchors, px, K, dist, flags=cv2.SOLVEPNP_ITERATIVE,
                                  rvec=cv2.Rodrigues(cam.R)[0], tvec=cam.t.reshape(3, 1).copy(), useExtrinsicGuess=True)
    R = rotvec_to_matrix(scale * rot) @ cv2.Rodrigues(rvec)[0]
    return replace(cam, intrinsics=intr, R=R, t=tvec.reshape(3), reprojection_error_px=None, residual_scale_px=None)


def reprojection_rms_px(true: Camera, given: Camera, points_w: np.ndarray) -> float:
    """RMS 2-D distance (px) between the true camera's and the given camera's images of points_w."""
    d = true.project(points_w) - given.project(points_w)
    return float(np.sqrt(np.nanmean(np.sum(d**2, axis=1))))


def realistic_rig(sim: SimSettings, true: CameraRig) -> CameraRig:
    """The rig a real calibration of `true` would leave (see the module doc); each camera's
    reprojection_error_px is its RMS error over the working volume. The true rig when the
    mode is off."""
    if sim.realism is None or sim.realism.calibration_error_px == 0:
        return true
    target = sim.realism.calibration_error_px
    vol, anchors = working_volume(sim), _anchor_points(sim)
    out = []
    for k, cam in enumerate(true):
        lo, hi = 0.0, 8.0
        for _ in range(30):  # bisect the perturbation's scale onto the target RMS
            mid = (lo + hi) / 2
            c = _perturbed(cam, anchors, np.random.default_rng([sim.realism.seed, 31, k]), mid)
            lo, hi = (mid, hi) if reprojection_rms_px(cam, c, vol) < target else (lo, mid)
        c = _perturbed(cam, anchors, np.random.default_rng([sim.realism.seed, 31, k]), (lo + hi) / 2)
        out.append(c.with_pose(c.R, c.t, round(reprojection_rms_px(cam, c, vol), 4)))
    return CameraRig.from_cameras(out)


# ---------------------------------------------------------------------------- genuine outliers
OUTLIERS = ("5px_corner", "5px_tag", "wrong_place")


def spoilt_detection(d: TagDetection, kind: str, angle_rad: float, rng: np.random.Generator) -> TagDetection:
    """One detection made a genuine outlier: 5px_corner, one corner 5 px off (the centre is then
    the diagonals' crossing, as the detector's homography centre is); 5px_tag, the whole tag 5 px
    off; wrong_place, the tag decoded 40-150 px from where it is. Direction angle_rad."""
    if kind not in OUTLIERS:
        raise ValueError(f"outlier kind: expected one of {OUTLIERS}, got {kind!r}")
    dv = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    corners = d.corners_px.copy()
    if kind == "5px_corner":
        corners[rng.integers(4)] += 5.0 * dv
        h = [np.append(p, 1.0) for p in corners]
        x = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
        return TagDetection(d.camera, d.frame, d.tag_id, corners, x[:2] / x[2], d.decision_margin)
    shift = 5.0 if kind == "5px_tag" else rng.uniform(40, 150)
    return TagDetection(d.camera, d.frame, d.tag_id, corners + shift * dv, d.center_px + shift * dv, d.decision_margin)


def spoilt_views(sets: list[FrameSet], kind: str, cameras: list[str], seed: int = 0) -> list[FrameSet]:
    """The frame sets (only `cameras`) with one view, drawn at random, of every tag seen by
    three or more of them made a genuine outlier (spoilt_detection)."""
    rng = np.random.default_rng(seed)
    out = []
    for fs in sets:
        dets = {c: list(v) for c, v in fs.detections.items() if c in cameras}
        for tid in sorted({d.tag_id for v in dets.values() for d in v}):
            seen = [c for c in dets if any(d.tag_id == tid for d in dets[c])]
            if len(seen) < 3:
                continue
            c = seen[rng.integers(len(seen))]
            a = rng.uniform(0, 2 * np.pi)
            dets[c] = [spoilt_detection(d, kind, a, rng) if d.tag_id == tid else d for d in dets[c]]
        out.append(FrameSet(fs.frame, fs.timestamp, dets))
    return out


def knocked(rig: CameraRig, name: str, deg: float) -> CameraRig:
    """The rig with camera `name` turned by deg about its own centre (knocked after calibration)."""
    cam = rig[name]
    axis = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    R = rotvec_to_matrix(np.radians(deg) * axis) @ cam.R
    return CameraRig({**rig.cameras, name: cam.with_pose(R, -R @ cam.center_w, cam.reprojection_error_px)})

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

import cv2
import numpy as np

from tracker.geometry.camera import Camera, Intrinsics
from tracker.geometry.transforms import rotvec_to_matrix
from tracker.io.config import SimSettings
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
    return Camera(cam.name, intr, R, tvec.reshape(3), None, cam.time_offset_s)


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

"""Rig refinement: all cameras together, by bundle adjustment.

Unknowns: every camera's world -> camera pose, and the pose of every joint tag seen by two
or more cameras at the same frame (a square of known size). Residuals: the reprojection of
every world/anchor tag corner (known in the world: they fix the gauge) and of every joint
tag corner, in every camera, robust loss. The joint tags are what couples the cameras: they
tie the relative poses that triangulation depends on.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from tracker.datatypes import TagDetection
from tracker.geometry.camera import undistort_pixels
from tracker.geometry.transforms import (
    matrix_to_rotvec,
    rotvec_to_matrix,
    tag_corners_local,
)
from tracker.geometry.square_fit import fit_tag_square
from tracker.io.rig import CameraRig


@dataclass
class RefineResult:
    rig: CameraRig
    rms_before_px: dict[str, float]
    rms_after_px: dict[str, float]
    joint_observations: int


def _project(params6: np.ndarray, K: np.ndarray, Xw: np.ndarray) -> np.ndarray:
    R = rotvec_to_matrix(params6[:3])
    p = Xw @ R.T + params6[3:]
    return p[:, :2] / p[:, 2:3] @ K[:2, :2].T + K[:2, 2]


def refine_rig(rig: CameraRig, frames: list[dict[str, list[TagDetection]]], world_corners: dict[int, np.ndarray],
               joint_sizes: dict[int, float], max_frames: int = 60) -> RefineResult:
    """frames: per frame, camera -> detections (world and joint tags)."""
    names = rig.names
    cam_index = {n: i for i, n in enumerate(names)}
    ideal = lambda cam, px: undistort_pixels(px, rig[cam].intrinsics)  # noqa: E731
    world_obs = []  # (cam_i, (4,3) world corners, (4,2) ideal px)
    joint_obs = []  # (cam_i, joint block index, tag size, (4,2) ideal px)
    joint_init = []
    step = max(1, len(frames) // max_frames)
    for fr in frames[::step][:max_frames]:
        by_tag: dict[int, dict[str, TagDetection]] = {}
        for cam, dets in fr.items():
            if cam not in cam_index:
                continue
            for d in dets:
                if d.tag_id in world_corners:
                    world_obs.append((cam_index[cam], world_corners[d.tag_id], ideal(cam, d.corners_px)))
                elif d.tag_id in joint_sizes:
                    by_tag.setdefault(d.tag_id, {})[cam] = d
        for tag_id, dets in by_tag.items():
            if len(dets) < 2:
                continue
            cams = sorted(dets)
            Ms = np.array([rig[c].projection_matrix for c in cams])
            uv = np.array([ideal(c, dets[c].corners_px) for c in cams])
            local = tag_corners_local(joint_sizes[tag_id])
            try:
                R, t, _, _ = fit_tag_square(Ms, uv, local)
            except ValueError:
                continue
            b = len(joint_init)
            joint_init.append(np.concatenate([matrix_to_rotvec(R), t]))
            for c, u in zip(cams, uv):
                joint_obs.append((cam_index[c], b, joint_sizes[tag_id], u))
    n_cam = len(names)
    p0 = np.concatenate([np.concatenate([matrix_to_rotvec(rig[n].R), rig[n].t]) for n in names] + joint_init)
    Ks = [rig[n].K for n in names]

    def residuals(p):
        cams = p[: 6 * n_cam].reshape(n_cam, 6)
        joints = p[6 * n_cam:].reshape(-1, 6)
        out = []
        for ci, Xw, uv in world_obs:
            out.append((_project(cams[ci], Ks[ci], Xw) - uv).ravel())
        for ci, b, size, uv in joint_obs:
            Xw = tag_corners_local(size) @ rotvec_to_matrix(joints[b, :3]).T + joints[b, 3:]
            out.append((_project(cams[ci], Ks[ci], Xw) - uv).ravel())
        return np.concatenate(out)

    n_res = 8 * (len(world_obs) + len(joint_obs))
    S = lil_matrix((n_res, p0.size), dtype=np.int8)
    r = 0
    for ci, _, _ in world_obs:
        S[r:r + 8, 6 * ci:6 * ci + 6] = 1
        r += 8
    for ci, b, _, _ in joint_obs:
        S[r:r + 8, 6 * ci:6 * ci + 6] = 1
        S[r:r + 8, 6 * n_cam + 6 * b:6 * n_cam + 6 * b + 6] = 1
        r += 8

    def per_camera_rms(p):
        res = residuals(p).reshape(-1, 8)
        owners = [o[0] for o in world_obs] + [o[0] for o in joint_obs]
        out = {}
        for i, n in enumerate(names):
            rows = res[[k for k, ci in enumerate(owners) if ci == i]]
            out[n] = float(np.sqrt(np.mean(rows.reshape(-1, 2) ** 2 @ np.ones(2)))) if len(rows) else float("nan")
        return out

    before = per_camera_rms(p0)
    sol = least_squares(residuals, p0, jac_sparsity=S, loss="huber", f_scale=1.0, x_scale="jac", method="trf",
                        xtol=1e-10, ftol=1e-10)
    after = per_camera_rms(sol.x)
    cams = sol.x[: 6 * n_cam].reshape(n_cam, 6)
    new = [replace(rig[n], R=rotvec_to_matrix(cams[i, :3]), t=cams[i, 3:], reprojection_error_px=after[n], residual_scale_px=None)
           for i, n in enumerate(names)]
    return RefineResult(CameraRig.from_cameras(new), before, after, len(joint_obs))

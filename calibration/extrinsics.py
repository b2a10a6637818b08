"""Extrinsics: each camera's world -> camera pose from the world and anchor tags (PnP), a
robust average over frames, then a refinement of every tag corner in every frame.

Per frame: IPPE for a single square tag, iterative LM over all corners when several tags
with known poses are seen. Over frames: rotations averaged (chordal mean), outlier frames
rejected by their distance from the median pose. Then least squares of the reprojection
error of every world/anchor corner of every kept frame (robust loss), which is the
maximum-likelihood pose for the static tags.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tracker.datatypes import TagDetection
from tracker.errors import DataError
from tracker.geometry.camera import Camera, Intrinsics
from tracker.geometry.mono import tag_pose_pnp
from tracker.geometry.transforms import (
    matrix_to_rotvec,
    rotvec_to_matrix,
    tag_corners_local,
    transform_points,
)
from tracker.io.scene import SceneSpec

log = logging.getLogger("armtrack.calibration")

MIN_TAG_PX = 20.0  # a world tag smaller than this (edge, pixels) gives a poor pose
AMBIGUITY_RATIO = 1.5  # IPPE's two solutions closer than this in error: ambiguous


@dataclass
class ExtrinsicsResult:
    camera: Camera
    frames_used: int
    frames_rejected: int
    tags_seen: list[int]
    reprojection_error_before_px: float
    reprojection_error_after_px: float
    warnings: list[str] = field(default_factory=list)

    @property
    def distance_from_origin_m(self) -> float:
        return float(np.linalg.norm(self.camera.center_w))

    def report_line(self) -> str:
        c = self.camera
        return (f"{c.name}: {self.frames_used} frames ({self.frames_rejected} rejected), tags {self.tags_seen}, "
                f"reprojection {self.reprojection_error_before_px:.3f} px -> {self.reprojection_error_after_px:.3f} px, "
                f"{self.distance_from_origin_m:.3f} m from the origin")


def world_corners(scene: SceneSpec) -> dict[int, np.ndarray]:
    """tag id -> (4, 3) metres, the world/anchor tag corners in the world frame."""
    return {t.id: transform_points(np.array(t.T_world_tag), tag_corners_local(t.size_m)) for t in scene.world_tags}


def _ideal(intr: Intrinsics, px: np.ndarray) -> np.ndarray:
    from tracker.geometry.camera import undistort_pixels

    return undistort_pixels(px.reshape(-1, 2), intr)


def frame_pose(intr: Intrinsics, dets: list[TagDetection], corners_w: dict[int, np.ndarray], sizes: dict[int, float],
               T_world_tags: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray, float, list[str]] | None:
    """One frame's world -> camera (R, t) from the world/anchor tags in it, or None.

    Returns (R, t, rms_px, warnings). Works on undistorted pixels with K only.
    """
    known = [d for d in dets if d.tag_id in corners_w]
    if not known:
        return None
    warnings = []
    K = intr.K
    # start from IPPE on the largest tag (a square of known size)
    spans = [np.ptp(d.corners_px, axis=0).max() for d in known]
    big = known[int(np.argmax(spans))]
    uv = _ideal(intr, big.corners_px)
    R_ct, t_ct, err, err2 = tag_pose_pnp(uv, K, tag_corners_local(sizes[big.tag_id]))
    if len(known) == 1 and err2 < AMBIGUITY_RATIO * max(err, 0.05):
        warnings.append(f"tag {big.tag_id}: pose ambiguous (IPPE solutions {err:.2f} px vs {err2:.2f} px)")
    T_wt = T_world_tags[big.tag_id]
    # camera <- world = camera <- tag  *  tag <- world
    R = R_ct @ T_wt[:3, :3].T
    t = t_ct - R @ T_wt[:3, 3]
    obj = np.vstack([corners_w[d.tag_id] for d in known])
    img = np.vstack([_ideal(intr, d.corners_px) for d in known])
    if len(known) > 1:
        rvec = cv2.Rodrigues(R)[0]
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, t.reshape(3, 1).copy(), useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        if ok:
            R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
    proj = (obj @ R.T + t)
    proj = proj[:, :2] / proj[:, 2:3] @ K[:2, :2].T + K[:2, 2]
    rms = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))
    return R, t, rms, warnings


def _residuals(params, K, obj_list, img_list):
    R = rotvec_to_matrix(params[:3])
    t = params[3:]
    out = []
    for obj, img in zip(obj_list, img_list):
        p = obj @ R.T + t
        out.append((p[:, :2] / p[:, 2:3] @ K[:2, :2].T + K[:2, 2] - img).ravel())
    return np.concatenate(out)


def calibrate_extrinsics(
    name: str,
    intr: Intrinsics,
    frames: Iterable[list[TagDetection]],
    scene: SceneSpec,
    max_rotation_dev_deg: float = 1.0,
    max_translation_dev_m: float = 0.02,
) -> ExtrinsicsResult:
    """World -> camera pose of one camera from its detections of the scene's world tags."""
    corners_w = world_corners(scene)
    sizes = {t.id: t.size_m for t in scene.world_tags}
    T_wt = {t.id: np.array(t.T_world_tag) for t in scene.world_tags}
    poses, obs, warnings = [], [], []
    seen: set[int] = set()
    small_warned: set[int] = set()
    for dets in frames:
        known = [d for d in dets if d.tag_id in corners_w]
        for d in known:
            edge = float(np.mean(np.linalg.norm(np.roll(d.corners_px, -1, axis=0) - d.corners_px, axis=1)))
            if edge < MIN_TAG_PX and d.tag_id not in small_warned:
                warnings.append(f"world tag {d.tag_id} is only {edge:.0f} px across in {name} "
                                f"(< {MIN_TAG_PX:.0f} px): its pose is poorly determined; use a larger tag or move closer")
                small_warned.add(d.tag_id)
        r = frame_pose(intr, known, corners_w, sizes, T_wt)
        if r is None:
            continue
        R, t, rms, w = r
        for msg in w:
            if msg not in warnings:
                warnings.append(msg)
        seen.update(d.tag_id for d in known)
        poses.append((R, t, rms))
        obs.append((np.vstack([corners_w[d.tag_id] for d in known]), np.vstack([_ideal(intr, d.corners_px) for d in known])))
    if not poses:
        raise DataError(f"camera {name!r}: no world tag ({sorted(corners_w)}) was seen in any frame; "
                        "point the camera at the world tag or add anchor tags it can see")
    Rs = Rotation.from_matrix(np.array([p[0] for p in poses]))
    centres = np.array([-p[0].T @ p[1] for p in poses])
    R_med = Rs.mean()  # chordal L2 mean, then reject by angle from it
    c_med = np.median(centres, axis=0)
    ang = np.degrees((Rs * R_med.inv()).magnitude())
    dev = np.linalg.norm(centres - c_med, axis=1)
    keep = (ang <= max_rotation_dev_deg) & (dev <= max_translation_dev_m)
    if keep.sum() == 0:
        keep = ang <= np.median(ang)
    R0 = Rotation.from_matrix(np.array([p[0] for p, k in zip(poses, keep) if k])).mean().as_matrix()
    c0 = np.mean(centres[keep], axis=0)
    t0 = -R0 @ c0
    kept_obs = [o for o, k in zip(obs, keep) if k]
    obj_list = [o[0] for o in kept_obs]
    img_list = [o[1] for o in kept_obs]
    p0 = np.concatenate([matrix_to_rotvec(R0), t0])
    before = _residuals(p0, intr.K, obj_list, img_list).reshape(-1, 2)
    res = least_squares(_residuals, p0, args=(intr.K, obj_list, img_list), loss="huber", f_scale=1.0,
                        x_scale="jac", xtol=1e-12, ftol=1e-12)
    after = _residuals(res.x, intr.K, obj_list, img_list).reshape(-1, 2)
    rms_before = float(np.sqrt(np.mean(np.sum(before**2, axis=1))))
    rms_after = float(np.sqrt(np.mean(np.sum(after**2, axis=1))))
    cam = Camera(name, intr, rotvec_to_matrix(res.x[:3]), res.x[3:], rms_after)
    if rms_after > 1.0:
        warnings.append(f"{name}: reprojection error {rms_after:.2f} px after refinement is high "
                        "(wrong tag size in the scene, a moved tag, or poor intrinsics)")
    return ExtrinsicsResult(cam, int(keep.sum()), int((~keep).sum()), sorted(seen), rms_before, rms_after, warnings)

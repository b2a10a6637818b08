"""The calibration graph of a board wave: each view's board pose (PnP), the cameras linked
by the board seen at one instant, and initial camera poses along the best-linked pairs.

Frames: T_a_b (4, 4) maps points of frame b into frame a. The initial poses are in the
frame of the root camera (the one with most links); calibration/bundle.py moves them to the
world frame and refines everything together.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from calibration.wave import WaveView
from tracker.geometry.camera import Intrinsics, undistort_pixels
from tracker.geometry.transforms import invert_transform, make_transform

MAX_VIEW_RMS_PX = 3.0  # a board pose that reprojects worse than this is a bad detection
MIN_LINKS = 2  # instants two cameras must share to be linked


@dataclass(frozen=True)
class BoardPose:
    """One view's board pose by PnP: T_cam_board (4, 4), and its reprojection RMS (px)."""

    T_cam_board: np.ndarray
    rms_px: float


def board_pose(view: WaveView, intr: Intrinsics) -> BoardPose | None:
    """The board's pose in one view (planar PnP, IPPE, then refined), or None when the
    corners do not fit a plane board (a bad detection)."""
    uv = undistort_pixels(view.image_px, intr)
    obj = view.object_m.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, uv.reshape(-1, 1, 2), intr.K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, uv.reshape(-1, 1, 2), intr.K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, None)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))
    if not np.isfinite(rms) or rms > MAX_VIEW_RMS_PX or tvec.reshape(3)[2] <= 0:
        return None
    return BoardPose(make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), rms)


def link_counts(poses: list[dict[str, BoardPose]]) -> dict[tuple[str, str], int]:
    """(a, b) with a < b -> the number of instants at which both cameras have a board pose."""
    out: dict[tuple[str, str], int] = {}
    for moment in poses:
        for a, b in combinations(sorted(moment), 2):
            out[(a, b)] = out.get((a, b), 0) + 1
    return out


def relative_pose(poses: list[dict[str, BoardPose]], a: str, b: str) -> np.ndarray:
    """T_b_a (4, 4): camera a's frame into camera b's, robustly over the shared instants
    (each instant gives T_b_board T_board_a; the rotations' chordal mean and the
    translations' median over the instants nearest the medoid)."""
    Ts = [m[b].T_cam_board @ invert_transform(m[a].T_cam_board) for m in poses if a in m and b in m]
    R = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts]))
    t = np.array([T[:3, 3] for T in Ts])
    # medoid: the instant closest to all others, then those within 2 degrees and 5 cm of it
    ang = np.array([(R * R[i].inv()).magnitude() for i in range(len(Ts))])
    dist = np.linalg.norm(t[:, None] - t[None], axis=2)
    k = int(np.argmin(np.median(ang, axis=1) + np.median(dist, axis=1) / 0.05 * np.radians(2)))
    near = (ang[k] < np.radians(2.0)) & (dist[k] < 0.05)
    return make_transform(R[near].mean().as_matrix(), np.median(t[near], axis=0))


def spanning_poses(cameras: list[str], poses: list[dict[str, BoardPose]], min_links: int = MIN_LINKS
                   ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Initial poses T_cam_root (4, 4) of every camera linked (directly or through others)
    to the root, the camera with the most links, grown along the best-linked pair first
    (Prim's maximum spanning tree); and {camera: why it could not be linked}."""
    links = link_counts(poses)
    strength = {c: sum(n for pair, n in links.items() if c in pair and n >= min_links) for c in cameras}
    problems: dict[str, str] = {}
    if not cameras or max(strength.values()) == 0:
        for c in cameras:
            problems[c] = (f"it saw the board together with another camera at fewer than {min_links} instants "
                           "(no camera pair shares enough board views)")
        return {}, problems
    root = max(cameras, key=lambda c: strength[c])
    placed = {root: np.eye(4)}
    while True:
        best = None
        for (a, b), n in links.items():
            if n < min_links or (a in placed) == (b in placed):
                continue
            if best is None or n > best[2]:
                best = (a, b, n)
        if best is None:
            break
        a, b, _ = best
        new, old = (b, a) if a in placed else (a, b)
        placed[new] = relative_pose(poses, old, new) @ placed[old]  # T_new_old T_old_root
    for c in cameras:
        if c not in placed:
            shared = {o: links.get(tuple(sorted((c, o))), 0) for o in cameras if o != c}
            best_other = max(shared, key=shared.get) if shared else None
            n = shared.get(best_other, 0) if best_other else 0
            problems[c] = (f"linked to no other camera: it saw the board together with another camera at {n} "
                           f"instant(s){f' (most with {best_other})' if n else ''}, {min_links} are needed")
    return placed, problems

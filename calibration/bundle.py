"""One bundle adjustment of a board wave: every camera's pose (and, on request, its
intrinsics) and the board's pose at every instant, fitted to every board corner seen.

Unknowns: per camera its world -> camera pose (rotation vector, t metres) and optionally
fx, fy, cx, cy and the distortion coefficients; per instant the board -> world pose. The
gauge: world tags' corners (known in the world) when any view shows them, else the board's
pose at the reference instant is held at the identity (the world is the board's own frame
there). Residuals: every corner's reprojection (px), robust (Huber, 1 px) so that a few bad
corners cannot pull the rig. scipy.optimize.least_squares with its sparse Jacobian
(jac_sparsity: a corner depends on one camera and one board pose): a dedicated
bundle-adjustment library (Ceres, g2o) would be faster, but the problem here is a few
hundred unknowns and scipy is already a dependency.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix, lil_matrix
from scipy.spatial.transform import Rotation

from calibration.camera_graph import BoardPose
from calibration.wave import WaveView
from tracker.geometry.camera import Camera, Intrinsics
from tracker.geometry.transforms import invert_transform, make_transform, matrix_to_rotvec, rotvec_to_matrix

ROBUST_PX = 1.0  # soft L1: quadratic under ~1 px, linear beyond (scipy's Huber converged 30x slower here)


@dataclass(frozen=True)
class FixedPoints:
    """Corners known in the world (a world tag's), seen by one camera: points_w (N, 3) m,
    image_px (N, 2) distorted px."""

    camera: str
    points_w: np.ndarray
    image_px: np.ndarray


@dataclass
class BundleResult:
    cameras: dict[str, Camera]
    T_world_board: dict[int, np.ndarray]  # moment index -> (4, 4)
    rms_px: dict[str, float]  # per camera, all its corners
    corners: dict[str, int]
    centre_sigma_mm: dict[str, float] = field(default_factory=dict)  # sqrt of the trace of the centre's covariance
    rotation_sigma_deg: dict[str, float] = field(default_factory=dict)
    iterations: int = 0


def _intrinsic_vector(intr: Intrinsics) -> np.ndarray:
    K = intr.K
    return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], intr.dist])


def _camera_matrix(vec: np.ndarray, skew: float) -> np.ndarray:
    """K (3, 3) from (fx, fy, cx, cy, ...), the skew kept as it was."""
    return np.array([[vec[0], skew, vec[2]], [0, vec[1], vec[3]], [0, 0, 1]])


def _intrinsics_from(vec: np.ndarray, like: Intrinsics) -> Intrinsics:
    return Intrinsics(_camera_matrix(vec, like.K[0, 1]), vec[4:], like.image_size, like.model)


def _project(points_c: np.ndarray, K: np.ndarray, dist: np.ndarray, model: str) -> np.ndarray:
    pc = points_c.reshape(-1, 1, 3)
    if model == "fisheye":
        px, _ = cv2.fisheye.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
    else:
        px, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
    return px.reshape(-1, 2)


def bundle_adjust(intrinsics: dict[str, Intrinsics], T_cam_world0: dict[str, np.ndarray],
                  T_world_board0: dict[int, np.ndarray], views: dict[int, dict[str, WaveView]],
                  fixed: list[FixedPoints] = (), reference_moment: int | None = None,
                  refine_intrinsics: Collection[str] = ()) -> BundleResult:
    """views: moment -> camera -> view (only the cameras and moments to fit); T_cam_world0:
    initial world -> camera poses; T_world_board0: initial board poses per moment.
    reference_moment: the board pose held at its initial value when no fixed points are
    given (the gauge). refine_intrinsics: the cameras whose intrinsics are fitted too."""
    names = sorted(T_cam_world0)
    ci = {n: i for i, n in enumerate(names)}
    moments = sorted(m for m in T_world_board0 if not (not fixed and m == reference_moment))
    mi = {m: i for i, m in enumerate(moments)}
    n_intr = {n: 4 + intrinsics[n].dist.size if n in refine_intrinsics else 0 for n in names}
    cam_off, off = {}, 0
    for n in names:
        cam_off[n] = off
        off += 6 + n_intr[n]
    board_off = off
    n_par = board_off + 6 * len(moments)

    # observations, grouped per camera: (moment or -1 for fixed, object points, pixels)
    obs: dict[str, list[tuple[int, np.ndarray, np.ndarray]]] = {n: [] for n in names}
    for m, by_cam in views.items():
        for c, v in by_cam.items():
            if c in ci and m in T_world_board0:
                obs[c].append((m, v.object_m, v.image_px))
    for f in fixed:
        if f.camera in ci:
            obs[f.camera].append((-1, f.points_w, f.image_px))
    packed = {}
    clusters: list[np.ndarray] = []
    for c in names:
        if not obs[c]:
            continue
        moment = np.concatenate([np.full(len(o[1]), o[0]) for o in obs[c]])
        packed[c] = (moment, np.vstack([o[1] for o in obs[c]]), np.vstack([o[2] for o in obs[c]]))
        # each view (and each tag) is one cluster of residuals: its errors move together
        # (the instant's timing, the tag's print), which the covariance must not average away
        clusters.append(np.concatenate([np.full(len(o[1]), len(clusters) * 100000 + k) for k, o in enumerate(obs[c])]))

    p0 = np.zeros(n_par)
    for n in names:
        T = T_cam_world0[n]
        p0[cam_off[n]:cam_off[n] + 6] = np.concatenate([matrix_to_rotvec(T[:3, :3]), T[:3, 3]])
        if n_intr[n]:
            p0[cam_off[n] + 6:cam_off[n] + 6 + n_intr[n]] = _intrinsic_vector(intrinsics[n])
    for m in moments:
        T = T_world_board0[m]
        p0[board_off + 6 * mi[m]:board_off + 6 * mi[m] + 6] = np.concatenate([matrix_to_rotvec(T[:3, :3]), T[:3, 3]])
    T_ref = T_world_board0.get(reference_moment) if reference_moment is not None else None

    def board_rt(p):
        """(n_moments, 3, 3), (n_moments, 3) board -> world; index by mi."""
        b = p[board_off:].reshape(-1, 6)
        R = Rotation.from_rotvec(b[:, :3]).as_matrix() if len(b) else np.zeros((0, 3, 3))
        return R, b[:, 3:]

    index_of = {c: np.array([mi.get(int(m), -1) if m >= 0 else -1 for m in packed[c][0]]) for c in packed}
    is_ref = {c: np.array([int(m) == reference_moment and not fixed for m in packed[c][0]]) for c in packed}

    def residuals(p):
        Rb, tb = board_rt(p)
        out = []
        for c in names:
            if c not in packed:
                continue
            moment, obj, px = packed[c]
            idx = index_of[c]
            Xw = obj.copy()
            free = idx >= 0
            Xw[free] = np.einsum("nij,nj->ni", Rb[idx[free]], obj[free]) + tb[idx[free]]
            ref = is_ref[c]
            if ref.any():
                Xw[ref] = obj[ref] @ T_ref[:3, :3].T + T_ref[:3, 3]
            o = cam_off[c]
            R = rotvec_to_matrix(p[o:o + 3])
            Xc = Xw @ R.T + p[o + 3:o + 6]
            if n_intr[c]:
                vec = p[o + 6:o + 6 + n_intr[c]]
                K = _camera_matrix(vec, intrinsics[c].K[0, 1])
                dist = vec[4:]
            else:
                K, dist = intrinsics[c].K, intrinsics[c].dist
            out.append((_project(Xc, K, dist, intrinsics[c].model) - px).ravel())
        return np.concatenate(out)

    n_res = sum(2 * len(packed[c][0]) for c in packed)
    S = lil_matrix((n_res, n_par), dtype=np.int8)
    r = 0
    for c in names:
        if c not in packed:
            continue
        idx = index_of[c]
        for k in range(len(idx)):
            S[r:r + 2, cam_off[c]:cam_off[c] + 6 + n_intr[c]] = 1
            if idx[k] >= 0:
                S[r:r + 2, board_off + 6 * idx[k]:board_off + 6 * idx[k] + 6] = 1
            r += 2
    sol = least_squares(residuals, p0, jac_sparsity=S.tocsr(), loss="soft_l1", f_scale=ROBUST_PX, x_scale="jac",
                        method="trf", tr_solver="lsmr", xtol=1e-8, ftol=1e-8,
                        max_nfev=200)
    res = residuals(sol.x).reshape(-1, 2)

    cameras, rms, counts = {}, {}, {}
    r = 0
    for c in names:
        o = cam_off[c]
        intr = _intrinsics_from(sol.x[o + 6:o + 6 + n_intr[c]], intrinsics[c]) if n_intr[c] else intrinsics[c]
        n = len(packed[c][0]) if c in packed else 0
        rc = res[r:r + n]
        r += n
        rms[c] = float(np.sqrt(np.mean(np.sum(rc**2, axis=1)))) if n else float("nan")
        counts[c] = n
        intr = Intrinsics(intr.K, intr.dist, intr.image_size, intr.model, intrinsics[c].reprojection_error_px)
        cameras[c] = Camera(c, intr, rotvec_to_matrix(sol.x[o:o + 3]), sol.x[o + 3:o + 6], rms[c])
    Rb, tb = board_rt(sol.x)
    boards = {m: make_transform(Rb[mi[m]], tb[mi[m]]) for m in moments}
    if T_ref is not None and not fixed:
        boards[reference_moment] = T_ref
    out = BundleResult(cameras, boards, rms, counts, iterations=int(sol.nfev))
    _pose_uncertainty(out, sol, cam_off, n_par, np.repeat(np.concatenate(clusters), 2))
    return out


def _pose_uncertainty(out: BundleResult, sol, cam_off: dict[str, int], n_par: int, cluster_of_row: np.ndarray) -> None:
    """Each camera's centre and rotation standard deviations. The Gauss-Newton covariance
    sigma^2 (J^T J)^-1 (J: the robust loss's weighted Jacobian, sigma^2 the residuals'
    variance per degree of freedom) takes every corner's error as independent; the errors of
    one view are not (a timing error or a free-running camera's interpolation shifts the
    whole board), so the cluster-robust (sandwich) covariance A (sum_g s_g s_g^T) A over the
    views is computed too, and the larger of the two is reported."""
    J = sol.jac.tocsr()  # sparse: least_squares was given jac_sparsity
    s2 = 2.0 * float(sol.cost) / max(J.shape[0] - n_par, 1)
    A = np.linalg.pinv((J.T @ J).toarray())
    labels, inv = np.unique(cluster_of_row, return_inverse=True)
    per_cluster = csr_matrix((np.ones(len(inv)), (inv, np.arange(len(inv)))), shape=(len(labels), len(inv)))
    scores = (per_cluster @ J.multiply(sol.fun[:, None]).tocsr()).toarray()  # (clusters, n_par): J_g^T r_g
    g = len(labels)
    covariances = (A * s2, A @ (scores.T @ scores) @ A * (g / max(g - 1, 1)))
    for c, o in cam_off.items():
        rv, t = sol.x[o:o + 3], sol.x[o + 3:o + 6]
        # centre -R^T t: its Jacobian by central differences over (rotvec, t)
        Jc = np.zeros((3, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = 1e-7
            cp = -rotvec_to_matrix(rv + d[:3]).T @ (t + d[3:])
            cm = -rotvec_to_matrix(rv - d[:3]).T @ (t - d[3:])
            Jc[:, k] = (cp - cm) / 2e-7
        blocks = [C[o:o + 6, o:o + 6] for C in covariances]
        out.centre_sigma_mm[c] = max(float(np.sqrt(max(np.trace(Jc @ C @ Jc.T), 0.0))) for C in blocks) * 1e3
        out.rotation_sigma_deg[c] = max(float(np.degrees(np.sqrt(max(np.trace(C[:3, :3]), 0.0)))) for C in blocks)


def initial_board_poses(T_cam_world: dict[str, np.ndarray], poses: list[dict[str, BoardPose]]) -> dict[int, np.ndarray]:
    """Each instant's board -> world pose from the cameras placed so far (the first camera's
    view of it; the bundle adjustment does the averaging)."""
    out = {}
    for m, by_cam in enumerate(poses):
        placed = [c for c in sorted(by_cam) if c in T_cam_world]
        if len(placed) == 0:
            continue
        best = min(placed, key=lambda c: by_cam[c].rms_px)
        out[m] = invert_transform(T_cam_world[best]) @ by_cam[best].T_cam_board
    return out

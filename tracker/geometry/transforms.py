"""Small rigid-body helpers: rotations, quaternions, 4x4 transforms, tag corner models."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# AprilTag corner order as the detector returns them for an upright tag:
# bottom-left, bottom-right, top-right, top-left (conventions.md).
_UNIT_SQUARE = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])


def tag_corners_local(size_m: float) -> np.ndarray:
    """(4, 3) metres: a tag's black-square corners in its own frame, in detector order."""
    return _UNIT_SQUARE * (size_m / 2.0)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T: (4, 4); points: (N, 3) -> (N, 3)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def rotvec_to_matrix(rvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64).reshape(3)).as_matrix()


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_rotvec()


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method,
    numpy only: it runs for every joint of every frame set)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def validate_transform(T: np.ndarray, what: str) -> np.ndarray:
    """Check a 4x4 rigid transform: rotation block orthonormal with det +1, last row 0 0 0 1."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or abs(np.linalg.det(R) - 1) > 1e-6:
        raise ValueError(f"{what}: the upper-left 3x3 block is not a rotation")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: the last row must be [0, 0, 0, 1]")
    return T


def cross_matrix(v: np.ndarray) -> np.ndarray:
    """v (..., 3) -> (..., 3, 3), the skew matrix [v]x with [v]x w = v x w."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def quad_center(corners_uv: np.ndarray) -> np.ndarray:
    """corners_uv (..., 4, 2) px, detector order -> (..., 2): where the quad's diagonals
    (corners 0-2 and 1-3) cross, the image of the tag's centre under the homography of its
    corners (the AprilTag detector's centre); NaN where the diagonals are parallel."""
    h = np.concatenate([corners_uv, np.ones(corners_uv.shape[:-1] + (1,))], axis=-1)
    p = np.cross(np.cross(h[..., 0, :], h[..., 2, :]), np.cross(h[..., 1, :], h[..., 3, :]))
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[..., :2] / p[..., 2:3]


def quad_center_jacobian(corners_uv: np.ndarray) -> np.ndarray:
    """corners_uv (..., 4, 2) px, detector order -> (..., 2, 8): the Jacobian of quad_center,
    the point where the quad's diagonals cross, with respect to the corners' pixels (u0, v0,
    u1, ..., v3). That point is the image of the tag's centre under the homography of its
    corners (a projective map keeps the square's diagonals and their crossing), i.e. the
    detector's centre: its noise is J Sigma_corners J^T. For a square
    image J J^T = I / 2; for a tag seen edge-on (diagonals near parallel) it grows without
    bound, as the centre's noise does."""
    h = np.concatenate([corners_uv, np.ones(corners_uv.shape[:-1] + (1,))], axis=-1)  # (..., 4, 3)
    X = cross_matrix(h)  # (..., 4, 3, 3)
    l1, l2 = np.cross(h[..., 0, :], h[..., 2, :]), np.cross(h[..., 1, :], h[..., 3, :])
    p = np.cross(l1, l2)
    L1, L2 = cross_matrix(l1), cross_matrix(l2)
    # p = l1 x l2, l1 = h0 x h2, l2 = h1 x h3: dp = -[l2]x dl1 + [l1]x dl2,
    # dl1 = -[h2]x dh0 + [h0]x dh2, dl2 = -[h3]x dh1 + [h1]x dh3
    dp = np.stack([L2 @ X[..., 2, :, :], -(L1 @ X[..., 3, :, :]),
                   -(L2 @ X[..., 0, :, :]), L1 @ X[..., 1, :, :]], axis=-3)[..., :2]  # (..., 4, 3, 2)
    dp = np.moveaxis(dp, -3, -2).reshape(dp.shape[:-3] + (3, 8))
    w = p[..., 2:3, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (dp[..., :2, :] - (p[..., :2, None] / w) * dp[..., 2:3, :]) / w

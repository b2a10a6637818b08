"""Image formation for the simulator: textured planar quads in depth order, supersampled,
then lens distortion, blur and sensor noise. Pure functions of the scene; no files.

Pixel convention: OpenCV's (centre of pixel (0, 0) at (0, 0)) everywhere. A quad is
rendered at ``ss`` times the resolution inside its own bounding box only, with nearest
texel sampling, and area-averaged down, so edges are anti-aliased by exact coverage
(to 1/ss px) and the cost follows the quads' area, not the frame's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracker.geometry.camera import Intrinsics, normalize_pixels


@dataclass(frozen=True)
class TexturedQuad:
    """A flat rectangle in the world.

    texture: (h, w) uint8, texel (0, 0) at the quad's top-left; T_world_quad: (4, 4),
    quad frame x right, y up, z out of the face; size_m: (width, height) of the texture's
    full extent in metres. Grey levels map 0 -> black_dn, 255 -> white_dn.
    """

    texture: np.ndarray
    T_world_quad: np.ndarray
    size_m: tuple[float, float]
    layer: int = 0  # drawn in layer order first, then far to near within a layer
    # printed paper is not flat: a cylindrical bow about the quad's y axis, its face raised by
    # bow_m (m, along +z) at x = 0 and by 0 at x = +-bow_half_m (the tag's corners), z ~ 1 - (x / half)^2
    bow_m: float = 0.0
    bow_half_m: float = 1.0
    # (3, 3) quad-local (x, y, 1) metres -> ideal pixels, for one camera, instead of the pose's
    # projection: a rolling shutter's image of a moving quad, each corner at its own row's time
    H_local_px: np.ndarray | None = None

    def texel_to_local(self) -> np.ndarray:
        """(3, 3): texel (u, v, 1) (OpenCV pixel centres) -> quad-local (x, y, 1) metres."""
        h, w = self.texture.shape[:2]
        sx = self.size_m[0] / w
        sy = self.size_m[1] / h
        return np.array([[sx, 0, (0.5 - w / 2) * sx], [0, -sy, -(0.5 - h / 2) * sy], [0, 0, 1.0]])

    def corners_local(self) -> np.ndarray:
        W, H = self.size_m
        return np.array([[-W / 2, H / 2, 0], [W / 2, H / 2, 0], [W / 2, -H / 2, 0], [-W / 2, -H / 2, 0]])


def quad_homography(quad: TexturedQuad, K: np.ndarray, R_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
    """(3, 3): texel -> ideal image pixel, for a camera with world -> camera (R_cw, t_cw)."""
    T = quad.T_world_quad
    R_cq = R_cw @ T[:3, :3]
    t_cq = R_cw @ T[:3, 3] + t_cw
    H_local = K @ np.column_stack([R_cq[:, 0], R_cq[:, 1], t_cq])
    return H_local @ quad.texel_to_local()


def _to_ss(ss: int) -> np.ndarray:
    # ideal pixel x -> supersampled pixel X = ss (x + 0.5) - 0.5
    return np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]])


def render_ideal(
    quads: list[TexturedQuad],
    K: np.ndarray,
    R_cw: np.ndarray,
    t_cw: np.ndarray,
    image_size: tuple[int, int],
    background_dn: float = 110.0,
    black_dn: float = 25.0,
    white_dn: float = 225.0,
    ss: int = 4,
) -> np.ndarray:
    """Undistorted float32 image (H, W) of the quads: higher layers on top, and within a
    layer the nearest to the camera on top (painter's algorithm)."""
    w, h = image_size
    img = np.full((h, w), background_dn, np.float32)
    depth = [(q.layer, -float((R_cw @ q.T_world_quad[:3, 3] + t_cw)[2])) for q in quads]
    S = _to_ss(ss)
    for i in sorted(range(len(quads)), key=lambda k: depth[k]):
        q = quads[i]
        corners_w = q.corners_local() @ q.T_world_quad[:3, :3].T + q.T_world_quad[:3, 3]
        cc = corners_w @ R_cw.T + t_cw
        if np.any(cc[:, 2] <= 0.05):
            continue  # behind or at the camera: not drawn
        # Only the side facing the camera is textured; a quad seen from behind is grey.
        normal_c = R_cw @ q.T_world_quad[:3, 2]
        facing = float(normal_c @ cc.mean(axis=0)) < 0
        if q.H_local_px is None:
            uv = cc[:, :2] / cc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        else:
            hc = np.column_stack([q.corners_local()[:, :2], np.ones(4)]) @ q.H_local_px.T
            uv = hc[:, :2] / hc[:, 2:3]
        x0 = int(np.floor(uv[:, 0].min())) - 1
        y0 = int(np.floor(uv[:, 1].min())) - 1
        x1 = int(np.ceil(uv[:, 0].max())) + 2
        y1 = int(np.ceil(uv[:, 1].max())) + 2
        x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1c <= x0c or y1c <= y0c:
            continue
        H = quad_homography(q, K, R_cw, t_cw) if q.H_local_px is None else q.H_local_px @ q.texel_to_local()
        # shift so the ROI's top-left ideal pixel is (0, 0), then supersample
        shift = np.array([[1, 0, -x0c], [0, 1, -y0c], [0, 0, 1.0]])
        Hss = S @ shift @ H
        rw, rh = (x1c - x0c) * ss, (y1c - y0c) * ss
        tex = q.texture if facing else np.full_like(q.texture, 128)
        tex_f = (black_dn + (white_dn - black_dn) * (tex.astype(np.float32) / 255.0)).astype(np.float32)
        if q.bow_m:
            mx, my = _bowed_maps(q, Hss, R_cw, t_cw, rw, rh)
            patch = cv2.remap(tex_f, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mask = cv2.remap(np.ones(tex.shape, np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)
        else:
            patch = cv2.warpPerspective(tex_f, Hss, (rw, rh), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mask = cv2.warpPerspective(np.ones(tex.shape, np.float32), Hss, (rw, rh), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        dw, dh = x1c - x0c, y1c - y0c
        patch = cv2.resize(patch, (dw, dh), interpolation=cv2.INTER_AREA)
        alpha = cv2.resize(mask, (dw, dh), interpolation=cv2.INTER_AREA)
        roi = img[y0c:y1c, x0c:x1c]
        # patch is premultiplied by the coverage (border value 0), so: out = roi (1 - a) + patch
        roi *= 1.0 - alpha
        roi += patch
    return img


def _bowed_maps(q: TexturedQuad, Hss: np.ndarray, R_cw: np.ndarray, t_cw: np.ndarray, rw: int, rh: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Texel coordinates (float32 maps for cv2.remap) of each supersampled pixel of a bowed
    quad: where its ray meets the plane, moved to where it meets the raised surface (first
    order in bow / distance: the bow is under a millimetre at metres)."""
    xs, ys = np.meshgrid(np.arange(rw, dtype=np.float64), np.arange(rh, dtype=np.float64))
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    T_tex = q.texel_to_local()
    local = T_tex @ np.linalg.inv(Hss) @ pix  # texel -> plane point (x, y, 1), per pixel
    local = local[:2] / local[2]
    T = q.T_world_quad
    c_q = T[:3, :3].T @ (-R_cw.T @ t_cw - T[:3, 3])  # camera centre in the quad frame
    z = q.bow_m * (1.0 - (local[0] / q.bow_half_m) ** 2)
    lam = z / c_q[2]  # p = p0 + lam (c - p0): the ray's point at height z
    hit = local + lam * (c_q[:2, None] - local)
    tex = np.linalg.inv(T_tex) @ np.vstack([hit, np.ones(hit.shape[1])])
    return (tex[0].reshape(rh, rw).astype(np.float32), tex[1].reshape(rh, rw).astype(np.float32))


def distortion_maps(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For every distorted output pixel, where to sample the ideal image: (H, W) x, y maps."""
    w, h = intr.image_size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
    n = normalize_pixels(pts, intr)
    ideal = n @ intr.K[:2, :2].T + intr.K[:2, 2]
    return ideal[:, 0].reshape(h, w).astype(np.float32), ideal[:, 1].reshape(h, w).astype(np.float32)


def finish_image(
    ideal: np.ndarray,
    maps: tuple[np.ndarray, np.ndarray] | None,
    blur_sigma_px: float,
    noise_sigma_dn: float,
    rng: np.random.Generator,
    background_dn: float = 110.0,
) -> np.ndarray:
    """Distort, blur, add Gaussian sensor noise and quantise to uint8."""
    img = ideal
    if maps is not None:
        img = cv2.remap(ideal, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background_dn)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_sigma_dn > 0:
        img = img + rng.normal(0.0, noise_sigma_dn, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)

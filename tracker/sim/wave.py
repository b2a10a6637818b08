"""A simulated board wave (conventions.md `wave/`): a ChArUco board moved along a smooth path
through the volume the cameras share, each camera rendering it at its own exposure times
(free-running cameras keep their phases, rates and timestamp noise), the scene's static
world tags in view too. Truth: the rig (rig_true.yaml) and the board's pose at any instant.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from tracker.geometry.transforms import make_transform, rotvec_to_matrix
from tracker.io.scene import BoardSpec
from tracker.io.timestamps import write_timestamps
from tracker.sim.render import TexturedQuad, distortion_maps, finish_image, render_ideal
from tracker.sim.scene import SimWorld

TEXELS_PER_SQUARE = 64
# the board the simulated wave uses unless told: 5 x 7 squares of 60 mm (0.30 x 0.42 m), as
# printed for a rig whose cameras stand 1.5-2 m away (markers ~30 px across there)
WAVE_BOARD = BoardSpec(type="charuco", squares_x=5, squares_y=7, square_m=0.06, marker_m=0.045,
                       dictionary="DICT_4X4_50")


def charuco_texture(board: BoardSpec) -> np.ndarray:
    """The printed board with a one-square white margin, TEXELS_PER_SQUARE texels a square."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary or "DICT_5X5_100"))
    cb = cv2.aruco.CharucoBoard((board.squares_x, board.squares_y), board.square_m,
                                board.marker_m or 0.75 * board.square_m, d)
    px = TEXELS_PER_SQUARE
    img = cb.generateImage(((board.squares_x + 2) * px, (board.squares_y + 2) * px), marginSize=px)
    return 255 - img if board.inverted else img


def quad_from_board(board: BoardSpec) -> np.ndarray:
    """T_quad_board (4, 4): OpenCV's ChArUco board frame (origin at the board's top-left
    corner, x right, y down the printed page, z into it) into the rendered quad's frame
    (origin at the page's centre, x right, y up, z out of the face)."""
    W, H = board.squares_x * board.square_m, board.squares_y * board.square_m
    return np.array([[1.0, 0, 0, -W / 2], [0, -1.0, 0, H / 2], [0, 0, -1.0, 0], [0, 0, 0, 1]])


def board_path(world: SimWorld, duration_s: float, board: BoardSpec = WAVE_BOARD):
    """t (s) -> T_world_board (4, 4) of the board frame (OpenCV's, quad_from_board): a smooth
    Lissajous path around the cameras' common look-at point, the face turned toward the mean
    camera direction and tilted up to ~30 degrees."""
    cams = list(world.rig)
    target = np.mean([np.array(world.cameras[c.name].look_at_m) for c in cams], axis=0)
    toward = np.mean([c.center_w - target for c in cams], axis=0)
    n = toward / np.linalg.norm(toward)
    x = np.cross([0.0, 0.0, 1.0], n)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    y = np.cross(n, x)
    R_face = np.column_stack([x, y, n])  # quad frame: x, y in the face, z toward the cameras
    T_qb = quad_from_board(board)
    w = 2 * np.pi / duration_s

    def at(t: float) -> np.ndarray:
        c = target + 0.22 * np.sin(w * t) * x + 0.15 * np.sin(2 * w * t + 0.5) * y + 0.12 * np.sin(3 * w * t) * n
        tilt = rotvec_to_matrix([0.45 * np.sin(2 * w * t + 1.0), 0.45 * np.cos(w * t), 0.3 * np.sin(w * t + 2.0)])
        return make_transform(R_face @ tilt, c) @ T_qb

    return at


def write_wave(world: SimWorld, out: str | Path, frames: int, board: BoardSpec = WAVE_BOARD,
               visible_frames: dict[str, int] | None = None, progress: bool = True) -> Path:
    """wave/<camera>/000000.png ... (and timestamps.csv for free-running cameras) of `frames`
    frames per camera over one pass of board_path. visible_frames: camera -> in how many of
    its frames (the middle ones) the board is not hidden from it (an occluded camera)."""
    out = Path(out)
    sim = world.sim
    duration = frames / sim.fps
    path = board_path(world, duration, board)
    tex = charuco_texture(board)
    size = ((board.squares_x + 2) * board.square_m, (board.squares_y + 2) * board.square_m)
    T_qb_inv = np.linalg.inv(quad_from_board(board))
    levels = dict(background_dn=110.0, black_dn=25.0, white_dn=225.0, ss=sim.supersample)
    bar = tqdm(total=frames * len(world.rig), desc="rendering the board wave", unit="img", disable=not progress)
    for cam in world.rig:
        d = out / "wave" / cam.name
        d.mkdir(parents=True, exist_ok=True)
        maps = distortion_maps(cam.intrinsics) if np.any(cam.intrinsics.dist) else None
        shown = range(frames)
        if visible_frames and cam.name in visible_frames:
            k0 = (frames - visible_frames[cam.name]) // 2
            shown = range(k0, k0 + visible_frames[cam.name])
        for k in range(frames):
            quads = list(world.static_quads)
            if k in shown:
                quads.append(TexturedQuad(tex, path(world.exposure_time(cam.name, k)) @ T_qb_inv, size, layer=2))
            ideal = render_ideal(quads, cam.K, cam.R, cam.t, cam.image_size, **levels)
            rng = np.random.default_rng([sim.seed, 4241, world.rig.names.index(cam.name), k])
            img = finish_image(ideal, maps, sim.blur_sigma_px, sim.noise_sigma_dn, rng, background_dn=110.0)
            cv2.imwrite(str(d / f"{k:06d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            bar.update(1)
        if world.free_running:
            write_timestamps(d / "timestamps.csv", {k: world.reported_time(cam.name, k) for k in range(frames)})
    bar.close()
    return out


def write_wave_dataset(world: SimWorld, out: str | Path, frames: int, board: BoardSpec = WAVE_BOARD,
                       visible_frames: dict[str, int] | None = None, progress: bool = True) -> Path:
    """A board-wave data set: wave/, scene.json (the board, the world tags), the true rig
    (rig_true.yaml) and each camera's true intrinsics (intrinsics/<camera>.yaml)."""
    from tracker.io.rig import write_intrinsics, write_rig
    from tracker.io.scene import write_scene

    out = Path(out)
    write_wave(world, out, frames, board, visible_frames, progress)
    write_scene(out / "scene.json", world.scene_spec().model_copy(update={"board": board, "joints": [], "link_distances": [], "arm": None}))
    write_rig(out / "rig_true.yaml", world.rig)
    for cam in world.rig:
        write_intrinsics(out / "intrinsics" / f"{cam.name}.yaml", cam.intrinsics)
    return out

"""The simulator as a camera: rendered frames, board views for calibration, and the data-set
folder of conventions.md (frames/, calib/, scene.json, gt.csv) plus the true rig."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from tracker.geometry.camera import Camera
from tracker.geometry.transforms import make_transform, rotvec_to_matrix
from tracker.sim.settings import SimSettings
from tracker.io.rig import write_rig
from tracker.io.scene import write_scene
from tracker.io.timestamps import write_timestamps
from tracker.sim.render import TexturedQuad, distortion_maps, finish_image, render_ideal
from tracker.sim.scene import SimWorld

BOARD_TEXELS_PER_SQUARE = 16
MOTION_STEP_PX = 0.5  # motion blur: sub-exposure renders at most this far apart (tag centre, image)
MOTION_MAX_SAMPLES = 24


class SimRenderer:
    """Renders frame f of camera c, deterministically (the noise seed depends on both)."""

    def __init__(self, world: SimWorld):
        self.world = world
        self._maps: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}

    def _maps_for(self, cam: Camera):
        if cam.name not in self._maps:
            self._maps[cam.name] = distortion_maps(cam.intrinsics) if np.any(cam.intrinsics.dist) else None
        return self._maps[cam.name]

    def render(self, camera: str, frame: int) -> np.ndarray:
        """(H, W) uint8 grey image of camera `camera` at frame `frame`."""
        sim = self.world.sim
        cam = self.world.rig[camera]
        light = sim.light_level
        levels = dict(background_dn=110.0 * light, black_dn=25.0 * light, white_dn=225.0 * light, ss=sim.supersample)
        if sim.shutter_s > 0:
            ideal = self._motion_blurred(camera, frame, levels)
        else:
            ideal = render_ideal(self.world.quads(frame, camera), cam.K, cam.R, cam.t, cam.image_size, **levels)
        rng = np.random.default_rng([sim.seed, frame, self.world.rig.names.index(camera)])
        return finish_image(ideal, self._maps_for(cam), sim.blur_sigma_px, sim.noise_sigma_dn, rng,
                            background_dn=110.0 * light)

    def _motion_blurred(self, camera: str, frame: int, levels: dict) -> np.ndarray:
        """The mean of renders at instants spread evenly over the exposure (shutter_s, centred
        on the frame's instant): enough of them that no joint tag moves more than
        MOTION_STEP_PX between two, so the blur follows each tag's own image motion."""
        sim = self.world.sim
        cam = self.world.rig[camera]
        u0 = self.world.nominal(camera, frame)
        half = 0.5 * sim.shutter_s * sim.fps  # half the exposure, in nominal frames
        ends = [self.world.truth_at_nominal(u0 + s * half).T_world_tags for s in (-1.0, 1.0)]
        motion_px = 0.0
        for tid in ends[0]:
            a, b = (cam.project(np.array([e[tid][:3, 3]]))[0] for e in ends)
            motion_px = max(motion_px, float(np.linalg.norm(a - b)))
        n = int(min(max(np.ceil(motion_px / MOTION_STEP_PX) + 1, 1), MOTION_MAX_SAMPLES))
        if n == 1:
            return render_ideal(self.world.quads_at_nominal(u0, camera), cam.K, cam.R, cam.t, cam.image_size, **levels)
        acc = None
        for s in np.linspace(-1.0, 1.0, n):
            img = render_ideal(self.world.quads_at_nominal(u0 + s * half, camera), cam.K, cam.R, cam.t,
                               cam.image_size, **levels)
            acc = img if acc is None else acc + img
        return acc / n


# ---------------------------------------------------------------------------- calibration boards
def chessboard_quad(squares_x: int, squares_y: int, square_m: float, T_cam_board: np.ndarray) -> TexturedQuad:
    """A printed chessboard with a one-square white margin. The board frame's origin is the
    board centre; x along the squares_x direction, y up."""
    cells = np.where(np.add.outer(np.arange(squares_y), np.arange(squares_x)) % 2 == 0, 0, 255).astype(np.uint8)
    page = np.full((squares_y + 2, squares_x + 2), 255, np.uint8)
    page[1:-1, 1:-1] = cells
    tex = np.kron(page, np.ones((BOARD_TEXELS_PER_SQUARE,) * 2, np.uint8))
    return TexturedQuad(tex, T_cam_board, ((squares_x + 2) * square_m, (squares_y + 2) * square_m))


def board_poses(cam: Camera, squares_x: int, squares_y: int, square_m: float, n: int, seed: int) -> list[np.ndarray]:
    """n board poses T_cam_board (4, 4) that keep the whole board in view, spread over the image
    (a coarse 3 x 3 grid of targets, cycled) and tilted up to ~40 degrees."""
    rng = np.random.default_rng(seed)
    w, h = cam.image_size
    K = cam.K
    W, H = (squares_x + 2) * square_m, (squares_y + 2) * square_m
    outline = np.array([[-W / 2, -H / 2, 0], [W / 2, -H / 2, 0], [W / 2, H / 2, 0], [-W / 2, H / 2, 0]])
    targets = [(gx, gy) for gy in (0.25, 0.5, 0.75) for gx in (0.22, 0.5, 0.78)]
    poses: list[np.ndarray] = []
    tries = 0
    while len(poses) < n and tries < 20000:
        tries += 1
        gx, gy = targets[len(poses) % len(targets)]
        z = rng.uniform(0.55, 0.95)
        u = (gx + rng.uniform(-0.08, 0.08)) * w
        v = (gy + rng.uniform(-0.08, 0.08)) * h
        c = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        tilt = rng.uniform(-0.7, 0.7, size=2)
        # board faces the camera (its +z toward -z_cam), then tilted about x and y
        R = rotvec_to_matrix([np.pi, 0, 0]) @ rotvec_to_matrix([tilt[0], 0, 0]) @ rotvec_to_matrix([0, tilt[1], 0])
        R = rotvec_to_matrix([0, 0, rng.uniform(-0.3, 0.3)]) @ R
        T = make_transform(R, c)
        pts = outline @ R.T + c
        if np.any(pts[:, 2] < 0.2):
            continue
        px = cam.intrinsics.K @ (pts.T / pts[:, 2])
        if px[0].min() < 10 or px[0].max() > w - 10 or px[1].min() < 10 or px[1].max() > h - 10:
            continue
        poses.append(T)
    return poses


def render_board_views(world: SimWorld, camera: str) -> Iterator[np.ndarray]:
    """The calibration board views of one simulated camera (calib/<camera>/)."""
    sim = world.sim
    idx = world.rig.names.index(camera)
    yield from render_board_images(world.rig[camera], sim, seed=sim.seed * 1000 + idx)


def render_board_images(cam: Camera, sim: SimSettings, seed: int) -> Iterator[np.ndarray]:
    """sim.calib_views images of sim.board held in front of `cam` (any lens model)."""
    b = sim.board
    maps = distortion_maps(cam.intrinsics) if np.any(cam.intrinsics.dist) else None
    for k, T in enumerate(board_poses(cam, b.squares_x, b.squares_y, b.square_m, sim.calib_views, seed)):
        q = chessboard_quad(b.squares_x, b.squares_y, b.square_m, T)
        ideal = render_ideal([q], cam.K, np.eye(3), np.zeros(3), cam.image_size, ss=sim.supersample, background_dn=90)
        rng = np.random.default_rng([seed, 99991, k])
        yield finish_image(ideal, maps, sim.blur_sigma_px, sim.noise_sigma_dn, rng, background_dn=90)


# ---------------------------------------------------------------------------- the data set
def write_dataset(sim: SimSettings, out: str | Path, with_calib: bool = True, progress: bool = True) -> Path:
    """Write a data set in the layout of conventions.md, plus ``rig_true.yaml`` beside it
    (inside the folder, for tests and comparisons) and ``truth_points.yaml`` for the holds."""
    out = Path(out)
    world = SimWorld(sim)
    renderer = SimRenderer(world)
    for cam in world.rig:
        (out / "frames" / cam.name).mkdir(parents=True, exist_ok=True)
    total = sim.frames * len(world.rig)
    bar = tqdm(total=total, desc="rendering frames", unit="img", disable=not progress)
    for f in range(sim.frames):
        for cam in world.rig:
            img = renderer.render(cam.name, f)
            cv2.imwrite(str(out / "frames" / cam.name / f"{f:06d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            bar.update(1)
    bar.close()
    if with_calib and sim.board is not None and sim.calib_views > 0:
        for cam in tqdm(list(world.rig), desc="rendering board views", unit="cam", disable=not progress):
            d = out / "calib" / cam.name
            d.mkdir(parents=True, exist_ok=True)
            for k, img in enumerate(render_board_views(world, cam.name)):
                cv2.imwrite(str(d / f"{k:03d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if world.free_running:
        for cam in world.rig.names:
            write_timestamps(out / "frames" / cam / "timestamps.csv",
                             {f: world.reported_time(cam, f) for f in range(sim.frames)})
    scene = world.scene_spec()
    if sim.arm.rigid_tags:  # the arm as a URDF, its tag mounts and its true joint angles (tracker/sim/urdf.py)
        from tracker.sim.urdf import URDF_NAME, sim_arm_spec, sim_joint_names, write_gt_joints, write_sim_urdf

        write_sim_urdf(sim, out / URDF_NAME)
        scene = scene.model_copy(update={"arm": sim_arm_spec(sim)})
        write_gt_joints(out / "gt_joints.csv", [(f, t, world.truth_at(t).q_rad if world.free_running
                                                 else world.truth(f).q_rad) for f, t in gt_instants(world)],
                        sim_joint_names(sim), world.free_running)
    write_scene(out / "scene.json", scene)
    write_gt(out / "gt.csv", world)
    write_rig(out / "rig_true.yaml", world.rig)
    write_truth_points(out / "truth_points.yaml", world)
    return out


def gt_instants(world: SimWorld) -> list[tuple[int, float]]:
    """(frame, timestamp_s) of the truth rows: frame / fps for triggered cameras; for
    free-running ones, the first (reference) camera's frames at its reported capture times,
    the instants that tracking reports by default."""
    sim = world.sim
    if not world.free_running:
        return [(f, f / sim.fps) for f in range(sim.frames)]
    ref = world.rig.names[0]
    return [(f, world.reported_time(ref, f)) for f in range(sim.frames)]


def write_gt(path: Path, world: SimWorld) -> None:
    """gt.csv: every joint tag's centre at each instant of gt_instants, exact (the truth at
    timestamp_s on the common clock, whatever the cameras' timestamp noise)."""
    sim = world.sim
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["frame", "timestamp_s", "tag_id", "joint", "x_m", "y_m", "z_m"])
        for f, t in gt_instants(world):
            centres = world.true_centers(f) if not world.free_running else world.true_centers_at(t)
            for j in sim.joints:
                x, y, z = centres[j.tag_id]
                wr.writerow([f, f"{t:.7f}" if world.free_running else f"{t:.6f}", j.tag_id, j.name,
                             f"{x:.7f}", f"{y:.7f}", f"{z:.7f}"])


def write_truth_points(path: Path, world: SimWorld) -> None:
    """The holds as fixed truth points (the paper's Table 1 form), in metres."""
    import yaml

    sim = world.sim
    poses = []
    for n, (_pose, first, last) in enumerate(world.holds):
        centres = world.true_centers(first)
        poses.append({
            "name": f"pose{n + 1}",
            "frames": [first, last],
            "joints": {j.name: [round(float(v), 7) for v in centres[j.tag_id]] for j in sim.joints},
        })
    path.write_text(yaml.safe_dump({"units": "m", "poses": poses}, sort_keys=False))

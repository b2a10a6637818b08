"""The simulator's schema (the `sim:` block of a config file, `armtrack sim`) and the rigs
tests and benchmarks build from it (default_sim_settings, poor_light)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from tracker.io.scene import BoardSpec, JointSpec, LinkDistanceSpec, SceneSpec, WorldTagSpec


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")

class SimCameraSpec(_Strict):
    name: str = Field(min_length=1)
    position_m: tuple[float, float, float] = Field(description="optical centre in the world, metres")
    look_at_m: tuple[float, float, float] = Field(default=(0.0, 0.25, 0.2), description="world point on the optical axis")
    fx_px: float = Field(default=1050.0, gt=0)
    fy_px: float = Field(default=1050.0, gt=0)
    cx_px: float | None = Field(default=None, description="principal point x; default the image centre")
    cy_px: float | None = None
    distortion: list[float] = Field(default_factory=lambda: [-0.12, 0.06, 0.0004, -0.0003, 0.0],
                                    description="OpenCV k1 k2 p1 p2 k3")
    # free-running cameras (all defaults: triggered together with the others, frame k at k / sim.fps)
    phase_s: float = Field(default=0.0, ge=0, description="frame k is exposed at phase_s + k / fps (true clock)")
    fps: float | None = Field(default=None, gt=0, description="this camera's own rate; default sim.fps")
    timestamp_jitter_s: float = Field(default=0.0, ge=0, description="std of the noise on its reported capture times")
    time_offset_s: float = Field(default=0.0, description="its reported capture times are late by this constant "
                                 "(driver and transport latency), unknown to the tracker")
    line_delay_s: float = Field(default=0.0, ge=0, lt=1e-3, description="rolling shutter: seconds from one row's "
                                "exposure to the next (readout = line_delay_s x image height; 0: a global shutter); "
                                "its timestamps are row 0's")

    @property
    def triggered(self) -> bool:
        return self.phase_s == 0 and self.fps is None and self.timestamp_jitter_s == 0 and self.time_offset_s == 0


class SimArmSpec(_Strict):
    base_m: tuple[float, float, float] = (0.0, 0.35, 0.0)
    base_height_m: float = Field(default=0.18, gt=0, description="height of joint 1 above the table")
    link_lengths_m: list[float] = Field(default_factory=lambda: [0.16, 0.14, 0.12])
    joint_min_rad: tuple[float, float, float, float] = (-0.5, -0.3, -0.2, -0.3)
    joint_max_rad: tuple[float, float, float, float] = (0.5, 0.5, 0.9, 0.6)
    tag_tilt_rad: float = Field(default=0.45, description="tag faces tilted up from vertical")
    rigid_tags: bool = Field(default=False, description="tags fixed on their links, as a URDF describes them "
                             "(the data set then has arm/arm.urdf, the mounts in scene.json and gt_joints.csv); "
                             "false: the older mount, in which each tag turns with only 0.35 of its link's pitch")


class SimOcclusion(_Strict):
    camera: str
    tag_id: int
    distance_m: float = Field(default=0.4, gt=0, description="card distance from the camera")
    size_m: float = Field(default=0.11, gt=0, description="width of the card's shadow at the tag, metres")
    start_s: float = Field(default=0.0, description="the card is in place from this time (s, true clock)")
    end_s: float | None = Field(default=None, description="until this time (s); default for ever")


class SimWorldTag(WorldTagSpec):
    pass


class SimRealism(_Strict):
    """The realistic mode: what a real rig adds to the ideal renders (tracker/sim/realism.py)."""

    calibration_error_px: float = Field(default=0.5, ge=0, le=5, description="the rig given to the tracker "
                                        "(realistic_rig) reprojects the working volume this far off (RMS px): "
                                        "rotation ~0.05-0.1 deg, focal 0.3-0.5%, principal point, distortion residue")
    tag_bow_m: tuple[float, float] = Field(default=(0.0002, 0.0005), description="each joint tag's bow, drawn "
                                           "uniformly in this range (m): printed paper is not flat")
    seed: int = 0


class SimSettings(_Strict):
    """The simulated rig and session (`armtrack sim`, the `sim` camera source, the demo)."""

    seed: int = 0
    fps: float = Field(default=30.0, gt=0)
    frames: int = Field(default=120, ge=1)
    image_size: tuple[int, int] = (1280, 720)
    tag_family: Literal["tag36h11", "tag25h9", "tag16h5"] = "tag36h11"  # the ones tracker/detect/tags.py renders
    cameras: list[SimCameraSpec] = Field(min_length=1)
    world_tags: list[SimWorldTag] = Field(min_length=1)
    joints: list[JointSpec] = Field(min_length=1)
    arm: SimArmSpec = Field(default_factory=SimArmSpec)
    n_hold_poses: int = Field(default=3, ge=1)
    hold_frames: int = Field(default=15, ge=1)
    move_frames: int = Field(default=25, ge=0)
    noise_sigma_dn: float = Field(default=2.0, ge=0, description="sensor noise, grey levels")
    blur_sigma_px: float = Field(default=0.6, ge=0, description="optical blur, Gaussian sigma in pixels")
    light_level: float = Field(default=1.0, gt=0, le=1.0, description="scene brightness, fraction of the nominal "
                               "light (grey levels of tags, table and background scale with it)")
    shutter_s: float = Field(default=0.0, ge=0, description="exposure time; > 0: motion blur, each frame the mean of "
                             "renders spread over the exposure (centred on the frame's instant)")
    supersample: int = Field(default=4, ge=1, le=8)
    table_size_m: float = Field(default=1.2, ge=0)
    occlusions: list[SimOcclusion] = Field(default_factory=list)
    board: BoardSpec | None = Field(default_factory=lambda: BoardSpec(type="chessboard", squares_x=12, squares_y=9, square_m=0.03))
    calib_views: int = Field(default=20, ge=0)
    realism: SimRealism | None = Field(default=None, description="the realistic mode (calibration errors, bowed "
                                       "tags); None: ideal")

    @model_validator(mode="after")
    def _check(self):
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        ids = {j.tag_id for j in self.joints}
        for o in self.occlusions:
            if o.camera not in names:
                raise ValueError(f"occlusions: camera {o.camera!r} is not one of {names}")
            if o.tag_id not in ids:
                raise ValueError(f"occlusions: tag_id {o.tag_id} is not a joint tag {sorted(ids)}")
        if len(self.arm.link_lengths_m) < len(self.joints) - 1:
            raise ValueError(f"arm.link_lengths_m: need {len(self.joints) - 1} links for {len(self.joints)} joints")
        return self

    def scene_spec(self) -> SceneSpec:
        """The scene a tracker is given for this simulated rig (what `armtrack sim` writes)."""
        return SceneSpec(
            tag_family=self.tag_family,
            fps=self.fps,
            cameras=[c.name for c in self.cameras],
            world_tags=[WorldTagSpec(id=t.id, size_m=t.size_m, T_world_tag=t.T_world_tag) for t in self.world_tags],
            joints=[JointSpec(name=j.name, tag_id=j.tag_id, size_m=j.size_m) for j in self.joints],
            board=BoardSpec(**self.board.model_dump()) if self.board else None,
            # the simulated tags sit on the arm's joints: consecutive ones are a link length apart
            link_distances=[LinkDistanceSpec(joints=(a.name, b.name), distance_m=L, sigma_m=0.0005)
                            for a, b, L in zip(self.joints[:-1], self.joints[1:], self.arm.link_lengths_m)],
        )


FREE_RUNNING_PHASES_S = (0.0, 0.011, 0.022)  # three untriggered 30 fps cameras, a third of a period apart
FREE_RUNNING_JITTER_S = 0.0005  # timestamp noise of a host-stamped USB camera
ROLLING_LINE_DELAYS_S = (2.9e-5, 3.5e-5, 4.1e-5)  # s/row: readouts of 21, 25, 30 ms at 720 rows, USB webcams'


POOR_LIGHT = dict(light_level=0.45, noise_sigma_dn=6.0, blur_sigma_px=1.0, shutter_s=1 / 60)


def poor_light(sim: SimSettings) -> SimSettings:
    """The same scene in poor light with motion blur (issue 12): 45% light, sensor noise 6
    grey levels, 1 px optical blur, a 1/60 s shutter."""
    return sim.model_copy(update=POOR_LIGHT)


def default_sim_settings(free_running: bool = False, rolling_shutter: bool = False, **overrides) -> SimSettings:
    """The three-camera rig of configs/sim.yaml (free_running=True: as there, the cameras
    untriggered at phases 0 / 11 / 22 ms with 0.5 ms timestamp noise; False: triggered
    together; rolling_shutter=True: as there, line delays of 29 / 35 / 41 us per row), for
    tests and benchmarks."""
    clock = [dict(phase_s=p, timestamp_jitter_s=FREE_RUNNING_JITTER_S) if free_running else {}
             for p in FREE_RUNNING_PHASES_S]
    for c, ld in zip(clock, ROLLING_LINE_DELAYS_S):
        if rolling_shutter:
            c["line_delay_s"] = ld
    base = dict(
        cameras=[
            SimCameraSpec(name="cam0", position_m=(1.05, -0.85, 0.95), **clock[0]),
            SimCameraSpec(name="cam1", position_m=(0.0, -1.3, 1.2), fx_px=1100, fy_px=1100, cx_px=645.0, cy_px=355.0,
                          **clock[1]),
            SimCameraSpec(name="cam2", position_m=(-1.2, -1.0, 0.85), distortion=[-0.1, 0.04, -0.0003, 0.0005, 0.0],
                          **clock[2]),
        ],
        world_tags=[
            SimWorldTag(id=0, size_m=0.2),
            SimWorldTag(id=10, size_m=0.12, T_world_tag=[[1, 0, 0, 0.38], [0, 1, 0, -0.05], [0, 0, 1, 0], [0, 0, 0, 1]]),
            SimWorldTag(id=11, size_m=0.12, T_world_tag=[[1, 0, 0, -0.38], [0, 1, 0, -0.05], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ],
        joints=[
            JointSpec(name="joint1", tag_id=1, size_m=0.06),
            JointSpec(name="joint2", tag_id=2, size_m=0.06),
            JointSpec(name="joint3", tag_id=3, size_m=0.06),
        ],
    )
    base.update(overrides)
    return SimSettings(**base)

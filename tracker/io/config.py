"""Configuration files (YAML), validated by pydantic. Every field is documented here and in
configs/*.yaml; an error names the file, the field path and what was expected."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from tracker.errors import ConfigError, format_validation_error, load_yaml_file
from tracker.io.scene import BoardSpec, JointSpec, LinkDistanceSpec, SceneSpec, TagFamily, WorldTagSpec, read_scene


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------- simulator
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


# ---------------------------------------------------------------------------- tracking
class DetectorConfig(_Strict):
    family: TagFamily = "tag36h11"
    nthreads: int = Field(default=1, ge=1)
    quad_decimate: float = Field(default=2.0, ge=1.0)
    quad_sigma: float = Field(default=0.0, ge=0.0)
    refine_edges: bool = True
    decode_sharpening: float = Field(default=1.0, ge=0.0)
    max_hamming: int = Field(default=0, ge=0, le=3)
    min_decision_margin: float = Field(default=20.0, ge=0.0)
    subpixel_refine: bool = False
    subpixel_window_px: int = Field(default=3, ge=2)
    adaptive_margin: bool = Field(default=True, description="the margin threshold scales with each tag's contrast")
    research: bool = Field(default=True, description="a wanted tag missing where it was predicted is searched for "
                           "again there with settings for weak tags (full resolution, sharpening 2, low margin)")
    crop_contrast_fraction: float = Field(
        default=0.5, ge=0.0, lt=1.0, description="ROI crops of tags whose contrast is known skip the pixels whose "
        "neighbourhood spreads less than this fraction of it (AprilTag's min_white_black_diff; 1.6x cheaper "
        "detection per frame, the same corners); a tag missed so is searched again at the library's value; 0: always the library's")
    search_min_white_black_dn: int = Field(
        default=15, ge=0, le=255, description="the ROI tracker's full-frame searches skip pixels whose neighbourhood "
        "spreads fewer grey levels than this (AprilTag's min_white_black_diff, library 5): half the contrast of a tag "
        "too dark to read (30); 10x cheaper searches on a flat background")


class FusionConfig(_Strict):
    method: Literal["nview", "pairwise_centroid"] = "nview"
    gate_px: float = Field(default=3.0, gt=0)
    min_ray_angle_deg: float = Field(default=2.0, ge=0)
    max_position_sigma_m: float = Field(default=0.05, gt=0)
    use_corners: bool = True
    allow_mono: bool = True
    pixel_sigma_px: float = Field(default=0.3, gt=0, description="gate threshold: pixel noise the covariances assume "
                                  "at least; gate chi2: a camera's residual scale when the rig file gives none")
    gate: Literal["chi2", "threshold"] = Field(
        default="chi2", description="chi2: each view judged against its camera's residual scale (rig file "
        "residual_scale_px, then learnt while measuring) and dropped only when the others agree significantly better "
        "without it; threshold: every view within gate_px (the older rule)")
    false_rejection_rate: float = Field(default=1e-3, gt=0, lt=1, description="chi2 gate: the probability that a "
                                        "good point loses a view")
    mono_prior: bool = Field(default=True, description="a one-view (mono) estimate also uses the joint's recent "
                             "multi-view track (position, velocity) for the depth one view measures poorly")
    calibration_check_px: float = Field(default=0.15, gt=0, description="camera pairs whose tag centres, triangulated "
                                        "from the pair alone, reproject worse than this (median px) and than 4x the "
                                        "best pair disagree; a camera in no agreeing pair is calibration suspect")
    compiled: bool = Field(default=True, description="nview with gate chi2 and the corners runs as one compiled call "
                           "per frame set (numba, tracker/fuse/nview_kernel.py); false: the numpy path, the same maths "
                           "(its reference, kept for comparison)")
    track_tiebreak: bool = Field(default=False, description="nview's chi2 gate: among passing view subsets of one "
                                 "size, the one whose point is nearest the joint's track prediction (experimental: "
                                 "helps only where the gate already rejects the full set; see FusionSettings)")


class CameraSourceConfig(_Strict):
    source: str = Field(description="image folder, video file, device index ('0'), URL (rtsp://, http://), 'sim', "
                        "or zenoh://<rig>/<camera>: a camera of an `armtrack camera` host, over Zenoh")
    width: int | None = None
    height: int | None = None

    @model_validator(mode="after")
    def _check_zenoh(self):
        if self.source.startswith("zenoh:") and zenoh_source(self.source) is None:
            raise ValueError(f"source: expected zenoh://<rig>/<camera> (letters, digits, _ and -), got {self.source!r}")
        return self


_ZENOH_SOURCE = re.compile(r"^zenoh://([A-Za-z0-9_-]+)/([A-Za-z0-9_-]+)$")


def zenoh_source(source: str) -> tuple[str, str] | None:
    """(rig, camera) of a zenoh://<rig>/<camera> source, None for any other source."""
    m = _ZENOH_SOURCE.match(source)
    return (m.group(1), m.group(2)) if m else None


class ServerConfig(_Strict):
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    token: str | None = Field(default=None, description="bearer token; env ARMTRACK_TOKEN overrides")
    history_s: float = Field(default=60.0, gt=0)
    cors_origins: list[str] = Field(default_factory=list)
    process: bool = Field(default=True, description="run the REST/WebSocket server in a process of its own, off "
                          "the tracking loop's interpreter lock (false: in the tracking process)")


class SyncConfig(_Strict):
    """How the cameras' frames are brought to common instants (tracker/align/timeline.py)."""

    mode: Literal["interpolate", "predict"] = Field(
        default="interpolate", description="interpolate: each camera's tag corners interpolated between its frames "
        "around the instant (accurate; live, waits for every camera's next frame, up to one frame period); predict: "
        "extrapolated from each camera's last two frames (live: no wait, less accurate on fast motion)")
    reference_camera: str | None = Field(default=None, description="the camera whose frames are the output instants; "
                                         "default the first camera (the next live one when it is down)")
    output_rate_hz: float | None = Field(default=None, gt=0, description="a fixed output rate instead of the "
                                         "reference camera's frames")
    max_gap_s: float | None = Field(default=None, gt=0, description="a camera whose frames around an instant are "
                                    "further apart leaves it; default 1.5 of that camera's frame periods")
    timeout_s: float = Field(default=0.1, gt=0, description="live: wait this long for late cameras")


class LiveConfig(_Strict):
    camera_workers: Literal["process", "thread"] = Field(
        default="process", description="process: each camera's capture and detection in a process of its own "
        "(no interpreter lock shared with fusion and the server); thread: all in this process")
    camera_nice: int = Field(
        default=0, ge=0, le=19, description="camera processes run this many scheduling steps (nice) below the "
        "tracking process, which every frame set passes through in turn (on a machine of its own, it then goes first "
        "when all cameras want the CPU); other programs then win over the cameras too")


class ZenohTlsConfig(_Strict):
    """Zenoh's TLS link settings (transport/link/tls in Zenoh's config); use tls/ endpoints with them."""

    root_ca_certificate: str | None = Field(default=None, description="CA certificate (PEM) the peers are checked against")
    listen_certificate: str | None = Field(default=None, description="this node's certificate (PEM) when it listens")
    listen_private_key: str | None = Field(default=None, description="its private key (PEM)")
    connect_certificate: str | None = Field(default=None, description="client certificate (PEM), mutual TLS")
    connect_private_key: str | None = Field(default=None, description="client private key (PEM), mutual TLS")
    enable_mtls: bool = Field(default=False, description="require and check client certificates")
    verify_name_on_connect: bool = Field(default=True, description="check the server certificate's name")


class ZenohConfig(_Strict):
    """Cameras on other computers (`armtrack camera` hosts) and poses published over Zenoh
    (tracker/net/). Default: peers on localhost only, no multicast discovery: the fusion
    node listens on tcp/127.0.0.1:7447 and camera hosts connect there."""

    rig: str = Field(default="rig", pattern=r"^[A-Za-z0-9_-]+$", description="the rig's name in the key expressions "
                     "armtrack/<rig>/camera/<camera>/... and armtrack/<rig>/poses")
    mode: Literal["peer", "client"] = Field(default="peer", description="Zenoh session mode (client: through a router)")
    listen: list[str] | None = Field(default=None, description="Zenoh endpoints to listen on, e.g. tcp/0.0.0.0:7447; "
                                     "default: the fusion node tcp/127.0.0.1:7447, camera hosts none")
    connect: list[str] | None = Field(default=None, description="Zenoh endpoints to connect to; default: camera hosts "
                                      "tcp/127.0.0.1:7447, the fusion node none")
    multicast_scouting: bool = Field(default=False, description="find peers by UDP multicast on the local network")
    lease_s: float = Field(default=3.0, gt=0, description="a silent peer is taken as gone after this, seconds "
                           "(Zenoh's transport lease)")
    clock: Literal["estimate", "host"] = Field(default="estimate", description="estimate: each host's clock offset "
                                               "measured by query round trips (min-RTT filter) and taken off its "
                                               "capture times; host: capture times used as sent (clocks already "
                                               "synchronised, e.g. PTP, or one machine)")
    clock_interval_s: float = Field(default=0.5, gt=0, description="seconds between clock round trips per camera")
    publish_poses: bool = Field(default=True, description="the fusion node publishes each frame set's poses on "
                                "armtrack/<rig>/poses (the poses schema, the WebSocket's JSON)")
    state_interval_s: float = Field(default=0.5, gt=0, description="camera hosts publish their cameras' state this often")
    preview_max_hz: float = Field(default=2.0, ge=0, description="camera hosts answer preview queries (downscaled "
                                  "JPEG) at most this often per camera; 0: no previews")
    preview_width_px: int = Field(default=320, ge=16, description="width of preview images, pixels")
    tls: ZenohTlsConfig | None = Field(default=None, description="TLS for tls/ endpoints")
    access_control: dict | None = Field(default=None, description="Zenoh's access_control block, passed as it is "
                                        "(enabled, default_permission, rules, subjects, policies)")
    json5: dict[str, object] = Field(default_factory=dict, description="any other Zenoh config keys, path -> value "
                                     "(e.g. 'transport/shared_memory/enabled': false), applied last")


class ArmtrackConfig(_Strict):
    """The config of `armtrack track --config` and `armtrack serve --config`.

    Relative paths are resolved against the config file's folder.
    """

    rig: str | None = Field(default=None, description="rig YAML; omitted with a sim block = the simulator's true rig")
    scene: SceneSpec | None = Field(default=None, description="tags and joints, as in scene.json")
    scene_file: str | None = None
    cameras: dict[str, CameraSourceConfig] = Field(default_factory=dict)
    fps: float | None = Field(default=None, gt=0, description="frame rate of file sources (timestamps = frame / fps)")
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    sync: SyncConfig = Field(default_factory=SyncConfig)
    live: LiveConfig = Field(default_factory=LiveConfig)
    server: ServerConfig = Field(default_factory=ServerConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    sim: SimSettings | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.scene is None and self.scene_file is None and self.sim is None:
            raise ValueError("one of 'scene', 'scene_file' or 'sim' must be given (tags and joints)")
        if not self.cameras and self.sim is None:
            raise ValueError("'cameras' must name at least one camera source (or give a 'sim' block)")
        return self

    _base_dir: Path = PrivateAttr(default_factory=Path.cwd)

    @property
    def base_dir(self) -> Path:
        return self._base_dir

    def resolve(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else self.base_dir / q

    def scene_spec(self) -> SceneSpec:
        if self.scene is not None:
            return self.scene.with_arm_paths(self.base_dir)
        if self.scene_file is not None:
            return read_scene(self.resolve(self.scene_file))
        return self.sim.scene_spec()


def load_config(path: str | Path) -> ArmtrackConfig:
    path = Path(path)
    data = load_yaml_file(path, "config file")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        cfg = ArmtrackConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(path, exc)) from None
    names = list(cfg.cameras) or ([c.name for c in cfg.sim.cameras] if cfg.sim is not None else [])
    ref = cfg.sync.reference_camera
    if ref is not None and ref not in names:
        raise ConfigError(f"{path}: sync.reference_camera: expected one of the cameras {names}, got {ref!r}")
    cfg._base_dir = path.parent.resolve()
    return cfg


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


__all__ = [
    "ArmtrackConfig", "BoardSpec", "CameraSourceConfig", "DetectorConfig", "FusionConfig", "LiveConfig", "ServerConfig",
    "SimArmSpec", "SimCameraSpec", "SimOcclusion", "SimRealism", "SimSettings", "SimWorldTag", "SyncConfig", "ZenohConfig",
    "ZenohTlsConfig", "default_sim_settings", "load_config", "poor_light",
]

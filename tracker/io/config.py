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
from tracker.io.scene import SceneSpec, TagFamily, read_scene
from tracker.sim.settings import SimSettings


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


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


__all__ = [
    "ArmtrackConfig", "CameraSourceConfig", "DetectorConfig", "FusionConfig", "LiveConfig", "ServerConfig",
    "SyncConfig", "ZenohConfig", "ZenohTlsConfig", "load_config",
]

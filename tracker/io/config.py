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

from tracker.detect.settings import DetectorSettings
from tracker.errors import ConfigError, format_validation_error, load_yaml_file
from tracker.fuse.settings import FusionSettings
from tracker.io.scene import SceneSpec, read_scene
from tracker.sim.settings import SimSettings


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---------------------------------------------------------------------------- tracking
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
    detector: DetectorSettings = Field(default_factory=DetectorSettings)
    fusion: FusionSettings = Field(default_factory=FusionSettings)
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
    "ArmtrackConfig", "CameraSourceConfig", "LiveConfig", "ServerConfig",
    "SyncConfig", "ZenohConfig", "ZenohTlsConfig", "load_config",
]

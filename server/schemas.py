"""The REST API's response bodies (the poses object itself is tracker/io/poses.py's)."""

from __future__ import annotations

from pydantic import BaseModel, Field

from tracker.io.poses import ArmPose, JointPose


class JointReading(BaseModel):
    frame: int
    timestamp: float = Field(description="capture time, seconds")
    joint: JointPose


class HistorySample(BaseModel):
    frame: int
    timestamp: float
    position_m: tuple[float, float, float]
    method: str
    views: list[str]
    reprojection_error_px: float


class JointHistory(BaseModel):
    joint: str
    window_s: float
    samples: list[HistorySample]


class CameraInfo(BaseModel):
    name: str
    state: str = Field(description="starting | running | stalled | retrying | failed | down (camera host gone) | "
                       "stopped")
    fps: float = Field(description="frames per second delivered")
    last_frame_time: float | None = Field(description="capture time of the newest frame, monotonic seconds")
    last_frame_age_s: float | None
    frames: int
    failures: int
    last_error: str | None
    detect_ms: float = Field(description="mean detection time per frame, milliseconds")
    reprojection_error_px: float | None = Field(description="of the camera's extrinsic calibration")
    pair_agreement_px: float | None = Field(
        default=None, description="while measuring, last 10 s: the lowest, over the camera's pairs, of the median "
        "RMS residual of tag centres triangulated from that pair alone, pixels (tenths of a pixel: it agrees)")
    calibration_suspect: bool = Field(default=False, description="it disagrees with every other camera while other "
                                      "cameras agree: moved, or its calibration is wrong")
    residual_scale_px: float | None = Field(
        default=None, description="the noise model's residual scale of this camera, pixels per image axis: from the "
        "rig file (residual_scale_px, else reprojection_error_px / sqrt 2), then learnt from its accepted views")
    detection: dict | None = Field(default=None, description="second looks for missed tags (searches, recovered, "
                                   "far_rejections) and, per wanted tag, size_px, margin, contrast_dn, blur_px and "
                                   "reason: ok | too small | too dark | too blurred | not found")
    host: str | None = Field(default=None, description="a camera of an `armtrack camera` host: the Zenoh key its "
                             "detections come from (state 'down': the host is gone)")
    clock_offset_s: float | None = Field(default=None, description="the host's clock minus this node's, seconds, from "
                                         "query round trips (min-RTT filter); taken off its capture times")
    clock_uncertainty_s: float | None = Field(default=None, description="the true offset is within this of "
                                              "clock_offset_s (half the kept round trip), seconds")
    lost_frames: int = Field(default=0, description="frames the host sent that never arrived")
    late_frames: int = Field(default=0, description="frames that arrived after every instant they could serve, "
                             "counted and not fused")


class Health(BaseModel):
    status: str = Field(description="ok | degraded (a camera down, or the calibration suspect): HTTP 200; "
                        "starting | down (no frame set for 5 s, or tracking stopped): HTTP 503")
    cameras_running: int
    cameras_total: int
    frame_sets: int
    last_frame_set_age_s: float | None
    warnings: list[str] = Field(default_factory=list, description="each camera not running (its state and last "
                                "error), then the calibration's findings, one line each")


class Stats(BaseModel):
    fps: float = Field(description="frame sets per second of capture time, over the last 300 sets")
    frame_sets: int
    latency_ms: dict[str, float] = Field(description="capture -> fused, percentiles over the last "
                                         "latency_window_s seconds, milliseconds")
    detect_latency_ms: dict[str, float] = Field(description="capture -> the last camera's detections ready, "
                                                "percentiles over the last latency_window_s seconds, milliseconds")
    latency_window_s: float
    dropped_frames: int
    sets_with_missing_cameras: int
    fuse_ms: float
    ws_clients: int
    ws_skipped_messages: int
    ws_dropped_clients: int
    uptime_s: float


class RerunInfo(BaseModel):
    mode: str = Field(description="off | spawn | connect | save | web (the --rerun option)")
    grpc_url: str | None = Field(default=None, description="web: Rerun's gRPC stream served by ArmTrack; connect: the "
                                 "Rerun server the stream is sent to")
    viewer_url: str | None = Field(default=None, description="web: the Rerun web viewer, connected to grpc_url")


class Info(BaseModel):
    service: str = "armtrack"
    version: str
    cameras: list[str]
    joints: list[str]
    history_s: float = Field(description="seconds of per-joint history kept")
    token_required: bool
    rerun: RerunInfo
    utc_offset_s: float = Field(description="add to a live pose's timestamp (this host's monotonic clock, s) for "
                                "its UTC time in Unix seconds; read now, so it follows the wall clock's corrections")


class ArmReading(ArmPose):
    """The arm's newest fit, with the frame set it was fitted to."""
    frame: int
    timestamp: float = Field(description="capture time, seconds")


class Problem(BaseModel):
    """An error's body (FastAPI's HTTPException)."""
    detail: str


def problem(description: str) -> dict:
    """An error response of a route, for its OpenAPI `responses`."""
    return {"model": Problem, "description": description}

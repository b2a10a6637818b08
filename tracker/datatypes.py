"""The plain value types on the pipeline's arrows: detections, frame sets, joint estimates."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class TagDetection:
    """One tag seen by one camera.

    corners_px: (4, 2) distorted pixels, OpenCV convention (centre of pixel (0,0) at 0,0),
    order bottom-left, bottom-right, top-right, top-left of the upright tag.
    center_px: (2,) distorted pixels (the detector's homography centre).
    """

    camera: str
    frame: int
    tag_id: int
    corners_px: np.ndarray
    center_px: np.ndarray
    decision_margin: float = 0.0
    hamming: int = 0
    # pixel noise that bringing the detection to another instant added (interpolation between
    # frames, timestamp noise), px, beyond the detector's own; 0 for a frame used as taken
    alignment_sigma_px: float = 0.0

    def __post_init__(self) -> None:
        c = np.asarray(self.corners_px, dtype=np.float64).reshape(4, 2)
        m = np.asarray(self.center_px, dtype=np.float64).reshape(2)
        object.__setattr__(self, "corners_px", c)
        object.__setattr__(self, "center_px", m)

    @classmethod
    def from_points(cls, camera: str, frame: int, tag_id: int, points_px: np.ndarray, decision_margin: float,
                    hamming: int, alignment_sigma_px: float) -> TagDetection:
        """From (5, 2) float64 distorted pixels (the centre, then the corners) already in
        shape, without __post_init__'s conversions: time alignment makes one per tag, camera
        and frame set. The corners and centre are views of points_px."""
        d = object.__new__(cls)
        for k, v in (("camera", camera), ("frame", frame), ("tag_id", tag_id), ("corners_px", points_px[1:]),
                     ("center_px", points_px[0]), ("decision_margin", decision_margin), ("hamming", hamming),
                     ("alignment_sigma_px", alignment_sigma_px)):
            object.__setattr__(d, k, v)
        d.__dict__["points_px"] = points_px
        return d

    @cached_property
    def points_px(self) -> np.ndarray:
        """(5, 2) distorted pixels: the centre, then the four corners (computed once; time
        alignment reads it for every instant the detection helps bring a tag to)."""
        p = np.empty((5, 2))
        p[0], p[1:] = self.center_px, self.corners_px
        return p


@dataclass(frozen=True)
class FrameSet:
    """The detections of every camera at one instant.

    timestamp: seconds, common clock: the instant the detections refer to (each camera's
    observations brought to it by tracker/align/timeline.py; for triggered cameras their shared
    capture time).
    detections: camera name -> list of that camera's detections (empty list: seen, no tags).
    missing: cameras expected but absent from this set (late, failed or dropped frames, or
    no frames close enough to the instant).
    capture_times: camera -> capture time (s, common clock) of its frame nearest the instant.
    """

    frame: int
    timestamp: float
    detections: dict[str, list[TagDetection]]
    missing: tuple[str, ...] = ()
    capture_times: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class JointEstimate:
    """A fused joint position. position_w: (3,) metres in the world frame.

    covariance_m2: (3, 3) m^2 position covariance (None when unknown);
    quat_xyzw_w: (4,) tag orientation in the world frame, where >= 2 views saw its corners;
    pair_residuals_px: for every pair of cameras that saw the tag (used or gated out), the RMS
    reprojection residual (pixels) of the tag centre triangulated from that pair alone.
    """

    name: str
    tag_id: int
    position_w: np.ndarray
    views: tuple[str, ...]
    reprojection_error_px: float
    method: str
    covariance_m2: np.ndarray | None = None
    quat_xyzw_w: np.ndarray | None = None
    rejected_views: tuple[str, ...] = ()
    pair_residuals_px: dict[tuple[str, str], float] | None = None
    # nview: used camera -> (its centre residual px, the variance px^2 of its detection and
    # alignment noise), what the running noise model (tracker/fuse/noise.py) learns from
    view_noise_px: dict[str, tuple[float, float]] | None = None
    mono_prior: str | None = None  # a mono estimate that also used the joint's multi-view track: "track"

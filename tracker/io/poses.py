"""The poses schema (conventions.md), defined once: JSON Lines files, REST responses,
WebSocket messages and recordings all use these models."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tracker.datatypes import JointEstimate
from tracker.errors import DataError


class JointPose(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    tag_id: int
    position_m: tuple[float, float, float] = Field(description="tag centre in the world frame, metres")
    views: list[str] = Field(description="cameras whose detections were used")
    reprojection_error_px: float = Field(description="RMS reprojection error of the used views, pixels")
    method: str = Field(description="nview | pairwise_centroid | mono")
    # extra keys (allowed by the conventions)
    covariance_m2: list[list[float]] | None = Field(default=None, description="3x3 position covariance, m^2")
    orientation_xyzw: tuple[float, float, float, float] | None = Field(
        default=None, description="tag orientation in the world frame, unit quaternion x y z w")
    rejected_views: list[str] | None = Field(default=None, description="cameras that saw the tag but were gated out")
    mono_prior: str | None = Field(default=None, description="mono only: 'track' when the joint's recent multi-view "
                                   "track fixed the depth that one view measures poorly")


# An arm fit's standard deviations and covariances are inf or NaN where the fit does not fix
# them (a singular information matrix); JSON writes those as null.
MaybeFloat = float | None
Vec3 = tuple[float, float, float]


class EndEffectorPose(BaseModel):
    link: str = Field(description="the URDF's tip link")
    position_m: Vec3 = Field(description="in the world frame, metres")
    orientation_xyzw: tuple[float, float, float, float] = Field(description="in the world frame, unit quaternion")
    covariance_m2: list[list[MaybeFloat]] = Field(description="3x3 position covariance, m^2")
    orientation_std_rad: list[MaybeFloat] = Field(description="standard deviations of the rotation about x, y, z")


class ArmTagPosition(BaseModel):
    position_m: Vec3 = Field(description="the tag centre from the chain at the fitted angles, world frame, metres")
    std_m: list[MaybeFloat] = Field(description="its standard deviations along x, y, z, metres")


class ArmPose(BaseModel):
    """The extra key `arm`: the arm's fit to one frame set (tracker/arm/fit.py: arm_block)."""
    joint_angles_rad: dict[str, float] = Field(description="joint -> angle, rad (m for a prismatic joint)")
    joint_std_rad: dict[str, MaybeFloat] = Field(description="joint -> standard deviation of its angle")
    rms_px: float = Field(description="RMS reprojection error of the tag corners, pixels")
    corners: int = Field(description="tag corners the fit used")
    tags_seen: list[str] = Field(description="joint tags detected in this frame set")
    end_effector: EndEffectorPose
    tags: dict[str, ArmTagPosition] = Field(description="every joint tag, from the chain")


class PosesFrame(BaseModel):
    model_config = ConfigDict(extra="allow")
    frame: int = Field(ge=0, description="frame-set counter from 0")
    timestamp: float = Field(description="capture time, seconds")
    joints: list[JointPose]
    missing_cameras: list[str] | None = Field(default=None, description="cameras absent from this frame set")
    # extra keys (allowed by the conventions), absent from the JSON when None
    arm: ArmPose | None = Field(default=None, description="the arm's fit (a scene with an `arm` block)")
    capture_times: dict[str, float] | None = Field(
        default=None, description="live: camera -> capture time of its frame nearest the instant, seconds")
    source_frame: int | None = Field(default=None, description="the recorded or simulated frame this set was "
                                     "taken at (where it differs from `frame`, or the cameras run free)")


def _joint_dict(e: JointEstimate) -> dict:
    """A joint estimate as the schema's plain values (rounded: 0.1 um, 1e-4 px, 4 significant
    digits of covariance), extra keys only where they apply."""
    d = {"name": e.name, "tag_id": e.tag_id, "position_m": [round(v, 7) for v in e.position_w.tolist()],
         "views": list(e.views), "reprojection_error_px": round(float(e.reprojection_error_px), 4), "method": e.method}
    if e.covariance_m2 is not None:
        # 8 digits: a one-view covariance is ~10^4 times longer along its ray than across it,
        # and 4 left it not positive definite
        d["covariance_m2"] = [[float(f"{v:.8g}") for v in row] for row in e.covariance_m2.tolist()]
    if e.quat_xyzw_w is not None:
        d["orientation_xyzw"] = [round(v, 6) for v in e.quat_xyzw_w.tolist()]
    if e.rejected_views:
        d["rejected_views"] = list(e.rejected_views)
    if e.mono_prior:
        d["mono_prior"] = e.mono_prior
    return d


def joint_pose(e: JointEstimate) -> JointPose:
    return JointPose.model_validate(_joint_dict(e))


def poses_frame(frame: int, timestamp: float, estimates: list[JointEstimate], missing: tuple[str, ...] = (),
                arm: dict | None = None) -> PosesFrame:
    """The poses object of one frame set: built as plain values and validated once (the
    per-joint models cost ~4x more, and this runs for every frame set). arm: arm_block's."""
    d = {"frame": frame, "timestamp": round(float(timestamp), 6), "joints": [_joint_dict(e) for e in estimates]}
    if missing:
        d["missing_cameras"] = list(missing)
    if arm is not None:
        d["arm"] = arm
    return PosesFrame.model_validate(d)


def to_json_bytes(p: PosesFrame) -> bytes:
    """The poses object as one line of JSON (UTF-8, no newline); orjson: ~15x faster than
    the standard library's encoder, which took ~50 us of every frame set."""
    return orjson.dumps(p.model_dump(exclude_none=True))


def to_json_line(p: PosesFrame) -> str:
    return to_json_bytes(p).decode()


class PosesWriter:
    """Append-only JSON Lines writer; each line is flushed so a crash loses nothing written."""

    def __init__(self, path: str | Path, fsync: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")
        self._fsync = fsync
        self.count = 0

    def write(self, p: PosesFrame) -> None:
        self._fh.write(to_json_line(p) + "\n")
        self._fh.flush()
        if self._fsync:
            import os

            os.fsync(self._fh.fileno())
        self.count += 1

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> PosesWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_poses(path: str | Path) -> Iterator[PosesFrame]:
    """Read a poses JSON Lines file. A malformed line is an error naming file and line; a
    truncated last line (a crash mid-write) is skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: poses file not found")
    lines = path.read_text(encoding="utf-8").split("\n")
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            yield PosesFrame.model_validate_json(line)
        except ValidationError as exc:
            if i == len(lines) and not line.endswith("}"):
                return  # the last line was cut by a crash
            raise DataError(f"{path}: line {i}: not a poses object ({exc.errors()[0]['msg']})") from None

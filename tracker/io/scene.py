"""scene.json of a data set (conventions.md): what a user knows about the scene, no more."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from tracker.errors import ConfigError, format_validation_error
from tracker.geometry.transforms import validate_transform


class WorldTagSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: int = Field(ge=0, description="tag id")
    size_m: float = Field(gt=0, description="edge of the black square, metres")
    T_world_tag: list[list[float]] = Field(
        default_factory=lambda: np.eye(4).tolist(),
        description="4x4 transform from the tag's own frame to the world frame (metres)",
    )

    @field_validator("T_world_tag")
    @classmethod
    def _rigid(cls, v):
        validate_transform(np.array(v, dtype=np.float64), "T_world_tag")
        return v


class JointSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1)
    tag_id: int = Field(ge=0)
    size_m: float = Field(gt=0, description="edge of the black square, metres")


class BoardSpec(BaseModel):
    model_config = ConfigDict(extra="allow")
    type: str = Field(pattern="^(chessboard|charuco)$")
    squares_x: int = Field(ge=3, description="squares as printed, horizontally")
    squares_y: int = Field(ge=3, description="squares as printed, vertically")
    square_m: float = Field(gt=0)
    marker_m: float | None = Field(default=None, gt=0, description="ChArUco marker edge, metres")
    dictionary: str | None = Field(default=None, description="ChArUco aruco dictionary name")


class SceneSpec(BaseModel):
    """The scene.json schema. Extra keys are kept (a data set may carry more)."""

    model_config = ConfigDict(extra="allow")
    tag_family: str = "tag36h11"
    fps: float = Field(default=30.0, gt=0)
    cameras: list[str] = Field(min_length=1)
    world_tags: list[WorldTagSpec] = Field(min_length=1)
    joints: list[JointSpec] = Field(default_factory=list)
    board: BoardSpec | None = None

    @field_validator("world_tags")
    @classmethod
    def _origin(cls, v):
        ids = [t.id for t in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"world tag ids must be unique, got {ids}")
        return v

    @field_validator("joints")
    @classmethod
    def _unique_joints(cls, v):
        names = [j.name for j in v]
        ids = [j.tag_id for j in v]
        if len(set(names)) != len(names) or len(set(ids)) != len(ids):
            raise ValueError("joint names and tag ids must be unique")
        return v


def read_scene(path: str | Path) -> SceneSpec:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: scene file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    try:
        return SceneSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(path, exc)) from None


def write_scene(path: str | Path, scene: SceneSpec) -> None:
    Path(path).write_text(json.dumps(scene.model_dump(exclude_none=True), indent=2) + "\n")

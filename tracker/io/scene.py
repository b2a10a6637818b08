"""scene.json of a data set (conventions.md): what a user knows about the scene, no more."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tracker.errors import ConfigError, format_validation_error, load_json_file
from tracker.geometry.transforms import validate_transform

# the families pupil-apriltags detects (it ignores any other name, then fails deep in a detection)
TagFamily = Literal["tag36h11", "tag25h9", "tag16h5", "tagCircle21h7", "tagCircle49h12", "tagCustom48h12",
                    "tagStandard41h12", "tagStandard52h13"]
TAG_FAMILY_CODES = {"tag36h11": 587, "tag25h9": 35, "tag16h5": 30, "tagCircle21h7": 38, "tagCircle49h12": 65535,
                    "tagCustom48h12": 42211, "tagStandard41h12": 2115, "tagStandard52h13": 48714}  # ids 0..n-1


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


class LinkDistanceSpec(BaseModel):
    """Two joint tags on one rigid link: the distance between their centres is known."""

    model_config = ConfigDict(extra="forbid")
    joints: tuple[str, str] = Field(description="the two joints' names")
    distance_m: float = Field(gt=0, description="distance between the two tag centres, metres")
    sigma_m: float = Field(default=0.001, gt=0, description="how well that distance is known, metres")


class BoardSpec(BaseModel):
    model_config = ConfigDict(extra="allow")
    type: str = Field(pattern="^(chessboard|charuco)$")
    squares_x: int = Field(ge=3, description="squares as printed, horizontally")
    squares_y: int = Field(ge=3, description="squares as printed, vertically")
    square_m: float = Field(gt=0)
    marker_m: float | None = Field(default=None, gt=0, description="ChArUco marker edge, metres")
    dictionary: str | None = Field(default=None, description="ChArUco aruco dictionary name")
    inverted: bool = Field(default=False, description="printed white on black (found in the inverted image)")


class ArmTagMount(BaseModel):
    model_config = ConfigDict(extra="forbid")
    link: str = Field(min_length=1, description="the URDF link the tag is fixed to")
    T_link_tag: list[list[float]] = Field(description="4x4 transform from the tag's own frame to the link's frame (metres)")

    @field_validator("T_link_tag")
    @classmethod
    def _rigid(cls, v):
        validate_transform(np.array(v, dtype=np.float64), "T_link_tag")
        return v


class ArmSpec(BaseModel):
    """The optional `arm` block: the arm's kinematic model (URDF) and where its joint tags
    sit on it (tracker/arm/). Paths are relative to the file that names them."""

    model_config = ConfigDict(extra="forbid")
    urdf: str = Field(min_length=1, description="URDF file of the arm")
    base_link: str = Field(min_length=1, description="URDF link fixed in the world")
    tip_link: str = Field(min_length=1, description="URDF link whose pose is the end effector's")
    T_world_base: list[list[float]] = Field(default_factory=lambda: np.eye(4).tolist(),
                                            description="4x4 transform from base_link's frame to the world frame")
    tags: dict[str, ArmTagMount] = Field(min_length=1, description="joint name (of `joints`) -> its tag's mount")
    prior_sigma_rad: float = Field(default=0.3, gt=0, description="weak prior: each angle near its previous value")
    max_rms_px: float = Field(default=3.0, gt=0, description="a fit worse than this starts again from many guesses")
    kinematic_joints: bool = Field(default=False, description="true: a joint tag no camera measured is put in the "
                                   "poses' joints from the chain (method kinematic); false (default, as the "
                                   "conventions ask: an unmeasured joint is left out): only in the arm block's tags")

    @field_validator("T_world_base")
    @classmethod
    def _rigid(cls, v):
        validate_transform(np.array(v, dtype=np.float64), "T_world_base")
        return v


class SceneSpec(BaseModel):
    """The scene.json schema. Extra keys are kept (a data set may carry more)."""

    model_config = ConfigDict(extra="allow")
    tag_family: TagFamily = "tag36h11"
    fps: float = Field(default=30.0, gt=0)
    cameras: list[str] = Field(min_length=1)
    # may be empty where a board wave (wave/) fixes the world frame instead (conventions.md)
    world_tags: list[WorldTagSpec] = Field(default_factory=list)
    joints: list[JointSpec] = Field(default_factory=list)
    board: BoardSpec | None = None
    arm: ArmSpec | None = Field(default=None, description="the arm's URDF and tag mounts (joint angles)")
    link_distances: list[LinkDistanceSpec] = Field(
        default_factory=list, description="joint tags on one rigid link and their distance: a joint that only one "
        "camera sees is put at that distance from a neighbour that several cameras see")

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

    @model_validator(mode="after")
    def _link_joints(self):
        names = [j.name for j in self.joints]
        for k, ln in enumerate(self.link_distances):
            bad = [n for n in ln.joints if n not in names]
            if bad or ln.joints[0] == ln.joints[1]:
                raise ValueError(f"link_distances[{k}].joints: {list(ln.joints)} must be two different joints of the "
                                 f"scene (joints: {names})")
        return self

    @model_validator(mode="after")
    def _ids_in_family(self):
        n = TAG_FAMILY_CODES[self.tag_family]
        for what, ids in (("joints", [j.tag_id for j in self.joints]), ("world_tags", [t.id for t in self.world_tags])):
            bad = [i for i in ids if i >= n]
            if bad:
                raise ValueError(f"{what}: tag ids {bad} are not in {self.tag_family} (ids 0..{n - 1})")
        return self

    @model_validator(mode="after")
    def _arm_tags(self):
        if self.arm is not None:
            names = [j.name for j in self.joints]
            bad = [k for k in self.arm.tags if k not in names]
            if bad:
                raise ValueError(f"arm.tags: {bad} are not joints of the scene (joints: {names})")
        return self

    def with_arm_paths(self, base_dir: str | Path) -> SceneSpec:
        """This scene with arm.urdf made absolute against base_dir (the folder of the file
        that named it)."""
        if self.arm is None or Path(self.arm.urdf).is_absolute():
            return self
        arm = self.arm.model_copy(update={"urdf": str((Path(base_dir) / self.arm.urdf).resolve())})
        return self.model_copy(update={"arm": arm})


def read_scene(path: str | Path) -> SceneSpec:
    path = Path(path)
    data = load_json_file(path, "scene file")
    try:
        return SceneSpec.model_validate(data).with_arm_paths(path.parent)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(path, exc)) from None


def write_scene(path: str | Path, scene: SceneSpec) -> None:
    Path(path).write_text(json.dumps(scene.model_dump(exclude_none=True), indent=2) + "\n")

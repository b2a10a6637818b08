"""The arm stage, after fusion: for a scene with an `arm` block, each frame set's joint
angles fitted to every camera's corners of the arm's tags (tracker/arm/fit.py), as the
poses' `arm` block, and the kinematic estimates of the arm's tags fusion did not measure."""

from __future__ import annotations

from dataclasses import dataclass

from tracker.arm.fit import ArmFitter, arm_fitter_for
from tracker.datatypes import FrameSet, JointEstimate
from tracker.fuse.settings import FusionSettings
from tracker.io.rig import CameraRig
from tracker.io.scene import SceneSpec


@dataclass(frozen=True)
class ArmResult:
    """block: the poses' `arm` block (joint angles, end effector: fit.arm_block), None when
    nothing of the arm was seen; filled: kinematic estimates of the arm's tags that fusion
    did not measure (only with the scene's arm.kinematic_joints)."""

    block: dict | None
    filled: tuple[JointEstimate, ...] = ()


class ArmStage:
    """Fits one frame set after another (each fit starts from the last)."""

    def __init__(self, fitter: ArmFitter):
        self.fitter = fitter

    @classmethod
    def for_scene(cls, scene: SceneSpec, rig: CameraRig, fusion: FusionSettings) -> ArmStage | None:
        """The scene's arm stage (its URDF read here, once), None for a scene without an arm."""
        fitter = arm_fitter_for(scene, rig.cameras, fusion.pixel_sigma_px, fusion.max_position_sigma_m)
        return cls(fitter) if fitter is not None else None

    def fit(self, fs: FrameSet, estimates: list[JointEstimate]) -> ArmResult:
        """fs's joint angles, given fusion's estimates of fs (what it measured is not filled)."""
        block, filled = self.fitter.fit(fs, estimates)
        return ArmResult(block, tuple(filled))

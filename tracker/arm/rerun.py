"""The arm in Rerun: the URDF (Rerun's own URDF loader) drawn at the fitted joint angles,
and the angles as time series. Used by tracker/io/rerun_log.py.

Entities: world/<robot name>/visual_geometries/<link>/... the URDF's geometry (static,
Rerun's loader; each on its link's named frame); world/arm_model/base its root link placed
in the world by T_world_base (parent frame tf#/world); world/arm_model/joints/<joint> each
joint's transform at the fitted angle (frame ids as the URDF names them);
plots/arm/joint_angles_rad one series per joint.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
from rerun.urdf import UrdfTree

from tracker.io.poses import ArmPose
from tracker.io.scene import ArmSpec

PREFIX = "world/arm_model"


class ArmRerun:
    def __init__(self, rec: rr.RecordingStream, arm: ArmSpec):
        # the loader takes the prefix as one path part: "world", so the model is in the 3D view
        self.tree = UrdfTree.from_file_path(arm.urdf, entity_path_prefix="world")
        self.tree.log_urdf_to_recording(rec)
        T = np.array(arm.T_world_base, dtype=np.float64)
        # base_link in the world: "world" is the entity every other 3D entity hangs from
        rec.log(f"{PREFIX}/base", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3], parent_frame="tf#/world",
                                                 child_frame=self.tree.root_link().name), static=True)
        self.joints = {j.name: j for j in self.tree.joints() if j.joint_type in ("revolute", "continuous", "prismatic")}
        self.names: list[str] | None = None

    def log(self, rec: rr.RecordingStream, arm: ArmPose) -> None:
        """One frame set's `arm` block (the caller has set the time)."""
        angles = arm.joint_angles_rad
        if self.names is None:
            self.names = [n for n in angles if n in self.joints]
            rec.log("plots/arm/joint_angles_rad", rr.SeriesLines(names=[f"{n} (rad)" for n in self.names]), static=True)
        for n in self.names:
            rec.log(f"{PREFIX}/joints/{n}", self.joints[n].compute_transform(float(angles[n])))
        rec.log("plots/arm/joint_angles_rad", rr.Scalars(np.array([angles[n] for n in self.names])))

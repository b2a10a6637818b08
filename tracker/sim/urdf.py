"""The simulated arm as a URDF (written with yourdfpy), its tag mounts as the scene's `arm`
block, and its true joint angles (gt_joints.csv).

The chain is the one tracker/sim/scene.py moves (with ``arm.rigid_tags``): ``base_link``
stands at ``arm.base_m`` with the world's axes; ``base_yaw`` turns about +z at
``arm.base_height_m`` above it; each further joint ``pitch<k>`` turns its link about the
yawed -x axis (positive angles lean the arm toward +y); link k is ``arm.link_lengths_m[k-1]``
long along its own +z; ``tool`` is fixed at the end of the last link. Joint tag 0 sits on
``link0`` at the shoulder, joint tag k (k >= 1) at the far end of ``link<k>``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yourdfpy

from tracker.geometry.transforms import make_transform
from tracker.sim.settings import SimSettings
from tracker.io.scene import ArmSpec, ArmTagMount
from tracker.sim.scene import _rot_x, joint_limits, tag_pitch_offsets

URDF_NAME = "arm/arm.urdf"
# columns x, y, z of an upright tag facing -y (scene.py: R_face)
_R_FACE = np.array([[1, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T


def check_rigid(sim: SimSettings) -> None:
    if not sim.arm.rigid_tags:
        raise ValueError("sim.arm.rigid_tags: false; only tags fixed on their links can be described by a URDF")


def sim_joint_names(sim: SimSettings) -> list[str]:
    """The URDF joint names of the simulated arm, one per joint tag: base yaw, then pitches."""
    return ["base_yaw"] + [f"pitch{k}" for k in range(1, len(sim.joints))]


def sim_urdf(sim: SimSettings) -> yourdfpy.URDF:
    check_rigid(sim)
    arm = sim.arm
    lo, hi = joint_limits(sim)
    n = len(sim.joints)
    def bar(length: float) -> list:
        # a grey cylinder along the link (for viewers: Rerun draws the URDF's visuals)
        if length <= 0:
            return []
        return [yourdfpy.Visual(name="bar", origin=make_transform(np.eye(3), [0, 0, length / 2]),
                                geometry=yourdfpy.Geometry(cylinder=yourdfpy.Cylinder(radius=0.015, length=length)),
                                material=yourdfpy.Material(name="grey", color=yourdfpy.Color(rgba=np.array(
                                    [0.55, 0.55, 0.6, 1.0]))))]

    lengths = [arm.base_height_m] + list(arm.link_lengths_m[: n - 1])
    links = [yourdfpy.Link(name="base_link", visuals=bar(lengths[0]))]
    links += [yourdfpy.Link(name=f"link{k}", visuals=bar(lengths[k] if k > 0 else 0.0)) for k in range(n)]
    links.append(yourdfpy.Link(name="tool"))
    joints = [yourdfpy.Joint(name="base_yaw", type="revolute", parent="base_link", child="link0",
                             origin=make_transform(np.eye(3), [0, 0, arm.base_height_m]), axis=np.array([0, 0, 1.0]),
                             limit=yourdfpy.Limit(effort=10.0, velocity=2.0, lower=float(lo[0]), upper=float(hi[0])))]
    for k in range(1, n):
        at = [0, 0, 0] if k == 1 else [0, 0, arm.link_lengths_m[k - 2]]
        joints.append(yourdfpy.Joint(name=f"pitch{k}", type="revolute", parent=f"link{k - 1}", child=f"link{k}",
                                     origin=make_transform(np.eye(3), at), axis=np.array([-1.0, 0, 0]),
                                     limit=yourdfpy.Limit(effort=10.0, velocity=2.0, lower=float(lo[k]),
                                                          upper=float(hi[k]))))
    end = [0, 0, arm.link_lengths_m[n - 2]] if n > 1 else [0, 0, 0]
    joints.append(yourdfpy.Joint(name="tool_joint", type="fixed", parent=f"link{n - 1}", child="tool",
                                 origin=make_transform(np.eye(3), end)))
    robot = yourdfpy.Robot(name="armtrack_sim_arm", links=links, joints=joints)
    return yourdfpy.URDF(robot=robot, build_scene_graph=False, load_meshes=False)


def sim_tag_mounts(sim: SimSettings) -> dict[str, np.ndarray]:
    """joint name -> (link name, (4, 4) T_link_tag) of every joint tag, exact."""
    check_rigid(sim)
    offsets = tag_pitch_offsets(sim)
    out = {}
    for k, j in enumerate(sim.joints):
        at = [0, 0, 0] if k == 0 else [0, 0, sim.arm.link_lengths_m[k - 1]]
        R = _rot_x(-(sim.arm.tag_tilt_rad - offsets[k])) @ _R_FACE
        out[j.name] = (f"link{k}", make_transform(R, at))
    return out


def sim_T_world_base(sim: SimSettings) -> np.ndarray:
    return make_transform(np.eye(3), sim.arm.base_m)


def sim_arm_spec(sim: SimSettings, urdf: str = URDF_NAME) -> ArmSpec:
    """The scene's `arm` block for the simulated arm (exact mounts and base pose)."""
    return ArmSpec(urdf=urdf, base_link="base_link", tip_link="tool", T_world_base=sim_T_world_base(sim).tolist(),
                   tags={name: ArmTagMount(link=link, T_link_tag=T.tolist())
                         for name, (link, T) in sim_tag_mounts(sim).items()})


def write_sim_urdf(sim: SimSettings, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sim_urdf(sim).write_xml_file(str(path))
    return path


def write_gt_joints(path: str | Path, rows: list[tuple[int, float, np.ndarray]], names: list[str],
                    free_running: bool) -> None:
    """gt_joints.csv: header frame,timestamp_s,joint,angle_rad; one row per frame and URDF joint.
    rows: (frame, timestamp_s, (n_joints,) angles rad)."""
    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["frame", "timestamp_s", "joint", "angle_rad"])
        for f, t, q in rows:
            for name, a in zip(names, q):
                wr.writerow([f, f"{t:.7f}" if free_running else f"{t:.6f}", name, f"{a:.9f}"])


def read_gt_joints(path: str | Path) -> dict[int, dict[str, float]]:
    """frame -> {joint: angle rad} of a gt_joints.csv."""
    out: dict[int, dict[str, float]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(int(row["frame"]), {})[row["joint"]] = float(row["angle_rad"])
    return out

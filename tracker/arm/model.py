"""The arm's kinematic model: a URDF (parsed by yourdfpy, once) reduced to arrays, and the
forward kinematics as pure numpy functions over them.

Only the joints on the paths from ``base_link`` to the links that carry joint tags and to
``tip_link`` are kept, as "nodes" in parent-before-child order; node k's frame is its
joint's child link. Frames: ``T_world_base`` (4, 4) takes base_link's frame to the world
frame; every pose returned here is in the world frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.errors import ConfigError
from tracker.geometry.transforms import cross_matrix, tag_corners_local, transform_points
from tracker.io.scene import ArmSpec, SceneSpec

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2
_KINDS = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC}


@dataclass(frozen=True)
class KinematicChain:
    """joint_names: (n,) the moving joints (the fit's unknowns), lower/upper: (n,) their
    limits (rad or m; +-inf when none). Per node k (K nodes): parent[k] (-1: base_link),
    T_origin[k] (4, 4) the joint's origin in its parent link, axis[k] (3,) unit, in the
    joint frame, kind[k] (FIXED | REVOLUTE | PRISMATIC), var[k] index into q or -1.
    node_of_link: link name -> node index (-1 for base_link). downstream: (n, K) bool,
    node k moves with variable i."""

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    parent: np.ndarray
    T_origin: np.ndarray
    axis: np.ndarray
    kind: np.ndarray
    var: np.ndarray
    node_of_link: dict[str, int]
    downstream: np.ndarray

    def __post_init__(self) -> None:
        # precomputed once for the per-frame kinematics: Rodrigues' cross-product matrices
        # of every axis, the moving nodes, and which point-carrying node moves with which joint
        Kx = cross_matrix(np.asarray(self.axis, dtype=np.float64).reshape(-1, 3))
        object.__setattr__(self, "_skew", Kx)
        object.__setattr__(self, "_skew2", Kx @ Kx)
        object.__setattr__(self, "moving", np.flatnonzero(self.var >= 0))
        # (n, K + 1): column K stands for base_link (node -1), which nothing moves
        object.__setattr__(self, "_down_ext", np.hstack([self.downstream, np.zeros((self.n, 1), bool)]))

    @property
    def n(self) -> int:
        return len(self.joint_names)

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)


def chain_from_urdf(urdf_path: str | Path, base_link: str, links: dict[str, str], where: str = "arm") -> KinematicChain:
    """The sub-tree of the URDF from base_link to every link of `links` (field name ->
    link name, e.g. "arm.tip_link": "tool"). Errors name the field and what was expected."""
    import yourdfpy

    path = Path(urdf_path)
    if not path.is_file():
        raise ConfigError(f"{where}.urdf: file not found: {path}")
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # yourdfpy raises several types (lxml, its own URDFError...)
        raise ConfigError(f"{where}.urdf: {path}: not a readable URDF ({exc})") from None
    joints = urdf.robot.joints
    link_names = [lk.name for lk in urdf.robot.links]
    if base_link not in link_names:
        raise ConfigError(f"{where}.base_link: {base_link!r} is not a link of {path.name} (links: {link_names})")
    by_child = {j.child: j for j in joints}
    nodes: list = []  # yourdfpy joints, parents first
    index: dict[str, int] = {base_link: -1}
    for field, link in links.items():
        if link not in link_names:
            raise ConfigError(f"{field}: {link!r} is not a link of {path.name} (links: {link_names})")
        path_up = []
        cur = link
        while cur not in index:
            j = by_child.get(cur)
            if j is None:
                raise ConfigError(f"{field}: link {link!r} is not below base_link {base_link!r} in {path.name}")
            path_up.append(j)
            cur = j.parent
        for j in reversed(path_up):
            if j.mimic is not None:
                raise ConfigError(f"{where}.urdf: joint {j.name!r} mimics another joint; mimic joints are not "
                                  "supported on the tags' chains")
            if j.type not in _KINDS:
                raise ConfigError(f"{where}.urdf: joint {j.name!r} has type {j.type!r}; expected one of {sorted(_KINDS)}")
            index[j.child] = len(nodes)
            nodes.append(j)
    K = len(nodes)
    kind = np.array([_KINDS[j.type] for j in nodes], dtype=int)
    moving = [k for k in range(K) if kind[k] != FIXED]
    var = np.full(K, -1, dtype=int)
    var[moving] = np.arange(len(moving))
    parent = np.array([index[j.parent] for j in nodes], dtype=int)
    T_origin = np.array([np.eye(4) if j.origin is None else np.asarray(j.origin, float) for j in nodes]).reshape(K, 4, 4)
    axis = np.array([[1.0, 0, 0] if j.axis is None else np.asarray(j.axis, float) for j in nodes]).reshape(K, 3)
    norms = np.linalg.norm(axis, axis=1)
    if np.any(norms[moving] < 1e-9):
        bad = [nodes[k].name for k in moving if norms[k] < 1e-9]
        raise ConfigError(f"{where}.urdf: joints {bad} have a zero axis")
    axis = axis / np.where(norms > 0, norms, 1.0)[:, None]
    lower, upper = [], []
    for k in moving:
        j = nodes[k]
        lim = j.limit
        if j.type == "continuous" or lim is None or lim.lower is None or lim.upper is None:
            lower.append(-np.inf)
            upper.append(np.inf)
        else:
            lower.append(float(lim.lower))
            upper.append(float(lim.upper))
    down = np.zeros((len(moving), K), dtype=bool)
    for i, k0 in enumerate(moving):
        for k in range(K):
            c = k
            while c >= 0 and c != k0:
                c = parent[c]
            down[i, k] = c == k0
    return KinematicChain(tuple(nodes[k].name for k in moving), np.array(lower), np.array(upper), parent, T_origin,
                          axis, kind, var, dict(index), down)


def forward_kinematics(chain: KinematicChain, q: np.ndarray, T_world_base: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q: (n,) -> T_world_node (K, 4, 4) the child link of every node; axes_w (K, 3) and
    origins_w (K, 3) of the joints in the world frame (what the Jacobians need)."""
    K = len(chain.kind)
    T = np.empty((K, 4, 4))
    axes = np.empty((K, 3))
    origins = np.empty((K, 3))
    M = np.eye(4)
    for k in range(K):
        p = chain.parent[k]
        F = (T_world_base if p < 0 else T[p]) @ chain.T_origin[k]
        axes[k] = F[:3, :3] @ chain.axis[k]
        origins[k] = F[:3, 3]
        v = chain.var[k]
        if v < 0:
            T[k] = F
            continue
        a = q[v]
        if chain.kind[k] == REVOLUTE:
            M[:3, :3] = np.sin(a) * chain._skew[k] + (1.0 - np.cos(a)) * chain._skew2[k]
            M[0, 0] += 1.0
            M[1, 1] += 1.0
            M[2, 2] += 1.0
            M[:3, 3] = 0.0
        else:
            M[:3, :3] = np.eye(3)
            M[:3, 3] = chain.axis[k] * a
        T[k] = F @ M
    return T, axes, origins


def link_pose(chain: KinematicChain, T_nodes: np.ndarray, T_world_base: np.ndarray, link: str) -> np.ndarray:
    k = chain.node_of_link[link]
    return T_world_base if k < 0 else T_nodes[k]


def point_jacobian(chain: KinematicChain, axes_w: np.ndarray, origins_w: np.ndarray, points_w: np.ndarray,
                   nodes: np.ndarray) -> np.ndarray:
    """d points_w / d q: (N, 3, n) for points_w (N, 3) fixed on nodes (N,) (-1: base)."""
    mv = chain.moving
    a = axes_w[mv]  # (n, 3)
    d = points_w[:, None, :] - origins_w[mv][None]  # (N, n, 3)
    J = np.empty((len(points_w), 3, chain.n))
    # a x d, written out (np.cross costs more than the rest of the fit step)
    J[:, 0] = a[:, 1] * d[..., 2] - a[:, 2] * d[..., 1]
    J[:, 1] = a[:, 2] * d[..., 0] - a[:, 0] * d[..., 2]
    J[:, 2] = a[:, 0] * d[..., 1] - a[:, 1] * d[..., 0]
    prism = chain.kind[mv] == PRISMATIC
    if prism.any():
        J[:, :, prism] = a[prism].T[None]
    J *= chain._down_ext[:, nodes].T[:, None, :]
    return J


def rotation_jacobian(chain: KinematicChain, axes_w: np.ndarray, node: int) -> np.ndarray:
    """(3, n): the angular velocity of node's frame per unit joint rate (world frame)."""
    J = np.zeros((3, chain.n))
    if node < 0:
        return J
    for i, k in enumerate(np.flatnonzero(chain.var >= 0)):
        if chain.kind[k] == REVOLUTE and chain.downstream[i, node]:
            J[:, i] = axes_w[k]
    return J


@dataclass(frozen=True)
class ArmModel:
    """A chain with the world pose of its base, its tip and its joint tags.

    tags: joint name -> (node, (4, 4) T_link_tag); tag_names (T,) in scene order;
    corners_link (T, 4, 3) each tag's corners in its link's frame (detector order);
    corner_nodes (T*4,) the node each corner is fixed on; tip_node the tip link's node."""

    chain: KinematicChain
    T_world_base: np.ndarray
    tip_link: str
    tip_node: int
    tag_names: tuple[str, ...]
    tag_ids: tuple[int, ...]
    tag_nodes: np.ndarray
    T_link_tags: np.ndarray
    corners_link: np.ndarray
    corner_nodes: np.ndarray
    corners_tag: np.ndarray  # (T, 4, 3) each tag's corners in its own frame

    def tag_poses(self, T_nodes: np.ndarray) -> np.ndarray:
        """(T, 4, 4) T_world_tag of every joint tag."""
        T_links = np.array([self.T_world_base if k < 0 else T_nodes[k] for k in self.tag_nodes])
        return T_links @ self.T_link_tags

    def corners_world(self, T_nodes: np.ndarray) -> np.ndarray:
        """(T*4, 3) every tag corner in the world frame."""
        out = np.empty((len(self.tag_names) * 4, 3))
        for t, k in enumerate(self.tag_nodes):
            T = self.T_world_base if k < 0 else T_nodes[k]
            out[4 * t:4 * t + 4] = transform_points(T, self.corners_link[t])
        return out

    def tip_pose(self, T_nodes: np.ndarray) -> np.ndarray:
        return self.T_world_base if self.tip_node < 0 else T_nodes[self.tip_node]

    def with_mounts(self, T_world_base: np.ndarray, T_link_tags: np.ndarray) -> ArmModel:
        """The same chain with another base pose and tag mounts (calibration)."""
        corners = np.array([transform_points(T, c) for T, c in zip(T_link_tags, self.corners_tag)])
        return ArmModel(self.chain, np.asarray(T_world_base, float), self.tip_link, self.tip_node, self.tag_names,
                        self.tag_ids, self.tag_nodes, np.asarray(T_link_tags, float), corners, self.corner_nodes,
                        self.corners_tag)


def load_arm_model(scene: SceneSpec, arm: ArmSpec | None = None) -> ArmModel:
    """The scene's arm block as an ArmModel (the URDF read once, here)."""
    arm = arm or scene.arm
    if arm is None:
        raise ConfigError("arm: the scene has no 'arm' block (urdf, base_link, tip_link, tags)")
    joints = {j.name: j for j in scene.joints}
    names = [j.name for j in scene.joints if j.name in arm.tags]
    links = {f"arm.tags.{n}.link": arm.tags[n].link for n in names}
    links["arm.tip_link"] = arm.tip_link
    chain = chain_from_urdf(arm.urdf, arm.base_link, links)
    nodes = np.array([chain.node_of_link[arm.tags[n].link] for n in names], dtype=int)
    T_lt = np.array([np.array(arm.tags[n].T_link_tag, float) for n in names]).reshape(-1, 4, 4)
    local = np.array([tag_corners_local(joints[n].size_m) for n in names]).reshape(-1, 4, 3)
    corners = np.array([transform_points(T, c) for T, c in zip(T_lt, local)]).reshape(-1, 4, 3)
    return ArmModel(chain, np.array(arm.T_world_base, float), arm.tip_link, chain.node_of_link[arm.tip_link],
                    tuple(names), tuple(joints[n].tag_id for n in names), nodes, T_lt, corners,
                    np.repeat(nodes, 4), local)


def read_arm_file(path: str | Path) -> ArmSpec:
    """The `arm` block of a JSON file: an arm.json of `armtrack calibrate arm` ({"arm": ...})
    or a scene.json; its urdf resolved against the file's folder."""
    from pydantic import ValidationError

    from tracker.errors import format_validation_error, load_json_file

    path = Path(path)
    doc = load_json_file(path, "arm file")
    if not isinstance(doc, dict) or not isinstance(doc.get("arm"), dict):
        raise ConfigError(f"{path}: expected an object with an 'arm' block")
    try:
        arm = ArmSpec.model_validate(doc["arm"])
    except ValidationError as exc:
        raise ConfigError(format_validation_error(path, exc)) from None
    if not Path(arm.urdf).is_absolute():
        arm = arm.model_copy(update={"urdf": str((path.parent / arm.urdf).resolve())})
    return arm

"""A simulated robot with a known pose accuracy and repeatability (for ISO 9283 reports).

How it produces them: each commanded pose p (joint angles q_c) has a commanded end-effector
position x_c = FK(q_c). The robot reaches, in cycle j, x_c + b_p + e_pj + k u_pj:
- b_p, the accuracy error: `bias_m` long, in a random direction fixed per pose, so the true
  AP of every pose is bias_m (plus the mean of its e_pj, ~repeatability / 60 at 30 cycles);
- e_pj, the repeatability: isotropic, with radii at the quantiles (j + 0.5) / n of the
  Maxwell distribution whose ISO 9283 RP (l_mean + 3 S_l, l Maxwell-distributed:
  l_mean = 2 sqrt(2 / pi) s, S_l = sqrt(3 - 8 / pi) s) is `repeatability_m`, in directions
  spread evenly over the sphere (a Fibonacci lattice, turned at random per pose), in random
  order: stratified, so that 30 cycles realise the stated RP to ~2% (independent draws
  would scatter it by ~9%);
- k u_pj, backlash: `backlash_m` along the direction the pose was approached from (u_pj,
  the unit vector from the pose held before), zero by default.
The joint angles of each cycle are the inverse kinematics of that position from q_c (the
minimum-norm Gauss-Newton correction), so angles and position agree exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import maxwell

from tracker.arm.model import ArmModel, forward_kinematics, point_jacobian

RP_PER_SIGMA = 2 * np.sqrt(2 / np.pi) + 3 * np.sqrt(3 - 8 / np.pi)


@dataclass(frozen=True)
class RobotSpec:
    bias_m: float = 0.5e-3
    repeatability_m: float = 0.05e-3
    backlash_m: float = 0.0
    seed: int = 0


def tip_position(model: ArmModel, q: np.ndarray) -> np.ndarray:
    T, _, _ = forward_kinematics(model.chain, q, model.T_world_base)
    return model.tip_pose(T)[:3, 3].copy()


def inverse_position(model: ArmModel, x: np.ndarray, q0: np.ndarray, tol_m: float = 1e-12) -> np.ndarray:
    """Joint angles near q0 whose tip is at x (m), by minimum-norm Gauss-Newton steps."""
    q = q0.astype(np.float64).copy()
    for _ in range(20):
        T, axes, origins = forward_kinematics(model.chain, q, model.T_world_base)
        p = model.tip_pose(T)[:3, 3]
        r = x - p
        if np.linalg.norm(r) < tol_m:
            return q
        J = point_jacobian(model.chain, axes, origins, p[None], np.array([model.tip_node]))[0]
        q = q + np.linalg.lstsq(J, r, rcond=None)[0]
    raise ValueError(f"inverse kinematics did not reach {x} (residual {np.linalg.norm(r):.3g} m)")


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (3 - np.sqrt(5)) * i
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@dataclass(frozen=True)
class RobotRun:
    """sequence: [(cycle, pose index)] in the order visited; q_attained / x_attained: (cycles,
    poses, n) rad and (cycles, poses, 3) m; x_commanded (poses, 3); bias (poses, 3)."""

    sequence: list[tuple[int, int]]
    q_attained: np.ndarray
    x_attained: np.ndarray
    x_commanded: np.ndarray
    bias_m: np.ndarray
    approach_from: dict[tuple[int, int], int]  # (cycle, pose) -> pose held before (-1: none)


def run_robot(model: ArmModel, q_commanded: np.ndarray, cycles: int, spec: RobotSpec = RobotSpec(),
              reverse_every: int = 0) -> RobotRun:
    """`cycles` passes through the commanded poses (P, n) rad; every `reverse_every`-th cycle
    (if > 0) goes through them backwards, so that they are approached from two directions."""
    rng = np.random.default_rng(spec.seed)
    P = len(q_commanded)
    xc = np.array([tip_position(model, q) for q in q_commanded])
    dirs = rng.normal(size=(P, 3))
    bias = spec.bias_m * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    sigma = spec.repeatability_m / RP_PER_SIGMA
    radii = maxwell.ppf((np.arange(cycles) + 0.5) / cycles) * sigma
    errors = np.empty((P, cycles, 3))
    for p in range(P):
        u = Rotation.random(random_state=rng.integers(1 << 31)).apply(_fibonacci_sphere(cycles))
        errors[p] = rng.permutation(radii)[:, None] * u
    seq = []
    for c in range(cycles):
        order = list(range(P))[::-1] if reverse_every and c % reverse_every == reverse_every - 1 else list(range(P))
        if seq and seq[-1][1] == order[0]:  # never the same pose twice in a row: start with the next one
            order = order[1:] + order[:1]
        seq += [(c, p) for p in order]
    before = {}
    prev = -1
    for c, p in seq:
        before[(c, p)] = prev
        prev = p
    qa = np.empty((cycles, P, q_commanded.shape[1]))
    xa = np.empty((cycles, P, 3))
    for c, p in seq:
        x = xc[p] + bias[p] + errors[p, c]
        b = before[(c, p)]
        if spec.backlash_m and b >= 0:
            d = xc[p] - xc[b]
            x = x + spec.backlash_m * d / np.linalg.norm(d)
        qa[c, p] = inverse_position(model, x, q_commanded[p])
        xa[c, p] = tip_position(model, qa[c, p])
    return RobotRun(seq, qa, xa, xc, bias, before)

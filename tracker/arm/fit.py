"""Joint angles per frame set: every camera's corners of every joint tag, fitted at once
through the forward kinematics.

Residuals: the reprojection error of each observed tag corner (undistorted pixels, the
cameras' projection matrices, as fusion uses them), divided by its pixel noise
(``pixel_sigma_px``, widened by each view's time-alignment noise); plus one weak prior row
per angle, (q - q_previous) / prior_sigma_rad. scipy's least_squares (trf, soft_l1 loss,
joint limits as bounds, analytic Jacobian). The angles' covariance is the inverse of the
Gauss-Newton information at the solution (robust weights included), scaled up by the
residuals' chi-square per degree of freedom when they show more noise than assumed.

A joint tag that fusion did not measure gets its position from the chain ("kinematic"),
with the angles' covariance propagated through the forward kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from tracker.arm.model import ArmModel, forward_kinematics, point_jacobian, rotation_jacobian
from tracker.datatypes import FrameSet, JointEstimate
from tracker.geometry.camera import Camera
from tracker.geometry.transforms import matrix_to_quat_xyzw


@dataclass(frozen=True)
class ArmFitSettings:
    pixel_sigma_px: float = 0.3  # corner noise assumed at least (as fusion's)
    prior_sigma_rad: float = 0.3  # weak prior toward the previous angles
    robust_f_scale: float = 3.0  # soft_l1 turns linear beyond this many sigma
    max_rms_px: float = 3.0  # worse fits are started again from many guesses
    max_position_sigma_m: float = 0.05  # kinematic positions less certain than this are not reported
    n_starts: int = 24  # guesses when there is no previous solution (or it was lost)
    xtol: float = 1e-6  # relative step at which the fit stops (1e-6 of ~1 rad: far below the noise)
    kinematic_joints: bool = False  # True: tags fusion did not measure go into the poses' joints from the chain


@dataclass(frozen=True)
class Observations:
    """One frame set's corners of the model's tags. uv: (N, 2) undistorted pixels;
    Ms: (N, 3, 4) the projection matrix of each corner's camera; corner: (N,) index into
    the model's corners (tag * 4 + corner); sigma_px: (N,) each corner's pixel noise;
    cameras: (N,) camera names; tags_seen: model tag indices with at least one view."""

    uv: np.ndarray
    Ms: np.ndarray
    corner: np.ndarray
    sigma_px: np.ndarray
    cameras: tuple[str, ...]
    tags_seen: tuple[int, ...]


def gather_observations(fs: FrameSet, model: ArmModel, cameras: dict[str, Camera], pixel_sigma_px: float
                        ) -> Observations:
    """Every model tag's corners in every camera of the frame set (a tag seen twice in one
    image is ambiguous and left out, as in fusion). One undistortion call per camera."""
    index = {tid: t for t, tid in enumerate(model.tag_ids)}
    uv, Ms, corner, sig, cams = [], [], [], [], []
    for cam_name in sorted(fs.detections):
        cam = cameras.get(cam_name)
        if cam is None:
            continue
        dets = fs.detections[cam_name]
        ids = [d.tag_id for d in dets]
        mine = [d for d in dets if d.tag_id in index and ids.count(d.tag_id) == 1]
        if not mine:
            continue
        px = cam.undistort_pixels(np.vstack([d.corners_px for d in mine]))
        M = cam.projection_matrix
        for i, d in enumerate(mine):
            t = index[d.tag_id]
            uv.append(px[4 * i:4 * i + 4])
            corner.append(4 * t + np.arange(4))
            s = float(np.hypot(pixel_sigma_px, d.alignment_sigma_px))
            sig += [s] * 4
            Ms += [M] * 4
            cams += [cam_name] * 4
    if not uv:
        return Observations(np.zeros((0, 2)), np.zeros((0, 3, 4)), np.zeros(0, int), np.zeros(0), (), ())
    corner_a = np.concatenate(corner)
    return Observations(np.vstack(uv), np.array(Ms), corner_a, np.array(sig), tuple(cams),
                        tuple(sorted(set((corner_a // 4).tolist()))))


def project_with_jacobian(Ms: np.ndarray, P: np.ndarray, dP: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ms (N, 3, 4), P (N, 3) world points, dP (N, 3, n) -> pixels (N, 2) and d pixels / dq (N, 2, n)."""
    x = np.einsum("nij,nj->ni", Ms[:, :, :3], P) + Ms[:, :, 3]
    z = x[:, 2:3]
    uv = x[:, :2] / z
    A = Ms[:, :2, :3] - uv[:, :, None] * Ms[:, 2:3, :3]  # (N, 2, 3)
    J = np.einsum("nij,njk->nik", A, dP) / z[:, :, None]
    return uv, J


@dataclass(frozen=True)
class ArmFit:
    q: np.ndarray  # (n,) rad (or m for prismatic joints)
    cov: np.ndarray  # (n, n)
    rms_px: float
    n_corners: int
    tags_seen: tuple[int, ...]
    T_nodes: np.ndarray
    axes_w: np.ndarray
    origins_w: np.ndarray


def _soft_l1(r: np.ndarray, f: float) -> tuple[float, np.ndarray]:
    """scipy's soft_l1 cost 0.5 * sum rho(r^2) and the IRLS weights rho'(r^2)."""
    z = (r / f) ** 2
    s = np.sqrt(1.0 + z)
    return float(f * f * np.sum(s - 1.0)), 1.0 / s


def _gauss_newton(evaluate, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, f: float, xtol: float,
                  max_iter: int = 12) -> np.ndarray | None:
    """The same robust problem as scipy's least_squares(loss="soft_l1"), by iteratively
    reweighted Gauss-Newton with step halving; a step that leaves the limits is clipped to
    them. ~5x faster per frame set than least_squares (its set-up and trust-region
    machinery dominate a 4-unknown problem); None when it does not converge (the caller
    then uses least_squares)."""
    x = x0
    c = evaluate(x, True)
    cost, wts = _soft_l1(c["r"], f)
    for _ in range(max_iter):
        J, r = c["J"], c["r"]
        H = (J * wts[:, None]).T @ J
        g = J.T @ (wts * r)
        try:
            dx = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(len(x)), g)
        except np.linalg.LinAlgError:
            return None
        step = 1.0
        for _half in range(6):
            x_new = np.clip(x + step * dx, lo, hi)
            c_new = evaluate(x_new, False)
            cost_new, wts_new = _soft_l1(c_new["r"], f)
            if cost_new <= cost:
                break
            step *= 0.5
        else:
            return x  # no step lowers the cost: at the minimum to numerical precision
        moved = np.abs(x_new - x)
        x, cost, wts = x_new, cost_new, wts_new
        c = evaluate(x, True)
        if np.all(moved <= xtol * (xtol + np.abs(x))):
            return x
    return None


def fit_angles(model: ArmModel, obs: Observations, q_start: np.ndarray, q_prior: np.ndarray | None,
               settings: ArmFitSettings, solver: str = "gn") -> ArmFit:
    """One robust least-squares fit of the joint angles to the observations, from q_start.
    solver "gn": _gauss_newton (falls back to least_squares); "scipy": least_squares."""
    chain = model.chain
    n = chain.n
    w = 1.0 / obs.sigma_px
    nodes = model.corner_nodes[obs.corner]
    local = model.corners_link.reshape(-1, 3)[obs.corner]
    prior_w = 1.0 / settings.prior_sigma_rad
    cache: dict = {}

    def evaluate(q, with_jac: bool):
        key = q.tobytes()
        if cache.get("key") != key:
            T, axes, origins = forward_kinematics(chain, q, model.T_world_base)
            Tn = T[nodes] if base_free else np.where((nodes < 0)[:, None, None], model.T_world_base, T[nodes])
            P = np.einsum("nij,nj->ni", Tn[:, :3, :3], local) + Tn[:, :3, 3]
            x = np.einsum("nij,nj->ni", obs.Ms[:, :, :3], P) + obs.Ms[:, :, 3]
            uv = x[:, :2] / x[:, 2:3]
            r = ((uv - obs.uv) * w[:, None]).reshape(-1)
            if q_prior is not None:
                r = np.concatenate([r, (q - q_prior) * prior_w])
            cache.clear()
            cache.update(key=key, r=r, T=T, axes=axes, origins=origins, P=P, x=x, uv=uv)
        if with_jac and "J" not in cache:
            dP = point_jacobian(chain, cache["axes"], cache["origins"], cache["P"], nodes)
            A = obs.Ms[:, :2, :3] - cache["uv"][:, :, None] * obs.Ms[:, 2:3, :3]  # (N, 2, 3)
            J = np.einsum("nij,njk->nik", A, dP) * (w / cache["x"][:, 2])[:, None, None]
            Jr = J.reshape(-1, n)
            if q_prior is not None:
                Jr = np.vstack([Jr, np.eye(n) * prior_w])
            cache["J"] = Jr
        return cache

    base_free = bool(np.all(nodes >= 0))
    lo, hi = chain.lower, chain.upper
    x0 = np.clip(q_start, lo + 1e-9 * np.isfinite(lo), hi - 1e-9 * np.isfinite(hi))
    f = settings.robust_f_scale
    if solver == "gn":
        x = _gauss_newton(lambda q, j: evaluate(q, j), x0, lo, hi, f, settings.xtol)
    else:
        x = None
    if x is None:  # scipy's trust-region reflective solver: the reference, and the fallback
        x = least_squares(lambda q: evaluate(q, False)["r"], x0, jac=lambda q: evaluate(q, True)["J"],
                          bounds=(lo, hi), method="trf", loss="soft_l1", f_scale=f, x_scale=1.0,
                          xtol=settings.xtol, ftol=1e-10, gtol=1e-10, max_nfev=100).x
    c = evaluate(x, True)
    m = 2 * len(obs.uv)
    r_data = c["r"][:m]
    J = c["J"]
    # robust (soft_l1) weights of each row, so an outlier does not shrink the covariance
    z = (c["r"] / settings.robust_f_scale) ** 2
    rw = 1.0 / np.sqrt(np.sqrt(1.0 + z))
    info = (J * rw[:, None] ** 2).T @ J
    dof = max(m - n, 1)
    chi2 = float(np.sum((r_data * rw[:m]) ** 2)) / dof
    try:
        cov = np.linalg.inv(info) * max(1.0, chi2)
    except np.linalg.LinAlgError:
        cov = np.full((n, n), np.inf)
    rms = float(np.sqrt(np.mean((r_data / np.repeat(w, 2)) ** 2))) if m else float("nan")
    return ArmFit(x, cov, rms, len(obs.uv), obs.tags_seen, c["T"], c["axes"], c["origins"])


def _starts(chain, n: int, rng: np.random.Generator) -> np.ndarray:
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    return np.vstack([(lo + hi) / 2, lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(n - 1, chain.n))])


def _f(x: float) -> float:
    return float(f"{x:.6g}")


class ArmFitter:
    """Fits the joint angles of one frame set after another (each starts from the last)."""

    def __init__(self, model: ArmModel, cameras: dict[str, Camera], settings: ArmFitSettings = ArmFitSettings()):
        self.model = model
        self.cameras = cameras
        self.settings = settings
        self.q_prev: np.ndarray | None = None
        self.last: ArmFit | None = None

    def fit_frameset(self, fs: FrameSet) -> ArmFit | None:
        obs = gather_observations(fs, self.model, self.cameras, self.settings.pixel_sigma_px)
        if len(obs.uv) < 2:  # nothing of the arm seen: nothing measured
            return None
        fit = None
        if self.q_prev is not None:
            fit = fit_angles(self.model, obs, self.q_prev, self.q_prev, self.settings)
        if fit is None or not fit.rms_px <= self.settings.max_rms_px:
            rng = np.random.default_rng(0)
            tries = [fit_angles(self.model, obs, q0, None, self.settings)
                     for q0 in _starts(self.model.chain, self.settings.n_starts, rng)]
            best = min(tries, key=lambda f: f.rms_px if np.isfinite(f.rms_px) else np.inf)
            if fit is None or best.rms_px < fit.rms_px:
                # the prior-free fit, refined once more with its own result as a (harmless) prior
                fit = fit_angles(self.model, obs, best.q, best.q, self.settings)
        self.q_prev = fit.q.copy()
        self.last = fit
        return fit

    def fit(self, fs: FrameSet, estimates: list[JointEstimate]) -> tuple[dict | None, list[JointEstimate]]:
        """The poses' `arm` block (plain floats and lists) and the kinematic estimates of the
        arm's joint tags that fusion did not measure."""
        fit = self.fit_frameset(fs)
        if fit is None:
            return None, []
        measured = {e.name for e in estimates}
        P, C = tag_position_covariances(self.model, fit)
        missing = [t for t, name in enumerate(self.model.tag_names) if name not in measured]
        filled = (kinematic_estimates(self.model, fit, self.settings, P, C, missing)
                  if missing and self.settings.kinematic_joints else [])
        return arm_block(self.model, fit, P, C), filled


def tag_position_covariances(model: ArmModel, fit: ArmFit) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) positions and (T, 3, 3) covariances, m^2, of every tag centre from the chain."""
    P = model.tag_poses(fit.T_nodes)[:, :3, 3]
    J = point_jacobian(model.chain, fit.axes_w, fit.origins_w, P, model.tag_nodes)
    return P, np.einsum("tin,nm,tjm->tij", J, fit.cov, J)


def kinematic_estimates(model: ArmModel, fit: ArmFit, settings: ArmFitSettings, P: np.ndarray, C: np.ndarray,
                        tags: list[int]) -> list[JointEstimate]:
    """The chain's estimates of the given tags (indices into model.tag_names); P, C from
    tag_position_covariances. A tag less certain than max_position_sigma_m is left out."""
    poses = model.tag_poses(fit.T_nodes)
    out = []
    for t in tags:
        name = model.tag_names[t]
        ev = np.linalg.eigvalsh(C[t])
        if not np.all(np.isfinite(ev)) or np.sqrt(max(ev.max(), 0.0)) > settings.max_position_sigma_m:
            continue
        out.append(JointEstimate(name, model.tag_ids[t], P[t], (), fit.rms_px, "kinematic", C[t],
                                 matrix_to_quat_xyzw(poses[t][:3, :3])))
    return out


def arm_block(model: ArmModel, fit: ArmFit, P: np.ndarray, C: np.ndarray) -> dict:
    """The poses' extra key `arm`, as plain Python numbers and lists (JSON as it is); P, C:
    the tags' positions and covariances from tag_position_covariances."""
    names = model.chain.joint_names
    std = np.sqrt(np.clip(np.diag(fit.cov), 0, None))
    T_tip = model.tip_pose(fit.T_nodes)
    tip_node = model.tip_node
    J_tip = point_jacobian(model.chain, fit.axes_w, fit.origins_w, T_tip[None, :3, 3], np.array([tip_node]))[0]
    C_tip = J_tip @ fit.cov @ J_tip.T
    J_rot = rotation_jacobian(model.chain, fit.axes_w, tip_node)
    C_rot = J_rot @ fit.cov @ J_rot.T
    return {
        "joint_angles_rad": {n: round(float(v), 7) for n, v in zip(names, fit.q)},
        "joint_std_rad": {n: _f(v) for n, v in zip(names, std)},
        "rms_px": round(fit.rms_px, 4),
        "corners": int(fit.n_corners),
        "tags_seen": [model.tag_names[t] for t in fit.tags_seen],
        "end_effector": {
            "link": model.tip_link,
            "position_m": [round(float(v), 7) for v in T_tip[:3, 3]],
            "orientation_xyzw": [round(float(v), 6) for v in matrix_to_quat_xyzw(T_tip[:3, :3])],
            "covariance_m2": [[_f(v) for v in row] for row in C_tip],
            "orientation_std_rad": [_f(v) for v in np.sqrt(np.clip(np.diag(C_rot), 0, None))],
        },
        "tags": {name: {"position_m": [round(float(v), 7) for v in P[t]],
                        "std_m": [_f(v) for v in np.sqrt(np.clip(np.diag(C[t]), 0, None))]}
                 for t, name in enumerate(model.tag_names)},
    }


def arm_fitter_for(scene, cameras: dict[str, Camera], pixel_sigma_px: float = 0.3,
                   max_position_sigma_m: float = 0.05) -> ArmFitter | None:
    """The fitter of a scene with an `arm` block (its URDF read here, once), else None."""
    if getattr(scene, "arm", None) is None:
        return None
    from tracker.arm.model import load_arm_model

    arm = scene.arm
    return ArmFitter(load_arm_model(scene), cameras,
                     ArmFitSettings(pixel_sigma_px=pixel_sigma_px, prior_sigma_rad=arm.prior_sigma_rad,
                                    max_rms_px=arm.max_rms_px, max_position_sigma_m=max_position_sigma_m,
                                    kinematic_joints=getattr(arm, "kinematic_joints", False)))

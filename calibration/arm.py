"""`armtrack calibrate arm`: the arm's base pose in the world and every joint tag's mount
on its link (optionally the joints' zero offsets), from a recorded motion, by least squares
over all frames at once.

Unknowns, as corrections to the scene's nominal `arm` block: the base pose (rotation
vector and translation, 6), each tag's T_link_tag (6 each), and either
- the joint angles of every frame set (no encoder readings), or
- with encoder readings (`--joints`, CSV frame,timestamp_s,joint,angle_rad, interpolated
  to each frame set's instant): nothing per frame, and with `--zero-offsets` one constant
  offset per joint (true angle = reading + offset).
Residuals: every camera's tag corners (undistorted px / pixel sigma, soft_l1), plus weak
priors toward the nominal block (5 cm, 0.2 rad), which only decide directions the data
cannot see. Without encoders the zero of every joint is defined only by the mounts and
the base, so the base's turn about a first revolute axis, and the last link's tags'
turn about the last axis, cannot be told from the angles: they keep their nominal values
and the report names them (their standard deviation is then the prior's).
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from tracker.arm.fit import ArmFitter, gather_observations
from tracker.arm.model import ArmModel, forward_kinematics, load_arm_model
from tracker.datatypes import FrameSet
from tracker.errors import DataError
from tracker.geometry.camera import Camera
from tracker.geometry.transforms import (
    make_transform,
    rotation_angle_deg,
    rotvec_to_matrix,
)
from tracker.io.scene import ArmSpec, ArmTagMount, SceneSpec

log = logging.getLogger("armtrack.calibration")

PRIOR_T_M = 0.05
PRIOR_R_RAD = 0.2


@dataclass
class ArmCalibration:
    T_world_base: np.ndarray  # (4, 4)
    T_link_tags: dict[str, np.ndarray]  # joint name -> (4, 4)
    zero_offsets_rad: dict[str, float]
    std: dict[str, dict]  # "base" | tag name | "zero_offsets" -> {"position_mm": (3,), "rotation_deg": (3,)} ...
    rms_px: float
    frame_sets: int
    corners: int
    per_tag_rms_px: dict[str, float] = field(default_factory=dict)
    unobservable: list[str] = field(default_factory=list)
    nominal_change: dict[str, dict] = field(default_factory=dict)

    def report_lines(self) -> list[str]:
        out = [f"arm calibration: {self.frame_sets} frame sets, {self.corners} tag corners, "
               f"RMS reprojection {self.rms_px:.3f} px"]
        b = self.std["base"]
        out.append(f"  base: position std (mm) {_v(b['position_mm'])}, rotation std (deg) {_v(b['rotation_deg'])}; "
                   f"moved {self.nominal_change['base']['position_mm']:.2f} mm, "
                   f"{self.nominal_change['base']['rotation_deg']:.3f} deg from the nominal")
        for name in self.T_link_tags:
            s = self.std[name]
            out.append(f"  {name}: RMS {self.per_tag_rms_px.get(name, float('nan')):.3f} px; mount position std (mm) "
                       f"{_v(s['position_mm'])}, rotation std (deg) {_v(s['rotation_deg'])}; moved "
                       f"{self.nominal_change[name]['position_mm']:.2f} mm, "
                       f"{self.nominal_change[name]['rotation_deg']:.3f} deg from the nominal")
        for j, v in self.zero_offsets_rad.items():
            out.append(f"  zero offset {j}: {np.degrees(v):.4f} deg (std {self.std['zero_offsets'][j]:.4f} deg)")
        for u in self.unobservable:
            out.append(f"  not observable from this motion, kept at the nominal: {u}")
        return out


def _v(a) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in a) + ")"


def read_joint_readings(path: str | Path, joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Encoder readings CSV (header frame,timestamp_s,joint,angle_rad) -> times (M,) s and
    angles (M, n) rad, for the chain's joints (each must be present at every time)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: joint readings file not found")
    rows: dict[float, dict[str, float]] = {}
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        need = {"timestamp_s", "joint", "angle_rad"}
        if rd.fieldnames is None or not need <= set(rd.fieldnames):
            raise DataError(f"{path}: expected the header frame,timestamp_s,joint,angle_rad, got {rd.fieldnames}")
        for i, row in enumerate(rd, 2):
            try:
                rows.setdefault(float(row["timestamp_s"]), {})[row["joint"]] = float(row["angle_rad"])
            except ValueError:
                raise DataError(f"{path}: line {i}: timestamp_s and angle_rad must be numbers") from None
    times = np.array(sorted(rows))
    missing = sorted({j for j in joints for t in times if j not in rows[t]})
    if missing:
        raise DataError(f"{path}: joints {missing} of the URDF chain are missing at some times "
                        f"(the chain's joints: {list(joints)})")
    return times, np.array([[rows[t][j] for j in joints] for t in times])


def _pose(T0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """T0 corrected by p = (rotation vector (3), translation (3)): R = exp(r) R0, t = t0 + dt."""
    return make_transform(rotvec_to_matrix(p[:3]) @ T0[:3, :3], T0[:3, 3] + p[3:6])


def calibrate_arm(frame_sets: list[FrameSet], model: ArmModel, cameras: dict[str, Camera],
                  readings: tuple[np.ndarray, np.ndarray] | None = None, zero_offsets: bool = False,
                  pixel_sigma_px: float = 0.3, progress: bool = True) -> ArmCalibration:
    """Least squares over all frame sets (see the module docstring). model: the nominal arm."""
    chain = model.chain
    n, nT = chain.n, len(model.tag_names)
    obs_all = [(fs, gather_observations(fs, model, cameras, pixel_sigma_px)) for fs in frame_sets]
    obs_all = [(fs, o) for fs, o in obs_all if len(o.uv) >= 8]
    if len(obs_all) < 5:
        raise DataError(f"arm calibration: only {len(obs_all)} frame sets see two or more arm tags' corners; "
                        "record a motion in which the cameras see the joint tags")
    F = len(obs_all)
    if readings is not None:
        t_r, q_r = readings
        ts = np.array([fs.timestamp for fs, _ in obs_all])
        if ts.min() < t_r[0] - 1e-6 or ts.max() > t_r[-1] + 1e-6:
            raise DataError(f"joint readings cover {t_r[0]:.3f}..{t_r[-1]:.3f} s but the frame sets span "
                            f"{ts.min():.3f}..{ts.max():.3f} s")
        q_enc = np.column_stack([np.interp(ts, t_r, q_r[:, i]) for i in range(n)])
        q_free = None
    else:
        q_enc = None
        fitter = ArmFitter(model, cameras)
        q_free = np.array([fitter.fit_frameset(fs).q for fs, _ in obs_all])
    n_off = n if (readings is not None and zero_offsets) else 0
    n_pose = 6 + 6 * nT
    n_q = 0 if q_free is None else F * n
    # stacked observations, frame by frame
    uv = np.vstack([o.uv for _, o in obs_all])
    Ms = np.concatenate([o.Ms for _, o in obs_all])
    w = 1.0 / np.concatenate([o.sigma_px for _, o in obs_all])
    corner = np.concatenate([o.corner for _, o in obs_all])
    frame_of = np.concatenate([np.full(len(o.uv), f) for f, (_, o) in enumerate(obs_all)])
    tag_of = corner // 4
    corners_tag = model.corners_tag.reshape(-1, 3)[corner]
    T_lt0 = model.T_link_tags
    prior_scale = np.tile(np.r_[[PRIOR_R_RAD] * 3, [PRIOR_T_M] * 3], 1 + nT)

    def unpack(p):
        base = _pose(model.T_world_base, p[:6])
        mounts = np.array([_pose(T_lt0[t], p[6 + 6 * t:12 + 6 * t]) for t in range(nT)])
        off = p[n_pose:n_pose + n_off] if n_off else np.zeros(n)
        q = (q_enc + off) if q_free is None else p[n_pose + n_off:].reshape(F, n)
        return base, mounts, off, q

    def residuals(p):
        base, mounts, _, q = unpack(p)
        P = np.empty((len(uv), 3))
        for f in range(F):
            T, _, _ = forward_kinematics(chain, q[f], base)
            sel = frame_of == f
            tags = tag_of[sel]
            nodes = model.tag_nodes[tags]
            T_links = np.where((nodes < 0)[:, None, None], base, T[np.maximum(nodes, 0)])
            T_wt = T_links @ mounts[tags]
            P[sel] = np.einsum("nij,nj->ni", T_wt[:, :3, :3], corners_tag[sel]) + T_wt[:, :3, 3]
        x = np.einsum("nij,nj->ni", Ms[:, :, :3], P) + Ms[:, :, 3]
        r = ((x[:, :2] / x[:, 2:3] - uv) * w[:, None]).reshape(-1)
        return np.concatenate([r, p[:n_pose] / prior_scale])

    p0 = np.zeros(n_pose + n_off + n_q)
    if q_free is not None:
        p0[n_pose + n_off:] = q_free.reshape(-1)
    m_rows = 2 * len(uv) + n_pose
    sparsity = None
    if q_free is not None:  # each frame's angles touch only that frame's rows
        S = lil_matrix((m_rows, len(p0)), dtype=int)
        S[:, :n_pose + n_off] = 1
        rows = np.repeat(np.arange(len(uv)), 2) * 2 + np.tile([0, 1], len(uv))
        for f in range(F):
            r_f = rows[np.repeat(frame_of == f, 2)]
            for i in range(n):
                S[r_f, n_pose + n_off + f * n + i] = 1
        S[2 * len(uv):, n_pose + n_off:] = 0
        sparsity = S
    lo = np.full(len(p0), -np.inf)
    hi = np.full(len(p0), np.inf)
    if q_free is not None:
        lo[n_pose + n_off:] = np.tile(chain.lower, F)
        hi[n_pose + n_off:] = np.tile(chain.upper, F)
        p0[n_pose + n_off:] = np.clip(p0[n_pose + n_off:], lo[n_pose + n_off:] + 1e-9, hi[n_pose + n_off:] - 1e-9)
    res = least_squares(residuals, p0, jac="2-point", jac_sparsity=sparsity, bounds=(lo, hi), method="trf",
                        loss="soft_l1", f_scale=3.0, x_scale="jac", xtol=1e-10, ftol=1e-10, max_nfev=200,
                        verbose=2 if progress else 0)
    base, mounts, off, _q = unpack(res.x)
    r = residuals(res.x)[: 2 * len(uv)] / np.repeat(w, 2)
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else res.jac
    dof = max(2 * len(uv) - len(p0), 1)
    chi2 = float(np.sum((r * np.repeat(w, 2)) ** 2)) / dof
    cov = np.linalg.pinv(J.T @ J) * max(chi2, 1.0)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))

    def pose_std(i0):
        return {"rotation_deg": np.degrees(sd[i0:i0 + 3]).tolist(), "position_mm": (sd[i0 + 3:i0 + 6] * 1e3).tolist()}

    std = {"base": pose_std(0)}
    for t, name in enumerate(model.tag_names):
        std[name] = pose_std(6 + 6 * t)
    std["zero_offsets"] = {j: float(np.degrees(sd[n_pose + i])) for i, j in enumerate(chain.joint_names)} if n_off else {}
    unobs = []
    for k, s in std.items():
        if k == "zero_offsets":
            continue
        rot = [a for a, v in zip("xyz", s["rotation_deg"]) if v > 0.25 * np.degrees(PRIOR_R_RAD)]
        pos = [a for a, v in zip("xyz", s["position_mm"]) if v > 0.25 * PRIOR_T_M * 1e3]
        what = (["rotation about " + "/".join(rot)] if rot else []) + (["position along " + "/".join(pos)] if pos else [])
        if what:
            unobs.append(f"{'base' if k == 'base' else k + ' mount'} {' and '.join(what)} "
                         f"({'world' if k == 'base' else 'its link' + chr(39) + 's'} axes)")
    change = {"base": {"position_mm": float(np.linalg.norm(base[:3, 3] - model.T_world_base[:3, 3]) * 1e3),
                       "rotation_deg": rotation_angle_deg(base[:3, :3], model.T_world_base[:3, :3])}}
    per_tag = {}
    for t, name in enumerate(model.tag_names):
        change[name] = {"position_mm": float(np.linalg.norm(mounts[t][:3, 3] - T_lt0[t][:3, 3]) * 1e3),
                        "rotation_deg": rotation_angle_deg(mounts[t][:3, :3], T_lt0[t][:3, :3])}
        rr = r.reshape(-1, 2)[tag_of == t]
        if len(rr):
            per_tag[name] = float(np.sqrt(np.mean(rr ** 2)))
    return ArmCalibration(base, {name: mounts[t] for t, name in enumerate(model.tag_names)},
                          {j: float(off[i]) for i, j in enumerate(chain.joint_names)} if n_off else {},
                          std, float(np.sqrt(np.mean(r ** 2))), F, len(uv), per_tag, unobs, change)


def calibrated_arm_spec(arm: ArmSpec, cal: ArmCalibration) -> ArmSpec:
    return arm.model_copy(update={
        "T_world_base": cal.T_world_base.tolist(),
        "tags": {**arm.tags, **{n: ArmTagMount(link=arm.tags[n].link, T_link_tag=T.tolist())
                                for n, T in cal.T_link_tags.items()}}})


def write_arm_calibration(path: str | Path, arm: ArmSpec, cal: ArmCalibration) -> list[Path]:
    """arm.json: {"arm": the calibrated block (scene.json's `arm`), "std": uncertainties,
    "zero_offsets_rad", "fit": the fit's figures}; and the report beside it (.md)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = calibrated_arm_spec(arm, cal)
    if Path(spec.urdf).is_absolute():  # written relative to arm.json, as scene.json's paths are
        import os

        spec = spec.model_copy(update={"urdf": os.path.relpath(spec.urdf, path.parent.resolve())})
    doc = {"arm": spec.model_dump(), "std": cal.std, "zero_offsets_rad": cal.zero_offsets_rad,
           "fit": {"rms_px": cal.rms_px, "frame_sets": cal.frame_sets, "corners": cal.corners,
                   "per_tag_rms_px": cal.per_tag_rms_px, "unobservable": cal.unobservable,
                   "change_from_nominal": cal.nominal_change}}
    path.write_text(json.dumps(doc, indent=2) + "\n")
    rep = path.with_suffix(".report.md")
    rep.write_text("# Arm calibration\n\n" + "\n".join(f"- {line.strip()}" for line in cal.report_lines()) + "\n")
    return [path, rep]


def frame_sets_of_dataset(dataset: str | Path, rig, scene: SceneSpec, max_frames: int | None = None,
                          progress: bool = True) -> list[FrameSet]:
    """Every frame set of a data set (time-aligned when it has timestamps.csv files)."""
    from tracker.align.timeline import align_sequence
    from tracker.offline.track import dataset_sources, dataset_timestamps, detect_timelines

    dataset = Path(dataset)
    cams = [c for c in scene.cameras if c in rig.cameras]
    sources = dataset_sources(dataset, cams)
    timestamps = dataset_timestamps(dataset, sources)
    timelines = detect_timelines(rig, scene, sources, timestamps, scene.fps, max_frames=max_frames, progress=progress)
    if not timelines:
        raise DataError(f"{dataset}: no frames with joint tags")
    ref = next(c for c in rig.names if c in timelines)
    return [fs for fs, _ in align_sequence(timelines, [j.tag_id for j in scene.joints], ref)]


def calibrate_arm_dataset(dataset: str | Path, rig, scene: SceneSpec, readings_path: str | Path | None = None,
                          zero_offsets: bool = False, max_frames: int | None = None,
                          progress: bool = True) -> ArmCalibration:
    if scene.arm is None:
        raise DataError(f"{dataset}/scene.json: no 'arm' block; give the URDF, base_link, tip_link and each tag's "
                        "link with a nominal T_link_tag (the calibration corrects them)")
    model = load_arm_model(scene)
    fss = frame_sets_of_dataset(dataset, rig, scene, max_frames, progress)
    readings = read_joint_readings(readings_path, model.chain.joint_names) if readings_path else None
    return calibrate_arm(fss, model, rig.cameras, readings, zero_offsets, progress=progress)

"""Robot accuracy per ISO 9283: pose accuracy (AP) and pose repeatability (RP) of the end
effector at each commanded pose over its cycles, multi-directional pose accuracy variation
(vAP), and the measured joint angles against encoder readings. Pure computation over
PosesFrame lists (with the `arm` key) plus file readers and the document writers.

Definitions (ISO 9283:1998, 7.2.1, 7.2.2, 7.2.3):
- attained position of cycle j: x_j, the mean of the measured positions in its hold;
- AP = |x_mean - x_commanded|, with its components AP_x, AP_y, AP_z (x_mean - x_c);
- RP = l_mean + 3 S_l, l_j = |x_j - x_mean|, S_l = sqrt(sum (l_j - l_mean)^2 / (n - 1));
- vAP = the largest distance between the mean attained positions of two approach
  directions (cycles labelled by `approach`, else by the pose held before);
- orientation, where the command fixes it (joint angles, or orientation_xyzw): APa, APb,
  APc = the mean of each cycle's deviation angles about the commanded tool axes, and
  RPa, RPb, RPc = +-3 S of them (each cycle's orientation: the mean rotation of its hold).
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker.errors import DataError, length_scale, load_yaml_file
from tracker.io.poses import PosesFrame

log = logging.getLogger("armtrack.report")


@dataclass(frozen=True)
class CommandedPose:
    """name; position_m (3,) commanded end-effector position (or from joint_angles_rad
    through the arm's kinematics); holds: one (t0, t1) s interval per cycle; approach: one
    label per hold (None: derived)."""

    name: str
    position_m: np.ndarray | None
    joint_angles_rad: dict[str, float] | None
    holds: list[tuple[float, float]]
    approach: list[str | None]
    orientation_xyzw: np.ndarray | None = None  # commanded orientation (Cartesian commands), optional


def frame_clock(poses: list[PosesFrame]) -> tuple[np.ndarray, np.ndarray]:
    """(frames, timestamps s) of the poses in time order, what `frames:` holds are read against:
    the data set's frame numbers (source_frame) where every pose has one and they rise with
    time, else the frame-set counter (a looped live source repeats its frame numbers)."""
    ps = sorted(poses, key=lambda p: p.timestamp)
    src = [p.source_frame for p in ps]
    numbered = all(f is not None for f in src) and all(b > a for a, b in zip(src, src[1:]))
    frames = src if numbered else [p.frame for p in ps]
    return np.array(frames, dtype=np.float64), np.array([p.timestamp for p in ps], dtype=np.float64)


def read_commanded(path: str | Path, clock: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[list[CommandedPose], float]:
    """YAML: {units: m | mm, settle_s: 0, poses: [{name, position_m: [x, y, z] | joint_angles_rad: {joint: rad},
    holds: [[t0, t1], ...] (s) | frames: [[f0, f1], ...], approach: [label, ...]}]} -> (poses, settle_s).
    clock: frame_clock(poses), which turns frame holds into the poses' timestamps (a hold
    outside the frames measured has no measurement)."""
    path = Path(path)
    d = load_yaml_file(path, "commanded poses file", DataError)
    if not isinstance(d, dict) or not isinstance(d.get("poses"), list) or not d["poses"]:
        raise DataError(f"{path}: expected 'poses:' with a list of commanded poses")
    scale = length_scale(d, path)
    settle = float(d.get("settle_s", 0.0))
    out = []
    for i, p in enumerate(d["poses"]):
        where = f"{path}: poses[{i}]"
        if not isinstance(p, dict):
            raise DataError(f"{where}: expected a mapping with name, position_m or joint_angles_rad, and holds")
        name = str(p.get("name", f"P{i + 1}"))
        pos = q = None
        if "position_m" in p:
            pos = np.array(p["position_m"], dtype=np.float64).reshape(-1) * scale
            if pos.shape != (3,):
                raise DataError(f"{where}.position_m: expected [x, y, z], got {p['position_m']}")
        elif isinstance(p.get("joint_angles_rad"), dict):
            q = {str(k): float(v) for k, v in p["joint_angles_rad"].items()}
        else:
            raise DataError(f"{where}: give position_m: [x, y, z] or joint_angles_rad: {{joint: angle}}")
        if "holds" in p:
            holds = [(float(a), float(b)) for a, b in p["holds"]]
        elif "frames" in p:
            if clock is None or not len(clock[0]):
                raise DataError(f"{where}.frames: no poses to read frame numbers against; give holds in seconds")
            frames, times = clock
            holds = [(float(np.interp(a, frames, times)), float(np.interp(b, frames, times)))
                     for a, b in p["frames"] if frames[0] <= b and a <= frames[-1]]
        else:
            raise DataError(f"{where}: holds: [[t0, t1], ...] (seconds, one per cycle) or frames: [[f0, f1], ...]")
        if not holds and "frames" in p:
            raise DataError(f"{where}.frames: no hold within the poses' frames {clock[0][0]:.0f}..{clock[0][-1]:.0f}")
        if not holds or any(b < a for a, b in holds):
            raise DataError(f"{where}.holds: expected intervals [t0, t1] with t0 <= t1")
        appr = p.get("approach") or [None] * len(holds)
        if len(appr) != len(holds):
            raise DataError(f"{where}.approach: expected one label per hold ({len(holds)}), got {len(appr)}")
        quat = None
        if "orientation_xyzw" in p:
            quat = np.array(p["orientation_xyzw"], dtype=np.float64).reshape(-1)
            if quat.shape != (4,) or not 0.99 < np.linalg.norm(quat) < 1.01:
                raise DataError(f"{where}.orientation_xyzw: expected a unit quaternion [x, y, z, w]")
        out.append(CommandedPose(name, pos, q, holds, [None if a is None else str(a) for a in appr], quat))
    return out, settle


def end_effector_series(poses: list[PosesFrame], source: str = "end_effector"
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(times (N,) s, positions (N, 3) m, orientations (N, 4) xyzw or None): the arm block's
    end effector, or a joint tag's measured position (source = its name; no orientation)."""
    t, x, o = [], [], []
    for p in poses:
        if source == "end_effector":
            if p.arm is not None:
                t.append(p.timestamp)
                x.append(p.arm.end_effector.position_m)
                o.append(p.arm.end_effector.orientation_xyzw)
        else:
            j = next((j for j in p.joints if j.name == source), None)
            if j is not None:
                t.append(p.timestamp)
                x.append(j.position_m)
    return np.array(t), np.array(x).reshape(-1, 3), (np.array(o).reshape(-1, 4) if o else None)


@dataclass
class PoseResult:
    name: str
    commanded_m: np.ndarray
    attained_m: np.ndarray  # (n, 3) per cycle
    approach: list[str]
    hold_jitter_m: np.ndarray  # (n,) std of the samples within each hold (the instrument's noise floor)
    stats: dict = field(default_factory=dict)
    commanded_R: np.ndarray | None = None  # (3, 3)
    attained_R: np.ndarray | None = None  # (n, 3, 3) per cycle


def pose_statistics(commanded: np.ndarray, attained: np.ndarray, approach: list[str]) -> dict:
    """ISO 9283 AP, RP and vAP of one pose. commanded (3,) m; attained (n, 3) m, one per cycle."""
    n = len(attained)
    mean = attained.mean(axis=0)
    dist = np.linalg.norm(attained - mean, axis=1)  # l_j
    s_l = float(np.sqrt(np.sum((dist - dist.mean()) ** 2) / (n - 1))) if n > 1 else float("nan")
    groups = {a: attained[[i for i, b in enumerate(approach) if b == a]].mean(axis=0) for a in sorted(set(approach))}
    names = list(groups)
    v = [float(np.linalg.norm(groups[a] - groups[b])) for i, a in enumerate(names) for b in names[i + 1:]]
    return {
        "cycles": n,
        "AP_mm": float(np.linalg.norm(mean - commanded) * 1e3),
        "AP_xyz_mm": ((mean - commanded) * 1e3).tolist(),
        "RP_mm": float((dist.mean() + 3 * s_l) * 1e3),
        "l_mean_mm": float(dist.mean() * 1e3),
        "S_l_mm": s_l * 1e3,
        "vAP_mm": max(v) * 1e3 if v else None,
        "approach_directions": len(names),
        "mean_attained_m": mean.tolist(),
        "commanded_m": commanded.tolist(),
    }


def orientation_statistics(R_c: np.ndarray, R: np.ndarray) -> dict:
    """ISO 9283 orientation AP (APa, APb, APc) and RP (+-3 S_a, S_b, S_c), degrees: the
    angles a, b, c of each cycle's deviation R_c^T R_j about the commanded tool axes x, y, z
    (its rotation vector; small angles)."""
    from scipy.spatial.transform import Rotation

    d = np.degrees(Rotation.from_matrix(np.einsum("ji,njk->nik", R_c, R)).as_rotvec())
    return {"AP_abc_deg": d.mean(axis=0).tolist(), "RP_abc_deg": (3 * d.std(axis=0, ddof=1)).tolist()}


def analyse_poses(poses: list[PosesFrame], commanded: list[CommandedPose], settle_s: float = 0.0,
                  source: str = "end_effector", model=None) -> list[PoseResult]:
    """Every commanded pose's cycles, from the measured positions in its holds. model: an
    ArmModel, needed for poses commanded in joint angles."""
    from scipy.spatial.transform import Rotation

    t, x, quats = end_effector_series(poses, source)
    if len(t) == 0:
        raise DataError("report: no measured end-effector positions in the poses (no 'arm' key: give the scene an arm "
                        "block, or choose a joint tag with --iso-point)")
    # the pose held before each hold, for approach directions not given
    order = sorted((h[0], k) for k, cp in enumerate(commanded) for h in cp.holds)
    before = {}
    for (t0, k), (_, k_prev) in zip(order[1:], order[:-1]):
        before[(k, t0)] = commanded[k_prev].name
    out = []
    for k, cp in enumerate(commanded):
        if cp.position_m is not None:
            xc = cp.position_m
            Rc = None if cp.orientation_xyzw is None else Rotation.from_quat(cp.orientation_xyzw).as_matrix()
        else:
            xc, Rc = _commanded_from_joints(cp, model)
        att, jit, appr, rots = [], [], [], []
        for (t0, t1), a in zip(cp.holds, cp.approach):
            sel = (t >= t0 + settle_s) & (t <= t1)
            if not sel.any():
                continue
            att.append(x[sel].mean(axis=0))
            if quats is not None:
                rots.append(Rotation.from_quat(quats[sel]).mean().as_matrix())
            jit.append(float(np.sqrt(x[sel].var(axis=0).sum())) if sel.sum() > 1 else float("nan"))
            appr.append(a if a is not None else f"from {before.get((k, t0), 'start')}")
        if len(att) < 2:
            raise DataError(f"commanded pose {cp.name}: {len(att)} cycles have measurements in their holds; "
                            "at least 2 are needed (check that the hold times match the poses' timestamps)")
        A = np.array(att)
        stats = pose_statistics(xc, A, appr)
        R_att = np.array(rots) if rots and Rc is not None else None
        if R_att is not None:
            stats.update(orientation_statistics(Rc, R_att))
        out.append(PoseResult(cp.name, xc, A, appr, np.array(jit), stats, Rc, R_att))
    return out


def _commanded_from_joints(cp: CommandedPose, model) -> tuple[np.ndarray, np.ndarray]:
    from tracker.arm.model import forward_kinematics

    if model is None:
        raise DataError(f"commanded pose {cp.name}: given in joint angles; the arm's URDF is needed (--arm)")
    missing = [j for j in model.chain.joint_names if j not in cp.joint_angles_rad]
    if missing:
        raise DataError(f"commanded pose {cp.name}: joint_angles_rad lacks {missing}")
    q = np.array([cp.joint_angles_rad[j] for j in model.chain.joint_names])
    T, _, _ = forward_kinematics(model.chain, q, model.T_world_base)
    tip = model.tip_pose(T)
    return tip[:3, 3].copy(), tip[:3, :3].copy()


def read_encoders(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Encoder readings CSV (frame,timestamp_s,joint,angle_rad) -> joint -> (times s, angles rad)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: encoder readings file not found")
    rows: dict[str, list] = {}
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        if rd.fieldnames is None or not {"timestamp_s", "joint", "angle_rad"} <= set(rd.fieldnames):
            raise DataError(f"{path}: expected the header frame,timestamp_s,joint,angle_rad, got {rd.fieldnames}")
        for i, r in enumerate(rd, 2):
            try:
                rows.setdefault(r["joint"], []).append((float(r["timestamp_s"]), float(r["angle_rad"])))
            except ValueError:
                raise DataError(f"{path}: line {i}: timestamp_s and angle_rad must be numbers") from None
    out = {}
    for j, v in rows.items():
        a = np.array(sorted(v))
        out[j] = (a[:, 0], a[:, 1])
    return out


def encoder_differences(poses: list[PosesFrame], encoders: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """joint -> {n, mean_deg, std_deg, max_abs_deg}: measured angle minus the encoder reading
    interpolated at each frame set's timestamp (inside the readings' span only)."""
    diffs: dict[str, list] = {}
    for p in poses:
        if p.arm is None:
            continue
        for j, q in p.arm.joint_angles_rad.items():
            if j in encoders:
                t, v = encoders[j]
                if t[0] <= p.timestamp <= t[-1]:
                    diffs.setdefault(j, []).append(q - float(np.interp(p.timestamp, t, v)))
    return {j: {"n": len(d), "mean_deg": float(np.degrees(np.mean(d))), "std_deg": float(np.degrees(np.std(d))),
                "max_abs_deg": float(np.degrees(np.max(np.abs(d))))} for j, d in diffs.items()}


# ---------------------------------------------------------------------------- documents
ISO_CYCLES = 30  # the cycles per pose ISO 9283 asks for; RP from fewer is an estimate with a wide spread


def cycle_warnings(results: list[PoseResult]) -> list[str]:
    """One line per pose whose RP rests on fewer cycles than ISO 9283 asks for."""
    return [f"pose {r.name}: RP from {len(r.attained_m)} cycles (ISO 9283 asks for {ISO_CYCLES}): its S_l, and so RP, "
            "is uncertain" for r in results if len(r.attained_m) < ISO_CYCLES]


def iso_content(results: list[PoseResult], encoders: dict | None, source: str) -> dict:
    return {"standard": "ISO 9283 (AP, RP, vAP; orientation AP and RP where commanded)", "position_source": source,
            "poses": [{"pose": r.name, **r.stats, "hold_jitter_median_mm": float(np.nanmedian(r.hold_jitter_m) * 1e3),
                       "attained_m": r.attained_m.tolist(), "approach": r.approach} for r in results],
            "encoders": encoders, "warnings": cycle_warnings(results)}


def iso_markdown(content: dict) -> list[str]:
    out = ["## Robot accuracy (ISO 9283)", "",
           f"Positions: {content['position_source']}. AP: distance from the commanded position to the mean attained "
           "one; RP = l_mean + 3 S_l; vAP: the largest distance between the mean positions reached from different "
           "approach directions. Hold jitter: the spread of the measurements within a hold, the instrument's own "
           "noise floor for these figures.", "",
           "| pose | cycles | AP (mm) | AP x (mm) | AP y (mm) | AP z (mm) | RP (mm) | l mean (mm) | S_l (mm) | "
           "vAP (mm) | directions | hold jitter (mm) |", "|" + "---|" * 12]
    out[2:2] = [f"**Warning**: {w}." for w in content.get("warnings", [])] + ([""] if content.get("warnings") else [])
    for p in content["poses"]:
        ax, ay, az = p["AP_xyz_mm"]
        v = "-" if p["vAP_mm"] is None else f"{p['vAP_mm']:.4f}"
        out.append(f"| {p['pose']} | {p['cycles']} | {p['AP_mm']:.4f} | {ax:.4f} | {ay:.4f} | {az:.4f} | "
                   f"{p['RP_mm']:.4f} | {p['l_mean_mm']:.4f} | {p['S_l_mm']:.4f} | {v} | "
                   f"{p['approach_directions']} | {p['hold_jitter_median_mm']:.4f} |")
    ori = [p for p in content["poses"] if "AP_abc_deg" in p]
    if ori:
        out += ["", "### Orientation (about the commanded tool axes)", "",
                "| pose | APa (deg) | APb (deg) | APc (deg) | RPa (+-deg) | RPb (+-deg) | RPc (+-deg) |",
                "|---|---|---|---|---|---|---|"]
        for p in ori:
            a, r = p["AP_abc_deg"], p["RP_abc_deg"]
            out.append(f"| {p['pose']} | " + " | ".join(f"{v:.4f}" for v in a + r) + " |")
    if content.get("encoders"):
        out += ["", "### Measured joint angles minus encoder readings", "",
                "| joint | n | mean (deg) | std (deg) | max abs (deg) |", "|---|---|---|---|---|"]
        for j, s in content["encoders"].items():
            out.append(f"| {j} | {s['n']} | {s['mean_deg']:.4f} | {s['std_deg']:.4f} | {s['max_abs_deg']:.4f} |")
    return out


def pose_figure(r: PoseResult) -> bytes:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = (r.attained_m - r.commanded_m) * 1e3
    m = d.mean(axis=0)
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    for ax, (i, k) in zip(axes, ((0, 1), (0, 2))):
        for a in sorted(set(r.approach)):
            sel = [n for n, b in enumerate(r.approach) if b == a]
            ax.plot(d[sel, i], d[sel, k], ".", ms=5, label=f"cycles ({a})")
        ax.plot([0], [0], "k+", ms=12, label="commanded")
        ax.plot([m[i]], [m[k]], "rx", ms=9, label="mean attained")
        ax.add_patch(plt.Circle((m[i], m[k]), r.stats["RP_mm"], fill=False, color="r", ls=":", label="RP"))
        ax.set_xlabel(f"{'xyz'[i]} - commanded (mm)")
        ax.set_ylabel(f"{'xyz'[k]} - commanded (mm)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{r.name}: AP {r.stats['AP_mm']:.3f} mm, RP {r.stats['RP_mm']:.3f} mm ({r.stats['cycles']} cycles)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def write_iso_report(out_dir: str | Path, results: list[PoseResult], encoders: dict | None,
                     source: str) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    content = iso_content(results, encoders, source)
    (out / "iso9283.json").write_text(json.dumps(content, indent=2) + "\n")
    lines = ["# ArmTrack robot accuracy report", ""] + iso_markdown(content) + ["", "## Figures", ""]
    for r in results:
        name = f"iso9283_{''.join(c if c.isalnum() else '_' for c in r.name)}.png"
        (out / name).write_bytes(pose_figure(r))
        lines.append(f"![{r.name}]({name})\n")
    (out / "iso9283.md").write_text("\n".join(lines) + "\n")
    return {"iso_md": out / "iso9283.md", "iso_json": out / "iso9283.json"}


def build_iso_report(poses: list[PosesFrame], commanded_path: str | Path, out_dir: str | Path,
                     encoders_path: str | Path | None = None, source: str = "end_effector", model=None,
                     ) -> dict[str, Path]:
    commanded, settle = read_commanded(commanded_path, frame_clock(poses))
    results = analyse_poses(poses, commanded, settle, source, model)
    for w in cycle_warnings(results):
        log.warning("%s", w)
    enc = encoder_differences(poses, read_encoders(encoders_path)) if encoders_path else None
    return write_iso_report(out_dir, results, enc, source)

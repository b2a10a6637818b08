"""Offline accuracy reports: poses against truth, the way the paper's Table 1 does, and more.

Computation (pure, over PosesFrame lists and truth dicts) is separate from rendering (HTML
with embedded figures, Markdown with PNG files, JSON for machines)."""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker.errors import DataError, length_scale, load_yaml_file
from tracker.io.poses import PosesFrame, read_poses
from tracker.io.rig import CameraRig
from tracker.offline.accuracy import error_stats_mm, read_gt
from tracker.offline.report_tables import md_to_html_tables, tables_md


# ---------------------------------------------------------------------------- truth
@dataclass(frozen=True)
class TruthPose:
    """A fixed truth point: the arm holds `name` over frames [first, last] (inclusive) or
    over capture times [t0, t1] seconds; joints: joint name -> (3,) metres."""

    name: str
    joints: dict[str, np.ndarray]
    frames: tuple[int, int] | None = None
    time_s: tuple[float, float] | None = None

    def contains(self, p: PosesFrame) -> bool:
        if self.frames is not None:
            return self.frames[0] <= _frame_of(p) <= self.frames[1]
        return self.time_s[0] <= p.timestamp <= self.time_s[1]


def _frame_of(p: PosesFrame) -> int:
    return p.frame if p.source_frame is None else p.source_frame


def read_truth_points(path: str | Path, known_joints: set[str] | None = None) -> list[TruthPose]:
    """YAML: {units: m | mm, poses: [{name, frames: [a, b] | time_s: [t0, t1], joints: {j: [x, y, z]}}]}."""
    path = Path(path)
    d = load_yaml_file(path, "truth file", DataError)
    if not isinstance(d, dict) or not isinstance(d.get("poses"), list) or not d["poses"]:
        raise DataError(f"{path}: expected 'poses:' with a list of named poses")
    scale = length_scale(d, path)
    out = []
    for i, p in enumerate(d["poses"]):
        where = f"{path}: poses[{i}]"
        if not isinstance(p, dict) or "joints" not in p or ("frames" not in p and "time_s" not in p):
            raise DataError(f"{where}: expected name, frames: [first, last] (or time_s: [t0, t1]) and joints")
        joints = {}
        for j, xyz in p["joints"].items():
            if known_joints is not None and j not in known_joints:
                raise DataError(f"{where}: joint {j!r} is not in the poses (they have {sorted(known_joints)})")
            a = np.array(xyz, dtype=np.float64).reshape(-1)
            if a.shape != (3,):
                raise DataError(f"{where}.joints.{j}: expected [x, y, z], got {xyz}")
            joints[j] = a * scale
        fr = tuple(int(v) for v in p["frames"]) if "frames" in p else None
        ts = tuple(float(v) for v in p["time_s"]) if "time_s" in p else None
        out.append(TruthPose(str(p.get("name", f"pose{i + 1}")), joints, fr, ts))
    return out


def holds_from_gt(gt: dict[tuple[int, str], np.ndarray], min_frames: int = 5) -> list[TruthPose]:
    """Static segments of a per-frame truth (every joint unchanged) as truth poses."""
    frames = sorted({f for f, _ in gt})
    joints = sorted({j for _, j in gt})
    segs, start = [], frames[0] if frames else None
    for a, b in zip(frames, frames[1:] + [None]):
        same = b is not None and b == a + 1 and all(
            (a, j) in gt and (b, j) in gt and np.allclose(gt[(a, j)], gt[(b, j)], atol=1e-9) for j in joints)
        if not same:
            if a - start + 1 >= min_frames:
                segs.append((start, a))
            start = b
    return [TruthPose(f"pose{k + 1}", {j: gt[(s, j)] for j in joints if (s, j) in gt}, (s, e)) for k, (s, e) in enumerate(segs)]


# ---------------------------------------------------------------------------- computation
@dataclass
class RunAnalysis:
    label: str
    errors_m: dict[str, np.ndarray]  # joint -> errors
    axis_errors_m: dict[str, np.ndarray]  # joint -> (n, 3) signed errors
    times_s: dict[str, np.ndarray]
    views: list[int]
    coverage: dict[str, int]
    frame_sets: int
    stats: dict[str, dict] = field(default_factory=dict)  # joint or "all" -> stats (mm)
    table: list[dict] = field(default_factory=list)  # per truth pose and joint
    jitter_mm: list[dict] = field(default_factory=list)
    positions: dict[str, np.ndarray] = field(default_factory=dict)


def analyse(label: str, poses: list[PosesFrame], gt: dict | None, truth_poses: list[TruthPose]) -> RunAnalysis:
    if not poses:
        raise DataError(f"{label}: the poses file is empty")
    errs: dict[str, list] = {}
    axis: dict[str, list] = {}
    times: dict[str, list] = {}
    pos: dict[str, list] = {}
    views, coverage = [], {}
    overlap = False
    for p in poses:
        f = _frame_of(p)
        for j in p.joints:
            coverage[j.name] = coverage.get(j.name, 0) + 1
            views.append(len(j.views))
            x = np.array(j.position_m)
            pos.setdefault(j.name, []).append(x)
            t = gt.get((f, j.name)) if gt is not None else None
            if t is None and truth_poses:
                tp = next((tp for tp in truth_poses if tp.contains(p) and j.name in tp.joints), None)
                t = None if tp is None else tp.joints[j.name]
            if t is not None:
                overlap = True
                errs.setdefault(j.name, []).append(float(np.linalg.norm(x - t)))
                axis.setdefault(j.name, []).append(x - t)
                times.setdefault(j.name, []).append(p.timestamp)
    if not overlap:
        raise DataError(f"{label}: no frame of the poses has a truth value (frames {_frame_of(poses[0])}.."
                        f"{_frame_of(poses[-1])}): check that poses and truth come from the same session")
    a = RunAnalysis(label, {k: np.array(v) for k, v in errs.items()}, {k: np.array(v) for k, v in axis.items()},
                    {k: np.array(v) for k, v in times.items()}, views, coverage, len(poses),
                    positions={k: np.array(v) for k, v in pos.items()})
    for j, e in a.errors_m.items():
        a.stats[j] = error_stats_mm(e)
    a.stats["all"] = error_stats_mm(np.concatenate(list(a.errors_m.values())))
    for tp in truth_poses:
        inside = [p for p in poses if tp.contains(p)]
        for j, true in tp.joints.items():
            xs = np.array([jj.position_m for p in inside for jj in p.joints if jj.name == j])
            if len(xs) == 0:
                a.table.append({"pose": tp.name, "joint": j, "true_mm": (true * 1000).tolist(), "measured_mm": None,
                                "n": 0})
                continue
            m = xs.mean(axis=0)
            rel = np.where(np.abs(true) > 1e-6, (m - true) / np.where(np.abs(true) > 1e-6, np.abs(true), 1) * 100, np.nan)
            a.table.append({
                "pose": tp.name, "joint": j, "n": int(len(xs)),
                "true_mm": (true * 1000).round(2).tolist(), "measured_mm": (m * 1000).round(2).tolist(),
                "error_mm": ((m - true) * 1000).round(3).tolist(), "distance_error_mm": float(np.linalg.norm(m - true) * 1000),
                "relative_error_pct": [None if np.isnan(v) else round(float(v), 3) for v in rel],
            })
            if len(xs) >= 2:
                a.jitter_mm.append({"pose": tp.name, "joint": j, "n": int(len(xs)),
                                    "std_xyz_mm": (xs.std(axis=0, ddof=1) * 1000).round(4).tolist(),
                                    "std_3d_mm": float(np.sqrt((xs.var(axis=0, ddof=1)).sum()) * 1000)})
    return a


# ---------------------------------------------------------------------------- figures
def _finish(fig, ax, xlabel: str, ylabel: str, title: str | None = None) -> bytes:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _fig_png(fig)


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def figures(runs: list[RunAnalysis], gt: dict | None, rig: CameraRig | None) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = {}
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for r in runs:
        e = np.sort(np.concatenate(list(r.errors_m.values()))) * 1000
        ax.plot(e, np.arange(1, len(e) + 1) / len(e) * 100, label=r.label)
    ax.axvline(3.0, color="grey", ls=":", lw=0.8)
    ax.set_xscale("log")
    out["error_cdf"] = _finish(fig, ax, "error (mm)", "% of measurements below", "error CDF")

    r0 = runs[0]
    fig, axes = plt.subplots(3, 1, figsize=(6, 5), sharex=True)
    for j in r0.axis_errors_m:
        for k, name in enumerate("xyz"):
            axes[k].plot(r0.times_s[j], r0.axis_errors_m[j][:, k] * 1000, ".", ms=2, label=j)
            axes[k].set_ylabel(f"{name} error (mm)")
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(f"per-axis error over time ({r0.label})")
    fig.tight_layout()
    out["axis_error_time"] = _fig_png(fig)

    if rig is not None:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        centres = np.array([c.center_w for c in rig])
        for r in runs:
            d_all, e_all = [], []
            for j, e in r.errors_m.items():
                P = r.positions[j][: len(e)]
                d_all.append(np.linalg.norm(P[:, None, :] - centres[None], axis=2).mean(axis=1))
                e_all.append(e * 1000)
            ax.plot(np.concatenate(d_all), np.concatenate(e_all), ".", ms=3, label=r.label)
        out["error_distance"] = _finish(fig, ax, "mean distance from the cameras (m)", "error (mm)", "error against distance")

    fig, ax = plt.subplots(figsize=(6, 3))
    for k, r in enumerate(runs):
        c = np.bincount(r.views, minlength=7)[1:]
        ax.bar(np.arange(1, 7) + (k - len(runs) / 2) * 0.8 / len(runs), c, width=0.8 / len(runs), label=r.label)
    out["views_hist"] = _finish(fig, ax, "views used per joint estimate", "count")

    fig, ax = plt.subplots(figsize=(5, 5))
    for j, P in r0.positions.items():
        ax.plot(P[:, 0] * 1000, P[:, 1] * 1000, "-", lw=1, label=f"{j} measured")
    if gt:
        joints = sorted({j for _, j in gt})
        for j in joints:
            T = np.array([v for (f, jj), v in sorted(gt.items()) if jj == j])
            ax.plot(T[:, 0] * 1000, T[:, 1] * 1000, "k:", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    out["top_view"] = _finish(fig, ax, "x (mm)", "y (mm)", f"top view: trajectories ({r0.label}) and truth (dotted)")
    return out


# ---------------------------------------------------------------------------- documents
def report_content(runs: list[RunAnalysis], rig: CameraRig | None, meta: dict) -> dict:
    return {
        "runs": [{"label": r.label, "frame_sets": r.frame_sets, "coverage_frame_sets": r.coverage,
                  "coverage_pct": {j: 100.0 * n / r.frame_sets for j, n in r.coverage.items()},
                  "stats_mm": r.stats, "truth_table": r.table, "jitter": r.jitter_mm,
                  "views_histogram": {str(k): int(v) for k, v in enumerate(np.bincount(r.views)) if v}} for r in runs],
        "rig": None if rig is None else [{"camera": c.name, "reprojection_error_px": c.reprojection_error_px,
                                          "distance_from_origin_m": float(np.linalg.norm(c.center_w))} for c in rig],
        "meta": meta,
    }


def write_report(out_dir: str | Path, runs: list[RunAnalysis], gt: dict | None, rig: CameraRig | None,
                 meta: dict) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    content = report_content(runs, rig, meta)
    figs = figures(runs, gt, rig)
    (out / "report.json").write_text(json.dumps(content, indent=2, default=float) + "\n")
    lines = ["# ArmTrack accuracy report", "", f"Runs: {', '.join(r.label for r in runs)}. Truth: {meta.get('truth')}.", ""]
    lines += tables_md(content)
    lines.append("\n## Figures\n")
    for name, png in figs.items():
        (out / f"{name}.png").write_bytes(png)
        lines.append(f"![{name}]({name}.png)\n")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    body = md_to_html_tables(lines[2:4] + tables_md(content))  # the title is the page's h1
    imgs = "\n".join(f'<figure><img alt="{n}" src="data:image/png;base64,{base64.b64encode(p).decode()}"/>'
                     f"<figcaption>{n.replace('_', ' ')}</figcaption></figure>" for n, p in figs.items())
    (out / "report.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>ArmTrack accuracy report</title><style>"
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}"
        "th{background:#eee}figure{display:inline-block;margin:0.5em}img{max-width:520px}</style></head><body>"
        f"<h1>ArmTrack accuracy report</h1>{body}<h2>Figures</h2>{imgs}</body></html>\n")
    return {"html": out / "report.html", "md": out / "report.md", "json": out / "report.json"}


def build_report(poses_files: dict[str, Path], out_dir: str | Path, gt_path: Path | None = None,
                 truth_points_path: Path | None = None, rig_path: Path | None = None,
                 commanded_path: Path | None = None, encoders_path: Path | None = None,
                 iso_point: str = "end_effector", arm_path: Path | None = None) -> dict[str, Path]:
    """commanded_path: the robot's commanded poses: the ISO 9283 report (tracker/offline/iso9283.py)
    of the first poses file, with encoders_path (joint readings CSV) and arm_path (a scene.json
    or arm.json, for poses commanded in joint angles) where given."""
    iso = {}
    if commanded_path is not None:
        from tracker.offline.iso9283 import build_iso_report

        model = None
        if arm_path is not None:
            from tracker.arm.model import load_arm_model, read_arm_file

            arm = read_arm_file(arm_path)
            model = load_arm_model(_scene_for_arm(arm), arm)
        first = next(iter(poses_files.values()))
        iso = build_iso_report(list(read_poses(first)), commanded_path, out_dir, encoders_path, iso_point, model)
        if gt_path is None and truth_points_path is None:
            return iso
    if gt_path is None and truth_points_path is None:
        raise DataError("report: give a truth source, --gt gt.csv or --truth-points truth.yaml (or the robot's "
                        "commanded poses, --commanded)")
    runs_poses = {label: list(read_poses(p)) for label, p in poses_files.items()}
    for label, ps in runs_poses.items():
        if not ps:
            raise DataError(f"{poses_files[label]}: the poses file is empty (no frame set)")
    known = {j.name for ps in runs_poses.values() for p in ps for j in p.joints}
    gt = read_gt(gt_path) if gt_path is not None else None
    truth = read_truth_points(truth_points_path, known) if truth_points_path is not None else (holds_from_gt(gt) if gt else [])
    runs = [analyse(label, ps, gt, truth) for label, ps in runs_poses.items()]
    rig = None
    if rig_path is not None:
        from tracker.io.rig import read_rig

        rig = read_rig(rig_path)
    meta = {"truth": truth_description(gt_path, truth_points_path), "throughput": {}}
    for label, p in poses_files.items():
        s = Path(str(p) + ".summary.json")
        if s.is_file():
            meta["throughput"][label] = json.loads(s.read_text())
    return {**write_report(out_dir, runs, gt, rig, meta), **iso}


def truth_description(gt_path: Path | None, truth_points_path: Path | None) -> str:
    """What the report's errors are measured against: the per-frame truth wherever it has the
    frame, the fixed points (holds) for the per-pose table and the frames it lacks."""
    if gt_path is not None and truth_points_path is not None:
        return (f"{gt_path} (per frame: the error statistics); {truth_points_path} (fixed points: the per-pose "
                f"table, and frames {Path(gt_path).name} does not have)")
    if gt_path is not None:
        return f"{gt_path} (per frame; its static segments as the per-pose table)"
    return f"{truth_points_path} (fixed points held over frames)"


def _scene_for_arm(arm):
    """A scene holding just the arm's tags (the kinematics need only the chain and mounts; the
    tag ids are placeholders, in tag36h11's range as the scene requires)."""
    from tracker.io.scene import SceneSpec

    return SceneSpec(cameras=["-"], world_tags=[{"id": 0, "size_m": 1.0}],
                     joints=[{"name": n, "tag_id": 1 + i, "size_m": 0.05} for i, n in enumerate(arm.tags)], arm=arm)

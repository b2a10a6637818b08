"""Ground truth files and error statistics against them (pure functions + the gt.csv reader)."""

from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from tracker.errors import DataError
from tracker.io.poses import PosesFrame

GT_HEADER = ["frame", "timestamp_s", "tag_id", "joint", "x_m", "y_m", "z_m"]


def read_gt(path: str | Path) -> dict[tuple[int, str], np.ndarray]:
    """gt.csv -> {(frame, joint name): (3,) metres}."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: ground-truth file not found")
    out = {}
    with open(path, newline="") as fh:
        rd = csv.reader(fh)
        header = next(rd, None)
        if header is None or [h.strip() for h in header] != GT_HEADER:
            raise DataError(f"{path}: expected the header {','.join(GT_HEADER)}, got {header}")
        for n, row in enumerate(rd, 2):
            if not row:
                continue
            try:
                out[(int(row[0]), row[3])] = np.array([float(row[4]), float(row[5]), float(row[6])])
            except (IndexError, ValueError):
                raise DataError(f"{path}: line {n}: expected 7 fields frame,timestamp_s,tag_id,joint,x_m,y_m,z_m") from None
    return out


def position_errors(poses: Iterable[PosesFrame], gt: dict[tuple[int, str], np.ndarray]) -> dict[str, np.ndarray]:
    """Euclidean errors in metres of every reported joint with truth, grouped by joint name."""
    errs: dict[str, list[float]] = {}
    for p in poses:
        frame = p.frame if p.source_frame is None else p.source_frame  # gt.csv counts the data set's frames
        for j in p.joints:
            t = gt.get((frame, j.name))
            if t is not None:
                errs.setdefault(j.name, []).append(float(np.linalg.norm(np.array(j.position_m) - t)))
    return {k: np.array(v) for k, v in errs.items()}


def error_stats_mm(errors_m: np.ndarray) -> dict[str, float]:
    """Summary of errors given in metres, reported in millimetres (keys say so)."""
    e = np.asarray(errors_m, dtype=np.float64) * 1000.0
    if e.size == 0:
        return {"n": 0}
    return {
        "n": int(e.size),
        "median_mm": float(np.median(e)),
        "mean_mm": float(np.mean(e)),
        "p90_mm": float(np.percentile(e, 90)),
        "p96_mm": float(np.percentile(e, 96)),
        "p99_mm": float(np.percentile(e, 99)),
        "max_mm": float(np.max(e)),
        "pct_under_1mm": float(np.mean(e < 1.0) * 100),
        "pct_under_3mm": float(np.mean(e < 3.0) * 100),
        "pct_under_10mm": float(np.mean(e < 10.0) * 100),
    }


def read_gt_series(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """gt.csv -> {joint: (timestamps (N,) s increasing, positions (N, 3) m)}, for truth at
    any instant (free-running cameras report at their own instants)."""
    rows: dict[str, list[tuple[float, np.ndarray]]] = {}
    gt = read_gt(path)  # validates the file
    with open(path, newline="") as fh:
        rd = csv.reader(fh)
        next(rd)
        for row in rd:
            if row:
                rows.setdefault(row[3], []).append((float(row[1]), gt[(int(row[0]), row[3])]))
    out = {}
    for joint, r in rows.items():
        r.sort(key=lambda x: x[0])
        out[joint] = (np.array([x[0] for x in r]), np.array([x[1] for x in r]))
    return out


def truth_at(series: tuple[np.ndarray, np.ndarray], t: float, max_dt_s: float = 0.1) -> np.ndarray | None:
    """Linear interpolation of a joint's truth at t (s); None outside the series or across
    a gap wider than max_dt_s."""
    ts, xs = series
    i = int(np.searchsorted(ts, t))
    if i < len(ts) and abs(ts[i] - t) <= 1e-6:
        return xs[i]
    if i > 0 and abs(ts[i - 1] - t) <= 1e-6:
        return xs[i - 1]
    if i == 0 or i >= len(ts) or ts[i] - ts[i - 1] > max_dt_s:
        return None
    w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
    return (1 - w) * xs[i - 1] + w * xs[i]


def position_errors_at_times(poses: Iterable[PosesFrame], series: dict[str, tuple[np.ndarray, np.ndarray]],
                             ) -> dict[str, np.ndarray]:
    """Like position_errors, each pose compared with the truth at its own timestamp."""
    errs: dict[str, list[float]] = {}
    for p in poses:
        for j in p.joints:
            if j.name not in series:
                continue
            t = truth_at(series[j.name], p.timestamp)
            if t is not None:
                errs.setdefault(j.name, []).append(float(np.linalg.norm(np.array(j.position_m) - t)))
    return {k: np.array(v) for k, v in errs.items()}

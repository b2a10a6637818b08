"""Temporal calibration: each camera's constant clock offset against a reference camera and,
for rolling shutters, its line delay (seconds per image row).

A camera whose capture times are late by a constant (driver and transport latency) puts
its view of a moving tag where the tag was earlier; the views then disagree across the
epipolar lines, by the tag's image velocity times the offset. The camera's tag centres are
interpolated to the instants at which the other cameras saw them (their frame times plus,
for a rolling shutter, their rows' delays; tracker/align/timeline.py and rolling.py) and
the signed epipolar distances of all camera pairs regressed on those velocities at once
(see _joint_fit), repeated on the corrected times: insensitive to the calibration's own
static disagreement (a rig calibrated here, ~0.7 mm off in its camera centres, biased a
search for the lowest pair residual by 0.5 ms; the regression by 0.03 ms). Only relative
offsets are observable: the reference camera's stays as it is.

Line delays are fitted with the offsets from the tags' shape instead (shutter_fit.py): a
delay common to all cameras hardly shows in the centres' disagreement (measured: the
centres' regression left the three delays 93% correlated, each uncertain by 25%; the shape
fit, on the same 100 frames, had every delay within 1%).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tracker.align.timeline import CameraTimeline, align_tag, max_gap_for
from tracker.geometry.camera import Camera
from tracker.geometry.triangulation import two_view_residuals

LATE_S = 0.002  # the step over which a tag's image velocity is taken
COST_CAP_PX = 10.0
SIGNIFICANT_SIGMAS = 3.0  # a line delay under this many standard errors is not told from none
MIN_READOUT_S = 0.5e-3  # nor one whose whole readout is shorter (0.5 mm of a 1 m/s arm across the image)


@dataclass(frozen=True)
class OffsetEstimate:
    camera: str
    time_offset_s: float  # how late its capture times are against the reference's clock
    cost_px: float  # RMS pair residual (each capped at 10 px) of its tag centres at the estimate
    cost_at_zero_px: float  # the same with the offset (and line delay) as it was
    observations: int  # tag centres paired with other cameras
    # rolling shutter (when estimated): the line delay (s per row; 0: written as a global
    # shutter), its standard error, whether it was told from none, and the pair residual with
    # the estimated offset but no line delay
    line_delay_s: float = 0.0
    line_delay_sigma_s: float = 0.0
    line_delay_significant: bool = False
    line_delay_estimate_s: float = 0.0  # the estimate itself, significant or not
    cost_without_line_delay_px: float | None = None
    # the tag-shape fit's RMS square residual (px, all cameras) at the estimate and with none
    tag_shape_rms_px: float | None = None
    tag_shape_rms_start_px: float | None = None


@dataclass(frozen=True)
class _Samples:
    """Tag centres of one camera paired with another camera's views of the same tag at the
    instants that camera saw them: ideal pixels (P, 2) of both, the camera's point a little
    later (for its image velocity), and a group per camera pair and tag."""

    uv: np.ndarray
    uv_late: np.ndarray
    uv_other: np.ndarray
    group: np.ndarray
    other: list[str]


def _view_instant(tl: CameraTimeline, k: int, center_px: np.ndarray) -> float:
    """When camera tl saw a point at center_px (distorted) in its frame k."""
    return float(tl.times_s[k] + tl.line_delay_s * center_px[1])


def _samples(tl: CameraTimeline, others: dict[str, CameraTimeline], cameras: dict[str, Camera],
             tag_ids: list[int]) -> _Samples:
    gap = max_gap_for(tl, None)
    uv, late, uv_o, group, names = [], [], [], [], []
    for g, (name, other) in enumerate(others.items()):
        a, b, o = [], [], []
        for k in range(len(other.times_s)):
            for tid in tag_ids:
                d_o = other.tags[k].get(tid)
                if d_o is None:
                    continue
                t = _view_instant(other, k, d_o.center_px)
                d = align_tag(tl, tid, t, gap)
                d_late = align_tag(tl, tid, t + LATE_S, gap) if d is not None else None
                if d is None or d_late is None:
                    continue
                a.append(d.center_px)
                b.append(d_late.center_px)
                o.append(d_o.center_px)
                group.append(g * 1000 + tid)
        if a:
            ideal = cameras[tl.name].undistort_pixels(np.array(a + b))
            uv.append(ideal[: len(a)])
            late.append(ideal[len(a):])
            uv_o.append(cameras[name].undistort_pixels(np.array(o)))
            names += [name] * len(a)
    cat = (lambda x: np.concatenate(x) if x else np.zeros((0, 2)))
    return _Samples(cat(uv), cat(late), cat(uv_o), np.array(group), names)


def _pair_cost(s: _Samples, cameras: dict[str, Camera], camera: str) -> tuple[float, int]:
    """RMS (each capped at COST_CAP_PX) of the two-view residuals (px) of the camera's tag
    centres paired with each other camera's, and the number of pairs. For the report: how
    much the offset (and line delay) helped."""
    if not s.uv.shape[0]:
        return np.inf, 0
    names = np.array(s.other)
    res = []
    for name in dict.fromkeys(s.other):
        m = names == name
        Ms = np.array([cameras[camera].projection_matrix, cameras[name].projection_matrix])
        uv = np.stack([s.uv[m], s.uv_other[m]], axis=1)  # (P, 2 views, 2)
        res.append(two_view_residuals(np.broadcast_to(Ms, (len(uv), *Ms.shape)), uv))
    r = np.concatenate(res)
    r = r[np.isfinite(r)]
    if not r.size:
        return np.inf, 0
    return float(np.sqrt(np.mean(np.minimum(r, COST_CAP_PX) ** 2))), int(r.size)


def fundamental_from_projections(M_a: np.ndarray, M_b: np.ndarray) -> np.ndarray:
    """(3, 3) F with x_b^T F x_a = 0 for ideal pixels of one point in views a and b."""
    C_a = np.linalg.svd(M_a)[2][-1]  # camera a's centre, homogeneous
    e_b = M_b @ C_a
    E = np.array([[0, -e_b[2], e_b[1]], [e_b[2], 0, -e_b[0]], [-e_b[1], e_b[0], 0]])
    return E @ M_b @ np.linalg.pinv(M_a)


def _distances(s: _Samples, cameras: dict[str, Camera], camera: str) -> tuple[np.ndarray, np.ndarray]:
    """(P,) signed distances (px) of the camera's points from the other views' epipolar lines,
    and (P,) the points' image velocities across those lines (px/s)."""
    names = np.array(s.other)
    d = np.empty(len(names))
    v = np.empty(len(names))
    for name in dict.fromkeys(s.other):
        m = names == name
        F = fundamental_from_projections(cameras[name].projection_matrix, cameras[camera].projection_matrix)
        lines = np.column_stack([s.uv_other[m], np.ones(m.sum())]) @ F.T  # (P, 3) lines in this camera
        norm = np.linalg.norm(lines[:, :2], axis=1)
        h = np.column_stack([s.uv[m], np.ones(m.sum())])
        d[m] = (lines * h).sum(axis=1) / norm
        v[m] = ((lines[:, :2] / norm[:, None]) * (s.uv_late[m] - s.uv[m])).sum(axis=1) / LATE_S
    return d, v


def _joint_fit(current: dict[str, CameraTimeline], cameras: dict[str, Camera], tag_ids: list[int],
               offsets: list[str]) -> tuple[np.ndarray, np.ndarray, int] | None:
    """One linear step for every camera's clock at once: (steps, covariance, samples) with
    steps = the offsets' corrections (s) to add to the assumed capture times. A point of
    camera a brought to the instant camera b saw it lies off b's epipolar line by its image
    velocity across it times the difference of their timing errors (off_a - off_b); one
    intercept per camera pair and tag takes the calibration's static disagreement out.
    (The rows' delays are not fitted here: a line delay common to the cameras hardly shows
    in the centres' disagreement, see shutter_fit.py.)"""
    names = list(current)
    cols = {n: i for i, n in enumerate(offsets)}
    Xs, ds, gs = [], [], []
    for ia, a in enumerate(names):
        for ib in range(ia + 1, len(names)):
            b = names[ib]
            s = _samples(current[a], {b: current[b]}, cameras, tag_ids)
            if not s.uv.shape[0]:
                continue
            d, v = _distances(s, cameras, a)
            X = np.zeros((len(d), len(cols)))
            for key, sign in ((a, 1), (b, -1)):
                if key in cols:
                    X[:, cols[key]] += sign * v
            Xs.append(X)
            ds.append(d)
            gs.append(s.group + 100000 * len(gs))
    if not Xs or not cols:
        return None
    X, d, g = np.concatenate(Xs), np.concatenate(ds), np.concatenate(gs)
    if len(d) < 10 + len(cols):
        return None
    groups = np.unique(g)
    for gid in groups:
        m = g == gid
        d[m] -= d[m].mean()
        X[m] -= X[m].mean(axis=0)
    scale = np.sqrt((X**2).sum(axis=0)) + 1e-30
    Xn = X / scale
    XtX = Xn.T @ Xn
    if np.linalg.cond(XtX) > 1e12:
        return None
    coef = np.linalg.solve(XtX, Xn.T @ d)
    dof = max(len(d) - len(groups) - len(cols), 1)
    s2 = float(((d - Xn @ coef) ** 2).sum()) / dof
    cov = s2 * np.linalg.inv(XtX) / np.outer(scale, scale)
    return coef / scale, cov, len(d)


def line_delay_significant(line_delay_s: float, sigma_s: float, image_height_px: int) -> bool:
    """Told from a global shutter: beyond SIGNIFICANT_SIGMAS standard errors and a readout
    of at least MIN_READOUT_S."""
    return abs(line_delay_s) > SIGNIFICANT_SIGMAS * sigma_s and abs(line_delay_s) * image_height_px >= MIN_READOUT_S


def estimate_time_offsets(timelines: dict[str, CameraTimeline], cameras: dict[str, Camera], tag_ids: list[int],
                          reference: str, iterations: int = 6, line_delays: bool = False,
                          tag_sizes_m: dict[int, float] | None = None) -> dict[str, OffsetEstimate]:
    """Every non-reference camera's offset (s, on top of the one its times already had taken
    off): all cameras fitted at once by the centres' epipolar regression, repeated on the
    corrected times.

    line_delays: every camera's line delay too (the reference's included; the timelines' own
    are replaced), with the offsets, by the tag-shape fit (shutter_fit.py; tag_sizes_m:
    tag id -> size, m); a camera whose delay is not significant (line_delay_significant) is
    then fitted again as a global shutter (line delay 0), its offset with the others."""
    current = dict(timelines)
    if line_delays:
        current = {n: replace(tl, line_delay_s=0.0, line_delay_sigma_s=0.0,
                              row_center_px=(cameras[n].image_size[1] - 1) / 2) for n, tl in timelines.items()}
    start = dict(current)
    offsets = [n for n in timelines if n != reference]
    total = {n: 0.0 for n in timelines}
    sigma = {n: 0.0 for n in timelines}
    estimate = {n: 0.0 for n in timelines}
    shape: tuple[float | None, float | None] = (None, None)
    if line_delays:
        from tracker.align.shutter_fit import fit_shutters

        sizes = {tid: (tag_sizes_m or {})[tid] for tid in tag_ids}
        fitting = list(timelines)
        fit = fit_shutters(current, cameras, sizes, reference, fitting)
        estimate.update(fit.line_delays_s)
        sigma.update({n: fit.sigmas[("ld", n)] for n in fitting})
        kept = [n for n in fitting if line_delay_significant(estimate[n], sigma[n], cameras[n].image_size[1])]
        if kept and kept != fitting:
            fit = fit_shutters(current, cameras, sizes, reference, kept)
            sigma.update({n: fit.sigmas[("ld", n)] for n in kept})
            estimate.update(fit.line_delays_s)
        shape = (fit.rms_px, fit.rms_start_px)
        for n in timelines:
            current[n] = replace(current[n], line_delay_s=fit.line_delays_s.get(n, 0.0) if n in kept else 0.0)
    # the offsets, with the line delays as fitted: the centres' epipolar regression measures
    # the cameras' relative timing better than the shape (global-shutter data: the shape fit
    # left cam2 1.5 ms off, the regression 0.1 ms)
    for _ in range(iterations):
        step_fit = _joint_fit(current, cameras, tag_ids, offsets)
        if step_fit is None:
            break
        step = step_fit[0]
        for i, n in enumerate(offsets):
            total[n] -= step[i]  # lateness: the times gain the step
            current[n] = replace(current[n], times_s=current[n].times_s + step[i])
        if np.abs(step).max() < 1e-5:
            break
    out = {}
    for n in timelines:
        if n == reference and not line_delays:
            continue
        others = {m: current[m] for m in current if m != n}
        c_best, n_obs = _pair_cost(_samples(current[n], others, cameras, tag_ids), cameras, n)
        c_zero, _ = _pair_cost(_samples(start[n], {m: start[m] for m in start if m != n}, cameras, tag_ids), cameras, n)
        ld = current[n].line_delay_s
        c_no_ld = None
        if line_delays:
            c_no_ld = c_best if ld == 0.0 else _pair_cost(
                _samples(replace(current[n], line_delay_s=0.0), others, cameras, tag_ids), cameras, n)[0]
        out[n] = OffsetEstimate(n, total[n], c_best, c_zero, n_obs, ld, sigma[n], ld != 0.0,
                                estimate[n], c_no_ld, shape[0], shape[1])
    return out

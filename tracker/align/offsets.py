"""Temporal calibration: each camera's constant clock offset against a reference camera.

A camera whose capture times are late by a constant (driver and transport latency) puts
its view of a moving tag where the tag was earlier; the views then disagree across the
epipolar lines, by the tag's image velocity times the offset. The camera's tag centres are
interpolated to the other cameras' frame instants (tracker/align/timeline.py) and the signed
epipolar distances regressed on those velocities (see estimate_time_offset): one linear
fit, repeated on the corrected times, and insensitive to the calibration's own static
disagreement (a rig calibrated here, ~0.7 mm off in its camera centres, biased a search
for the lowest pair residual by 0.5 ms; the regression by 0.03 ms). Only relative offsets
are observable: the reference camera's stays as it is.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tracker.align.timeline import CameraTimeline, align_tag, max_gap_for
from tracker.geometry.camera import Camera
from tracker.geometry.triangulation import two_view_residuals


@dataclass(frozen=True)
class OffsetEstimate:
    camera: str
    time_offset_s: float  # how late its capture times are against the reference's clock
    cost_px: float  # RMS pair residual (each capped at 10 px) of its tag centres at the estimate
    cost_at_zero_px: float  # the same with the offset as it was
    observations: int  # tag centres paired with other cameras


def _pair_cost(tl: CameraTimeline, others: dict[str, CameraTimeline], cameras: dict[str, Camera],
               tag_ids: list[int], instants: dict[str, np.ndarray], cap_px: float) -> tuple[float, int]:
    """RMS (each capped at cap_px) of the two-view residuals (px) of tl's tag centres paired
    with each other camera's, at that camera's own frames, and the number of pairs. For the
    report: how much the offset helped."""
    cam = cameras[tl.name]
    res = []
    gap = max_gap_for(tl, None)
    for name, other in others.items():
        Ms = np.array([cam.projection_matrix, cameras[name].projection_matrix])
        uvs = []
        for k in instants[name]:
            t = other.times_s[k]
            for tid in tag_ids:
                d_o = other.tags[k].get(tid)
                if d_o is None:
                    continue
                d = align_tag(tl, tid, t, gap)
                if d is not None:
                    uvs.append((d.center_px, d_o.center_px))
        if uvs:
            uv = np.array(uvs)  # (P, 2 views, 2)
            res.append(two_view_residuals(np.broadcast_to(Ms, (len(uv), *Ms.shape)), uv))
    r = np.concatenate(res) if res else np.zeros(0)
    r = r[np.isfinite(r)]
    if not r.size:
        return np.inf, 0
    return float(np.sqrt(np.mean(np.minimum(r, cap_px) ** 2))), int(r.size)


def undistorted_timeline(tl: CameraTimeline, cam: Camera) -> CameraTimeline:
    """tl with every tag centre in ideal (undistorted) pixels, undistorted once, in one call."""
    keys = [(k, tid) for k, tags in enumerate(tl.tags) for tid in tags]
    if not keys:
        return tl
    ideal = cam.undistort_pixels(np.array([tl.tags[k][tid].center_px for k, tid in keys]))
    tags: list[dict] = [dict() for _ in tl.tags]
    for (k, tid), c in zip(keys, ideal):
        d = tl.tags[k][tid]
        tags[k][tid] = replace(d, center_px=c)
    return replace(tl, tags=tags)


def fundamental_from_projections(M_a: np.ndarray, M_b: np.ndarray) -> np.ndarray:
    """(3, 3) F with x_b^T F x_a = 0 for ideal pixels of one point in views a and b."""
    C_a = np.linalg.svd(M_a)[2][-1]  # camera a's centre, homogeneous
    e_b = M_b @ C_a
    E = np.array([[0, -e_b[2], e_b[1]], [e_b[2], 0, -e_b[0]], [-e_b[1], e_b[0], 0]])
    return E @ M_b @ np.linalg.pinv(M_a)


def estimate_time_offset(tl: CameraTimeline, others: dict[str, CameraTimeline], cameras: dict[str, Camera],
                         tag_ids: list[int], iterations: int = 3) -> OffsetEstimate:
    """The offset (s) to subtract from tl's times (already corrected by what it has) that
    best agrees with the other cameras (at their current offsets).

    A camera whose times are late by d shows, at a labelled instant, where a tag was d
    earlier: its tag centre lies off the epipolar line of another camera's view by the tag's
    image velocity across that line times d. The signed distances are regressed on those
    velocities (one intercept per camera pair and tag, which takes the calibration's own
    static disagreement out), and the fit is repeated on the corrected times."""
    total = 0.0
    cur = tl
    for _ in range(iterations):
        d_px, v_px, group = [], [], []
        gap = max_gap_for(cur, None)
        for g, (name, other) in enumerate(others.items()):
            F = fundamental_from_projections(cameras[name].projection_matrix, cameras[tl.name].projection_matrix)
            for k, t in enumerate(other.times_s):
                for tid in tag_ids:
                    d_o = other.tags[k].get(tid)
                    if d_o is None:
                        continue
                    d = align_tag(cur, tid, t, gap)
                    d_late = align_tag(cur, tid, t + 0.002, gap)
                    if d is None or d_late is None:
                        continue
                    line = F @ np.append(d_o.center_px, 1.0)
                    n = line[:2] / np.linalg.norm(line[:2])
                    d_px.append((line @ np.append(d.center_px, 1.0)) / np.linalg.norm(line[:2]))
                    v_px.append(float(n @ (d_late.center_px - d.center_px)) / 0.002)
                    group.append(g * 1000 + tid)
        if len(d_px) < 10:
            break
        d_a, v_a, g_a = np.array(d_px), np.array(v_px), np.array(group)
        # remove each group's mean (its intercept), then least squares through the origin
        for gid in np.unique(g_a):
            m = g_a == gid
            d_a[m] -= d_a[m].mean()
            v_a[m] -= v_a[m].mean()
        step = -float(v_a @ d_a) / max(float(v_a @ v_a), 1e-12)
        # a late camera's samples sit behind: d = -v * delay, so delay = -slope
        total += step
        cur = replace(cur, times_s=cur.times_s - step)
        if abs(step) < 1e-5:
            break
    instants = {n: np.arange(len(o.times_s)) for n, o in others.items()}
    c_best, n_obs = _pair_cost(cur, others, cameras, tag_ids, instants, 10.0)
    c_zero, _ = _pair_cost(tl, others, cameras, tag_ids, instants, 10.0)
    return OffsetEstimate(tl.name, total, c_best, c_zero, n_obs)


def estimate_time_offsets(timelines: dict[str, CameraTimeline], cameras: dict[str, Camera], tag_ids: list[int],
                          reference: str, rounds: int = 2) -> dict[str, OffsetEstimate]:
    """Every non-reference camera's offset (s, on top of the one its times already had
    taken off), by rounds of one camera at a time against all others at their current
    estimates (the first round against the reference and those already estimated)."""
    current = {n: undistorted_timeline(tl, cameras[n]) for n, tl in timelines.items()}
    done: dict[str, OffsetEstimate] = {}
    total = {n: 0.0 for n in timelines}
    order = [n for n in timelines if n != reference]
    for r in range(rounds):
        for n in order:
            others = {m: current[m] for m in current if m != n and (r > 0 or m == reference or m in done)}
            if not others:
                continue
            est = estimate_time_offset(current[n], others, cameras, tag_ids)
            total[n] += est.time_offset_s
            current[n] = replace(current[n], times_s=current[n].times_s - est.time_offset_s)
            done[n] = OffsetEstimate(n, total[n], est.cost_px, done[n].cost_at_zero_px if n in done else est.cost_at_zero_px,
                                     est.observations)
    return done

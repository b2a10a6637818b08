"""Rolling shutters: time alignment of each image point from its own row's capture time.

A rolling-shutter camera exposes its rows one after another, `line_delay_s` apart; its
timestamps are row 0's (conventions.md). A tag's corner at row v of frame k was captured at
t_k + v x line_delay_s, so the corners of one tag (and a tag high in the image and one low
in it) were seen at different instants, and the tag is sheared by the motion. To bring a
camera's view of a tag to an instant T, each of its five points (centre, four corners) is
interpolated through its own capture times: Lagrange weights per point, the frames chosen
around T on the tag centre's own time axis (up to two before and `max_after` after, or the
last two when extrapolating), gaps measured on the frame times as for a global shutter.

Honest uncertainty (`alignment_sigma_px`): as for a global shutter (timestamp noise times
the image speed, the interpolant's truncation error, extrapolation's noise gain), plus the
line delay's own uncertainty: image speed x the points' row distance from `row_center_px`
(the row whose time a jointly estimated clock offset pins) x `line_delay_sigma_s`.
"""

from __future__ import annotations

import numpy as np

from tracker.align.camera_timeline import CameraTimeline, consecutive_frames
from tracker.datatypes import TagDetection
from tracker.geometry.camera import Camera


def rolling_shutter(cam: Camera) -> dict[str, float]:
    """A camera's rolling-shutter fields of CameraTimeline (none for a global shutter)."""
    if not (cam.line_delay_s or cam.line_delay_sigma_s):
        return {}
    return {"line_delay_s": cam.line_delay_s, "line_delay_sigma_s": cam.line_delay_sigma_s,
            "row_center_px": (cam.image_size[1] - 1) / 2}


def point_times_s(t_frame_s: np.ndarray, points_px: np.ndarray, line_delay_s: float) -> np.ndarray:
    """(..., P) capture times (s) of image points (..., P, 2) distorted px of frames taken
    (row 0) at t_frame_s (...,): each point's row (its y) x line_delay_s later."""
    return np.asarray(t_frame_s, dtype=np.float64)[..., None] + line_delay_s * points_px[..., 1]


def lagrange_weights_per_point(t_nodes: np.ndarray, t: float) -> np.ndarray:
    """(n, ...) weights for points whose n node times t_nodes (n, ...) differ from point to point."""
    n = t_nodes.shape[0]
    diff = t_nodes[:, None] - t_nodes[None, :]  # (n, n, ...): t_i - t_j
    eye = np.eye(n, dtype=bool).reshape((n, n) + (1,) * (t_nodes.ndim - 1))
    ratio = np.where(eye, 1.0, (t - t_nodes)[None] / np.where(eye, 1.0, diff))
    return ratio.prod(axis=1)


def _window(tl: CameraTimeline, t: float) -> tuple[int, int]:
    """The frames whose rows can have been exposed around t: from a few periods before to a
    few after, more for a readout longer than a period."""
    i = int(np.searchsorted(tl.times_s, t, side="right"))
    reach = 3
    if tl.period_s and tl.period_s > 0:
        reach += int(np.ceil(abs(tl.line_delay_s) * 4000.0 / tl.period_s))
    return max(i - reach, 0), min(i + reach, tl.times_s.size)


def _tag_nodes(tl: CameraTimeline, tag_id: int, t: float, lo: int, hi: int, max_gap_s: float, extrapolate: bool,
               max_after: int) -> list[int] | None:
    """The frames through which the tag is brought to t: the first frame (in lo..hi) whose
    tag centre was captured after t, up to max_after from it on, and two before it."""
    ld = tl.line_delay_s
    j = hi
    for k in range(lo, hi):
        d = tl.tags[k].get(tag_id)
        if d is not None and tl.times_s[k] + ld * d.center_px[1] > t:
            j = k
            break
    if j == hi and hi < tl.times_s.size:
        return None  # the window did not reach past t: cannot happen for readouts under 4000 rows
    before = consecutive_frames(tl, tag_id, j - 1, -1, 2, max_gap_s) if j >= 1 else []
    after = consecutive_frames(tl, tag_id, j, 1, max_after, max_gap_s) if max_after > 0 and j < tl.times_s.size else []
    if before and after and tl.times_s[after[0]] - tl.times_s[before[0]] <= max_gap_s:
        return before[::-1] + after
    if extrapolate and len(before) == 2 and not after:
        d = tl.tags[before[0]][tag_id]
        if t - (tl.times_s[before[0]] + ld * d.center_px[1]) <= max_gap_s:
            return before[::-1]
    return None


def align_camera_rolling(tl: CameraTimeline, tag_ids: list[int], t: float, max_gap_s: float,
                         extrapolate: bool = False, detector_sigma_px: float = 0.3,
                         max_after: int = 2) -> list[TagDetection]:
    """The rolling-shutter camera's detections of the tags brought to instant t (s), each
    point from its own row's time; a tag whose frames cannot say where it was is left out.
    Tags brought through as many frames (the usual case) are computed in one batched pass,
    each through its own frames."""
    lo, hi = _window(tl, t)
    ld = tl.line_delay_s
    groups: dict[int, list[tuple[int, list[int]]]] = {}
    for tid in tag_ids:
        nodes = _tag_nodes(tl, tid, t, lo, hi, max_gap_s, extrapolate, max_after)
        if nodes is not None:
            groups.setdefault(len(nodes), []).append((tid, nodes))
    out: list[TagDetection] = []
    for n, members in groups.items():
        tids = [tid for tid, _ in members]
        node_idx = np.array([nodes for _, nodes in members]).T  # (n, G) each tag's frames
        g = len(tids)
        pts = np.array([[tl.tags[k][tid].points_px for tid, k in zip(tids, row)] for row in node_idx.tolist()])
        tau = point_times_s(tl.times_s[node_idx], pts, ld)  # (n, G, 5)
        w = lagrange_weights_per_point(tau, t)
        p = np.einsum("ngp,ngpc->gpc", w, pts)
        if n >= 3:
            far = np.argmax(np.abs(tau[:, :, 0] - t), axis=0)  # (G,) each tag's farthest node
            keep = np.array([[k for k in range(n) if k != f] for f in far])  # (G, n - 1)
            gi = np.arange(g)[None, :]
            tau_l, pts_l = tau[keep.T, gi], pts[keep.T, gi]
            p_lower = np.einsum("ngp,ngpc->gpc", lagrange_weights_per_point(tau_l, t), pts_l)
            model_px2 = ((p - p_lower) ** 2).sum(axis=2).max(axis=1)
        else:
            model_px2 = np.zeros(g)
        noise_gain2 = np.maximum((w * w).sum(axis=0).max(axis=1) - 1.0, 0.0)
        dt = tau[-1, :, 0] - tau[0, :, 0]
        d2 = ((pts[-1] - pts[0]) ** 2).sum(axis=2).max(axis=1)
        speed2 = np.divide(d2, dt**2, out=np.zeros(g), where=(dt > 0)) if n > 1 else np.zeros(g)
        row_spread = np.abs(pts[:, :, :, 1] - tl.row_center_px).max(axis=(0, 2))
        timing_px2 = speed2 * (tl.jitter_s**2 + (row_spread * tl.line_delay_sigma_s) ** 2)
        sigma = np.sqrt(timing_px2 + model_px2 + noise_gain2 * detector_sigma_px**2).tolist()
        nearest = np.argmin(np.abs(tau[:, :, 0] - t), axis=0)
        for j, (tid, nodes) in enumerate(members):
            d0 = tl.tags[nodes[int(nearest[j])]][tid]
            margin = min(tl.tags[k][tid].decision_margin for k in nodes)
            out.append(TagDetection.from_points(tl.name, d0.frame, tid, p[j], margin, d0.hamming, sigma[j]))
    order = {tid: k for k, tid in enumerate(tag_ids)}
    out.sort(key=lambda d: order[d.tag_id])
    return out

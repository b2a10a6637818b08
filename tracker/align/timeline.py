"""Time alignment: every camera's tag observations brought to one instant.

Free-running cameras expose at their own phases (and slightly different rates), so frame k
of two cameras is not one instant. For an instant T, each camera's detection of a tag is
interpolated between that camera's frames around T: Lagrange interpolation of the 2D
corners (distorted pixels) through up to two frames before and two after T (cubic; fewer
where the tag or a frame is missing), or, when extrapolation is allowed (live `predict`),
linear extrapolation from the last two frames. A camera whose frames around T are further
apart than `max_gap_s` (a dropped frame, a stall) or that has no frame after T (when
extrapolation is not allowed) leaves the instant: never a silent extrapolation over a gap.

Honest uncertainty: each aligned view carries `alignment_sigma_px`, the pixel noise the
alignment added: the tag's image speed times the camera's timestamp noise, the change
between the interpolant and the next lower order (its truncation error), and the detector
noise amplified by extrapolation weights. Fusion weights views by it (tracker/fuse/fusion.py).

Times here are on the common clock: a camera's reported capture time minus its
`time_offset_s` (rig file), see `corrected_times`.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from tracker.align.camera_timeline import (
    EXACT_S,
    MAX_SAME_INSTANT_S,
    MODES,
    CameraTimeline,
    consecutive_frames,
    tags_by_id,
    timestamp_jitter_s,
)
from tracker.align.rolling import align_camera_rolling
from tracker.datatypes import FrameSet, TagDetection

def corrected_times(reported_s: np.ndarray, time_offset_s: float) -> np.ndarray:
    """Reported capture times -> common clock: a camera whose timestamps are late by
    time_offset_s (rig file) captured each frame that much earlier."""
    return np.asarray(reported_s, dtype=np.float64) - time_offset_s


def lagrange_weights(t_nodes: np.ndarray, t: float) -> np.ndarray:
    """(n,) weights w with p(t) = sum_i w_i y_i for the polynomial through (t_nodes, y)."""
    ts = [float(x) for x in t_nodes]  # two to four nodes: plain floats beat array calls
    w = []
    for i, ti in enumerate(ts):
        wi = 1.0
        for j, tj in enumerate(ts):
            if i != j:
                wi *= (t - tj) / (ti - tj)
        w.append(wi)
    return np.array(w)


def _points(tl: CameraTimeline, k: int, tag_id: int) -> np.ndarray:
    return tl.tags[k][tag_id].points_px  # (5, 2): centre, then corners


def _speeds_px_s(tl: CameraTimeline, first: list[int], last: list[int], tag_ids: list[int]) -> np.ndarray:
    """(G,) each tag's fastest image point speed (px/s) between its frames first and last."""
    dp = np.array([_points(tl, b, tid) - _points(tl, a, tid) for a, b, tid in zip(first, last, tag_ids)])
    dt = tl.times_s[last] - tl.times_s[first]
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.linalg.norm(dp, axis=2).max(axis=1) / dt
    return np.where(np.asarray(last) != np.asarray(first), v, 0.0)


def frame_at_instant(tl: CameraTimeline, t: float, i: int) -> int | None:
    """The camera's frame taken at t (within tl.same_instant_s; the nearer of i-1 and i, where
    times[i-1] <= t < times[i]), or None."""
    times, tol = tl.times_s, max(tl.same_instant_s, EXACT_S)
    before = t - times[i - 1] if i >= 1 else np.inf
    after = times[i] - t if i < times.size else np.inf
    if min(before, after) > tol:
        return None
    return i - 1 if before <= after else i


def _nodes(tl: CameraTimeline, tag_id: int | None, t: float, i: int, max_gap_s: float, extrapolate: bool,
           max_after: int) -> tuple[list[int], int | None] | None:
    """The frames through which tag_id is brought to t (times[i-1] <= t < times[i]) and
    the frame at t itself when there is one; None when the frames cannot say where it was.
    tag_id None: the frames for a tag seen in every frame (those of any tag seen in all of
    them, since each tag's frames are the same runs stopped at its first absence)."""
    times = tl.times_s
    a = i - 1
    k = frame_at_instant(tl, t, i)
    if k is not None:
        if tag_id is not None and tag_id not in tl.tags[k]:
            return None
        return consecutive_frames(tl, tag_id, k, -1, 2, max_gap_s)[::-1] + consecutive_frames(tl, tag_id, k + 1, 1, 1, max_gap_s), k
    before = consecutive_frames(tl, tag_id, a, -1, 2, max_gap_s) if a >= 0 else []
    after = consecutive_frames(tl, tag_id, i, 1, max_after, max_gap_s) if max_after > 0 else []
    if before and after and times[after[0]] - times[before[0]] <= max_gap_s:
        return before[::-1] + after, None
    if extrapolate and len(before) == 2 and t - times[before[0]] <= max_gap_s:
        return before[::-1], None
    return None


def align_camera(tl: CameraTimeline, tag_ids: list[int], t: float, max_gap_s: float, extrapolate: bool = False,
                 detector_sigma_px: float = 0.3, max_after: int = 2) -> list[TagDetection]:
    """The camera's detections of the tags brought to instant t (s); a tag whose frames
    cannot say where it was then is left out. max_after: frames after t to use (live
    interpolation uses one, so as not to wait for a second). Tags brought through the same
    frames (the usual case) share one set of interpolation weights and one batched pass."""
    if tl.line_delay_s or tl.line_delay_sigma_s:
        return align_camera_rolling(tl, tag_ids, t, max_gap_s, extrapolate, detector_sigma_px, max_after)
    i = int(np.searchsorted(tl.times_s, t, side="right"))  # times[i-1] <= t < times[i]
    out: list[TagDetection] = []
    groups: dict[tuple[int, ...], list[int]] = {}
    exact: list[tuple[int, list[int], int]] = []
    every = _nodes(tl, None, t, i, max_gap_s, extrapolate, max_after)
    if every is None:  # no tag's frames can do better than all frames'
        return out
    # the usual case, tags seen in all of those frames, without a search per tag
    common = set(tag_ids).intersection(*[tl.tags[k].keys() for k in every[0]])
    for tid in tag_ids:
        found = every if tid in common else _nodes(tl, tid, t, i, max_gap_s, extrapolate, max_after)
        if found is None:
            continue
        nodes, at_t = found
        if at_t is not None:
            exact.append((tid, nodes, at_t))
        else:
            groups.setdefault(tuple(nodes), []).append(tid)
    if exact:
        sig = _speeds_px_s(tl, [n[0] for _, n, _ in exact], [n[-1] for _, n, _ in exact], [tid for tid, _, _ in exact])
        k = exact[0][2]  # one frame at the instant for every tag
        off_s = abs(t - tl.times_s[k])  # beyond EXACT_S: a clock estimate's few tens of microseconds
        timing_s = tl.jitter_s if off_s <= EXACT_S else float(np.hypot(tl.jitter_s, off_s))
        for (tid, _, _), sigma in zip(exact, (sig * timing_s).tolist()):
            d = tl.tags[k][tid]
            out.append(d if sigma == 0.0 else TagDetection.from_points(d.camera, d.frame, d.tag_id, d.points_px,
                                                                       d.decision_margin, d.hamming, sigma))
    for nodes_t, tids in groups.items():
        nodes = list(nodes_t)
        t_nodes = tl.times_s[nodes]
        n, g = len(nodes), len(tids)
        pts = np.array([[tl.tags[k][tid].points_px for tid in tids] for k in nodes]).reshape(n, g * 10)
        w = lagrange_weights(t_nodes, t)
        p = (w @ pts).reshape(g, 5, 2)
        # truncation error: the change from the interpolant of one node fewer (the farthest one)
        if n >= 3:
            far = int(np.argmax(np.abs(t_nodes - t)))
            keep = [k for k in range(n) if k != far]
            p_lower = (lagrange_weights(t_nodes[keep], t) @ pts[keep]).reshape(g, 5, 2)
            model_px2 = ((p - p_lower) ** 2).sum(axis=2).max(axis=1)
        else:
            model_px2 = 0.0
        noise_gain2 = max(float(w @ w) - 1.0, 0.0)  # > 0 only when extrapolating
        # timing noise: each tag's fastest image point (px/s) between the first and last node
        dt = t_nodes[-1] - t_nodes[0]
        d2 = ((pts[-1] - pts[0]).reshape(g, 5, 2) ** 2).sum(axis=2).max(axis=1)
        timing_px2 = d2 * (tl.jitter_s / dt) ** 2 if n > 1 and dt > 0 else np.zeros(g)
        sigma = np.sqrt(timing_px2 + model_px2 + noise_gain2 * detector_sigma_px**2).tolist()
        nearest = nodes[int(np.argmin(np.abs(t_nodes - t)))]
        for gi, tid in enumerate(tids):
            d0 = tl.tags[nearest][tid]
            margin = min([tl.tags[k][tid].decision_margin for k in nodes])
            out.append(TagDetection.from_points(tl.name, d0.frame, tid, p[gi], margin, d0.hamming, sigma[gi]))
    order = {tid: k for k, tid in enumerate(tag_ids)}
    out.sort(key=lambda d: order[d.tag_id])
    return out


def align_tag(tl: CameraTimeline, tag_id: int, t: float, max_gap_s: float, extrapolate: bool = False,
              detector_sigma_px: float = 0.3, max_after: int = 2) -> TagDetection | None:
    """One tag: the camera's detection of tag_id brought to instant t (s), or None. See
    align_camera."""
    out = align_camera(tl, [tag_id], t, max_gap_s, extrapolate, detector_sigma_px, max_after)
    return out[0] if out else None


def covering_frame(tl: CameraTimeline, t: float, max_gap_s: float, extrapolate: bool = False) -> int | None:
    """The camera's frame nearest to t when its frames cover t: one at t, or one on each
    side at most max_gap_s apart (or, extrapolating, one at most max_gap_s before t); else
    None (the camera leaves the instant)."""
    times = tl.times_s
    i = int(np.searchsorted(times, t, side="right"))
    a, b = i - 1, i
    k = frame_at_instant(tl, t, i)
    if k is not None:
        return k
    if a >= 0 and b < times.size and times[b] - times[a] <= max_gap_s:
        return a if t - times[a] <= times[b] - t else b
    if extrapolate and a >= 0 and t - times[a] <= max_gap_s:
        return a
    return None


def max_gap_for(tl: CameraTimeline, max_gap_s: float | None) -> float:
    """The largest frame interval bridged: max_gap_s, or 1.5 frame periods of the camera
    (none while its period is unknown: only its frames at an instant are used)."""
    if max_gap_s is not None:
        return max_gap_s
    return 1.5 * tl.period_s if tl.period_s > 0 else 0.0


def align_frame_set(timelines: dict[str, CameraTimeline], tag_ids: list[int], frame: int, t: float,
                    mode: str = "interpolate", max_gap_s: float | None = None, detector_sigma_px: float = 0.3,
                    max_after: int = 2) -> FrameSet:
    """Every camera's observations of the wanted tags at instant t (s): a FrameSet whose
    missing cameras are those with no frame within the gap of t."""
    if mode not in MODES:
        raise ValueError(f"sync.mode: expected one of {MODES}, got {mode!r}")
    detections: dict[str, list[TagDetection]] = {}
    capture_times: dict[str, float] = {}
    missing = []
    for cam, tl in timelines.items():
        gap = max_gap_for(tl, max_gap_s)
        k = covering_frame(tl, t, gap, mode == "predict")
        if k is None:
            missing.append(cam)
            continue
        capture_times[cam] = float(tl.times_s[k])
        detections[cam] = align_camera(tl, tag_ids, t, gap, mode == "predict", detector_sigma_px, max_after)
    return FrameSet(frame, t, detections, tuple(missing), capture_times)


def reference_instants(tl: CameraTimeline, others: list[CameraTimeline], rate_hz: float | None = None,
                       ) -> list[tuple[float, int | None]]:
    """Output instants (t s, source frame or None) within the span that every camera
    covers (no camera can be interpolated before its first frame or after its last): every
    frame of the reference camera `tl` there, or a fixed rate."""
    spans = [x.times_s for x in [tl, *others] if x.times_s.size]
    if not spans:
        return []
    t0, t1 = max(s[0] for s in spans), min(s[-1] for s in spans)
    if rate_hz is None:
        return [(float(t), tl.source_index[k] if tl.source_index else k) for k, t in enumerate(tl.times_s)
                if t0 - EXACT_S <= t <= t1 + EXACT_S]
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1 if t1 >= t0 else 0
    start = np.ceil(t0 * rate_hz - 1e-9) / rate_hz
    return [(float(start + k / rate_hz), None) for k in range(n) if start + k / rate_hz <= t1]


def align_sequence(timelines: dict[str, CameraTimeline], tag_ids: list[int], reference: str,
                   mode: str = "interpolate", rate_hz: float | None = None, max_gap_s: float | None = None,
                   detector_sigma_px: float = 0.3) -> Iterator[tuple[FrameSet, int | None]]:
    """Offline: (FrameSet, reference source frame or None) for every output instant."""
    ref = timelines[reference]
    others = [tl for n, tl in timelines.items() if n != reference]
    for n, (t, src) in enumerate(reference_instants(ref, others, rate_hz)):
        yield align_frame_set(timelines, tag_ids, n, t, mode, max_gap_s, detector_sigma_px), src

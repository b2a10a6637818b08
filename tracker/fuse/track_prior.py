"""What is known of a joint besides this frame's one view: its recent multi-view track.

- ``JointTracks`` keeps each joint's last multi-view estimates (time, position, covariance)
  and predicts its position at another instant at constant velocity, with a covariance
  that grows with the time since (velocity error and an acceleration bound).
- ``with_track_prior``: a one-view (``mono``) estimate combined with that prediction by
  information fusion. The single view fixes the tag's direction from its camera well and
  its depth (from the tag's apparent size) poorly; the track fixes the depth. The result
  keeps method ``mono`` (one camera's detection was used) and says ``mono_prior: track``.
- ``predicted_pixels``: where the predicted joints fall in each camera, so a camera that
  missed a tag can look for it again there (tracker/detect/research.py).
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np

from tracker.datatypes import JointEstimate
from tracker.geometry.camera import Camera

MAX_TRACK_AGE_S = 0.25  # a prediction from multi-view estimates older than this is not made
ACCEL_M_S2 = 20.0  # acceleration the prediction allows (measured: the fast simulated arm's wrist reaches ~12 m/s^2)
MAX_PRIOR_CHI2 = 25.0  # a mono estimate this far (Mahalanobis^2) from the prediction: one of them is wrong
MULTI_VIEW = ("nview", "pairwise_centroid")


class JointTracks:
    """Each joint's recent multi-view estimates: (t s, position (3,) m, covariance (3, 3) m^2)."""

    def __init__(self, keep: int = 4):
        self._hist: dict[str, deque] = {}
        self.keep = keep

    def update(self, timestamp: float, estimates: list[JointEstimate]) -> None:
        for e in estimates:
            if e.method in MULTI_VIEW and len(e.views) >= 2 and e.covariance_m2 is not None:
                h = self._hist.setdefault(e.name, deque(maxlen=self.keep))
                if h and timestamp <= h[-1][0]:
                    continue
                h.append((float(timestamp), np.asarray(e.position_w, dtype=np.float64), np.asarray(e.covariance_m2)))

    def predict(self, name: str, timestamp: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(position (3,) m, covariance (3, 3) m^2) of the joint at timestamp, from its last
        two multi-view estimates, or None when there are not two recent ones."""
        h = self._hist.get(name)
        if not h or len(h) < 2:
            return None
        (t0, p0, c0), (t1, p1, c1) = h[-2], h[-1]
        dt = timestamp - t1
        if dt < 0 or timestamp - t0 > MAX_TRACK_AGE_S + (t1 - t0) or t1 <= t0:
            return None
        r = dt / (t1 - t0)
        pos = p1 + (p1 - p0) * r
        cov = (1 + r) ** 2 * c1 + r**2 * c0 + np.eye(3) * (0.5 * ACCEL_M_S2 * (dt + (t1 - t0)) ** 2) ** 2
        return pos, cov


def with_track_prior(e: JointEstimate, prior: tuple[np.ndarray, np.ndarray] | None) -> JointEstimate:
    """A mono estimate combined with the joint's predicted position (information fusion);
    unchanged without a prediction, or when the two disagree beyond MAX_PRIOR_CHI2."""
    if prior is None or e.method != "mono" or e.covariance_m2 is None:
        return e
    xp, Cp = prior
    xm, Cm = np.asarray(e.position_w, dtype=np.float64), np.asarray(e.covariance_m2, dtype=np.float64)
    d = xm - xp
    try:
        if float(d @ np.linalg.solve(Cm + Cp, d)) > MAX_PRIOR_CHI2:
            return e
        Im, Ip = np.linalg.inv(Cm), np.linalg.inv(Cp)
        C = np.linalg.inv(Im + Ip)
    except np.linalg.LinAlgError:
        return e
    C = 0.5 * (C + C.T)
    x = C @ (Im @ xm + Ip @ xp)
    return replace(e, position_w=x, covariance_m2=C, mono_prior="track")


def predicted_pixels(cameras: dict[str, Camera], positions_w: dict[int, np.ndarray], size_m: dict[int, float]
                     ) -> dict[str, dict[int, tuple[np.ndarray, float]]]:
    """camera -> tag id -> (predicted centre (2,) distorted px, expected edge px) for the tags
    whose predicted position (3,) m falls inside that camera's image."""
    out: dict[str, dict[int, tuple[np.ndarray, float]]] = {}
    for name, cam in cameras.items():
        w, h = cam.image_size
        for tid, X in positions_w.items():
            Z = float((cam.R @ X + cam.t)[2])
            if Z <= 0.05:
                continue
            uv = cam.project(X[None])[0]
            if not np.all(np.isfinite(uv)) or not (0 <= uv[0] < w and 0 <= uv[1] < h):
                continue
            out.setdefault(name, {})[tid] = (uv, float(cam.K[0, 0]) * size_m[tid] / Z)
    return out


def with_link_prior(e: JointEstimate, links: list[tuple[np.ndarray, np.ndarray, float, float]]) -> JointEstimate:
    """A mono estimate put at the known distances from neighbours on rigid links.

    links: (neighbour's position (3,) m, its covariance (3, 3) m^2, distance m, its sigma m)
    for each neighbour measured by several cameras. Each is the measurement |x - p_n| = L,
    linearised about the estimate (re-linearised twice), added as information along
    n = (x - p_n) / |x - p_n| with variance sigma_L^2 + n^T C_n n. The one view fixes the
    directions across its ray; a link fixes the position along itself, so the depth as far
    as the link points along the view ray (a link square to the ray adds nothing)."""
    if e.method != "mono" or e.covariance_m2 is None or not links:
        return e
    x0 = np.asarray(e.position_w, dtype=np.float64)
    C0 = np.asarray(e.covariance_m2, dtype=np.float64)
    try:
        I0 = np.linalg.inv(C0)
    except np.linalg.LinAlgError:
        return e
    x = x0.copy()
    for _ in range(3):
        info, vec = I0.copy(), I0 @ x0
        for pn, Cn, L, sL in links:
            r = x - pn
            dist = float(np.linalg.norm(r))
            if dist < 1e-6:
                continue
            n = r / dist
            var = sL**2 + float(n @ Cn @ n)
            # n . x = L + n . p_n  (linearised |x - p_n| = L)
            info += np.outer(n, n) / var
            vec += n * (L + float(n @ pn)) / var
        try:
            C = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return e
        x = C @ vec
    # the links must agree with the view: a neighbour further than the link allows (a wrong
    # detection, a wrong distance) leaves the estimate as it was
    d = x - x0
    if float(d @ I0 @ d) > MAX_PRIOR_CHI2:
        return e
    C = 0.5 * (C + C.T)
    tag = "link" if e.mono_prior is None else f"{e.mono_prior}+link"
    return replace(e, position_w=x, covariance_m2=C, mono_prior=tag)

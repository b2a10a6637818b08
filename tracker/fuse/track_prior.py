"""What is known of a joint besides this frame's one view: its recent multi-view track.

- ``JointTracks`` keeps each joint's last multi-view estimates (time, position, covariance)
  and predicts its position at another instant at constant velocity, with a covariance
  that grows with the time since (velocity error and an acceleration bound).
- ``with_track_prior``: a one-view (``mono``) estimate combined with that prediction by
  information fusion. The single view fixes the tag's direction from its camera well and
  its depth (from the tag's apparent size) poorly; the track fixes the depth. The result
  keeps method ``mono`` (one camera's detection was used) and says ``mono_prior: track``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np

from tracker.datatypes import JointEstimate

MAX_TRACK_AGE_S = 0.25  # a prediction from multi-view estimates older than this is not made
ACCEL_M_S2 = 20.0  # acceleration the prediction allows (measured: the fast simulated arm's wrist reaches ~12 m/s^2)
MAX_PRIOR_CHI2 = 25.0  # a mono estimate this far (Mahalanobis^2) from the prediction: one of them is wrong
MULTI_VIEW = ("nview", "pairwise_centroid")
NEAR_ROOT_MARGIN_M = 0.01  # the link's other root must be this much further from the mono depth as well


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

    def predict_all(self, timestamp: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """joint name -> predict(name, timestamp), for every joint that has a prediction."""
        out = {}
        for name in self._hist:
            p = self.predict(name, timestamp)
            if p is not None:
                out[name] = p
        return out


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


def with_link_prior(e: JointEstimate, camera_center_w: np.ndarray,
                    links: list[tuple[np.ndarray, np.ndarray, float, float]]) -> JointEstimate:
    """A mono estimate put at the known distances from neighbours on rigid links.

    The one view fixes the tag's ray from its camera (centre camera_center_w (3,) m) well
    and the depth along it poorly. links: (neighbour's position (3,) m, its covariance
    (3, 3) m^2, distance m, its sigma m) for each neighbour measured by several cameras.
    Each gives the depth s where the ray meets the sphere |x - p_n| = L (the root nearer
    the mono depth; none when the ray misses it or the other root is nearly as near), with sigma
    (sigma_L^2 + n^T C_n n)^0.5 / |cos| (cos: between the ray and n = (x - p_n) / L, so a
    link square to the ray adds little). The depths are fused along the ray; the directions
    across it keep the mono covariance."""
    if e.method != "mono" or e.covariance_m2 is None or not links:
        return e
    C0 = np.asarray(e.covariance_m2, dtype=np.float64)
    x0 = np.asarray(e.position_w, dtype=np.float64)
    c = np.asarray(camera_center_w, dtype=np.float64)
    s0 = float(np.linalg.norm(x0 - c))
    if s0 <= 0:
        return e
    d = (x0 - c) / s0
    var0 = float(d @ C0 @ d)
    info, acc = 1.0 / var0, s0 / var0
    used = False
    for pn, Cn, L, sL in links:
        q = np.asarray(pn, dtype=np.float64) - c
        b = float(d @ q)
        disc = b * b - float(q @ q) + L * L
        n_t = c + b * d - pn  # from the neighbour to the ray's closest point: square to the ray
        n_t = n_t / max(float(np.linalg.norm(n_t)), 1e-9)
        var_t = sL**2 + float(n_t @ Cn @ n_t)  # (the tangent depth b hardly depends on either)
        if disc <= var_t:
            # the ray (nearly) touches the sphere: the depth is the closest point's, to within
            # the sphere's radius error and the (small) chord
            s_l, var_l = b, var_t + max(disc, 0.0) + float(d @ Cn @ d)
        else:
            roots = [b - np.sqrt(disc), b + np.sqrt(disc)]
            k = int(np.argmin([abs(r - s0) for r in roots]))
            n = (c + roots[k] * d - pn) / L
            cos = abs(float(n @ d))
            var_l = (sL**2 + float(n @ Cn @ n)) / max(cos, 1e-3) ** 2
            if abs(roots[1 - k] - s0) < 3.0 * abs(roots[k] - s0) + 3.0 * np.sqrt(var_l) + NEAR_ROOT_MARGIN_M:
                # both roots are plausible: the link cannot tell which (the mono depth's own
                # sigma is not used to decide: it carries the IPPE ambiguity, far above its
                # error; their middle was measured worse than the mono depth)
                continue
            s_l = roots[k]
        if (s_l - s0) ** 2 > MAX_PRIOR_CHI2 * (var0 + var_l):
            continue  # far from the view's depth: a wrong neighbour or distance
        info += 1.0 / var_l
        acc += s_l / var_l
        used = True
    if not used:
        return e
    s = acc / info
    P = np.eye(3) - np.outer(d, d)
    scale = s / s0
    C = scale**2 * (P @ C0 @ P) + np.outer(d, d) / info
    C = 0.5 * (C + C.T)
    tag = "link" if e.mono_prior is None else f"{e.mono_prior}+link"
    return replace(e, position_w=c + s * d, covariance_m2=C, mono_prior=tag)

"""Calibration check while measuring: is one camera's pose or intrinsics no longer right?

A camera that was bumped, or whose calibration was wrong from the start, still passes the
view gate when it is only a little off (0.5 degrees stays under the default 3 px), and its
error then goes into every fused position. Residuals against the fused position do not
show which camera it is (the fit spreads the error over all of them), but the cameras'
pairwise agreement does: the tag centre triangulated from a pair of good cameras
reprojects to within noise (tenths of a pixel), and every pair that includes the bad
camera disagrees. A pair agrees when its median RMS residual over the window is within
max(floor_px, ratio x that of the best pair): relative, because what good cameras achieve
depends on the lenses, the calibration and the tags (measured on the simulator: 0.02 px for
a good pair, 0.2 px for pairs with a camera 0.5 degrees off). A camera is suspect when no
pair with it agrees while some pair without it does; when even the best pair is beyond
rig_px, the rig as a whole is suspect and no camera can be singled out.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from tracker.datatypes import JointEstimate


@dataclass(frozen=True)
class PairAgreement:
    """median_px: median over the window of the RMS residual of tag centres triangulated
    from this pair of cameras alone (pixels), over n tag sightings."""

    median_px: float
    n: int


class CalibrationCheck:
    """Pairwise agreement of the cameras over the last window_s seconds of frame sets."""

    def __init__(self, floor_px: float = 0.15, ratio: float = 4.0, rig_px: float = 1.0, window_s: float = 10.0,
                 min_samples: int = 30, max_samples: int = 5000, refresh_s: float = 0.5, noise=None):
        self.floor_px = floor_px
        # the rig's noise model (tracker/fuse/noise.py RunningNoise) or None. A pair of good
        # cameras of residual scale s agrees to ~0.5 s (median RMS of a two-view point), so the
        # floor is 1.5 s and rig_px at least 3 s, with s the median of the rig file's figures:
        # not the learnt ones, which a miscalibrated camera inside the gate inflates
        self.noise = noise
        self.ratio = ratio
        self.rig_px = rig_px
        self.window_s = window_s
        self.min_samples = min_samples
        # per pair: capture times and residuals (px) of the window, oldest first
        self._times: dict[tuple[str, str], deque] = {}
        self._values: dict[tuple[str, str], deque] = {}
        self._max = max_samples
        self._lock = threading.Lock()
        # the medians are recomputed at most every refresh_s (wall clock): the server and
        # the status line ask several times a second, over up to 15 pairs x 5000 samples
        self.refresh_s = refresh_s
        self._cached: dict[tuple[str, str], PairAgreement] | None = None
        self._cached_at = -np.inf

    def add(self, timestamp: float, estimates: list[JointEstimate]) -> None:
        """The estimates of one frame set (timestamp in seconds)."""
        with self._lock:
            for e in estimates:
                for pair, r in (e.pair_residuals_px or {}).items():
                    key = tuple(sorted(pair))
                    ts = self._times.get(key)
                    if ts is None:
                        ts = self._times[key] = deque(maxlen=self._max)
                        self._values[key] = deque(maxlen=self._max)
                    vs = self._values[key]
                    ts.append(timestamp)
                    vs.append(r)
                    while ts and ts[0] < timestamp - self.window_s:
                        ts.popleft()
                        vs.popleft()

    def pairs(self) -> dict[tuple[str, str], PairAgreement]:
        """Every pair with enough sightings in its window (relative to its newest one)."""
        now = time.monotonic()
        with self._lock:
            if self._cached is not None and now - self._cached_at < self.refresh_s:
                return self._cached
            out = {}
            for pair, vs in self._values.items():
                if len(vs) >= self.min_samples:
                    out[pair] = PairAgreement(float(np.median(np.fromiter(vs, dtype=np.float64, count=len(vs)))),
                                              len(vs))
            self._cached, self._cached_at = out, now
        return out

    def camera_medians(self) -> dict[str, float]:
        """Each camera: the lowest median among its pairs (px); low = it agrees with someone."""
        out: dict[str, float] = {}
        for (a, b), p in self.pairs().items():
            for c in (a, b):
                out[c] = min(out.get(c, np.inf), p.median_px)
        return out

    def noise_px(self) -> float:
        """The median of the rig file's residual scales (px), 0 without any."""
        scales = list(self.noise.initial.scale_px.values()) if self.noise is not None else []
        return float(np.median(scales)) if scales else 0.0

    def residual_scales(self) -> dict[str, float]:
        """camera -> its residual scale (px) in the noise model (empty without one)."""
        return self.noise.scales_px() if self.noise is not None else {}

    def limit_px(self, pairs: dict[tuple[str, str], PairAgreement]) -> float:
        """The residual up to which a pair agrees: floor_px, 1.5x the rig's median residual
        scale, or ratio x the best pair's, whichever is largest."""
        return max(self.floor_px, 1.5 * self.noise_px(), self.ratio * min(p.median_px for p in pairs.values()))

    def suspects(self) -> tuple[list[str], bool]:
        """(cameras that disagree with every other camera while some pair agrees, whether the
        rig as a whole is suspect: even its best pair is beyond rig_px)."""
        pairs = self.pairs()
        if not pairs:
            return [], False
        if min(p.median_px for p in pairs.values()) > max(self.rig_px, 3.0 * self.noise_px()):
            return [], True
        limit = self.limit_px(pairs)
        agree = {p for p, a in pairs.items() if a.median_px <= limit}
        cams = {c for p in pairs for c in p}
        bad = sorted(c for c in cams if all(p not in agree for p in pairs if c in p))
        return bad, False

    def warnings(self) -> list[str]:
        """One line per finding, for logs and the health endpoint."""
        bad, whole_rig = self.suspects()
        if not bad and not whole_rig:
            return []
        med = self.camera_medians()
        if whole_rig:
            return [f"no two cameras agree on the tag positions (best pair {min(med.values()):.2f} px, limit "
                    f"{self.rig_px:g} px): the rig's calibration is suspect; recalibrate"]
        limit = self.limit_px(self.pairs())
        return [f"{c}: disagrees with every other camera (its best pair {med[c]:.2f} px, limit {limit:.2f} px): "
                "calibration suspect (camera moved?); recalibrate its extrinsics" for c in bad]

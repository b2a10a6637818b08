"""Score the whole tracking step (real AprilTag detection on rendered frames, then fusion)
on a simulated scene against its exact truth: detection recall per joint-tag/frame pair,
wrong detections, the methods used and the position errors. For tests and benchmarks
(benchmarks/poor_light.py); the rendered frames come from the render cache."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tracker.fuse.pipeline import Tracker
from tracker.io.config import DetectorConfig, FusionConfig, SimSettings
from tracker.sim.cache import cached_sim_frames
from tracker.sim.scene import SimWorld

WRONG_PX = 5.0  # a detection whose centre is further than this from the tag's true image is wrong
CHI2_3_MEDIAN = 2.366  # median of a chi-square with 3 degrees of freedom


@dataclass
class SimScore:
    frames: int
    pairs: int  # joint-tag/frame pairs
    views_hist: dict[int, int]  # number of cameras with a correct detection -> pairs
    wrong_detections: int  # joint-tag detections far from the tag's true image
    wrong_used: int  # of those, how many were in an estimate's views
    methods: dict[str, int]
    errors_mm: dict[str, np.ndarray] = field(default_factory=dict)  # method -> (n,) errors
    nees: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) e^T C^-1 e, all estimates
    reported: int = 0  # joint/frame pairs with an estimate
    extra: dict = field(default_factory=dict)

    @property
    def multi_view_fraction(self) -> float:
        return sum(n for v, n in self.views_hist.items() if v >= 2) / max(self.pairs, 1)

    def all_errors_mm(self) -> np.ndarray:
        return np.concatenate(list(self.errors_mm.values())) if self.errors_mm else np.zeros(0)

    def p96_mm(self, method: str | None = None) -> float:
        e = self.all_errors_mm() if method is None else self.errors_mm.get(method, np.zeros(0))
        return float(np.percentile(e, 96)) if e.size else float("nan")

    @property
    def nees_ratio(self) -> float:
        """Median normalised squared error over its expected median (1 = honest covariances)."""
        return float(np.median(self.nees) / CHI2_3_MEDIAN) if self.nees.size else float("nan")

    def row(self) -> dict:
        e = self.all_errors_mm()
        n_est = max(sum(self.methods.values()), 1)
        return {"pairs": self.pairs, "multi_view_pct": 100 * self.multi_view_fraction,
                "reported_pct": 100 * self.reported / max(self.pairs, 1),
                "mono_pct": 100 * self.methods.get("mono", 0) / n_est,
                "median_mm": float(np.median(e)) if e.size else float("nan"), "p96_mm": self.p96_mm(),
                "under_3mm_pct": 100 * float(np.mean(e < 3.0)) if e.size else float("nan"),
                "mono_p96_mm": self.p96_mm("mono"), "nview_p96_mm": self.p96_mm("nview"),
                "wrong_detections": self.wrong_detections, "wrong_used": self.wrong_used,
                "nees_ratio": self.nees_ratio, **self.extra}


def score_sim_tracking(sim: SimSettings, n_frames: int, detector: DetectorConfig = DetectorConfig(),
                       fusion: FusionConfig = FusionConfig(), progress: bool = False) -> SimScore:
    """Track the first n_frames frame sets of `sim` (triggered cameras, the true rig) and
    score every joint tag of every frame against the truth."""
    world = SimWorld(sim)
    frames = cached_sim_frames(sim, n_frames, progress=progress)
    scene = sim.scene_spec()
    tracker = Tracker(world.rig, scene, detector, fusion)
    hist: Counter = Counter()
    methods: Counter = Counter()
    errs: dict[str, list[float]] = {}
    nees: list[float] = []
    wrong = wrong_used = reported = 0
    try:
        for f in range(n_frames):
            images = {c: np.asarray(frames[c][f]) for c in world.rig.names}
            fs, poses = tracker.process(f, f / sim.fps, images)
            truth = world.true_centers(f)
            good: dict[int, set[str]] = {j.tag_id: set() for j in scene.joints}
            bad: dict[int, set[str]] = {j.tag_id: set() for j in scene.joints}
            for cam, dets in fs.detections.items():
                for d in dets:
                    if d.tag_id not in truth:
                        continue
                    uv = world.rig[cam].project(truth[d.tag_id][None])[0]
                    ok = np.linalg.norm(d.center_px - uv) <= WRONG_PX
                    (good if ok else bad)[d.tag_id].add(cam)
            for j in scene.joints:
                hist[len(good[j.tag_id])] += 1
                wrong += len(bad[j.tag_id])
            for j in poses[tracker.methods[0]].joints:
                methods[j.method] += 1
                reported += 1
                wrong_used += len(set(j.views) & bad[j.tag_id])
                e = np.asarray(j.position_m) - truth[j.tag_id]
                errs.setdefault(j.method, []).append(1e3 * float(np.linalg.norm(e)))
                cov = getattr(j, "covariance_m2", None)
                if cov is not None:
                    C = np.asarray(cov, dtype=np.float64).reshape(3, 3)
                    nees.append(float(e @ np.linalg.solve(C, e)))
    finally:
        tracker.close()
    return SimScore(n_frames, n_frames * len(scene.joints), dict(hist), wrong, wrong_used, dict(methods),
                    {m: np.array(v) for m, v in errs.items()}, np.array(nees), reported)

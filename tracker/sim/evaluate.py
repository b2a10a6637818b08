"""Score the whole tracking step (real AprilTag detection on rendered frames, then fusion)
on a simulated scene against its exact truth: detection recall per joint-tag/frame pair,
wrong detections, the methods used and the position errors. For tests and benchmarks
(benchmarks/poor_light.py); the rendered frames come from the render cache."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from tracker.datatypes import FrameSet, TagDetection
from tracker.detect.detector import TagDetector
from tracker.detect.settings import DetectorSettings
from tracker.fuse.pipeline import Tracker
from tracker.fuse.points import dlt_points
from tracker.fuse.settings import FusionSettings
from tracker.io.rig import CameraRig
from tracker.sim.cache import cache_root, cached_sim_frames
from tracker.sim.realism import realistic_rig
from tracker.sim.scene import SimWorld
from tracker.sim.settings import SimCameraSpec, SimRealism, SimSettings, default_sim_settings

LOOK_AT_M = np.array([0.0, 0.25, 0.2])  # the default simulated cameras' look-at point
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


def cameras_moved_to(sim: SimSettings, distances_m: tuple[float, ...], look_at_m: np.ndarray = LOOK_AT_M) -> SimSettings:
    """The scene with its cameras moved along their lines of sight to these distances (m)
    from look_at_m, one per camera in order."""
    if len(distances_m) != len(sim.cameras):
        raise ValueError(f"distances_m: one per camera ({len(sim.cameras)}), got {len(distances_m)}")
    cams = []
    for c, dist in zip(sim.cameras, distances_m):
        d = np.array(c.position_m) - look_at_m
        cams.append(c.model_copy(update={"position_m": tuple(look_at_m + dist * d / np.linalg.norm(d))}))
    return sim.model_copy(update={"cameras": cams})


def _correct_views(world: SimWorld, f: int, dets: dict[str, list[TagDetection]], truth: dict[int, np.ndarray]
                   ) -> tuple[dict[int, set[str]], dict[int, set[str]]]:
    """tag id -> cameras whose detection of it is within WRONG_PX of its true image, and
    -> cameras whose detection is further off."""
    good: dict[int, set[str]] = {t: set() for t in truth}
    bad: dict[int, set[str]] = {t: set() for t in truth}
    for cam, ds in dets.items():
        for d in ds:
            if d.tag_id not in truth:
                continue
            uv = world.rig[cam].project(truth[d.tag_id][None])[0]
            ok = np.linalg.norm(d.center_px - uv) <= WRONG_PX
            (good if ok else bad)[d.tag_id].add(cam)
    return good, bad


def score_sim_tracking(sim: SimSettings, n_frames: int, detector: DetectorSettings = DetectorSettings(),
                       fusion: FusionSettings = FusionSettings(), progress: bool = False,
                       reference: bool = False) -> SimScore:
    """Track the first n_frames frame sets of `sim` (triggered cameras, the true rig) and
    score every joint tag of every frame against the truth. reference: also search every
    image at full resolution with no margin threshold (the issue's reference for what can
    be seen): extra["reference_multi_view_pct"], and per joint the share of the frames where
    >= 2 cameras see it so that the joint was reported (extra["reported_where_visible_pct"])."""
    world = SimWorld(sim)
    frames = cached_sim_frames(sim, n_frames, progress=progress)
    scene = sim.scene_spec()
    tracker = Tracker(world.rig, scene, detector, fusion)
    ref_det = TagDetector(DetectorSettings(family=scene.tag_family, quad_decimate=1.0, decode_sharpening=1.0,
                                           min_decision_margin=0.0, adaptive_margin=False)) if reference else None
    ref_multi = 0
    visible: Counter = Counter()
    visible_reported: Counter = Counter()
    hist: Counter = Counter()
    methods: Counter = Counter()
    errs: dict[str, list[float]] = {}
    nees: list[float] = []
    mono_nees: list[float] = []
    wrong = wrong_used = reported = 0
    try:
        for f in range(n_frames):
            images = {c: np.asarray(frames[c][f]) for c in world.rig.names}
            fs, poses = tracker.process(f, f / sim.fps, images)
            truth = world.true_centers(f)
            good, bad = _correct_views(world, f, fs.detections, truth)
            for j in scene.joints:
                hist[len(good[j.tag_id])] += 1
                wrong += len(bad[j.tag_id])
            reported_now = {j.name for j in poses[tracker.methods[0]].joints}
            if ref_det is not None:
                ref_good, _ = _correct_views(world, f, {c: ref_det.detect(im, c, f) for c, im in images.items()}, truth)
                for j in scene.joints:
                    if len(ref_good[j.tag_id]) >= 2:
                        ref_multi += 1
                        visible[j.name] += 1
                        visible_reported[j.name] += j.name in reported_now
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
                    if j.method == "mono":
                        mono_nees.append(nees[-1])
    finally:
        times = tracker.times
        research = [d.status() for d in tracker.detection.detectors.values() if hasattr(d, "status")]
        tracker.close()
        if ref_det is not None:
            ref_det.close()
    extra = {}
    if reference:
        extra["reference_multi_view_pct"] = 100 * ref_multi / max(n_frames * len(scene.joints), 1)
        extra["reported_where_visible_pct"] = {j.name: 100 * visible_reported[j.name] / max(visible[j.name], 1)
                                               for j in scene.joints}
    extra["detect_ms_per_set"] = 1e3 * times.detect_s / max(times.frames, 1)
    extra["second_looks"] = sum(r.get("searches", 0) for r in research)
    extra["recovered"] = sum(r.get("recovered", 0) for r in research)
    extra["far_rejections"] = sum(r.get("far_rejections", 0) for r in research)
    extra["mono_nees_ratio"] = (float(np.median(mono_nees) / CHI2_3_MEDIAN) if mono_nees else float("nan"))
    return SimScore(n_frames, n_frames * len(scene.joints), dict(hist), wrong, wrong_used, dict(methods),
                    {m: np.array(v) for m, v in errs.items()}, np.array(nees), reported, extra)


# ---------------------------------------------------------------------------- the four-camera scene
def four_cameras(distance_m: float = 1.7) -> list[SimCameraSpec]:
    """Four cameras around LOOK_AT_M at distance_m, spread in azimuth and elevation."""
    az, el = np.radians([-145, -108, -72, -35]), np.radians([35, 45, 30, 40])
    return [SimCameraSpec(name=f"cam{k}", position_m=tuple(LOOK_AT_M + distance_m * np.array(
        [np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])), look_at_m=tuple(LOOK_AT_M))
        for k, (a, e) in enumerate(zip(az, el))]


def four_camera_scene(n_sets: int, realistic: bool = True, progress: bool = False
                      ) -> tuple[SimWorld, CameraRig, list[FrameSet]]:
    """(world, rig given to the tracker, detections of each frame set) of the four-camera
    scene the noise model is judged on: realistic adds sensor noise 4 DN, blur 0.9 px and a rig
    0.5 px RMS off (tracker/sim/realism.py). Frames come from the tests' render cache."""
    extra = dict(noise_sigma_dn=4.0, blur_sigma_px=0.9, realism=SimRealism(calibration_error_px=0.5)) if realistic else {}
    sim = default_sim_settings(frames=n_sets, seed=6, cameras=four_cameras(), **extra)
    world = SimWorld(sim)
    frames = cached_sim_frames(sim, n_sets, cache_dir=cache_root() / "tests", progress=progress)
    det = TagDetector()
    sets = [FrameSet(f, f / sim.fps, {c: det.detect(np.asarray(frames[c][f]), c, f) for c in world.rig.names})
            for f in range(n_sets)]
    det.close()
    return world, realistic_rig(sim, world.rig), sets


def dlt_center_errors(world: SimWorld, rig: CameraRig, sets: list[FrameSet], cameras: list[str]) -> np.ndarray:
    """(N,) metres: plain DLT of every tag centre over all of `cameras` that saw it (two or
    more), against the truth: the baseline nview is held to."""
    out = []
    for fs in sets:
        truth = world.true_centers(fs.frame)
        by: dict[int, dict[str, TagDetection]] = {}
        for c in cameras:
            for d in fs.detections.get(c, []):
                by.setdefault(d.tag_id, {})[c] = d
        for tid, dets in by.items():
            if tid in truth and len(dets) >= 2:
                ns = sorted(dets)
                Ms = np.array([[rig[c].projection_matrix for c in ns]])
                uv = np.array([[rig[c].undistort_pixels(dets[c].center_px[None])[0] for c in ns]])
                out.append(np.linalg.norm(dlt_points(Ms, uv)[0] - truth[tid]))
    return np.array(out)


def centre_observations(world: SimWorld, sets: list[FrameSet], cameras: list[str]
                        ) -> tuple[dict[tuple[int, int], dict[str, np.ndarray]], dict[tuple[int, int], np.ndarray]]:
    """Every tag centre of the frame sets as a single point (tracker/offline/real_points.py's
    observations): key (frame, tag id) -> {camera: (2,) distorted px}, and key -> (3,) its
    true position, metres."""
    obs: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    truth: dict[tuple[int, int], np.ndarray] = {}
    for fs in sets:
        tc = world.true_centers(fs.frame)
        for c in cameras:
            for d in fs.detections.get(c, []):
                if d.tag_id in tc:
                    obs.setdefault((fs.frame, d.tag_id), {})[c] = d.center_px
                    truth[(fs.frame, d.tag_id)] = tc[d.tag_id]
    return obs, truth

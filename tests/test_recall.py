"""Detection recall in poor light and motion blur, the second look for missing tags, the
per-tag diagnostics and one-view estimates helped by the track and rigid links (issue 12)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tracker.datatypes import JointEstimate
from tracker.detect.research import Researcher, diagnose
from tracker.detect.roi import RoiDetector
from tracker.detect.settings import DetectorSettings
from tracker.fuse.track_prior import with_link_prior
from tracker.sim.cache import cached_sim_frames
from tracker.sim.evaluate import cameras_moved_to, score_sim_tracking
from tracker.sim.scene import SimWorld
from tracker.sim.settings import default_sim_settings, poor_light

FRAMES = 20


def fast_poor_light():
    """Poor light (45%, noise 6 dn, 1 px blur, 1/60 s shutter) on a fast arm: 3 frames held,
    8 to swing to the next pose, so the wrist tag is motion-blurred by up to ~10 px."""
    return poor_light(default_sim_settings(frames=120, seed=1, move_frames=8, hold_frames=3))


def test_poor_light_scene_recall_and_accuracy():
    s = score_sim_tracking(fast_poor_light(), FRAMES)
    r = s.row()
    # before (sharpening 0.25, fixed margin 20, no second look, mono from the tag size):
    # 92% with >= 2 views, p96 10.6 mm on 30 frame sets (benchmarks/results.md poor_light)
    assert s.multi_view_fraction >= 0.80, r
    assert s.wrong_used == 0, r
    assert s.p96_mm() < 3.0, r
    assert r["reported_pct"] == 100.0, r


def test_far_cameras_in_poor_light_report_the_wrist_wherever_two_cameras_can_see_it():
    """Cameras at 2.7, 2.9 and 3.1 m, poor light: joint tags ~25 px. Before (sharpening
    0.25, margin 20) no joint was reported at all (benchmarks/results.md poor_light)."""
    sim = poor_light(cameras_moved_to(default_sim_settings(frames=120, seed=1), (2.7, 2.9, 3.1)))
    s = score_sim_tracking(sim, 12, reference=True)
    r = s.row()
    assert r["reported_where_visible_pct"]["joint3"] >= 95.0, r
    assert r["multi_view_pct"] >= r["reference_multi_view_pct"], r  # the second look finds more than a plain search
    assert s.wrong_used == 0 and s.p96_mm() < 3.0, r


def _frame_with_tag(tag_id: int = 2, camera: str = "cam1"):
    sim = fast_poor_light()
    img = np.asarray(cached_sim_frames(sim, FRAMES, progress=False)[camera][0])
    world = SimWorld(sim)
    uv = world.rig[camera].project(world.true_centers(0)[tag_id][None])[0]
    return img, uv


def test_second_look_finds_the_tag_near_its_prediction_and_rejects_far_ones():
    img, uv = _frame_with_tag()
    res = Researcher(DetectorSettings())
    try:
        d = res.search(img, 2, uv + [3.0, -2.0], 35.0, "cam1", 0)
        assert d is not None and np.linalg.norm(d.center_px - uv) < 1.0
        # predicted 15 px off with 5 px allowed: found, not used, counted
        assert res.search(img, 2, uv + [15.0, 0.0], 35.0, "cam1", 0, max_offset_px=5.0) is None
        assert res.far_rejections == 1 and res.recovered == 1
    finally:
        res.close()


def test_camera_status_tells_why_a_tag_is_missed():
    img, uv = _frame_with_tag()
    det = RoiDetector(DetectorSettings(), {1, 2, 3}, retry_interval_s=0.0, discover_async=False)
    try:
        for f in range(3):  # found tags are diagnosed one per frame
            det.detect(img, "cam1", f)
        st = det.status()
        assert st["tags"]["2"]["found"] and st["tags"]["2"]["reason"] == "ok"
        assert 20 < st["tags"]["2"]["size_px"] < 50 and 60 < st["tags"]["2"]["contrast_dn"] < 110
    finally:
        det.close()
    rng = np.random.default_rng(0)
    flat = np.clip(60 + rng.normal(0, 3, (200, 200)), 0, 255).astype(np.uint8)
    assert diagnose(flat, 1, np.array([100.0, 100.0]), 40.0, np.nan, False).reason == "too dark"
    assert diagnose(flat, 1, np.array([100.0, 100.0]), 9.0, np.nan, False).reason == "too small"
    step = np.full((200, 200), 30.0, np.float32)
    step[:, 100:] = 220.0
    for sigma, reason in ((1.0, "not found"), (4.0, "too blurred")):
        im = cv2.GaussianBlur(step, (0, 0), sigma).astype(np.uint8)
        dg = diagnose(im, 1, np.array([100.0, 100.0]), 40.0, np.nan, False)
        assert dg.reason == reason and dg.blur_px == pytest.approx(sigma, rel=0.3), dg


def test_link_prior_fixes_the_depth_of_a_one_view_estimate():
    """One camera at the origin looking along +z sees the joint 1 m away: 1 mm across the
    ray, 20 mm along it; a neighbour 0.15 m away, mostly further along the ray (as the next
    joint of an arm that leans toward or away from the camera), measured to 0.2 mm, fixes
    the depth."""
    rng = np.random.default_rng(3)
    truth = np.array([0.0, 0.0, 1.0])
    offset = np.array([0.05, 0.0, 0.14])
    neighbour = truth + offset
    L = float(np.linalg.norm(offset))
    C = np.diag([1e-3, 1e-3, 20e-3]) ** 2
    Cn = np.eye(3) * 2e-4**2
    nees, errs = [], []
    for _ in range(300):
        x = truth + rng.multivariate_normal(np.zeros(3), C)
        pn = neighbour + rng.multivariate_normal(np.zeros(3), Cn)
        e = with_link_prior(JointEstimate("j", 1, x, ("cam0",), 0.1, "mono", C), np.zeros(3), [(pn, Cn, L, 5e-4)])
        assert e.mono_prior == "link"
        d = e.position_w - truth
        errs.append(np.linalg.norm(d))
        nees.append(d @ np.linalg.solve(e.covariance_m2, d))
    assert np.percentile(errs, 96) < 5e-3  # from ~40 mm (2 sigma of the depth)
    assert 0.5 < np.median(nees) / 2.366 < 2.0  # honest covariance


def test_camera_worker_status_carries_the_diagnostics():
    """What /v1/cameras shows as `detection` comes from the worker's status."""
    import time

    from tracker.live.handoff import DropOldestQueue
    from tracker.live.worker import CameraWorker, make_live_detector

    img, _ = _frame_with_tag()

    class Still:
        name = "cam1"

        def open(self):
            pass

        def read(self):
            time.sleep(0.01)
            return img, time.monotonic()

        def close(self):
            pass

    w = CameraWorker(Still(), make_live_detector(DetectorSettings(), {1, 2, 3}, 0), DropOldestQueue(4))
    w.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (w.status.detection and w.status.frames > 16):
            time.sleep(0.05)
    finally:
        w.stop()
        w.join(10)
    det = w.status.detection
    assert det is not None and set(det["tags"]) == {"1", "2", "3"}, det
    assert all(t["reason"] == "ok" for t in det["tags"].values()), det

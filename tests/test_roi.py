"""ROI tag tracking: corners as accurate as a full-frame search's, and lost tags found again."""

import numpy as np

from tracker.detect.detector import DetectorSettings, TagDetector
from tracker.detect.roi import RoiDetector
from tracker.geometry.transforms import tag_corners_local, transform_points
from tracker.io.config import default_sim_settings
from tracker.sim.dataset import SimRenderer
from tracker.sim.scene import SimWorld


def test_roi_search_matches_the_full_frame_search_and_recovers_lost_tags():
    occ = [{"camera": "cam1", "tag_id": 2}]
    world = SimWorld(default_sim_settings(frames=40, seed=3))
    hidden = SimWorld(default_sim_settings(frames=40, seed=3, occlusions=occ))
    r, rh = SimRenderer(world), SimRenderer(hidden)
    full = TagDetector(DetectorSettings())
    roi = RoiDetector(DetectorSettings(), wanted={1, 2, 3}, full_interval_s=0.0, retry_interval_s=0.0,
                      discover_async=False)
    cam = world.rig["cam1"]
    err_roi, err_full = [], []
    for f in range(40):
        # frames 10-19: joint 2's tag hidden from this camera, then back
        img = (rh if 10 <= f < 20 else r).render("cam1", f)
        got = {d.tag_id: d for d in roi.detect(img, "cam1", f)}
        ref = {d.tag_id: d for d in full.detect(img, "cam1", f) if d.tag_id in (1, 2, 3)}
        if 10 <= f < 20:
            assert 2 not in got
        elif f >= 21:  # one frame to find it again
            assert set(got) == {1, 2, 3}
        truth = world.truth(f).T_world_tags
        for tid in set(got) & set(ref):
            true_px = cam.project(transform_points(truth[tid], tag_corners_local(0.06)))
            err_roi.append(got[tid].corners_px - true_px)
            err_full.append(ref[tid].corners_px - true_px)
    rms_roi = np.sqrt(np.mean(np.square(err_roi)))
    rms_full = np.sqrt(np.mean(np.square(err_full)))
    assert len(err_roi) >= 100
    assert rms_roi < 0.12 and rms_roi < 1.2 * rms_full, (rms_roi, rms_full)
    assert roi.full_searches >= 10
    roi.close()
    full.close()


def test_a_tag_that_stays_hidden_is_searched_for_less_and_less_often():
    """Full-resolution searches for a tag that never shows: at once, then after 1, 2, 4, 4 s
    (not one ~80 ms search a second for ever); when what is missing changes, at once again."""
    roi = RoiDetector(DetectorSettings(), wanted={1, 2}, retry_interval_s=1.0, retry_max_s=4.0)
    try:
        launched = []
        for step in range(120):  # 12 s at 10 Hz, tag 2 never found
            now = 100.0 + step * 0.1
            if roi._retry_due({2}, now):
                roi._last_fine = now
                launched.append(round(now - 100.0, 1))
        assert launched == [0.0, 1.0, 3.0, 7.0, 11.0]
        assert roi._retry_due({1, 2}, 112.5)  # another tag lost too: searched for at once
        roi._last_fine = 112.5
        assert not roi._retry_due({1, 2}, 113.0) and roi._retry_due({1, 2}, 113.6)  # and a second later
    finally:
        roi.close()

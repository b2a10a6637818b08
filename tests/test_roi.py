"""ROI tag tracking: corners as accurate as a full-frame search's, and lost tags found again."""

import numpy as np

from tracker.config import default_sim_settings
from tracker.detection import DetectorSettings, TagDetector
from tracker.geometry import tag_corners_local, transform_points
from tracker.roi import RoiDetector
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

"""ROI tag tracking: corners as accurate as a full-frame search's, and lost tags found again."""

import numpy as np

from tracker.detect.detector import TagDetector
from tracker.detect.roi import RoiDetector
from tracker.detect.settings import DetectorSettings
from tracker.geometry.transforms import tag_corners_local, transform_points
from tracker.sim.dataset import SimRenderer
from tracker.sim.scene import SimWorld
from tracker.sim.settings import default_sim_settings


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


def test_a_tag_that_flickers_in_and_out_of_view_keeps_its_back_off():
    """A tag found for a frame now and then (grazing, at the image edge) is searched for on
    the same doubling schedule as one that stays hidden: being found again for less than
    retry_max_s does not restart it (it did: ~one 80 ms search a second per flickering tag);
    found for longer, its next loss is searched for at once."""
    roi = RoiDetector(DetectorSettings(), wanted={1, 2}, retry_interval_s=1.0, retry_max_s=4.0)
    try:
        launched = []
        for step in range(120):  # 12 s at 10 Hz; tag 2 seen on every fifth frame only
            now = 100.0 + step * 0.1
            missing = {2} if step % 5 else set()
            if missing and roi._retry_due(missing, now):
                launched.append(round(now - 100.0, 1))
            elif not missing:
                roi._note_losses(missing, now)
        assert launched == [0.1, 1.1, 3.1, 7.1, 11.1]
        for step in range(50):  # tracked for 5 s
            roi._note_losses(set(), 112.0 + step * 0.1)
        assert roi._retry_due({2}, 117.0)
    finally:
        roi.close()


def _tracked(settings: DetectorSettings, frames: list[np.ndarray]) -> tuple[list[dict], RoiDetector]:
    roi = RoiDetector(settings, wanted={1, 2, 3}, retry_interval_s=0.0, discover_async=False)
    return [{d.tag_id: d.corners_px for d in roi.detect(img, "cam0", k) if d.tag_id in roi.wanted}
             for k, img in enumerate(frames)], roi


def test_raised_thresholds_find_the_same_tags_with_the_same_corners():
    """Crops at half the tag's contrast and full-frame searches at 15 grey levels (AprilTag's
    min_white_black_diff, library 5) are what make 6 cameras x 6 tags fit 60 fps on 2 cores;
    (and second looks at a quarter of the contrast) must not change a detection: on the
    nominal scene and in a dark one (25% light,
    noise 6 grey levels, motion blur: contrast ~50), the same tags, the same corners to the
    bit, as at the library's threshold everywhere."""

    from tracker.sim.settings import poor_light

    library = DetectorSettings(crop_contrast_fraction=0.0, search_min_white_black_dn=5)
    for sim in (default_sim_settings(frames=24, seed=1),
                poor_light(default_sim_settings(frames=24, seed=1, move_frames=8, hold_frames=3)).model_copy(
                    update={"light_level": 0.25})):
        r = SimRenderer(SimWorld(sim))
        frames = [r.render("cam0", f) for f in range(24)]
        new, roi = _tracked(DetectorSettings(), frames)
        old, ref = _tracked(library, frames)
        assert roi.crop._qtp is not None and roi._crop_threshold([1, 2, 3]) > 5  # raised, not the library's
        assert not roi._low_contrast_until  # no tag was found only at the library's threshold
        assert sum(map(len, new)) >= 0.9 * 3 * 24
        assert [set(a) for a in new] == [set(b) for b in old]
        assert all(np.array_equal(a[t], b[t]) for a, b in zip(new, old) for t in a)
        roi.close()
        ref.close()


def test_a_tag_darker_than_its_measured_contrast_is_found_by_the_retry():
    """The crop threshold comes from a contrast measured up to DIAG_EVERY frames before: a
    tag that went into shadow since is missed at it, and its crop is searched again at the
    library's threshold (counted), so it is not lost."""
    r = SimRenderer(SimWorld(default_sim_settings(frames=12, seed=1)))
    frames = [r.render("cam0", f) for f in range(12)]
    dim = [(128 + (img.astype(np.float64) - 128) * 0.15).astype(np.uint8) for img in frames[6:]]  # contrast ~30
    got, roi = _tracked(DetectorSettings(), frames[:6] + dim)
    ref, lib = _tracked(replace_settings(crop_contrast_fraction=0.0), frames[:6] + dim)
    assert roi.crop_threshold_retries >= 1
    assert [set(a) for a in got] == [set(b) for b in ref] and all(len(a) == 3 for a in got)
    roi.close()
    lib.close()


def replace_settings(**kw) -> DetectorSettings:

    return DetectorSettings(**kw)


def test_the_quad_threshold_parameters_are_where_the_detector_reads_them():
    """pupil-apriltags does not expose apriltag's quad threshold parameters; TagDetector
    reaches them through the C struct's layout, checked against the library's defaults:
    a value set there must change what the detector does (a flat grey ramp's "tag" pixels)."""
    det = TagDetector(DetectorSettings(quad_decimate=1.0))
    assert det._qtp is not None and det._qtp.min_white_black_diff == 5 and det._qtp.max_nmaxima == 10
    r = SimRenderer(SimWorld(default_sim_settings(frames=2, seed=1)))
    img = r.render("cam0", 0)
    n = len(det.detect(img))
    assert n >= 3
    assert det.set_min_white_black_diff(255)  # nothing spreads more than 255 grey levels: no pixel segmented
    assert det.detect(img) == []
    det.close()
    assert not det.set_min_white_black_diff(20)  # freed with the detector: never written after

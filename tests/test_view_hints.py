"""Cross-camera hints (tracker/live/hints.py): a camera that lost a joint tag behind an
occluder finds it again on the frame after the occluder goes, where the other cameras' fused
estimate puts it, instead of at its next full-frame search (seconds later)."""

import numpy as np
import pytest
from live_helpers import LIVE_SIM, wait_until

from tracker.datatypes import FrameSet
from tracker.detect.detector import TagDetector
from tracker.detect.roi import RoiDetector
from tracker.detect.settings import DetectorSettings
from tracker.fuse.pipeline import Tracker
from tracker.geometry.transforms import tag_corners_local, transform_points
from tracker.io.config import ArmtrackConfig
from tracker.live.hints import ViewHints
from tracker.live.service import build_pipeline
from tracker.sim.dataset import SimRenderer
from tracker.sim.scene import SimWorld
from tracker.sim.settings import default_sim_settings

HIDDEN = range(6, 16)  # frames in which cam0 does not see joint 2's tag


@pytest.fixture(scope="module")
def occluded():
    """The scene's frames: cam0's (joint 2 behind a card in HIDDEN) and the other two
    cameras' full-frame detections of the joint tags."""
    occ = [{"camera": "cam0", "tag_id": 2}]
    world = SimWorld(default_sim_settings(frames=24, seed=5))
    r, rh = SimRenderer(world), SimRenderer(SimWorld(default_sim_settings(frames=24, seed=5, occlusions=occ)))
    full = TagDetector(DetectorSettings())
    cam0 = [(rh if f in HIDDEN else r).render("cam0", f) for f in range(24)]
    others = [{c: [d for d in full.detect(r.render(c, f), c, f) if d.tag_id in (1, 2, 3)] for c in ("cam1", "cam2")}
              for f in range(24)]
    full.close()
    return world, cam0, others


def _run(occluded, with_hints: bool):
    """cam0's ROI detector through the occlusion, full searches never due again after the
    first; the other two cameras' detections fused with its own. Returns (frames in which
    cam0 found tag 2, its corners there, their true projections, hints sent, hinted finds)."""
    world, cam0, others = occluded
    tracker = Tracker(world.rig, world.scene_spec())
    roi = RoiDetector(DetectorSettings(), wanted={1, 2, 3}, retry_interval_s=1e6, discover_async=False)
    hints = ViewHints({"cam0": world.rig["cam0"]}, {j.tag_id: j.size_m for j in world.sim.joints}, interval_sets=3)
    found, got, ref = [], {}, {}
    cam = world.rig["cam0"]
    try:
        for f in range(24):
            dets = {"cam0": roi.detect(cam0[f], "cam0", f), **others[f]}
            if any(d.tag_id == 2 for d in dets["cam0"]):
                found.append(f)
                got[f] = next(d for d in dets["cam0"] if d.tag_id == 2).corners_px
                ref[f] = cam.project(transform_points(world.truth(f).T_world_tags[2], tag_corners_local(0.06)))
            poses = tracker.fuse(FrameSet(f, f / 30, dets))[tracker.methods[0]]
            seen = {c: {d.tag_id for d in ds} for c, ds in dets.items()}
            sent = hints.after_set(poses.joints, seen)
            if with_hints and "cam0" in sent:
                roi.hint(sent["cam0"])
        return found, got, ref, hints.sent, roi.hinted_finds
    finally:
        roi.close()
        tracker.close()


def test_a_tag_lost_behind_an_occluder_is_found_again_where_the_others_put_it(occluded):
    found, got, ref, sent, hinted = _run(occluded, with_hints=True)
    back = HIDDEN.stop
    assert set(range(HIDDEN.start)) <= set(found) and not set(HIDDEN) & set(found)
    # hinted every third set while hidden; found again within the hint interval of its return
    assert min(f for f in found if f >= back) <= back + 2 and hinted >= 1
    assert set(range(back + 3, 24)) <= set(found)  # and tracked from then on
    assert 3 <= sent <= len(HIDDEN) // 3 + 2  # one crop search per 3 sets, not one per set
    err = np.array([got[f] - ref[f] for f in found if f >= back])  # as accurate as the ROI tracker's (test_roi.py)
    assert np.sqrt(np.mean(err**2)) < 0.12
    # without hints the ROI detector waits for its next full search (here never due)
    found_without, *_ = _run(occluded, with_hints=False)
    assert not [f for f in found_without if f >= back]


@pytest.mark.timeout(180)
def test_live_camera_processes_take_hints(live_sim_frames):
    """The hint's way to a camera process (pipe, reader thread, detector): in a live run in
    which cam0 loses joint 2 behind a card every loop of the simulated trajectory, its
    detector reports finds in hinted boxes."""
    sim = default_sim_settings(frames=30, seed=4, occlusions=[{"camera": "cam0", "tag_id": 2, "start_s": 0.2,
                                                               "end_s": 0.6}])
    # the card is in cam0's view only: cam1's and cam2's frames are LIVE_SIM's, rendered once per session
    assert sim.model_copy(update={"occlusions": LIVE_SIM.occlusions}) == LIVE_SIM
    cam0 = SimRenderer(SimWorld(sim))
    frames = {**live_sim_frames, "cam0": [cam0.render("cam0", f) for f in range(sim.frames)]}
    cfg = ArmtrackConfig(sim=sim, live={"camera_workers": "process"})
    pipeline, _ = build_pipeline(cfg, progress=False, sim_images=frames)
    pipeline.start()
    try:
        def hinted():
            st = pipeline.camera_status()["cam0"].detection or {}
            return st.get("hinted_finds", 0) >= 2
        wait_until(hinted, 120)
        assert pipeline.hints.sent >= 2 and pipeline.running
    finally:
        pipeline.stop()

"""Free-running cameras: timestamps files, time alignment, clock offsets, honest covariances.

Accuracy bounds are on the simulator's exact truth at each pose's own timestamp."""

import dataclasses

import numpy as np
import pytest

from tracker.align.timeline import (
    CameraTimeline,
    align_frame_set,
    align_tag,
    lagrange_weights,
    timestamp_jitter_s,
)
from tracker.datatypes import TagDetection
from tracker.errors import DataError
from tracker.fuse.settings import FusionSettings
from tracker.io.config import SyncConfig
from tracker.io.poses import read_poses
from tracker.io.rig import read_rig, write_rig
from tracker.io.timestamps import read_timestamps
from tracker.offline.track import track_dataset
from tracker.sim.dataset import write_dataset
from tracker.sim.scene import SimWorld
from tracker.sim.settings import default_sim_settings

PERIOD = 1 / 30
OFFSET_S = 0.007  # cam1's capture times are this late, unknown to the tracker


def free_running(frames=80, offset_cam1=0.0, **kw):
    """The default rig, cameras at phases 0, 1/3 and 2/3 of the period, 0.5 ms timestamp noise."""
    base = default_sim_settings()
    cams = [c.model_copy(update=dict(phase_s=i * PERIOD / 3, timestamp_jitter_s=0.0005,
                                     time_offset_s=offset_cam1 if c.name == "cam1" else 0.0))
            for i, c in enumerate(base.cameras)]
    return default_sim_settings(cameras=cams, frames=frames, **kw)


@pytest.fixture(scope="module")
def offset_dataset(tmp_path_factory):
    """Free-running cameras, cam1 reporting 7 ms late; rig_true.yaml knows nothing of it."""
    sim = free_running(offset_cam1=OFFSET_S)
    return write_dataset(sim, tmp_path_factory.mktemp("free") / "ds", with_calib=False, progress=False), sim


def errors_mm(poses_path, world, method=None):
    out = []
    for p in read_poses(poses_path):
        truth = world.true_centers_at(p.timestamp)
        out += [1e3 * np.linalg.norm(np.array(j.position_m) - truth[j.tag_id]) for j in p.joints
                if method is None or j.method == method]
    return np.array(out)


# ---------------------------------------------------------------------------- the pieces
def test_lagrange_interpolation_is_exact_for_a_cubic():
    t = np.array([0.0, 0.031, 0.068, 0.1])  # uneven, as a free-running camera's frames are
    y = 2 - 3 * t + 40 * t**2 - 300 * t**3
    w = lagrange_weights(t, 0.05)
    assert w @ y == pytest.approx(2 - 3 * 0.05 + 40 * 0.05**2 - 300 * 0.05**3, abs=1e-12)


def _timeline(times, corner0_of_t, seen=None):
    tags = []
    for k, t in enumerate(times):
        c = corner0_of_t(t)
        corners = c + np.array([[0, 0], [20, 0], [20, -20], [0, -20]])
        tags.append({} if seen is not None and not seen[k] else
                    {1: TagDetection("camX", k, 1, corners, corners.mean(axis=0), 50.0)})
    return CameraTimeline("camX", np.array(times), tags)


def test_align_tag_interpolates_extrapolates_and_refuses_gaps():
    times = np.arange(10) / 30 + 0.004
    tl = _timeline(times, lambda t: np.array([100 + 900 * t, 50 + 30 * t**2]))  # 900 px/s
    d = align_tag(tl, 1, 0.15, max_gap_s=1.5 / 30)
    assert np.allclose(d.corners_px[0], [100 + 900 * 0.15, 50 + 30 * 0.15**2], atol=1e-9)
    assert d.alignment_sigma_px >= 0
    # beyond the last frame: only when extrapolation is allowed, and only for a short way
    t_after = times[-1] + 0.01
    assert align_tag(tl, 1, t_after, 1.5 / 30) is None
    d = align_tag(tl, 1, t_after, 1.5 / 30, extrapolate=True)
    assert np.allclose(d.corners_px[0, 0], 100 + 900 * t_after, atol=1e-6)
    assert align_tag(tl, 1, times[-1] + 0.1, 1.5 / 30, extrapolate=True) is None
    # a dropped frame (the tag missing in frame 5) leaves a gap that is not bridged
    seen = [k != 5 for k in range(10)]
    tl_gap = _timeline(times, lambda t: np.array([100 + 900 * t, 50.0]), seen)
    assert align_tag(tl_gap, 1, (times[4] + times[5]) / 2, 1.5 / 30) is None
    # a frame at the instant itself is used as taken
    assert align_tag(tl, 1, times[3], 1.5 / 30).frame == 3


def test_a_camera_whose_frames_do_not_cover_the_instant_is_missing():
    times = np.array([0.0, 1 / 30, 2 / 30, 5 / 30, 6 / 30])  # frames 3 and 4 dropped
    tl = _timeline(times, lambda t: np.array([100.0 + 300 * t, 80.0]))
    fs = align_frame_set({"camX": tl}, [1], 0, 3.5 / 30)
    assert fs.missing == ("camX",) and "camX" not in fs.detections
    fs = align_frame_set({"camX": tl}, [1], 0, 1.5 / 30)
    assert fs.missing == () and len(fs.detections["camX"]) == 1


def test_timestamp_noise_is_estimated_from_the_capture_times():
    rng = np.random.default_rng(1)
    t = np.arange(300) / 29.97 + rng.normal(0, 0.0005, 300)
    t = np.delete(t, [50, 51, 120])  # dropped frames do not count as noise
    assert timestamp_jitter_s(t) == pytest.approx(0.0005, rel=0.25)


def test_timestamps_file_errors_name_the_file_and_row(tmp_path):
    p = tmp_path / "timestamps.csv"
    p.write_text("frame,timestamp_s\n0,0.0\n1,0.033\n2,0.030\n")
    with pytest.raises(DataError, match=r"timestamps.csv: line 4: .*not after"):
        read_timestamps(p)
    p.write_text("frame,timestamp_s\n0,0.0\n1,0.033\n")
    with pytest.raises(DataError, match=r"timestamps.csv: no row for frame 2"):
        read_timestamps(p, [0, 1, 2])
    with pytest.raises(DataError, match=r"timestamps.csv: row for frame 1, which the camera does not have"):
        read_timestamps(p, [0])
    p.write_text("frame,time\n0,0.0\n")
    with pytest.raises(DataError, match=r"timestamps.csv: expected the header frame,timestamp_s"):
        read_timestamps(p)
    p.write_text("frame,timestamp_s\n0,abc\n")
    with pytest.raises(DataError, match=r"timestamps.csv: line 2: expected 'frame,timestamp_s'"):
        read_timestamps(p)


# ---------------------------------------------------------------------------- acceptance
def test_free_running_cameras_measure_a_moving_arm_as_well_as_triggered_ones(offset_dataset, tmp_path):
    ds, sim = offset_dataset
    world = SimWorld(sim)
    ts = np.arange(0, sim.frames / sim.fps, 0.002)
    wrist = np.array([world.true_centers_at(t)[3] for t in ts])
    assert np.linalg.norm(np.diff(wrist, axis=0), axis=1).max() / 0.002 >= 0.5  # m/s: a fast arm
    # the true rig, with cam1's true clock offset in it
    rig = read_rig(ds / "rig_true.yaml")
    rig_path = tmp_path / "rig_offset.yaml"
    write_rig(rig_path, type(rig).from_cameras([c.with_time_offset(OFFSET_S if c.name == "cam1" else 0.0)
                                                for c in rig]))
    summary, _ = track_dataset(ds, rig_path, tmp_path / "p.jsonl", ["nview"], progress=False)
    e = errors_mm(tmp_path / "p.jsonl", world)
    assert np.median(e) < 0.2 and np.percentile(e, 96) < 1.0 and e.max() < 3.0, (np.median(e), np.percentile(e, 96))
    poses = list(read_poses(tmp_path / "p.jsonl"))
    # every frame of the reference camera except the first and last, every joint, all three cameras
    assert len(poses) >= sim.frames - 2
    assert all(len(p.joints) == 3 and all(j.method == "nview" and len(j.views) == 3 for j in p.joints) for p in poses)
    ref_times = read_timestamps(ds / "frames" / "cam0" / "timestamps.csv")
    assert all(abs(p.timestamp - ref_times[p.source_frame]) < 1e-6 for p in poses)
    # the gt.csv the summary scores against agrees with the exact truth
    assert summary.errors["nview"]["p96_mm"] == pytest.approx(np.percentile(e, 96), rel=0.05)

    # frame-index pairing of the same frames (what ArmTrack did before): far off
    (ds / "frames_naive").mkdir()
    naive_rig = tmp_path / "rig_naive.yaml"
    write_rig(naive_rig, rig)
    for cam in sim.cameras:
        (ds / "frames" / cam.name / "timestamps.csv").rename(ds / "frames_naive" / f"{cam.name}.csv")
    try:
        track_dataset(ds, naive_rig, tmp_path / "naive.jsonl", ["nview"], progress=False)
    finally:
        for cam in sim.cameras:
            (ds / "frames_naive" / f"{cam.name}.csv").rename(ds / "frames" / cam.name / "timestamps.csv")
    naive = errors_mm(tmp_path / "naive.jsonl", world)
    assert np.percentile(naive, 96) > 5 * np.percentile(e, 96)


def test_clock_offset_is_estimated_and_the_accuracy_holds(offset_dataset, tmp_path):
    from calibration.dataset import calibrate_dataset

    ds, sim = offset_dataset
    true = read_rig(ds / "rig_true.yaml")
    result, _ = calibrate_dataset(ds, intrinsics_given={c.name: c.intrinsics for c in true}, progress=False)
    assert result.reference_camera == "cam0"
    est = result.time_offsets
    assert est["cam1"].time_offset_s == pytest.approx(OFFSET_S, abs=0.0005)
    assert est["cam2"].time_offset_s == pytest.approx(0.0, abs=0.001)
    assert any("clock offsets" in line for line in result.report_lines())
    # the estimated offsets with the true geometry (the extrinsics' own error is another test's)
    rig = type(true).from_cameras([c.with_time_offset(result.rig[c.name].time_offset_s) for c in true])
    rig_path = tmp_path / "rig.yaml"
    write_rig(rig_path, rig)
    assert read_rig(rig_path)["cam1"].time_offset_s == pytest.approx(est["cam1"].time_offset_s)
    track_dataset(ds, rig_path, tmp_path / "p.jsonl", ["nview"], progress=False)
    e = errors_mm(tmp_path / "p.jsonl", SimWorld(sim))
    assert np.median(e) < 0.2 and np.percentile(e, 96) < 1.0 and e.max() < 3.0


def test_covariance_grows_with_the_time_gap_honestly(tmp_path):
    """A fast arm (wrist up to ~2 m/s): where a view was brought from another instant, the
    reported covariance must cover the error it made. The normalised squared error
    e^T C^-1 e of a 3-D position is chi-square with 3 degrees of freedom (median 2.37) when
    the covariance is right; its median must be within a factor of 2 of that. Without the
    alignment's pixel noise the same estimates are confidently wrong (median far above)."""
    import tracker.align.timeline as ta

    sim = free_running(hold_frames=4, move_frames=8)
    ds = write_dataset(sim, tmp_path / "fast", with_calib=False, progress=False)
    world = SimWorld(sim)
    # the renderer's corner noise is ~0.1 px: the floor the covariance assumes at least
    fusion = FusionSettings(pixel_sigma_px=0.1)

    def moving_nees(path):
        out = []
        for p in read_poses(path):
            now, later = world.true_centers_at(p.timestamp), world.true_centers_at(p.timestamp + 0.01)
            for j in p.joints:
                if np.linalg.norm(later[j.tag_id] - now[j.tag_id]) / 0.01 > 0.2:  # m/s
                    e = np.array(j.position_m) - now[j.tag_id]
                    out.append(e @ np.linalg.solve(np.array(j.covariance_m2), e))
        return np.array(out)

    track_dataset(ds, ds / "rig_true.yaml", tmp_path / "p.jsonl", ["nview"], fusion=fusion, progress=False)
    nees = moving_nees(tmp_path / "p.jsonl")
    assert nees.size >= 50
    assert 2.37 / 2 <= np.median(nees) <= 2.37 * 2, np.median(nees)

    original = ta.align_camera

    def without_alignment_noise(*a, **k):
        return [dataclasses.replace(d, alignment_sigma_px=0.0) for d in original(*a, **k)]

    ta.align_camera = without_alignment_noise
    try:
        track_dataset(ds, ds / "rig_true.yaml", tmp_path / "q.jsonl", ["nview"], fusion=fusion, progress=False)
    finally:
        ta.align_camera = original
    assert np.median(moving_nees(tmp_path / "q.jsonl")) > 2.37 * 2


def test_fixed_output_rate_reports_at_its_own_instants(offset_dataset, tmp_path):
    ds, sim = offset_dataset
    rig = read_rig(ds / "rig_true.yaml")
    rig_path = tmp_path / "rig.yaml"
    write_rig(rig_path, type(rig).from_cameras([c.with_time_offset(OFFSET_S if c.name == "cam1" else 0.0)
                                                for c in rig]))
    track_dataset(ds, rig_path, tmp_path / "p.jsonl", ["nview"], progress=False,
                  sync=SyncConfig(output_rate_hz=20.0))
    poses = list(read_poses(tmp_path / "p.jsonl"))
    stamps = np.array([p.timestamp for p in poses])
    assert np.allclose(np.diff(stamps), 0.05, atol=1e-6) and len(poses) >= 20 * (sim.frames - 2) / sim.fps - 1
    e = errors_mm(tmp_path / "p.jsonl", SimWorld(sim))
    assert np.median(e) < 0.3 and e.max() < 3.0


# ---------------------------------------------------------------------------- live
LIVE_SIM = default_sim_settings(free_running=True, frames=40, n_hold_poses=2, hold_frames=5, move_frames=15)


@pytest.fixture(scope="module")
def live_frames():
    """LIVE_SIM's frames, rendered once for both sync modes."""
    from tracker.sim.live import prerender

    return prerender(SimWorld(LIVE_SIM), progress=False)


def _live_run(mode: str, frames: dict, n_sets: int = 90):
    """The simulated demo's free-running cameras (phases 0 / 11 / 22 ms, 0.5 ms noise) in
    camera processes, on a periodic trajectory of 40 frames; (frame sets, poses) and the
    world."""
    from live_helpers import wait_until

    from tracker.io.config import ArmtrackConfig
    from tracker.live.service import build_pipeline

    sim = LIVE_SIM
    pipeline, world = build_pipeline(ArmtrackConfig(sim=sim, sync=SyncConfig(mode=mode)), progress=False,
                                     sim_images=frames)
    got = []
    pipeline.add_sink(lambda fs, poses, images: got.append((fs, poses)))
    pipeline.start()
    try:
        wait_until(lambda: len(got) >= n_sets, 120)
    finally:
        pipeline.stop()
    return got[:n_sets], world, pipeline.sim.trigger.t0, sim


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["interpolate", "predict"])
def test_live_free_running_cameras_make_trinocular_sets(mode, live_frames):
    got, world, t0, sim = _live_run(mode, live_frames)
    period_s = sim.frames / sim.fps  # the simulated cameras loop over the trajectory
    trinocular = sum(len(fs.detections) == 3 and not fs.missing for fs, _ in got) / len(got)
    # > 95% on an idle machine; a loaded one delays camera processes past the aligner's
    # timeout now and then (such a set goes out with two cameras, as it should). The errors
    # below say whether the cameras that were in a set were brought to its instant.
    assert trinocular > 0.85, f"{100 * trinocular:.0f}% of frame sets had all three cameras"
    e = []
    for fs, p in got:
        truth = world.true_centers_at((p.timestamp - t0) % period_s)
        e += [1e3 * np.linalg.norm(np.array(j.position_m) - truth[j.tag_id]) for j in p.joints]
    e = np.array(e)
    assert len(e) >= 3 * 0.9 * len(got)
    # interpolation: as offline (3-point, one frame after); prediction: extrapolated views
    bound_p96 = 1.0 if mode == "interpolate" else 5.0
    assert np.median(e) < 0.3 and np.percentile(e, 96) < bound_p96, (np.median(e), np.percentile(e, 96))
    assert all("cam0" in fs.capture_times for fs, _ in got)


def _det(cam: str, k: int) -> list[TagDetection]:
    """Frame k's one tag, its points at 10 + k px (so that where a view came from shows)."""
    return [TagDetection(cam, k, 1, np.full((4, 2), 10.0 + k), np.full(2, 10.0 + k))]


def _two_cameras(n: int, b_delivers, numbered_b: bool = False):
    """A live aligner over camera a (every frame, numbered) and b (the frames k where
    b_delivers(k), numbered or not), both 30 fps triggered, each instant waiting for b:
    (aligner, emitted sets)."""
    from tracker.align.aligner import TimeAligner
    from tracker.live.worker import CameraFrame

    al = TimeAligner(["a", "b"], [1], timeout_s=10.0)
    sets = []
    for k in range(n):
        now = k / 30
        al.add(CameraFrame("a", now, k, _det("a", k), source_index=k), now=now, live={"a", "b"})
        if b_delivers(k):
            al.add(CameraFrame("b", now, k, _det("b", k), source_index=k if numbered_b else None), now=now,
                   live={"a", "b"})
        sets += al.ready({"a", "b"}, now=now)
    return al, sets


def test_a_starved_camera_is_not_interpolated_over_its_dropped_frames():
    """A camera that, under load, delivers only every third frame for a while: its median
    frame interval is three periods, but the gap bridged stays 1.5 of its true period, so
    it leaves the instants between its frames instead of being interpolated over 100 ms of
    motion (live: tracker/align/aligner.py)."""
    _, sets = _two_cameras(150, lambda k: k < 15 or k % 3 == 0)  # b: every frame, then starved
    late = [s.frame_set for s in sets if s.frame_set.timestamp > 90 / 30]  # after b's interval is re-estimated
    assert late and all(("b" in fs.detections) == (round(fs.timestamp * 30) % 3 == 0) for fs in late)


def test_a_camera_starved_for_long_keeps_its_period():
    """Starved for 400 frames (every second frame: each interval of its window is then two
    periods, so the 10th percentile is too), the camera is still not interpolated over its
    dropped frames: the period estimate rises 5% per refresh at most. (Found under two busy
    loops: a replayed camera bridged 66 ms at 30 fps, 5.3 mm off.)"""
    al, sets = _two_cameras(430, lambda k: k < 30 or k % 2 == 0)
    late = [s.frame_set for s in sets if s.frame_set.timestamp > 300 / 30]  # b's window all starved since k ~270
    assert late and all(("b" in fs.detections) == (round(fs.timestamp * 30) % 2 == 0) for fs in late)
    assert al.cameras["b"].period_s < 1.5 / 30


def test_a_camera_just_started_is_not_interpolated_over_a_gap():
    """At start-up a camera's period is not known yet: its first frames five periods apart
    (a slow first render under load) bridge nothing, and the instants between them are fused
    without it; at its own frames it joins. (CI, a busy machine: an unknown period bridged
    any gap, and a live set fused a camera interpolated over 160 ms, 1.5 mm off.)"""
    _, sets = _two_cameras(12, lambda k: k in (0, 5) or k >= 8)  # b: a frame, four lost, then every frame
    with_b = [round(s.frame_set.timestamp * 30) for s in sets if "b" in s.frame_set.detections]
    assert with_b == [0, 5, 8, 9, 10, 11], with_b
    for s in sets:
        for d in s.frame_set.detections.get("b", []):  # b's tag where b saw it at that instant
            assert np.allclose(d.center_px, 10.0 + round(s.frame_set.timestamp * 30))


def test_a_recorded_camera_skipping_frames_from_its_start_keeps_its_period():
    """A replayed camera that, under load, delivers every second frame from its very first one:
    its intervals are all two periods, but its frame numbers say one frame was skipped each
    time, so the period stays 1/30 s and no instant between its frames is interpolated over
    66 ms of motion. (Found by the replay test under load: three-view sets 7.7 and 12 mm off,
    capture times 1-3 periods apart.) A camera without frame numbers cannot tell, as before."""
    for numbered in (True, False):
        al, sets = _two_cameras(60, lambda k: k % 2 == 0, numbered_b=numbered)
        odd_with_b = [round(s.frame_set.timestamp * 30) for s in sets
                      if "b" in s.frame_set.detections and round(s.frame_set.timestamp * 30) % 2]
        if numbered:
            assert al.cameras["b"].period_s == pytest.approx(1 / 30) and odd_with_b == []
        else:  # its period looks like 66 ms: its frames are bridged
            assert al.cameras["b"].period_s == pytest.approx(2 / 30) and len(odd_with_b) > 20


def test_slow_free_running_cameras_are_waited_for_one_period():
    """10 fps free-running cameras (period 0.1 s = sync.timeout_s): an instant waits for the
    other camera's next frame (up to 1.2 periods), instead of timing out just before it and
    leaving that camera out of every set."""
    from tracker.align.aligner import TimeAligner
    from tracker.live.worker import CameraFrame

    al = TimeAligner(["a", "b"], [1], timeout_s=0.1)
    sets = []
    for k in range(40):  # arrivals in order: a's frame k 5 ms after its capture, then b's frame k - 1
        t = k / 10
        al.add(CameraFrame("a", t, k, _det("a", k)), now=t + 0.005, live={"a", "b"})
        sets += al.ready({"a", "b"}, now=t + 0.005)
        if k:  # b exposes 90 ms after a, its detections 25 ms later: 115 ms after the instant it serves
            al.add(CameraFrame("b", t - 0.01, k - 1, _det("b", k - 1)), now=t + 0.015, live={"a", "b"})
            sets += al.ready({"a", "b"}, now=t + 0.015)
    late = [s.frame_set for s in sets if s.frame_set.timestamp > 1.5]
    assert late and all("b" in fs.detections for fs in late)

"""Rolling-shutter cameras: each row at its own instant (issue 24).

Accuracy bounds are on the simulator's exact truth at each pose's own timestamp. The data:
three free-running 30 fps cameras with rolling shutters (readouts 21, 25 and 30 ms at
720 rows), cam1's capture times 7 ms late, the arm moving fast (wrist up to 1.1 m/s)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from global_shutter_pin import PIN, live_record, offline_record

from tracker.align.rolling import align_camera_rolling
from tracker.align.timeline import CameraTimeline
from tracker.datatypes import TagDetection
from tracker.sim.settings import default_sim_settings
from tracker.io.poses import read_poses
from tracker.io.rig import CalibrationFileError, read_rig, rig_from_dict, rig_to_dict, write_rig
from tracker.offline.track import track_dataset
from tracker.sim.dataset import write_dataset
from tracker.sim.scene import SimWorld

LINE_DELAYS_S = {"cam0": 2.9e-5, "cam1": 3.5e-5, "cam2": 4.1e-5}  # x 720 rows: 20.9, 25.2, 29.5 ms
OFFSET_S = 0.007  # cam1's capture times are this late


def rolling_sim(frames: int = 100, **kw):
    base = default_sim_settings(free_running=True)
    cams = [c.model_copy(update=dict(line_delay_s=LINE_DELAYS_S[c.name],
                                     time_offset_s=OFFSET_S if c.name == "cam1" else 0.0)) for c in base.cameras]
    return default_sim_settings(cameras=cams, frames=frames, **{"hold_frames": 4, "move_frames": 16, **kw})


@pytest.fixture(scope="module")
def rolling_dataset(tmp_path_factory):
    sim = rolling_sim()
    return write_dataset(sim, tmp_path_factory.mktemp("rolling") / "ds", with_calib=False, progress=False), sim


def scores(path, world):
    """(errors mm, normalised errors sqrt(e^T C^-1 e)) of every joint of every pose."""
    e, ne = [], []
    for p in read_poses(path):
        truth = world.true_centers_at(p.timestamp)
        for j in p.joints:
            d = np.array(j.position_m) - truth[j.tag_id]
            e.append(1e3 * np.linalg.norm(d))
            ne.append(np.sqrt(d @ np.linalg.solve(np.array(j.covariance_m2), d)))
    return np.array(e), np.array(ne)


def rig_with(rig, offsets=None, delays=None, sigmas=None):
    return type(rig).from_cameras([c.with_time_offset((offsets or {}).get(c.name, 0.0))
                                   .with_line_delay((delays or {}).get(c.name, 0.0), (sigmas or {}).get(c.name, 0.0))
                                   for c in rig])


# ---------------------------------------------------------------------------- the pieces
def test_global_shutter_positions_are_bit_for_bit_those_before_rolling_shutters(tmp_path):
    pin = json.loads(PIN.read_text())
    assert live_record() == pin["live"]
    assert offline_record(tmp_path) == pin["offline"]


def test_each_point_is_aligned_from_its_own_rows_time():
    """A tag moving at constant image velocity, seen by a rolling shutter: every corner
    brought to an instant is where it was then, though its frames' rows were exposed up to
    20 ms after the frames' timestamps."""
    ld, vel = 3.0e-5, np.array([600.0, -250.0])  # s/row, px/s
    base = np.array([[0, 0], [0, 300], [40, 300], [40, 260], [0, 260]], float) + [500, 100]  # centre, 4 corners

    def at(t):  # (5, 2) the points where they are at time t (rows move a little: a fixed point)
        p = base + vel * t
        return p

    times = np.arange(12) / 30 + 0.003
    tags = []
    for k, tk in enumerate(times):
        p = base.copy()
        for _ in range(20):  # the point at row y was exposed at tk + y ld
            p = base + vel[None] * (tk + ld * p[:, 1:2])
        tags.append({1: TagDetection.from_points("c", k, 1, p, 50.0, 0, 0.0)})
    tl = CameraTimeline("c", times, tags, line_delay_s=ld)
    for t in (0.15, 0.2011, times[5]):
        d = align_camera_rolling(tl, [1], t, 1.5 / 30)[0]
        assert np.allclose(d.points_px, at(t), atol=1e-9)
    # ignoring the shutter, the same points are off by the speed x their rows' delays (~6 px)
    g = align_camera_rolling(replace(tl, line_delay_s=1e-12), [1], 0.15, 1.5 / 30)[0]
    assert np.abs(g.points_px - at(0.15)).max() > 5.0


def test_rig_line_delay_round_trips_and_bad_values_name_the_key(tmp_path):
    sim = rolling_sim(frames=2)
    rig = SimWorld(sim).rig
    assert rig["cam2"].line_delay_s == LINE_DELAYS_S["cam2"]
    write_rig(tmp_path / "rig.yaml", rig_with(rig, delays=LINE_DELAYS_S, sigmas={"cam0": 1e-6}))
    back = read_rig(tmp_path / "rig.yaml")
    assert back["cam1"].line_delay_s == LINE_DELAYS_S["cam1"] and back["cam0"].line_delay_sigma_s == 1e-6
    d = rig_to_dict(rig_with(rig))
    assert "line_delay_s" not in d["cameras"]["cam0"]  # a global shutter: the key is absent
    d["cameras"]["cam0"]["line_delay_s"] = "fast"
    with pytest.raises(CalibrationFileError, match=r"x.yaml: cameras.cam0: line_delay_s: expected seconds per image row"):
        rig_from_dict(d, "x.yaml")
    d["cameras"]["cam0"]["line_delay_s"] = 0.03
    with pytest.raises(CalibrationFileError, match=r"cameras.cam0: line_delay_s: expected seconds per row under 1e-3"):
        rig_from_dict(d, "x.yaml")


# ---------------------------------------------------------------------------- acceptance
def test_rolling_shutter_cameras_measure_a_fast_arm_with_honest_covariances(rolling_dataset, tmp_path):
    ds, sim = rolling_dataset
    world = SimWorld(sim)
    ts = np.arange(0, sim.frames / sim.fps, 0.002)
    wrist = np.array([world.true_centers_at(t)[3] for t in ts])
    assert np.linalg.norm(np.diff(wrist, axis=0), axis=1).max() / 0.002 >= 0.7  # m/s
    true = read_rig(ds / "rig_true.yaml")
    assert {c.name: c.line_delay_s for c in true} == LINE_DELAYS_S
    write_rig(tmp_path / "true.yaml", rig_with(true, {"cam1": OFFSET_S}, LINE_DELAYS_S))
    track_dataset(ds, tmp_path / "true.yaml", tmp_path / "p.jsonl", ["nview"], progress=False)
    e, ne = scores(tmp_path / "p.jsonl", world)
    assert len(e) >= 3 * (sim.frames - 4)
    # measured: median 0.07 mm, p96 0.23, max 0.55; normalised error median 1.14 (chi(3): 1.54)
    assert np.percentile(e, 96) < 0.6 and e.max() < 3.0, (np.median(e), np.percentile(e, 96), e.max())
    assert 1.54 / 1.5 <= np.median(ne) <= 1.54 * 1.5, np.median(ne)
    # the same frames ignoring the shutter (as before): measured p96 4.2 mm, 91% under 3 mm, median 5.0
    write_rig(tmp_path / "global.yaml", rig_with(true, {"cam1": OFFSET_S}))
    track_dataset(ds, tmp_path / "global.yaml", tmp_path / "g.jsonl", ["nview"], progress=False)
    eg, neg = scores(tmp_path / "g.jsonl", world)
    assert np.percentile(eg, 96) > 5 * np.percentile(e, 96) and np.median(neg) > 2 * 1.54


def test_line_delays_and_clock_offsets_are_calibrated_and_the_accuracy_holds(rolling_dataset, tmp_path, capsys):
    from tracker.cli import main
    from tracker.io.rig import write_intrinsics

    ds, sim = rolling_dataset
    world = SimWorld(sim)
    true = read_rig(ds / "rig_true.yaml")
    for c in true:
        write_intrinsics(tmp_path / "intr" / f"{c.name}.yaml", c.intrinsics)
    assert main(["calibrate", "--dataset", str(ds), "--out", str(tmp_path / "rig.yaml"),
                 "--intrinsics-dir", str(tmp_path / "intr"), "--rolling-shutter", "--quiet"]) == 0
    report = capsys.readouterr().out
    rig = read_rig(tmp_path / "rig.yaml")
    for n, ld in LINE_DELAYS_S.items():
        # measured on these 100 frames (3.3 s): +0.3%, +3.4%, +5.1%, standard errors 7-9%;
        # 240 frames: within 2.5% (benchmarks/results.md, rolling_shutter)
        assert rig[n].line_delay_s == pytest.approx(ld, rel=0.10), (n, rig[n].line_delay_s)
        assert abs(rig[n].line_delay_s - ld) < 2 * rig[n].line_delay_sigma_s < 0.3 * ld  # an honest uncertainty
        assert f"{n}: line_delay_s" in report
    assert rig["cam1"].time_offset_s == pytest.approx(OFFSET_S, abs=0.0005)
    assert rig["cam2"].time_offset_s == pytest.approx(0.0, abs=0.0005)
    assert "rolling shutters" in report and "pair residual" in report
    # the estimated clocks with the true geometry (the extrinsics' own error is another test's)
    est = rig_with(true, {c.name: c.time_offset_s for c in rig}, {c.name: c.line_delay_s for c in rig},
                   {c.name: c.line_delay_sigma_s for c in rig})
    write_rig(tmp_path / "est.yaml", est)
    write_rig(tmp_path / "true.yaml", rig_with(true, {"cam1": OFFSET_S}, LINE_DELAYS_S))
    for name in ("est", "true"):
        track_dataset(ds, tmp_path / f"{name}.yaml", tmp_path / f"{name}.jsonl", ["nview"], progress=False)
    e_est, _ = scores(tmp_path / "est.jsonl", world)
    e_true, _ = scores(tmp_path / "true.jsonl", world)
    assert np.percentile(e_est, 96) < 1.2 * np.percentile(e_true, 96) and e_est.max() < 3.0


def test_a_global_shutter_is_not_taken_for_a_rolling_one(tmp_path):
    """Free-running global-shutter cameras calibrated with --rolling-shutter: no line delay is
    significant, every camera is written as a global shutter."""
    from calibration.dataset import calibrate_dataset

    base = default_sim_settings(free_running=True)
    cams = [c.model_copy(update=dict(time_offset_s=OFFSET_S if c.name == "cam1" else 0.0)) for c in base.cameras]
    sim = default_sim_settings(cameras=cams, frames=50, hold_frames=4, move_frames=16)
    ds = write_dataset(sim, tmp_path / "gs", with_calib=False, progress=False)
    true = read_rig(ds / "rig_true.yaml")
    result, _ = calibrate_dataset(ds, intrinsics_given={c.name: c.intrinsics for c in true}, progress=False,
                                  rolling_shutter=True)
    assert all(c.line_delay_s == 0.0 and c.line_delay_sigma_s == 0.0 for c in result.rig)
    assert result.rig["cam1"].time_offset_s == pytest.approx(OFFSET_S, abs=0.0005)
    assert sum("global shutter (written without line_delay_s)" in ln for ln in result.report_lines()) == 3
    assert "line_delay_s" not in (tmp_path / "gs").joinpath("rig_true.yaml").read_text()


def test_an_uncertain_line_delay_grows_the_covariance_honestly(rolling_dataset, tmp_path):
    """Every line delay 10% too long, the clock offsets right at the middle row (as a joint
    fit of both leaves them), and the rig saying so (line_delay_sigma_s = 10%): the
    covariance grows with image speed x row distance from the middle x that uncertainty, so
    the normalised errors' tail is where chi(3)'s is (p96 2.9); without the sigma, beyond it."""
    ds, sim = rolling_dataset
    world = SimWorld(sim)
    true = read_rig(ds / "rig_true.yaml")
    mid = (true["cam0"].image_size[1] - 1) / 2
    delays = {n: 1.1 * ld for n, ld in LINE_DELAYS_S.items()}
    offsets = {n: (OFFSET_S if n == "cam1" else 0.0) + mid * 0.1 * ld for n, ld in LINE_DELAYS_S.items()}
    p96 = {}
    for name, sig in (("sigma", 0.1), ("none", 0.0)):
        write_rig(tmp_path / f"{name}.yaml", rig_with(true, offsets, delays, {n: sig * ld for n, ld in LINE_DELAYS_S.items()}))
        track_dataset(ds, tmp_path / f"{name}.yaml", tmp_path / f"{name}.jsonl", ["nview"], progress=False)
        e, ne = scores(tmp_path / f"{name}.jsonl", world)
        p96[name] = np.percentile(ne, 96)
        assert e.max() < 3.0
    # measured on these 100 frames: p96 3.06 with the sigma, 3.88 without
    assert p96["sigma"] < 3.5 and p96["none"] > 1.15 * p96["sigma"], p96


# ---------------------------------------------------------------------------- live
@pytest.fixture(scope="module")
def live_rolling():
    """(sim, its frames): 40 frame sets of the rolling-shutter cameras, rendered once for both
    sync modes."""
    from tracker.sim.live import prerender

    sim = rolling_sim(frames=40, n_hold_poses=2, hold_frames=5, move_frames=15)
    return sim, prerender(SimWorld(sim), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["interpolate", "predict"])
def test_live_rolling_shutter_cameras_make_trinocular_sets_and_are_corrected(mode, live_rolling):
    """The simulated rolling-shutter cameras served at 30 fps (camera processes, the demo's
    free-running phases): frame sets with all three cameras, and each camera's points
    brought to the instant from their own rows' times."""
    from live_helpers import full_sets

    from tracker.io.config import ArmtrackConfig, SyncConfig
    from tracker.live.service import build_pipeline

    sim, frames = live_rolling
    # sync.timeout_s 0.5 s (default 0.1): on a loaded machine a camera process delayed past the
    # default timeout leaves its sets, which says nothing of the rolling shutters; waiting for it does
    pipeline, world = build_pipeline(ArmtrackConfig(sim=sim, sync=SyncConfig(mode=mode, timeout_s=0.5)), progress=False,
                                     sim_images=frames)
    assert pipeline.aligner.cameras["cam2"].rolling["line_delay_s"] == LINE_DELAYS_S["cam2"]
    got = full_sets(pipeline, 90, 3)
    t0, period_s = pipeline.sim.trigger.t0, sim.frames / sim.fps
    trinocular = sum(len(fs.detections) == 3 and not fs.missing for fs, _ in got) / len(got)
    # the bound; measured 100% (idle, default timeout: benchmarks/results.md rolling_shutter)
    assert trinocular > 0.95, f"{100 * trinocular:.0f}% of frame sets had all three cameras"
    e = np.array([1e3 * np.linalg.norm(np.array(j.position_m) - world.true_centers_at((p.timestamp - t0) % period_s)[j.tag_id])
                  for _, p in got for j in p.joints])
    assert len(e) >= 3 * 0.9 * len(got)
    # measured (benchmarks/results.md, rolling_shutter, 300 sets): interpolate p96 ~1.0 mm, as
    # global-shutter cameras; predict (extrapolated views) bounded as for those
    bound_p96 = 1.5 if mode == "interpolate" else 5.0
    assert np.median(e) < 0.3 and np.percentile(e, 96) < bound_p96, (np.median(e), np.percentile(e, 96))

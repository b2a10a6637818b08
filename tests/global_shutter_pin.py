"""Today's positions on global-shutter data, pinned bit for bit (tests/data/global_shutter_pin.json,
written before rolling shutters were modelled): the offline path on a rendered free-running
sequence, fused by nview and pairwise_centroid, and the live aligner in both sync modes.

Re-pinned once, the live part only: a live camera bridges no gap until its period is known
(its 5th frame; tracker/align/aligner.py MIN_PERIOD_FRAMES), so the first three instants of
each mode lost their interpolated or extrapolated cameras (24 rows of 468); every other row
was bit for bit the old pin's."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

PIN = Path(__file__).parent / "data" / "global_shutter_pin.json"
PERIOD = 1 / 30


def _hex(a) -> list[str]:
    return [float(v).hex() for v in np.asarray(a, dtype=np.float64).ravel()]


def offline_record(tmp: Path) -> list:
    from tracker.align.timeline import align_sequence
    from tracker.fuse.noise import NoiseModel
    from tracker.fuse.settings import FusionSettings
    from tracker.fuse.stage import fuse_frameset
    from tracker.io.rig import read_rig
    from tracker.io.scene import read_scene
    from tracker.offline.track import dataset_sources, dataset_timestamps, detect_timelines
    from tracker.sim.dataset import write_dataset
    from tracker.sim.settings import default_sim_settings

    base = default_sim_settings()
    cams = [c.model_copy(update=dict(phase_s=i * PERIOD / 3, timestamp_jitter_s=0.0005,
                                     time_offset_s=0.004 if c.name == "cam1" else 0.0))
            for i, c in enumerate(base.cameras)]
    sim = default_sim_settings(cameras=cams, frames=14, hold_frames=3, move_frames=8)
    ds = write_dataset(sim, tmp / "pin", with_calib=False, progress=False)
    true = read_rig(ds / "rig_true.yaml")
    rig = type(true).from_cameras([c.with_time_offset(0.004 if c.name == "cam1" else 0.0) for c in true])
    scene = read_scene(ds / "scene.json")
    sources = dataset_sources(ds, scene.cameras)
    timelines = detect_timelines(rig, scene, sources, dataset_timestamps(ds, sources), scene.fps, progress=False)
    fusion = FusionSettings()
    noise = NoiseModel.from_cameras(rig.cameras, fusion.pixel_sigma_px)
    out = []
    for mode in ("interpolate", "predict"):
        for fs, _ in align_sequence(timelines, [j.tag_id for j in scene.joints], "cam0", mode):
            for method in ("nview", "pairwise_centroid"):
                for e in fuse_frameset(fs, rig, scene, method, fusion, noise):
                    out.append([mode, fs.frame, method, e.tag_id, list(e.views), _hex(e.position_w),
                                _hex(e.covariance_m2) if e.covariance_m2 is not None else None])
    return out


def live_record() -> list:
    """The live aligner on synthetic detections (a tag moving on a curve, three free-running
    cameras with timestamp noise and a clock offset)."""
    from tracker.align.aligner import TimeAligner
    from tracker.datatypes import TagDetection
    from tracker.live.worker import CameraFrame

    rng = np.random.default_rng(3)
    out = []
    for mode in ("interpolate", "predict"):
        al = TimeAligner(["a", "b", "c"], [1, 2], mode=mode, time_offsets_s={"b": 0.003})
        events = []
        for i, cam in enumerate("abc"):
            for k in range(40):
                t = k / 30 + i * 0.011 + rng.normal(0, 0.0005)
                tt = t - (0.003 if cam == "b" else 0.0)
                dets = []
                for tid in (1, 2):
                    c = np.array([300 + 400 * np.sin(2 * tt + tid), 200 + 150 * tt ** 2 + 100 * tid])
                    corners = c + np.array([[-10, 10], [10, 10], [10, -10], [-10, -10]]) * (1 + 0.1 * tt)
                    dets.append(TagDetection(cam, k, tid, corners, c, 60.0))
                events.append((t + 0.02, CameraFrame(cam, t, k, dets, source_index=k)))
        events.sort(key=lambda e: e[0])
        for now, f in events:
            al.add(f, now=now, live={"a", "b", "c"})
            for s in al.ready({"a", "b", "c"}, now=now):
                fs = s.frame_set
                for cam in sorted(fs.detections):
                    for d in fs.detections[cam]:
                        out.append([mode, fs.frame.__int__(), float(fs.timestamp).hex(), cam, d.tag_id,
                                    _hex(d.points_px), float(d.alignment_sigma_px).hex()])
    return out


if __name__ == "__main__":  # writes the pin (run once, on the code before rolling shutters)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        rec = {"offline": offline_record(Path(d)), "live": live_record()}
    PIN.write_text(json.dumps(rec) + "\n")
    print(len(rec["offline"]), len(rec["live"]), file=sys.stderr)

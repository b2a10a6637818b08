"""What fitting the arm costs per frame set: the joint-angle fit of a four-joint chain
(tracker/arm/fit.py) on real detections of rendered frames, alone and as the difference
it makes to Tracker.fuse. Writes benchmarks/results.md (section arm_fit).

    python benchmarks/arm_fit.py [--frames 30] [--repeats 5]

The frame sets are detected once; each is then fused (and fitted) `repeats` times in
order, so every fit starts from the previous frame set's angles, as it does live.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.arm.fit import ArmFitter  # noqa: E402
from tracker.datatypes import FrameSet  # noqa: E402
from tracker.fuse.pipeline import Tracker  # noqa: E402
from tracker.sim.settings import SimArmSpec, default_sim_settings  # noqa: E402
from tracker.io.scene import JointSpec  # noqa: E402
from tracker.sim.dataset import SimRenderer  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402
from tracker.sim.urdf import sim_arm_spec, write_sim_urdf  # noqa: E402


def frame_sets(sim, scene, rig, n: int) -> list[FrameSet]:
    renderer = SimRenderer(SimWorld(sim))
    tracker = Tracker(rig, scene)
    out = []
    try:
        for f in range(n):
            dets = tracker.detect_all(f, {c: renderer.render(c, f) for c in rig.names})
            out.append(FrameSet(f, f / sim.fps, dets))
            print(f"\rdetected {f + 1}/{n} frame sets", end="", flush=True)
    finally:
        tracker.close()
    print()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    joints = [JointSpec(name=f"joint{k + 1}", tag_id=k + 1, size_m=0.06) for k in range(4)]
    sim = default_sim_settings(joints=joints, arm=SimArmSpec(rigid_tags=True), frames=a.frames, seed=1)
    world = SimWorld(sim)
    tmp = Path(tempfile.mkdtemp())
    write_sim_urdf(sim, tmp / "arm.urdf")
    plain = sim.scene_spec()
    with_arm = plain.model_copy(update={"arm": sim_arm_spec(sim, str(tmp / "arm.urdf"))})
    sets = frame_sets(sim, plain, world.rig, a.frames)
    t_plain = Tracker(world.rig, plain)
    t_arm = Tracker(world.rig, with_arm)
    t_arm.fuse(sets[0])  # the first fit starts from many guesses: timed apart
    fitter = t_arm.arm.fitter
    fitter.q_prev = None
    t0 = time.perf_counter()
    fitter.fit(sets[0], [])
    first_ms = (time.perf_counter() - t0) * 1e3
    # the three alternate frame set by frame set, so that the machine's load hits them alike;
    # the stand-alone fitter follows the same sequence as the tracker's
    solo = ArmFitter(fitter.model, fitter.cameras, fitter.settings)
    solo.fit(sets[0], [])
    fuse_plain, fuse_arm, fit = [], [], []
    for _ in range(a.repeats):
        for fs in sets:
            for fn, acc in ((t_plain.fuse, fuse_plain), (t_arm.fuse, fuse_arm), (lambda f: solo.fit(f, []), fit)):
                t0 = time.perf_counter()
                fn(fs)
                acc.append(time.perf_counter() - t0)
    t_plain.close()
    t_arm.close()
    fuse_plain, fuse_arm, fit = (np.array(x) * 1e3 for x in (fuse_plain, fuse_arm, fit))
    rows = [[name, float(np.median(x)), float(np.percentile(x, 90)), float(np.percentile(x, 99)), len(x)]
            for name, x in (("Tracker.fuse, no arm", fuse_plain), ("Tracker.fuse with the arm fit", fuse_arm),
                            ("arm fit alone (ArmFitter.fit)", fit))]
    added = float(np.median(fuse_arm - fuse_plain))
    table = md_table(["per frame set", "median (ms)", "p90 (ms)", "p99 (ms)", "n"], rows)
    print(table)
    print(f"the arm adds {added:.2f} ms per frame set (median); first fit (many starts) {first_ms:.0f} ms")
    write_section("arm_fit", "## Arm fit cost (benchmarks/arm_fit.py)\n\n"
                  f"Machine: {machine_info()}.\n\n"
                  f"Four-joint chain (the simulator's arm with four tags), three cameras at 1280x720, "
                  f"{a.frames} rendered frame sets detected once, fused {a.repeats} times each in order "
                  "(each fit starts from the previous angles). Target: the arm adds under 3 ms per frame set. "
                  "The machine is shared with other work: absolute times vary by up to 2x between runs.\n\n"
                  f"{table}\n\nThe arm adds **{added:.2f} ms** per frame set (median over frame sets of "
                  f"Tracker.fuse with minus without, timed one after the other). The first fit, from {fitter.settings.n_starts} guesses (no previous angles), took "
                  f"{first_ms:.0f} ms.\n")


if __name__ == "__main__":
    main()

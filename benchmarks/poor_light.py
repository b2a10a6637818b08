"""Poor light and motion blur (issue 12): detection recall, wrong detections, methods and
errors of the whole tracking step (real AprilTag detection on rendered frames, then fusion)
against the exact truth, before and after the recall work, on three scenes:

- poor light, fast arm: 45% light, noise 6 grey levels, 1 px blur, 1/60 s shutter, the arm
  holding 3 frames and swinging in 8 (the wrist blurred by up to ~10 px), cameras at ~1.7 m;
- poor light at 2.7-3.1 m: the same light on the default arm, the cameras moved out to
  2.7, 2.9 and 3.1 m (joint tags ~25 px);
- poor light, the wrist tag occluded in two of the three cameras: one view left for it,
  what the one-view priors (track, rigid link to joint2) are for;
- nominal: the default scene (full light, noise 2, blur 0.6 px, no motion blur), ~1.7 m.

Writes the `poor_light` section of results.md.

    python benchmarks/poor_light.py [--frames 30] [--no-write]
"""

from __future__ import annotations

import argparse
import time

from _common import machine_info, write_section

from tracker.detect.settings import DetectorSettings
from tracker.fuse.settings import FusionSettings
from tracker.sim.evaluate import cameras_moved_to, score_sim_tracking
from tracker.sim.settings import SimOcclusion, default_sim_settings, poor_light

BEFORE = (dict(decode_sharpening=0.25, adaptive_margin=False, research=False), dict(mono_prior=False))
AFTER = ({}, {})


def scenes(frames: int):
    base = default_sim_settings(frames=120, seed=1)
    return [("poor light, fast arm", poor_light(default_sim_settings(frames=120, seed=1, move_frames=8, hold_frames=3)),
             frames, False),
            ("poor light, 2.7-3.1 m", poor_light(cameras_moved_to(base, (2.7, 2.9, 3.1))), frames, True),
            ("poor light, wrist occluded in cam0 and cam2 (one view left)",
             poor_light(default_sim_settings(frames=120, seed=1, occlusions=[
                 SimOcclusion(camera="cam0", tag_id=3), SimOcclusion(camera="cam2", tag_id=3)])), frames, False),
            ("nominal", base, 2 * frames, False)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    rows = []
    for name, sim, n, ref in scenes(args.frames):
        for label, (dopts, fopts) in (("before", BEFORE), ("after", AFTER)):
            t0 = time.perf_counter()
            s = score_sim_tracking(sim, n, DetectorSettings(**dopts), FusionSettings(**fopts), reference=ref)
            r = s.row()
            r["wall_s"] = time.perf_counter() - t0
            print(name, label, {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
            rows.append((name, label, n, r))
    if args.no_write:
        return
    lines = [f"Machine: {machine_info()}. The machine (2 cores) was shared with three other engineers' work while "
             "this ran: detection times are indicative only.", "",
             "Three triggered cameras, true rig, real AprilTag detection on the rendered frames. before = the "
             "settings of issue 12 (decode_sharpening 0.25, fixed min_decision_margin 20, no second look, mono from "
             "the tag size alone); after = today's defaults (sharpening 1.0, margin threshold scaled by the tag's "
             "contrast, second look for missing joint tags, mono with the track and link priors). Pairs: "
             "joint-tag/frame pairs; views: cameras with a correct detection of the tag (centre within 5 px of its "
             "true image); wrong: joint-tag detections further off (in brackets: used in an estimate); NEES: median "
             "e^T C^-1 e over its expected 2.366 (1 = honest; < 1 conservative).", "",
             "| scene | settings | sets | >= 2 views % | reported % | mono % | median mm | p96 mm | < 3 mm % | "
             "mono p96 mm | wrong (used) | second looks / recovered / far | NEES all / mono | detect ms/set |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, label, n, r in rows:
        lines.append(f"| {name} | {label} | {n} | {r['multi_view_pct']:.1f} | {r['reported_pct']:.1f} | "
                     f"{r['mono_pct']:.1f} | {r['median_mm']:.3f} | {r['p96_mm']:.3f} | {r['under_3mm_pct']:.1f} | "
                     f"{r['mono_p96_mm']:.2f} | {r['wrong_detections']} ({r['wrong_used']}) | "
                     f"{r['second_looks']} / {r['recovered']} / {r['far_rejections']} | "
                     f"{r['nees_ratio']:.2f} / {r['mono_nees_ratio']:.2f} | {r['detect_ms_per_set']:.1f} |")
    far = [r for name, label, n, r in rows if "2.7" in name]
    if far:
        lines += ["", "Poor light at 2.7-3.1 m, against a full-resolution search of every image with no margin "
                  "threshold (what can be seen): " + "; ".join(
                      f"{label}: {r['reference_multi_view_pct']:.1f}% of pairs seen by >= 2 cameras there, joints "
                      f"reported where they are: " + ", ".join(f"{j} {v:.0f}%" for j, v in
                                                              r["reported_where_visible_pct"].items())
                      for (name, label, n, _), r in zip([x for x in rows if "2.7" in x[0]], far))]
    write_section("poor_light", "\n".join(lines))


if __name__ == "__main__":
    main()

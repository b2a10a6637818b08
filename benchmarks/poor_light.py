"""Poor light and motion blur (issue 12): detection recall, wrong detections, methods and
errors of the whole tracking step on the simulator's poor-light scene (45% light, noise 6
grey levels, 1 px blur, 1/60 s shutter) and on the nominal scene, for a few detector
settings. Writes the `poor_light` section of results.md.

    python benchmarks/poor_light.py [--frames 60] [--no-write] [--only LABEL ...]
"""

from __future__ import annotations

import argparse
import time

from _common import machine_info, write_section

from tracker.io.config import DetectorConfig, FusionConfig, default_sim_settings, poor_light
from tracker.sim.evaluate import score_sim_tracking

# label -> (detector overrides, fusion overrides)
VARIANTS = {
    "before (issue 12 defaults: sharpening 0.25, margin 20, no re-search, mono from tag size)":
        (dict(decode_sharpening=0.25, min_decision_margin=20.0, adaptive=False, research=False),
         dict(mono_prior=False)),
    "after (defaults)": ({}, {}),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--only", nargs="*")
    args = ap.parse_args()
    rows = []
    for scene_name, sim in (("poor light", poor_light(default_sim_settings(frames=120, seed=1))),
                            ("nominal", default_sim_settings(frames=120, seed=1))):
        for label, (dopts, fopts) in VARIANTS.items():
            if args.only and not any(o in label for o in args.only):
                continue
            t0 = time.perf_counter()
            s = score_sim_tracking(sim, args.frames, DetectorConfig(**dopts), FusionConfig(**fopts))
            r = s.row()
            r["wall_s"] = time.perf_counter() - t0
            print(scene_name, label, {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
            rows.append((scene_name, label, r))
    if args.no_write:
        return
    lines = [f"Machine: {machine_info()}. The machine was shared with three other engineers' work while this ran "
             f"(2 cores): wall times are indicative only.", "",
             f"{args.frames} frame sets, three triggered cameras at ~1.7 m, true rig, real AprilTag detection on the "
             "rendered frames. Pairs: joint-tag/frame pairs; views: cameras with a correct detection of the tag "
             "(centre within 5 px of its true image); wrong: detections further off (used: in an estimate's views); "
             "NEES ratio: median of e^T C^-1 e over its expected 2.366 (1 = honest covariances).", "",
             "| scene | settings | >= 2 views % | reported % | mono % | median mm | p96 mm | under 3 mm % | "
             "mono p96 mm | nview p96 mm | wrong (used) | NEES ratio | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for scene_name, label, r in rows:
        lines.append(f"| {scene_name} | {label} | {r['multi_view_pct']:.1f} | {r['reported_pct']:.1f} | "
                     f"{r['mono_pct']:.1f} | {r['median_mm']:.3f} | {r['p96_mm']:.3f} | {r['under_3mm_pct']:.1f} | "
                     f"{r['mono_p96_mm']:.2f} | {r['nview_p96_mm']:.3f} | {r['wrong_detections']} ({r['wrong_used']}) | "
                     f"{r['nees_ratio']:.2f} | {r['wall_s']:.0f} |")
    write_section("poor_light", "\n".join(lines))


if __name__ == "__main__":
    main()

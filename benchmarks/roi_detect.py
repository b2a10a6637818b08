"""What a camera process spends on detection per frame: the ROI tracker (tracker/detect/roi.py)
at the library's AprilTag thresholds against the raised ones (crops at half the tag's
contrast, full-frame searches at 15 grey levels, second looks at a quarter), on the same
rendered frames, and the detections of both compared tag by tag and corner by corner.

    python benchmarks/roi_detect.py [--repeats 5] [--no-write]

Scenes: the six-camera, six-tag rig of the live benchmarks (1280x720, ~35-48 px tags), the
three-camera rig in poor light with a fast arm (45% light, noise 6 grey levels, motion blur),
the same at 25% light, and in poor light at 2.7-3.1 m (~25 px tags). Costs are CPU time
(time.process_time) of detect() over each camera's frames in order (as offline, every search
on the frame itself), medians of interleaved repeats; the full-frame search costs are of
single searches of the first frame of every camera. Writes the `roi_detect` section.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

from tracker.detect.detector import TagDetector  # noqa: E402
from tracker.detect.roi import RoiDetector  # noqa: E402
from tracker.detect.settings import DetectorSettings  # noqa: E402
from tracker.sim.evaluate import cameras_moved_to  # noqa: E402
from tracker.sim.live import prerender  # noqa: E402
from tracker.sim.scene import SimWorld  # noqa: E402
from tracker.sim.settings import default_sim_settings, poor_light  # noqa: E402

LIBRARY = DetectorSettings(crop_contrast_fraction=0.0, search_min_white_black_dn=5)
RAISED = DetectorSettings()


def scenes(frames: int) -> dict[str, tuple[object, set[int]]]:
    from throughput import sim_with

    fast = dict(frames=frames, seed=1, move_frames=8, hold_frames=3)
    return {
        "6 cameras x 6 tags (live benchmark rig)": (sim_with(6, 6, frames), set(range(1, 7))),
        "poor light, fast arm": (poor_light(default_sim_settings(**fast)), {1, 2, 3}),
        "25% light, fast arm": (poor_light(default_sim_settings(**fast)).model_copy(update={"light_level": 0.25}),
                                {1, 2, 3}),
        "poor light, 2.7-3.1 m": (poor_light(cameras_moved_to(default_sim_settings(frames=frames, seed=1),
                                                              (2.7, 2.9, 3.1))), {1, 2, 3}),
    }


def track(settings: DetectorSettings, frames: dict[str, list[np.ndarray]], wanted: set[int]):
    """(CPU s per frame, detections: camera -> [tag id -> corners]) of ROI tracking every
    camera: the first frame's full-frame search, then crops and second looks only (no
    further full-frame search: live, those run in a background thread and back off)."""
    cpu, frames_n, out = 0.0, 0, {}
    for cam, imgs in frames.items():
        det = RoiDetector(settings, wanted, retry_interval_s=1e9, discover_async=False)
        first = {d.tag_id: d.corners_px for d in det.detect(imgs[0], cam, 0) if d.tag_id in wanted}
        t0 = time.process_time()
        out[cam] = [first] + [{d.tag_id: d.corners_px for d in det.detect(img, cam, k) if d.tag_id in wanted}
                              for k, img in enumerate(imgs[1:], 1)]
        cpu += time.process_time() - t0
        frames_n += len(imgs) - 1
        det.close()
    return cpu / frames_n, out


def compare(a: dict, b: dict) -> tuple[int, int, float]:
    """(detections in one and not the other, found in both, largest corner difference px)."""
    only, both, worst = 0, 0, 0.0
    for cam in a:
        for x, y in zip(a[cam], b[cam]):
            only += len(set(x) ^ set(y))
            for t in set(x) & set(y):
                both += 1
                worst = max(worst, float(np.abs(x[t] - y[t]).max()))
    return only, both, worst


def full_search_ms(frames: dict[str, list[np.ndarray]], decimate: float, threshold: int, repeats: int) -> float:
    det = TagDetector(DetectorSettings(quad_decimate=decimate))
    det.set_min_white_black_diff(threshold)
    first = [imgs[0] for imgs in frames.values()]
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        for img in first:
            det.detect(img)
        times.append((time.process_time() - t0) / len(first))
    det.close()
    return float(np.median(times)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="rendered frame sets per scene")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-write", action="store_true")
    a = ap.parse_args()
    rows, search_rows = [], []
    for label, (sim, wanted) in scenes(a.frames).items():
        frames = prerender(SimWorld(sim), progress=True)
        lib, new = [], []
        for _ in range(a.repeats):  # interleaved
            t, det_lib = track(LIBRARY, frames, wanted)
            lib.append(t)
            t, det_new = track(RAISED, frames, wanted)
            new.append(t)
        only, both, worst = compare(det_lib, det_new)
        ms_lib, ms_new = np.median(lib) * 1e3, np.median(new) * 1e3
        rows.append([label, f"{ms_lib:.2f}", f"{ms_new:.2f}", f"{ms_lib / ms_new:.2f}", both, only, f"{worst:.1g}"])
        print(rows[-1], flush=True)
        if label.startswith("6 cameras"):
            for dec in (2.0, 1.0):
                s_lib = full_search_ms(frames, dec, 5, a.repeats)
                s_new = full_search_ms(frames, dec, RAISED.search_min_white_black_dn, a.repeats)
                search_rows.append([f"quad_decimate {dec:g}", f"{s_lib:.1f}", f"{s_new:.1f}", f"{s_lib / s_new:.1f}"])
                print(search_rows[-1], flush=True)
    body = "\n".join([
        "## Detection per frame: library against raised AprilTag thresholds (benchmarks/roi_detect.py)", "",
        f"Machine: {machine_info()}", "",
        f"ROI tracking of every camera's {a.frames} rendered frames (1280x720): CPU time per frame of crops and "
        "second looks after the first frame's search, no retry searches (live, those run in a background thread and "
        "back off); a frame on which no tag is tracked any more (the fast arm's blur) runs its own full-frame search, "
        "as live. Medians of "
        f"{a.repeats} interleaved repeats. Library: min_white_black_diff 5 everywhere; raised (the defaults): crops at "
        f"{RAISED.crop_contrast_fraction:g} x the tag's contrast (again at 5 when a tag is missed), full-frame searches "
        f"at {RAISED.search_min_white_black_dn}, second looks at a quarter of the contrast.", "",
        md_table(["scene", "library ms/frame", "raised ms/frame", "speed-up", "tags found by both",
                  "found by one only", "largest corner difference px"], rows), "",
        "One full-frame search (the first frame of each of the six cameras):", "",
        md_table(["search", "library ms", "raised ms", "speed-up"], search_rows), ""])
    print(body)
    if not a.no_write:
        write_section("roi_detect", body)


if __name__ == "__main__":
    main()

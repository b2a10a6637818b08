"""Before and after, same machine, same run: the live service of an older revision and of
this one, run alternately on the same pre-rendered frames (benchmarks/throughput.py's
`run` of each revision, in a subprocess with that revision's code first on the path).

    python benchmarks/live_compare.py --before REV [--runs 3] [--seconds 8]

The frames are played forwards then backwards (no jump at the loop; see throughput.ping_pong).
Rows: three cameras at 60 fps paced (latency capture -> WebSocket), the same with a Rerun
recording, lockstep (the maximum rate), and six cameras with six tags at 60 fps paced.
Medians over the runs; each run of one revision is followed by the same run of the other.
Writes the section `live_compare` of benchmarks/results.md.
"""

from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

# Warm-up before measuring: every camera process must be up and delivering. Six spawned
# camera processes (each importing numpy, OpenCV, the detector, the service) take ~15 s of
# a 2-core machine to start, and frame sets are not fused until all are up: with the old
# 3 s warm-up the six-camera row measured the start-up (sets/s low, latency a backlog's).
ROWS = {  # label: (cameras, tags, run() keyword arguments)
    "3 cameras x 3 tags, 60 fps paced": (3, 3, {"lockstep": False, "fps": 60.0, "warmup_s": 8.0}),
    "3 x 3, 60 fps paced + Rerun save": (3, 3, {"lockstep": False, "fps": 60.0, "rerun": True, "warmup_s": 8.0}),
    "3 x 3, lockstep (maximum rate)": (3, 3, {"lockstep": True, "warmup_s": 8.0}),
    "6 cameras x 6 tags, 60 fps paced": (6, 6, {"lockstep": False, "fps": 60.0, "warmup_s": 20.0}),
}

CHILD = r"""
import json, pickle, sys

if __name__ == "__main__":  # camera and server processes are spawned: they re-import this file
    tree, frames_path, n_cams, n_joints, n_frames, seconds, kw = sys.argv[1:8]
    sys.path[:0] = [tree, tree + "/tests", tree + "/benchmarks"]
    import throughput as T
    sim = T.sim_with(int(n_cams), int(n_joints), int(n_frames))
    with open(frames_path, "rb") as f:
        frames = pickle.load(f)
    r = T.run(sim, frames, float(seconds), **json.loads(kw))
    print("RESULT " + json.dumps(r), flush=True)
"""


def frames_file(n_cams: int, n_joints: int, n_frames: int) -> Path:
    """The simulator's frames for this rig, rendered once and kept in the temp folder, played
    forwards then backwards (throughput.ping_pong: no jump at the loop)."""
    path = Path(tempfile.gettempdir()) / f"armtrack-frames-{n_cams}x{n_joints}-{n_frames}-pingpong.pkl"
    if not path.exists():
        from throughput import ping_pong, sim_with

        from tracker.sim.live import prerender
        from tracker.sim.scene import SimWorld

        frames = ping_pong(prerender(SimWorld(sim_with(n_cams, n_joints, n_frames)), progress=True))
        path.write_bytes(pickle.dumps(frames, protocol=5))
    return path


def run_tree(tree: Path, frames: Path, n_cams: int, n_joints: int, n_frames: int, seconds: float, kw: dict) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(CHILD)
    out = subprocess.run([sys.executable, f.name, str(tree), str(frames), str(n_cams), str(n_joints), str(n_frames),
                          str(seconds), json.dumps(kw)], capture_output=True, text=True, cwd=tree,
                         env={"PYTHONPATH": "", "PATH": "/usr/bin:/bin", "HOME": str(Path.home())}, timeout=600)
    Path(f.name).unlink()
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{tree}: run failed:\n{out.stderr[-3000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, help="the older revision (git rev)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--frames", type=int, default=60, help="pre-rendered frame sets per camera (looped)")
    ap.add_argument("--rows", help="comma-separated row numbers to run (default all)")
    a = ap.parse_args()
    before = Path(tempfile.mkdtemp(prefix="armtrack-before-"))
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(before), a.before], check=True,
                   capture_output=True)
    rows = list(ROWS.items())
    if a.rows:
        rows = [rows[int(k)] for k in a.rows.split(",")]
    results: dict[str, dict[str, list[dict]]] = {label: {"before": [], "after": []} for label, _ in rows}
    try:
        for k in range(a.runs):
            for label, (nc, nj, kw) in rows:
                fr = frames_file(nc, nj, a.frames)
                for which, tree in (("before", before), ("after", ROOT)):
                    r = run_tree(tree, fr, nc, nj, a.frames, a.seconds, kw)
                    results[label][which].append(r)
                    print(f"run {k + 1} {which:6s} {label}: {r['sets_per_s']:.1f} sets/s, WS p50 {r['p50_ms']:.1f} ms, "
                          f"p99 {r['p99_ms']:.1f} ms, fuse {r['fuse_ms']:.2f} ms/set", flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(before)], capture_output=True)

    def med(rs, key):
        return float(np.median([r[key] for r in rs]))

    table = []
    for label, rr in results.items():
        b, n = rr["before"], rr["after"]
        table.append([label, med(b, "sets_per_s"), med(n, "sets_per_s"), med(b, "p50_ms"), med(n, "p50_ms"),
                      med(b, "p99_ms"), med(n, "p99_ms"), med(b, "fuse_ms"), med(n, "fuse_ms")])
    body = ["## Live service before and after (benchmarks/live_compare.py)", "",
            f"Machine: {machine_info()}", "",
            f"`{a.before}` (before) against this revision (after), each run of one followed by the same run of the other, "
            f"{a.runs} runs, {a.seconds:.0f} s measured per run after a warm-up (8 s, six cameras 20 s: every camera process up); medians. Simulated cameras 1280x720 "
            "(pre-rendered, played forwards then backwards in a loop, triggered), camera processes, detection with ROI tracking, nview fusion, one "
            "WebSocket client in a process of its own; latency from capture to the client's receipt.", "",
            md_table(["run", "sets/s before", "sets/s after", "WS p50 ms before", "WS p50 ms after", "WS p99 ms before",
                      "WS p99 ms after", "fuse ms/set before", "fuse ms/set after"], table), ""]
    lock = next((r for r in table if "lockstep" in r[0]), None)
    if lock:
        body.append(f"- Maximum rate: {lock[2]:.1f} sets/s after vs {lock[1]:.1f} before = {lock[2] / lock[1]:.2f}x.")
    text = "\n".join(body)
    print(text)
    write_section("live_compare", text)


if __name__ == "__main__":
    main()

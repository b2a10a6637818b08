"""How long `armtrack demo` takes to answer, as a user runs it: the first start (an empty
frame cache: the one-time render) and the following ones (frames read from the cache).

    python benchmarks/demo_start.py              # 1 cold + 5 cached starts of configs/sim.yaml
    python benchmarks/demo_start.py --cached 3

For each start: seconds from launching the command until /v1/health answers, and until
/v1/joints first reports every joint (the page shows values). Medians of the cached starts
are written to benchmarks/results.md (section demo_start) with the machine and its load.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent / "armtrack"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_once(cache: Path, workdir: Path, config: Path, n_joints: int) -> tuple[float, float]:
    """(s until /v1/health answers, s until /v1/joints has every joint) for one demo start."""
    port = _free_port()
    t0 = time.monotonic()
    proc = subprocess.Popen([str(BIN), "demo", "--config", str(config), "--duration", "60", "--port", str(port),
                             "--cache-dir", str(cache), "--rerun", "save", str(workdir / "demo.rrd")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=workdir)
    health = joints = None
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=1.0) as http:
            while proc.poll() is None and time.monotonic() - t0 < 600 and joints is None:
                try:
                    if health is None:
                        http.get("/v1/health")
                        health = time.monotonic() - t0
                    r = http.get("/v1/joints")
                    if r.status_code == 200 and len(r.json().get("joints", {})) >= n_joints:
                        joints = time.monotonic() - t0
                except httpx.HTTPError:
                    pass
                time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(60)
    if health is None or joints is None:
        raise SystemExit(f"the demo did not answer (exit code {proc.returncode})")
    return health, joints


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cached", type=int, default=5, help="cached starts after the cold one (default 5)")
    ap.add_argument("--config", default=str(REPO / "configs" / "sim.yaml"))
    args = ap.parse_args()
    from tracker.io.config import load_config

    n_joints = len(load_config(args.config).scene_spec().joints)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = tmp / "cache"
        load0 = os.getloadavg()[0]
        cold = start_once(cache, tmp, Path(args.config), n_joints)
        print(f"cold start (one-time render): health after {cold[0]:.2f} s, every joint after {cold[1]:.2f} s")
        cached = []
        for k in range(args.cached):
            cached.append(start_once(cache, tmp, Path(args.config), n_joints))
            print(f"cached start {k + 1}/{args.cached}: health after {cached[-1][0]:.2f} s, "
                  f"every joint after {cached[-1][1]:.2f} s")
        load1 = os.getloadavg()[0]
    med_h = statistics.median(h for h, _ in cached)
    med_j = statistics.median(j for _, j in cached)
    rows = [["cold (one-time render)", cold[0], cold[1]],
            [f"cached, median of {len(cached)}", med_h, med_j],
            ["cached, worst", max(h for h, _ in cached), max(j for _, j in cached)]]
    body = (f"## demo_start\n\n`python benchmarks/demo_start.py` ({Path(args.config).name}); machine: {machine_info()}; "
            f"load average {load0:.1f} before, {load1:.1f} after.\n\n"
            + md_table(["start", "server answers (s)", "every joint reported (s)"], rows)
            + "\n\nTarget (issue 15): a cached start answers in under 5 s.\n")
    print(body)
    write_section("demo_start", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The test suite on a busy machine: `make test` N times in a row while busy-loop processes
(one per core) keep every core busy, as when a user's computer, or CI's, runs another job.

    python benchmarks/busy_suite.py                 # 3 runs of the whole suite
    python benchmarks/busy_suite.py --runs 1 --pytest-args "tests/test_config.py"

Prints each run's wall time and pass/fail, keeps each run's output in out/busy_suite/, and
writes the table to benchmarks/results.md (section busy_suite). Exit code 0 only if every
run passed. The busy loops are stopped however the runs end (Ctrl-C included).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, md_table, write_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SUMMARY = re.compile(r"^=*\s*(.*\b(passed|failed|error|errors|skipped)\b.*) in ([\d.]+)s", re.MULTILINE)


def start_busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def stop_busy(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def run_once(k: int, pytest_args: str, logs: Path) -> dict:
    """One `make test`; its wall time (s), exit code, pytest's summary line and log file."""
    log = logs / f"run{k}.log"
    env = {**os.environ, "PYTEST_ARGS": pytest_args} if pytest_args else dict(os.environ)
    t0 = time.monotonic()
    with open(log, "w") as fh:
        rc = subprocess.run(["make", "test"], cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, env=env).returncode
    wall = time.monotonic() - t0
    found = SUMMARY.findall(log.read_text())
    summary = found[-1][0].strip(" =") if found else "(no pytest summary: see the log)"
    return {"run": k, "wall_s": wall, "rc": rc, "summary": summary, "log": log}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="make test this many times in a row (default 3)")
    ap.add_argument("--busy", type=int, default=os.cpu_count() or 2,
                    help="busy-loop processes (default one per core: %(default)s)")
    ap.add_argument("--pytest-args", default=os.environ.get("PYTEST_ARGS", ""),
                    help="passed to make test as PYTEST_ARGS (default: $PYTEST_ARGS, i.e. the whole suite)")
    ap.add_argument("--no-write", action="store_true", help="do not write benchmarks/results.md")
    a = ap.parse_args()
    if a.runs < 1 or a.busy < 0:
        ap.error("--runs must be >= 1 and --busy >= 0")
    logs = REPO / "out" / "busy_suite"
    logs.mkdir(parents=True, exist_ok=True)
    selection = a.pytest_args or "the whole suite"
    print(f"make test x{a.runs} ({selection}) with {a.busy} busy-loop processes on {os.cpu_count()} cores; "
          f"logs in {logs}/", flush=True)
    results = []
    busy = start_busy(a.busy)
    try:
        for k in range(1, a.runs + 1):
            r = run_once(k, a.pytest_args, logs)
            results.append(r)
            print(f"run {k}/{a.runs}: {'passed' if r['rc'] == 0 else 'FAILED'} in {r['wall_s'] / 60:.1f} min "
                  f"({r['wall_s']:.0f} s): {r['summary']}", flush=True)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
    finally:
        stop_busy(busy)
    if not results:
        return 1
    ok = all(r["rc"] == 0 for r in results)
    if not a.no_write:
        rows = [[r["run"], "pass" if r["rc"] == 0 else "FAIL", round(r["wall_s"] / 60, 1), r["summary"]]
                for r in results]
        body = "\n".join([
            "## Test suite on a busy machine (benchmarks/busy_suite.py)",
            "",
            f"`make test` {len(results)} time(s) in a row ({selection}) while {a.busy} busy-loop processes kept "
            f"the {os.cpu_count()} cores busy. {'Every run passed.' if ok else 'NOT every run passed.'}",
            "",
            md_table(["run", "result", "wall time (min)", "pytest summary"], rows),
            "",
            f"Machine: {machine_info()}.",
        ])
        write_section("busy_suite", body)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

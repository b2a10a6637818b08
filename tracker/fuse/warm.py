"""Compile fusion's numba code once, ahead of use: `python -m tracker.fuse.warm`.

The compiled nview kernel (nview_kernel.py) and the square fit (square_gn.py) take ~30 s of
CPU to compile on a small machine the first time they run; numba caches the result
(`__pycache__` beside the sources, or NUMBA_CACHE_DIR), and later processes load it in
~0.3 s. Without this step the first frame set of a fresh install would wait for the
compiler: `make venv` and the Docker image run it after installing.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from tracker.datatypes import TagDetection
from tracker.fuse.fusion import fuse_joints
from tracker.fuse.settings import FusionSettings
from tracker.geometry.camera import Camera, Intrinsics, look_at
from tracker.geometry.transforms import make_transform, tag_corners_local, transform_points


def _synthetic_joints() -> tuple[list, dict[str, Camera]]:
    """One tag seen by three cameras (every path of the kernel's gate and fit), one by one."""
    target = np.array([0.0, 0.0, 0.3])
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    cams = {f"c{i}": Camera(f"c{i}", Intrinsics(K, [0.0] * 5, (1280, 720)), *look_at(np.array(p), target))
            for i, p in enumerate([(1.5, 0.0, 1.0), (0.0, 1.6, 1.2), (-1.4, -0.3, 0.9)])}
    size = 0.06
    corners_w = transform_points(make_transform(np.eye(3), target), tag_corners_local(size))
    dets = {}
    for name, cam in cams.items():
        px = cam.project(corners_w)
        dets[name] = TagDetection(name, 0, 1, px, px.mean(axis=0), 100.0)
    return [("joint1", 1, size, dets), ("joint2", 1, size, {"c0": dets["c0"]})], cams


def warm_up() -> float:
    """Run fusion once on both nview paths (compiled kernel, numpy path with its compiled
    square fit); returns the seconds it took (the compile, when nothing was cached)."""
    t0 = time.perf_counter()
    joints, cams = _synthetic_joints()
    for compiled in (True, False):
        out = fuse_joints(joints, cams, "nview", FusionSettings(compiled=compiled))
        if out[0] is None or out[0].method != "nview":
            raise RuntimeError("fusion warm-up: the synthetic tag was not fused")
    return time.perf_counter() - t0


def main() -> None:
    print("compiling fusion's numba code once (cached for later runs; ~30 s on a small machine the first time)...",
          file=sys.stderr, flush=True)
    print(f"fusion compiled in {warm_up():.1f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
